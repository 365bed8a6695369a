"""ALADIN's coordinator: the coordination QP of each iteration, and the ways to its solution.

``Coordinator._coordinate`` assembles the QP from the areas' local steps and solves it
whole by active sets over the KKT solves of ``solver.aladin.kkt`` (guessing rounds from
the last working set, PIQP on the convexified QP, the primal active-set method, a proximal
term or the convexified QP's step where the exact QP does not settle, and the exact step's
second-order correction), or in the coupling space over ``solver.condense``
(``_coordinate_condensed``, ``_coordinate_interior``). The coordinators return what they
did (``CoupledStep``, ``Proximal``, ``Corrected``); ``_coordinate`` returns the QP's answer
(``Step``) and keeps the record of what it took (``Coordination``) for the iteration's
history. ``Coordinator`` is ``AladinSolver``'s base (``solver.aladin.solver`` runs the
iterations).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp

from solver import condense
from solver.agents import LocalStep
from solver.aladin.kkt import _block_diag, _Kkt
from solver.aladin.settings import AladinSettings
from solver.distributed import DistributedSolver, admittance_weight
from solver.network import Network

log = logging.getLogger("dempc.aladin")


class _Qp(NamedTuple):
    """One coordination QP's data (see ``Coordinator._coordinate``)."""

    m_rows: sp.csr_matrix  # [J_ineq; I]
    j_eq: sp.csr_matrix
    h: sp.csc_matrix
    u: sp.csc_matrix  # the Hessian is h + u u' (see _Kkt)
    a: sp.csc_matrix
    grad: np.ndarray
    y: np.ndarray
    lam: np.ndarray
    mu: np.ndarray  # per consensus row
    r_eq: np.ndarray
    m_lo: np.ndarray
    m_hi: np.ndarray
    fixed: np.ndarray
    base: int  # offset of the working rows' multipliers in the KKT solution
    kkt: _Kkt  # the KKT matrix but for the working rows, assembled once per QP


class Step(NamedTuple):
    """A coordination QP's answer: per area dy and the multipliers of g, the consensus rows'
    multipliers, and per area the multipliers of the variable bounds (None from the
    condensed and interior coordinators, whose areas keep theirs)."""

    dys: list[np.ndarray]
    lam_qp: np.ndarray
    kappa: list[np.ndarray]
    kappa_x: list[np.ndarray] | None


class Corrected(NamedTuple):
    """The exact QP's step with its second-order correction (``Coordinator._second_order``):
    dy, the KKT solution and its working rows, and the wall time of the areas' call."""

    dy: np.ndarray
    sol: np.ndarray
    used: np.ndarray
    area_wall: float


@dataclass(frozen=True)
class AreaTime:
    """A coordination's calls of the areas: their wall time and, per call, the slowest
    area's own seconds, summed."""

    wall: float = 0.0
    slowest: float = 0.0

    def __add__(self, other: AreaTime) -> AreaTime:
        return AreaTime(self.wall + other.wall, self.slowest + other.slowest)


@dataclass(frozen=True)
class CoupledStep:
    """What a coupling-space coordinator did: its step (None where it did not settle or
    converge: the full QP then decides), its rounds or iterations, the areas' time."""

    step: Step | None
    rounds: int
    areas: AreaTime


@dataclass(frozen=True)
class Proximal:
    """The exact QP with a proximal term 1/2 delta |dy|^2 that settled
    (``Coordinator._proximal``): that QP, its solution (dy, the KKT solution, its working
    rows) and delta."""

    qp: _Qp
    solution: tuple[np.ndarray, np.ndarray, np.ndarray]
    delta: float


@dataclass(frozen=True)
class Coordination:
    """What one coordination did: its answer (``step``) and what ``AladinSolver.solve``
    records of it in the iteration's history."""

    step: Step
    # The QP's own step per area, before its second-order correction: what the model and
    # step stopping tests measure.
    qp_step: list[np.ndarray]
    flipped: bool  # the QP had the convexified Hessians
    corrected: bool  # its step had the second-order correction
    prox: float  # the proximal term's delta (``Coordinator._proximal``; 0: none)
    rounds: int  # the condensed or interior coordinator's rounds or iterations (0: full QP alone)
    areas: AreaTime


class Coordinator(DistributedSolver):
    """ALADIN's coordinator on the distributed solver's partition and agents: the settings,
    the coordination QP of each iteration and its last working set (the next QP's first
    guess, also across MPC steps)."""

    def __init__(
        self,
        net: Network,
        T: int,
        dt_h: float,
        settings: AladinSettings | None = None,
        executor: str = "serial",
        ray_address: str | None = None,
        cost_scale: float | None = None,
    ) -> None:
        s = settings or AladinSettings()
        super().__init__(net, T, dt_h, s.ipopt, executor, ray_address, cost_scale or s.cost_scale,
                         prox_admittance_power=s.prox_admittance_power,
                         loose_tol=s.loose_tol)
        if s.coordinator == "auto":
            n_vars = sum(m.layout.n for m in self.part.models)
            s = replace(s, coordinator="interior" if n_vars >= s.interior_from else "full")
        self.settings = s
        self.mu_weight = admittance_weight(self.part, s.slack_admittance_power)
        # The coordination QP's last working set (lower, upper), the next QP's first guess,
        # and the inequality rows of g it was over (the rows of M before the bounds).
        self._last_work: tuple[np.ndarray, np.ndarray] | None = None
        self._last_ineq: np.ndarray | None = None

    # ------------------------------------------------------------------------------
    def _coordinate(
        self, steps: list[LocalStep], ys: list[np.ndarray], lam: np.ndarray, mu: float,
        cons_viol: float, loose: bool = False,
    ) -> Coordination:
        """The coordination QP, with its limits handled by active sets over sparse KKT solves:
        its answer and what it took (``Coordination``).

        min sum 1/2 dy' H dy + g' dy + lam' s + 1/2 s' diag(mu w) s   (w: admittance weights)
        s.t. sum A (y + dy) = s                    (consensus, slack s)
             J_eq dy = b_eq - h(y)                 (equality rows of the local problems)
             l <= M dy <= u,  M = [J_ineq; I]      (linearized inequalities and the bounds)
        For a working set W of rows of M held at a limit, one sparse solve of
        [H  A'     C'] [dy    ]   [-g           ]
        [A  -I/mu  0 ] [lam_qp] = [-A y - lam/mu]      C = [J_eq; M_W]
        [C  0      0 ] [kappa ]   [r            ]
        gives the QP's solution if dy meets the other rows and the multipliers of W have the
        right signs (the KKT conditions). W comes from, in turn: the last QP's working set
        with a few primal-dual rounds; PIQP's interior-point solution while the QP is convex
        (flipped Hessians); or the primal active-set method (Nocedal & Wright, Alg. 16.3)
        from the rows within ``active_tol`` of a limit. Weakly active limits (the bus energy
        state, Q limits, the two ends of a congested line) switch here, where the coupled
        problem decides, not in the local steps.
        """
        s = self.settings
        # Loose local solutions (``AladinSettings.loose_tol``) keep the convexified QP: its
        # rows near their limits are only known to the loose tol, and the exact QP's primal
        # active-set method ran 500 rounds unsettled from such a guess (case300, 8 areas).
        flip = cons_viol > s.flip_until or loose
        mu = mu * self.mu_weight
        areas, rounds, prox = AreaTime(), 0, 0.0
        work0 = self._last_work  # the last QP's final working set, before this QP's guesses
        if s.coordinator in ("condensed", "interior"):
            run = (self._coordinate_condensed if s.coordinator == "condensed"
                   else self._coordinate_interior)
            coupled = run(lam, mu, flip)
            areas, rounds = coupled.areas, coupled.rounds
            if coupled.step is not None:
                return Coordination(
                    step=coupled.step, qp_step=coupled.step.dys, flipped=flip,
                    corrected=False, prox=prox, rounds=rounds, areas=areas)
            steps = self.pool.call("full_step", [() for _ in steps])

        h, u, took = self._hessians(steps, s.convexify if flip else None)
        areas += took
        a = self.consensus
        jac = _block_diag([st.jac for st in steps]).tocsr()
        grad = np.concatenate([st.grad for st in steps])
        y = np.concatenate(ys)
        gv = np.concatenate([st.g for st in steps])
        lbg, ubg, lo, hi = self._lbg, self._ubg, self._lo, self._hi
        n, nc, n_g = h.shape[0], a.shape[0], jac.shape[0]
        eq = np.flatnonzero(lbg == ubg)
        ineq = np.flatnonzero(lbg != ubg)
        j_eq = jac[eq]
        m_rows = sp.vstack([jac[ineq], sp.identity(n, format="csr")], format="csr")
        m_lo = np.r_[lbg[ineq] - gv[ineq], lo - y]
        m_hi = np.r_[ubg[ineq] - gv[ineq], hi - y]
        fixed = m_lo == m_hi
        base = n + nc + eq.size  # where the working rows' multipliers start in sol
        self._last_ineq = ineq
        # Near convergence the active set settles, so the last one is usually right.
        qp = _Qp(m_rows, j_eq, h, u, a, grad, y, lam, mu, lbg[eq] - gv[eq], m_lo, m_hi, fixed,
                 base, _Kkt(h, u, a, j_eq, m_rows, mu))
        # Without a last working set (a cold solve's first QP) the rows near their limits
        # are a poor guess: a convex QP goes to PIQP at once (on the 1,000-bus feeder the
        # guessing rounds took 3 KKT solves, 2 of them singular and solved again whole).
        guess = self._qp_guess(qp, from_limits=not flip)
        interior = None  # PIQP's working set and point, the active-set method's start
        convex = qp
        if guess is None:
            # An interior-point solve of the convex QP (flipped Hessians) finds its active set
            # in one go, which the exact KKT solve of the guess then confirms and polishes.
            # Once the Hessians are no longer flipped, the flipped QP's active set is still
            # a guess worth one PIQP solve before the primal active-set method's rounds.
            if not flip:
                h_c, u_c, took = self._hessians(steps, s.convexify)
                areas += took
                convex = qp._replace(h=h_c, u=u_c)
            interior = self._qp_interior(convex, ineq.size)
            if interior is not None:
                self._last_work = interior[:2]
                guess = self._qp_guess(qp)
        if guess is not None:
            dy, sol, used = guess
            qp_rounds, on_exact = 0, True
        else:
            dy, sol, used, qp_rounds, settled = self._qp_active_set(qp, interior)
            on_exact = settled  # (else a proximal step or the convexified QP's, below)
            if not settled and not flip:
                prox_qp = self._proximal(qp, work0)
                if prox_qp is not None:
                    qp, (dy, sol, used), prox = prox_qp.qp, prox_qp.solution, prox_qp.delta
                    on_exact = True
            if not on_exact and interior is not None:
                # The exact QP's rounds did not settle (its Hessian is indefinite: they can
                # cycle, and their last point is no step at all; case2869pegase's at
                # ALADIN's iteration 17 threw consensus from 9e-6 back to 1.5e-3), nor did
                # the proximal QP's: the convexified QP's solution is a step ALADIN can
                # take. Where the QP is the convexified one and its rounds did not settle
                # (they cycled: case2869pegase on a random partition into 6 areas), PIQP's
                # working set held exactly, as its guessing rounds have failed already, or
                # PIQP's own point where that breaks limits (``_held_or_piqp``).
                self._last_work = interior[:2]
                got = None
                if convex is not qp:
                    log.info("coordination QP: the exact QP did not settle; the convexified "
                             "QP's step instead")
                    convex = convex._replace(kkt=_Kkt(convex.h, convex.u, a, j_eq, m_rows, mu))
                    got = self._qp_guess(convex)
                else:
                    log.info("coordination QP: the convexified QP did not settle; PIQP's "
                             "working set held exactly instead")
                if got is None:
                    got = self._held_or_piqp(convex, interior)
                dy, sol, used = got
        sizes = np.cumsum([0] + [st.y.size for st in steps])
        qp_step = [dy[sizes[i] : sizes[i + 1]] for i in range(len(steps))]
        corrected = s.second_order and not flip and on_exact
        if corrected:
            dy, sol, used, wall = self._second_order(qp, steps, qp_step, jac, gv, eq, ineq)
            areas += AreaTime(wall=wall)
        log.debug("coordination QP: %d active-set rounds", qp_rounds)
        lam_qp = lam + mu * (a @ (y + dy))  # the QP multipliers of the consensus rows
        kappa_g = np.zeros(n_g)
        kappa_g[eq] = sol[n + nc : base]
        k_act = sol[base:]
        in_g = used < ineq.size
        kappa_g[ineq[used[in_g]]] = k_act[in_g]
        gsz = np.cumsum([0] + [st.g.size for st in steps])
        dys = [dy[sizes[i] : sizes[i + 1]] for i in range(len(steps))]
        kappa = [kappa_g[gsz[i] : gsz[i + 1]] for i in range(len(steps))]
        kappa_x = np.zeros(n)  # the working bounds' multipliers (rows of M's identity)
        kappa_x[used[~in_g] - ineq.size] = k_act[~in_g]
        kappa_xs = [kappa_x[sizes[i] : sizes[i + 1]] for i in range(len(steps))]
        return Coordination(
            step=Step(dys, lam_qp, kappa, kappa_xs), qp_step=qp_step, flipped=flip,
            corrected=corrected, prox=prox, rounds=rounds, areas=areas)

    def _hessians(
        self, steps: list[LocalStep], how: str | None
    ) -> tuple[sp.csc_matrix, sp.csc_matrix, AreaTime]:
        """The areas' Hessians convexified by ``how`` (by the areas, in parallel), as
        H + U U' (U of 0 columns but for "flip", whose dense blocks come as sparse plus low
        rank), and the areas' time; with None, the exact Hessians."""
        if how is None:
            h = _block_diag([st.hess for st in steps]).tocsc()
            return h, sp.csc_matrix((h.shape[0], 0)), AreaTime()
        t0 = time.perf_counter()
        parts = self.pool.call("convexified_hessian",
                               [(how, self.settings.hess_floor)] * len(steps))
        took = AreaTime(time.perf_counter() - t0, max(p[2] for p in parts))
        return (_block_diag([p[0] for p in parts]).tocsc(),
                _block_diag([p[1] for p in parts]).tocsc(), took)

    # The exact QP's Hessian plus delta I, delta in turn (scaled cost units per (p.u.)^2).
    PROX_DELTAS = (1e-2, 1e-1, 1.0)
    PROX_ROUNDS = 10

    def _proximal(
        self, qp: _Qp, work0: tuple[np.ndarray, np.ndarray] | None
    ) -> Proximal | None:
        """Where the exact QP's active-set methods do not settle, the same QP with a
        proximal term 1/2 delta |dy|^2, from the last QP's working set: the QP, its
        solution as ``_qp_guess`` gives it, and delta (None if no delta of ``PROX_DELTAS``
        settles).

        The exact QP is flat or indefinite along some directions (reactive power traded
        between generators of equal cost, the angles of an area against its neighbours).
        There its KKT step runs along them for p.u. (case2869pegase in 16 graph areas, at
        consensus 4e-6: 2.3-2.9 p.u.) until rows of M stop it, and which rows do swings
        from round to round: the working sets cycled between two sets (the rounds from the
        last QP's set) or filled with dependent rows (multipliers of 1e12-1e18). The
        convexified QP's step taken instead threw consensus from 1.8e-7 back to 9.7e-2.
        With delta = 0.1 each of 7 unsettled QPs of that run settled within 10 rounds, its
        step 0.01-0.23 p.u. At the coupled problem's solution dy = 0, so the term leaves the
        fixed point as it is; on every QP it slowed ALADIN (case118 in 4 areas: 41
        iterations at delta = 1e-2 instead of 10), so it is only the fallback."""
        for delta in self.PROX_DELTAS:
            h = (qp.h + delta * sp.identity(qp.h.shape[0], format="csc")).tocsc()
            qp_d = qp._replace(h=h, kkt=_Kkt(h, qp.u, qp.a, qp.j_eq, qp.m_rows, qp.mu))
            self._last_work = work0
            got = self._qp_guess(qp_d, rounds=self.PROX_ROUNDS)
            if got is not None:
                log.info("coordination QP: settled with a proximal term of %.0e", delta)
                return Proximal(qp_d, got, delta)
        return None

    def _second_order(
        self, qp: _Qp, steps: list[LocalStep], dys: list[np.ndarray], jac: sp.csr_matrix,
        gv: np.ndarray, eq: np.ndarray, ineq: np.ndarray,
    ) -> Corrected:
        """The QP's step (``dys``, per area) with a second-order correction: the same working
        set, its rows linearized at y + dy instead of y (the constraints' values there from
        the areas)."""
        t0 = time.perf_counter()
        g_new = np.concatenate(self.pool.call(
            "constraints", [(st.y + d,) for st, d in zip(steps, dys, strict=True)]))
        wall = time.perf_counter() - t0
        dy = np.concatenate(dys)
        e = g_new - gv - jac @ dy
        shift = np.r_[e[ineq], np.zeros(qp.h.shape[0])]
        qp2 = qp._replace(r_eq=qp.r_eq - e[eq], m_lo=qp.m_lo - shift, m_hi=qp.m_hi - shift)
        sol, used = self._solve_on(qp2, *self._last_work)
        log.info("second-order correction: |e| %.1e, |ddy| %.1e", float(np.max(np.abs(e))),
                 float(np.max(np.abs(sol[: dy.size] - dy))))
        return Corrected(sol[: dy.size], sol, used, wall)

    def _coordinate_condensed(
        self, lam: np.ndarray, mu: np.ndarray, flip: bool, rounds: int | None = None
    ) -> CoupledStep:
        """The coordination QP in the coupling space (``solver.condense``): per round, each
        area condenses its block for its working set, the coordinator solves the coupled
        system of the consensus rows, each area takes its step and checks its own rows.
        Settled when no area changes its working set; no step if that takes more than
        ``condensed_rounds`` (the full QP then decides)."""
        s, n_areas = self.settings, len(self.part.areas)
        t0 = time.perf_counter()
        how = ("flip" if s.coordinator == "condensed" else s.convexify) if flip else None
        self.pool.call("qp_begin", [(how, s.hess_floor, s.active_tol)] * n_areas)
        wall, slowest, done = time.perf_counter() - t0, 0.0, 0
        for rnd in range(1, (rounds or s.condensed_rounds) + 1):
            t0 = time.perf_counter()
            blocks = self.pool.call("qp_condense", [()] * n_areas)
            t1 = time.perf_counter()
            try:
                lam_qp, eff = condense.solve_coupled([b[:3] for b in blocks], self.rows_of,
                                                     lam, mu)
            except np.linalg.LinAlgError as exc:
                log.warning("condensed coordination QP: coupled system: %s", exc)
                return CoupledStep(None, done, AreaTime(wall, slowest))
            t2 = time.perf_counter()
            out = self.pool.call("qp_expand", [(e,) for e in eff])
            t3 = time.perf_counter()
            wall += (t1 - t0) + (t3 - t2)
            slowest += max(b[3] for b in blocks) + max(o[3] for o in out)
            done = rnd
            if all(o[2] for o in out):
                step = Step([o[0] for o in out], lam_qp, [o[1] for o in out], None)
                return CoupledStep(step, done, AreaTime(wall, slowest))
        if rounds is None:
            log.warning("condensed coordination QP: working set not settled in %d rounds",
                        s.condensed_rounds)
        return CoupledStep(None, done, AreaTime(wall, slowest))

    def _coordinate_interior(self, lam: np.ndarray, mu: np.ndarray, flip: bool) -> CoupledStep:
        """The coordination QP by a primal-dual interior-point method in the coupling
        space (``condense.AreaQp``): per iteration each area factors and condenses its
        Newton block, the coordinator solves the coupled system of the consensus rows and
        takes the largest step that keeps every area's slacks and multipliers positive.
        No step if it does not converge in ``interior_iter`` iterations."""
        s, n_areas, rows_of = self.settings, len(self.part.areas), self.rows_of
        t0 = time.perf_counter()
        how = s.convexify if flip else None
        comp = self.pool.call("ipm_begin", [(how, s.hess_floor)] * n_areas)
        wall, slowest = time.perf_counter() - t0, 0.0
        count = max(sum(c[1] for c in comp), 1)
        mu_c = sum(c[0] for c in comp) / count
        lam_qp = lam.copy()
        alpha: float | None = None
        pool = self.pool
        history: list[float] = []

        def timed(method: str, args: list[tuple]) -> list[Any]:
            nonlocal wall, slowest
            t0 = time.perf_counter()
            out = pool.call(method, args)
            wall += time.perf_counter() - t0
            slowest += max(o[-1] for o in out)
            return out

        def polished(it: int) -> CoupledStep:
            step, polish = self._polished(lam, mu, flip, lam_qp)
            return CoupledStep(step, it, AreaTime(wall, slowest) + polish)

        for it in range(1, s.interior_iter + 1):
            blocks = timed("ipm_factor", [(alpha, lam_qp[r]) for r in rows_of])
            r_c = -(lam_qp - lam) / mu
            for r, b in zip(rows_of, blocks, strict=True):
                r_c[r] += b[1]
            resid = max(max(b[2] for b in blocks), float(np.max(np.abs(r_c), initial=0)))
            history.append(resid)
            # Done at the tolerances; or stalled at the solves' accuracy (no tenfold gain
            # in 10 iterations, complementarity met, residuals <= interior_stall).
            stalled = (len(history) > 10 and resid > 0.1 * min(history[-11:-1])
                       and resid <= s.interior_stall)
            if mu_c <= s.interior_tol and (resid <= s.interior_tol or stalled):
                return polished(it)
            # Mehrotra: a predictor to complementarity 0, then a corrector centred at
            # sigma mu_c with sigma = (predicted / current)^3, on the same factorizations.
            alpha, dirs = 1.0, []
            for corrector in (False, True):
                target = 0.0
                if corrector:
                    mu_aff = sum(d[1] + d[2] * alpha + d[3] * alpha**2 for d in dirs) / count
                    target = min(max(mu_aff / mu_c, 0.0), 1.0) ** 3 * mu_c
                    # ... but, while the rows are far from met (residual > 1), not far
                    # below the residual (and back up if it fell): a barrier that
                    # collapses first jams the steps at the boundary (the 1,000-bus
                    # feeder's first QP; synthetic:60:3 at T = 5). Kept on later, the
                    # floor costs accuracy (case118's ALADIN stalled at 1e-9).
                    if resid > 1.0:
                        target = max(target, min(mu_c, 0.1 * resid), 1e-3 * resid)
                    # Never far below the tolerance: z / t past 1e12 only costs accuracy.
                    target = max(target, 0.1 * s.interior_tol)
                au = timed("ipm_rhs", [(target, corrector)] * n_areas)
                try:
                    d_lam, eff = condense.solve_coupled(
                        [(b[0], b[1], u[0]) for b, u in zip(blocks, au, strict=True)],
                        rows_of, lam - lam_qp, mu)
                except np.linalg.LinAlgError as exc:
                    log.warning("interior-point coordinator: coupled system: %s", exc)
                    return CoupledStep(None, it, AreaTime(wall, slowest))
                dirs = timed("ipm_direction", [(e,) for e in eff])
                alpha = min(d[0] for d in dirs)
            mu_c = sum(d[1] + d[2] * alpha + d[3] * alpha**2 for d in dirs) / count
            lam_qp = lam_qp + alpha * d_lam
            log.debug("interior-point it %d alpha %.3f mu %.1e resid %.1e", it, alpha, mu_c, resid)
        if resid <= 1e-6 and mu_c <= 1e-6:  # an inexact step is still a step
            log.info("interior-point coordinator: %d iterations, residual %.1e, "
                     "complementarity %.1e: step taken as is", s.interior_iter, resid, mu_c)
            return polished(s.interior_iter)
        log.warning("interior-point coordinator: not converged in %d iterations (residual "
                    "%.1e, complementarity %.1e)", s.interior_iter, resid, mu_c)
        return CoupledStep(None, s.interior_iter, AreaTime(wall, slowest))

    def _polished(
        self, lam: np.ndarray, mu: np.ndarray, flip: bool, lam_qp: np.ndarray
    ) -> tuple[Step, AreaTime]:
        """The interior point's step, polished: the limits it holds are held exactly in a
        condensed active-set round (``solver.condense.AreaBlock``), kept if that meets the
        QP's KKT conditions (else the interior point's step); and the polish's area time.
        An interior point sits near the centre of a flat optimal face, which moves from one
        QP to the next: on case118 ALADIN's step norm cycled at 1e-6..5e-5 instead of
        going to 0."""
        n_areas = len(self.part.areas)
        out = self.pool.call("ipm_result", [()] * n_areas)
        exact = self._coordinate_condensed(lam, mu, flip, rounds=self.settings.polish_rounds)
        if exact.step is not None:
            return exact.step, exact.areas
        return Step([o[0] for o in out], lam_qp, [o[1] for o in out], None), exact.areas

    def _qp_guess(
        self, qp: _Qp, from_limits: bool = True, rounds: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """A few primal-dual active-set rounds (add the violated rows, drop the wrong-sign
        ones) from the last QP's final working set, or without one from the rows near their
        limits (None at once unless ``from_limits``). The first working set whose solution
        meets the KKT conditions (feasible, multipliers of the right sign) is the QP's
        solution; None if none is found quickly (the primal method then takes over)."""
        m_rows, m_lo, m_hi, fixed = qp.m_rows, qp.m_lo, qp.m_hi, qp.fixed
        last = self._last_work
        if last is None or last[0].size != m_lo.size:
            if not from_limits:
                return None
            last = self._near_limits(qp)
        work_lo, work_hi = last[0] | fixed, last[1] & ~fixed & ~last[0]
        for _round in range(rounds or self.settings.qp_guess_rounds):
            # (a guess that holds more than it can is dropped from, not solved whole)
            sol, act = self._solve_on(qp, work_lo, work_hi, whole=False)
            dy = sol[: qp.h.shape[0]]
            v = m_rows @ dy
            free = ~(work_lo | work_hi)
            add_lo = free & (v < m_lo - 1e-10)
            add_hi = free & (v > m_hi + 1e-10)
            drop = self._wrong_sign(qp, sol, act, work_lo, work_hi) > 1e-12
            if not (add_lo.any() or add_hi.any() or drop.any()):
                self._last_work = (work_lo, work_hi)
                log.debug("coordination QP: working set confirmed in %d rounds", _round + 1)
                return dy, sol, act
            work_lo = (work_lo & ~drop) | add_lo
            work_hi = (work_hi & ~drop) | add_hi
            log.debug("coordination QP: guess round %d: %d rows added, %d dropped", _round + 1,
                      int(add_lo.sum() + add_hi.sum()), int(drop.sum()))
        return None

    def _shifted_work(self, ineq: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The last MPC step's final working set moved one interval earlier, as its
        variables and multipliers are, over this step's inequality rows ``ineq``: the
        limits held at interval k + 1 are held at k now. Unshifted, the first QP of every
        step missed (on the lebanon13 day: 4 wasted rounds and a PIQP solve each)."""
        last, old = self._last_work, self._last_ineq
        if last is None or old is None or last[0].size != old.size + self._lo.size:
            return None
        models, n_g = self.part.models, self._lbg.size
        gsz = np.cumsum([0] + [m.rows.n for m in models])
        ysz = np.cumsum([0] + [m.layout.n for m in models])
        out = []
        for mask in last:
            g = np.zeros(n_g, dtype=bool)
            g[old] = mask[: old.size]
            y = mask[old.size :]
            g = np.concatenate([m.shift_rows(g[gsz[i] : gsz[i + 1]])
                                for i, m in enumerate(models)])
            y = np.concatenate([m.shift(y[ysz[i] : ysz[i + 1]]) for i, m in enumerate(models)])
            out.append(np.r_[g[ineq], y])
        return out[0], out[1]  # one shift of both: still disjoint

    def _near_limits(self, qp: _Qp) -> tuple[np.ndarray, np.ndarray]:
        """The rows within ``active_tol`` of a limit at the local solutions (and the fixed)."""
        tol = self.settings.active_tol
        work_lo = qp.fixed | (qp.m_lo >= -tol)
        return work_lo, ~work_lo & (qp.m_hi <= tol)

    def _solve_on(
        self, qp: _Qp, work_lo: np.ndarray, work_hi: np.ndarray, whole: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """The KKT solve with the working set's rows held at their limits; returns the
        solution and the working rows (in the order of their multipliers in it)."""
        act = np.flatnonzero(work_lo | work_hi)
        r = np.r_[qp.r_eq, np.where(work_lo[act], qp.m_lo[act], qp.m_hi[act])]
        rhs = np.r_[-qp.grad, -(qp.a @ qp.y) - qp.lam / qp.mu, r]
        return qp.kkt.solve(act, rhs, whole), act

    @staticmethod
    def _wrong_sign(
        qp: _Qp, sol: np.ndarray, act: np.ndarray, work_lo: np.ndarray, work_hi: np.ndarray
    ) -> np.ndarray:
        """Per row of M, how far its multiplier has the wrong sign (> 0: drop it). With the
        Lagrangian f + kappa' c, kappa <= 0 at a lower limit and >= 0 at an upper one."""
        k_m = np.zeros(qp.m_lo.size)
        k_m[act] = sol[qp.base :]
        return np.where(work_lo & ~qp.fixed, k_m, 0.0) - np.where(work_hi, k_m, 0.0)

    # PIQP's ways to the convex coordination QP, tried in turn (``_qp_interior``): the
    # consensus slack as unknowns with the cost scaled too, then substituted (mu A'A added
    # to the Hessian) with PIQP's default scaling. Neither solves every QP: substituted,
    # P's entries reach 1e9 once mu is 1e6, and case1354pegase's QPs from ALADIN's
    # iteration 11 stopped at the iteration limit (dual residual 50-4,300), which cost the
    # primal active-set method 26-200 rounds each (up to 94 s); with the slack unknowns
    # they take 27-30 iterations, but case2869pegase's third QP (mu 4e3) took 121, which
    # the substituted form solves in 28. Solved ones take 22-58 iterations. Third, the
    # slack form with PIQP's default scaling: case2869pegase's QP at ALADIN's iteration 8
    # (16 graph areas, mu 1.6e6-1.3e8; piqp 0.7.0) took 64 iterations cost-scaled and was
    # not solved substituted in 200; default, 26.
    PIQP_FORMS = (("slack", True), ("substituted", False), ("slack", False))
    PIQP_MAX_ITER = 60
    # Where no form solves the QP, the attempt with the least dual residual among those
    # feasible to this still starts the active-set method (from dy = 0 and the limits,
    # case2869pegase's QP above ran its primal rounds for minutes).
    PIQP_FEASIBLE = 1e-8

    def _qp_interior(
        self, qp: _Qp, n_ineq: int
    ) -> tuple[np.ndarray, ...] | None:
        """The active set of the convex coordination QP from PIQP (an interior-point QP
        solver), as (lower, upper) masks over the rows of M, its solution dy, and its
        multipliers of the equality rows and of the rows of M (PIQP's Lagrangian is
        c + P x + A' y + G' (z_u - z_l) + (z_bu - z_bl), ours f + kappa' c: y, z_u - z_l);
        where each of ``PIQP_FORMS`` stops unsolved, its best feasible point's (None if
        none is within ``PIQP_FEASIBLE``)."""
        import piqp

        m_rows, j_eq, h, u, a, grad, y, lam, mu, r_eq, m_lo, m_hi, fixed, _, _ = qp
        n, r, nc = h.shape[0], u.shape[1], a.shape[0]
        # With the Hessian's low-rank part as unknowns w = u' dy (cost 1/2 |w|^2), P is
        # indefinite in (dy, w) where h is -h_i's part, but the QP is convex on the rows
        # w = u' dy, and PIQP's regularized KKT steps solve it (the 1,000-bus feeder's and
        # case1354pegase's flipped QPs in 22-28 iterations, as with the dense flip).
        lim = np.flatnonzero(np.isfinite(m_lo[:n_ineq]) | np.isfinite(m_hi[:n_ineq]))
        zero = sp.csr_matrix
        x_lo, x_hi = m_lo[n_ineq:], m_hi[n_ineq:]
        best, best_dual = None, np.inf
        for form, scale_cost in self.PIQP_FORMS:
            if form == "slack":  # unknowns (dy, w, s), s = A (y + dy)
                extra = r + nc
                p_mat = sp.block_diag([sp.triu(h), sp.identity(r), sp.diags(mu)], format="csc")
                c = np.r_[grad, np.zeros(r), lam]
                a_eq = sp.vstack([sp.hstack([j_eq, zero((j_eq.shape[0], extra))]),
                                  sp.hstack([u.T, -sp.identity(r), zero((r, nc))]),
                                  sp.hstack([a, zero((nc, r)), -sp.identity(nc)])],
                                 format="csc")
                b_eq = np.r_[r_eq, np.zeros(r), -(a @ y)]
            else:  # unknowns (dy, w)
                extra = r
                p_mat = sp.block_diag([sp.triu(h + a.T @ sp.diags(mu) @ a), sp.identity(r)],
                                      format="csc")
                c = np.r_[grad + a.T @ (lam + mu * (a @ y)), np.zeros(r)]
                a_eq = sp.vstack([sp.hstack([j_eq, zero((j_eq.shape[0], r))]),
                                  sp.hstack([u.T, -sp.identity(r)])], format="csc")
                b_eq = np.r_[r_eq, np.zeros(r)]
            g_mat = sp.hstack([m_rows[lim], zero((lim.size, extra))], format="csc")
            free = np.full(extra, np.inf)
            solver = piqp.SparseSolver()
            solver.settings.verbose = False
            solver.settings.eps_abs = solver.settings.eps_rel = 1e-9
            solver.settings.preconditioner_scale_cost = scale_cost
            solver.settings.max_iter = self.PIQP_MAX_ITER
            solver.setup(p_mat, c, a_eq, b_eq, g_mat, m_lo[lim], m_hi[lim],
                         np.r_[x_lo, -free], np.r_[x_hi, free])
            status = solver.solve()
            info = solver.result.info
            log.debug("PIQP (%s): %s in %d iterations", form, status, info.iter)
            if status == piqp.PIQP_SOLVED:
                res = solver.result
                break
            if info.primal_res <= self.PIQP_FEASIBLE and info.dual_res < best_dual:
                r_ = solver.result  # copied: the solver goes with the next form
                best = SimpleNamespace(**{k: getattr(r_, k).copy()
                                          for k in ("x", "y", "z_l", "z_u", "z_bl", "z_bu")})
                best_dual = info.dual_res
        else:
            if best is None:
                return None
            log.debug("PIQP not solved: its best point (dual residual %.1e) goes on", best_dual)
            res = best
        v = m_rows @ res.x[:n]
        z_lo, z_hi = np.zeros(m_lo.size), np.zeros(m_lo.size)
        z_lo[lim], z_hi[lim] = res.z_l, res.z_u
        z_lo[n_ineq:], z_hi[n_ineq:] = res.z_bl[:n], res.z_bu[:n]
        # Complementarity: at each limit either the slack or the multiplier is ~0.
        act_lo = fixed | (z_lo > v - m_lo)
        act_hi = ~act_lo & (z_hi > m_hi - v)
        return act_lo, act_hi, res.x[:n].copy(), res.y[: j_eq.shape[0]].copy(), z_hi - z_lo

    HELD_FEASIBLE = 1e-6  # (p.u.) how far the held working set's point may break a limit

    def _held_or_piqp(
        self, qp: _Qp, interior: tuple[np.ndarray, ...]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The step where no working set settles the convexified QP: the KKT solve with
        PIQP's working set held exactly, if that point keeps the QP's other limits (to
        ``HELD_FEASIBLE``); else PIQP's own point and multipliers, laid out as the KKT
        solve's (every finite limit a working row)."""
        sol, used = self._solve_on(qp, *interior[:2])
        dy = sol[: qp.h.shape[0]]
        v = qp.m_rows @ dy
        viol = float(np.max(np.maximum(qp.m_lo - v, v - qp.m_hi), initial=0.0))
        x, kappa_eq, kappa_m = interior[2:]
        log.info("coordination QP: PIQP's working set held: limits broken by %.1e, |dy| "
                 "%.1e; PIQP's point: |dy| %.1e", viol, float(np.max(np.abs(dy))),
                 float(np.max(np.abs(x))))
        if viol <= self.HELD_FEASIBLE:
            return dy, sol, used
        used = np.flatnonzero(np.isfinite(qp.m_lo) | np.isfinite(qp.m_hi))
        lam_qp = qp.lam + qp.mu * (qp.a @ (qp.y + x))
        return x, np.r_[x, lam_qp, kappa_eq, kappa_m[used]], used

    DROP_SHARE = 0.5

    def _qp_active_set(
        self, qp: _Qp, start: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:
        """The primal active-set method from ``start`` (a working set's lower and upper
        masks and a point of the QP's feasible set on them: PIQP's solution of the QP, or
        of its convexified copy, which has the same rows), else from dy = 0 with the rows
        within ``active_tol`` of a limit. From PIQP's solution of the convexified QP (and
        dropping several rows a round, below): case1354pegase's first exact QP (ALADIN's
        iteration 14) 89 rounds at T = 1 instead of 140, 281 at T = 5 instead of 500
        unsettled; case2869pegase's (16 areas, iteration 17), still one row a round, 293
        rounds in 22 s, where it had run 7.4 minutes from the limits and thrown consensus
        back to 2e-3."""
        m_rows, m_lo, m_hi = qp.m_rows, qp.m_lo, qp.m_hi
        s = self.settings
        n = qp.h.shape[0]
        if start is None:
            (work_lo, work_hi), dy = self._near_limits(qp), np.zeros(n)
        else:
            work_lo, work_hi, dy = start[0] | qp.fixed, start[1] & ~qp.fixed, start[2]
            work_hi &= ~work_lo
        sol = np.zeros(0)
        used = np.zeros(0, dtype=int)
        settled = False
        # The working sets whose stationary point the method has reached. On a convex QP
        # the objective falls from one to the next, so none comes again; on the exact
        # QP's indefinite one a set coming again is a cycle, which no further round
        # leaves (case2869pegase in 16 graph areas: at round 21 of 500, and at 211).
        reached: set[bytes] = set()
        for _round in range(s.qp_max_rounds):
            sol, used = self._solve_on(qp, work_lo, work_hi)
            p = sol[:n] - dy
            free = ~(work_lo | work_hi)
            v, mp = m_rows @ dy, m_rows @ p
            # Ratio test on the rows not in W; a row blocks only if the full step would cross
            # its limit by more than round-off (else degenerate rows cycle: drop, re-add).
            feas = 1e-10
            with np.errstate(divide="ignore", invalid="ignore"):
                t_lo = np.where(free & (mp < 0) & (v + mp < m_lo - feas), (m_lo - v) / mp, np.inf)
                t_hi = np.where(free & (mp > 0) & (v + mp > m_hi + feas), (m_hi - v) / mp, np.inf)
            t_block = float(min(t_lo.min(initial=np.inf), t_hi.min(initial=np.inf)))
            if t_block < 1.0:  # a blocking row: step to it and hold it
                t_block = max(t_block, 0.0)
                dy = dy + t_block * p
                work_lo |= t_lo <= t_block * (1 + 1e-12) + 1e-15
                work_hi |= t_hi <= t_block * (1 + 1e-12) + 1e-15
                continue
            dy = dy + p
            wrong = self._wrong_sign(qp, sol, used, work_lo, work_hi)
            worst = float(np.max(wrong, initial=0.0))
            if worst <= 1e-12:
                settled = True
                break
            key = np.packbits(work_lo).tobytes() + np.packbits(work_hi).tobytes()
            if key in reached:
                log.warning("coordination QP: the active-set method cycles (round %d)",
                            _round + 1)
                break
            reached.add(key)
            # Every row whose multiplier is within DROP_SHARE of the most wrong one goes:
            # the horizon's intervals and the areas are alike, and their rows' multipliers
            # with them (case1354pegase at T = 5 from PIQP's point: one row a round was
            # not settled in 500 rounds, 132 at T = 1).
            drop = wrong >= self.DROP_SHARE * worst
            work_lo[drop] = work_hi[drop] = False
        if not settled and _round + 1 == s.qp_max_rounds:
            log.warning("coordination QP: active set not settled in %d rounds", s.qp_max_rounds)
        self._last_work = (work_lo.copy(), work_hi.copy())
        return dy, sol, used, _round + 1, settled
