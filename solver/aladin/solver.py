"""ALADIN: the EMPC ACOPF distributed over control areas (formulation note, ALADIN section).

``AladinSolver.solve`` runs the iterations: each area agent solves its local NLP, the
coordinator (``solver.aladin.coordinators``) solves the coordination QP, and the loop
tests for a stop, then updates the primal guesses z, the consensus multipliers lambda and
the penalties rho and mu. What made it converge on lebanon13 and the meshed MATPOWER cases
(``docs/aladin.md`` and this project's measurements): the objective scaled to O(1)
marginal costs; Hessians made positive definite per area only while the consensus
violation is large; the limits (bounds, branch and angle limits) decided by the QP's own
active set rather than by the local steps, with exact bounds in the local NLPs (no IPOPT
bound relaxation); and prices taken from the coordinator's multipliers of the P state
equations.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from solver.agents import LocalStep
from solver.aladin.coordinators import Coordinator
from solver.distributed import AladinWarm
from solver.inputs import EmpcInputs
from solver.results import EmpcResult

log = logging.getLogger("dempc.aladin")


class AladinSolver(Coordinator):
    """Compiled distributed EMPC: agents per area and the ALADIN coordinator."""

    method = "aladin"

    def solve(self, inp: EmpcInputs, warm: AladinWarm | EmpcResult | None = None) -> EmpcResult:
        s, p = self.settings, self.part
        if isinstance(warm, EmpcResult):
            warm = warm.warm
        t_start = time.perf_counter()
        starts = self._begin(inp, warm is not None)
        if warm is not None:
            # The next MPC step: the first QP's guess moves one interval with it.
            self._last_work = self._shifted_work(np.flatnonzero(self._lbg != self._ubg))
            z = [zi.copy() for zi in warm.z]
            lam = warm.lam * (warm.cost_scale / self.cost_scale)  # same prices, new scale
            rho, mu = (warm.rho, warm.mu) if s.warm_penalties == "keep" else (s.rho0, s.mu0)
        else:
            z, lam, rho, mu = starts, np.zeros(p.n_cons), s.rho0, s.mu0
        a_mats = p.consensus
        history: list[dict[str, float]] = []
        status, message = "max_iterations", ""
        kappa: list[np.ndarray] = []
        steps: list[LocalStep] = []
        cons_viol = np.inf
        dual_eps = s.dual_eps
        duals: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(p.areas)
        damp, prev_viol = 1.0, np.inf
        damped = s.step_rule == "damped"
        it = 0
        for it in range(1, s.max_iter + 1):
            t0 = time.perf_counter()
            light = s.coordinator != "full"
            # Far from consensus (and at a warm step's first iteration, before it is known)
            # the local solves need not be exact: the coordinator's step corrects them. A
            # cold solve's first local solves start cold, to the ipopt settings' tol.
            loose = (s.loose_tol is not None and (it > 1 or warm is not None)
                     and cons_viol > s.loose_above)
            args = [(lam[self.rows_of[i]], z[i], rho, True, light, loose, duals[i])
                    for i in range(len(p.areas))]
            steps = self.pool.call("step", args)
            t_local = time.perf_counter() - t0
            if any(st.status != "optimal" for st in steps):
                status, message = "local_failure", self._local_failure(steps, it)
                log.warning(message)
                break
            ys = [st.y for st in steps]
            resid = sum(a @ y for a, y in zip(a_mats, ys, strict=True))
            cons_viol = float(np.max(np.abs(resid))) if resid.size else 0.0
            # The dual residual in the proximal term's own weights: rho Sigma (y - z).
            dual = rho * max(float(np.max(np.abs(sig * (y - zi))))
                             for y, zi, sig in zip(ys, z, self.sigma, strict=True))
            t1 = time.perf_counter()
            done = self._coordinate(steps, ys, lam, mu, cons_viol, loose)
            dy, lam_qp, kappa, kappa_x = done.step
            # The next local solves start from the QP's primal-dual point (where the
            # coordinator has the bounds' multipliers: the full QP).
            duals = ([None] * len(p.areas) if kappa_x is None
                     else list(zip(kappa, kappa_x, strict=True)))
            t_qp = time.perf_counter() - t1 - done.areas.wall
            obj = sum(st.f for st in steps)
            # (the condensed and interior coordinators' light steps leave the Hessians with
            # the areas: None there)
            model = None if light else self.cost_scale * abs(sum(
                float(st.grad @ d + 0.5 * d @ (st.hess @ d))
                for st, d in zip(steps, done.qp_step, strict=True)
            )) / max(abs(obj), 1.0)
            history.append(
                dict(
                    iteration=it, objective=obj, consensus_violation=cons_viol,
                    dual_residual=dual, rho=rho, mu=mu,
                    step_norm=float(max(np.max(np.abs(d)) for d in done.qp_step)),
                    step_size=damp,
                    model_change=model, convexified=float(done.flipped),
                    corrected=float(done.corrected), qp_prox=done.prox,
                    local_tol=s.loose_tol if loose else s.ipopt.tol,
                    ipopt_iterations=float(sum(st.iterations for st in steps)),
                    local_seconds=t_local + done.areas.wall, qp_seconds=t_qp,
                    local_max_seconds=max(st.seconds for st in steps) + done.areas.slowest,
                    qp_rounds=done.rounds,
                    communication_seconds=self._communication_seconds(t_local, steps),
                )
            )
            log.info("aladin it %d obj %.8g cons %.2e dual %.2e", it, obj, cons_viol, dual)
            step_norm = history[-1]["step_norm"]
            # Converged: consensus, and either the dual residual (with a small coordinator
            # step) or the coordinator's Newton step alone (which goes to 0 at a KKT point
            # even when rho |y - z| stalls at rho x the local solvers' accuracy).
            # A small step in p.u. can still be worth much of the objective (the
            # coordinator's model): the step tests count only where the model is small too.
            model_ok = s.model_accept is None or model is None or model <= s.model_accept
            small_dual = model_ok and dual <= dual_eps and step_norm <= s.step_accept
            small_step = model_ok and step_norm <= s.step_eps
            last = history[-s.plateau:]
            objs = [h["objective"] for h in last]
            plateau = (len(last) == s.plateau
                       and all(h["consensus_violation"] <= s.eps for h in last)
                       and max(objs) - min(objs) <= s.plateau_rel * max(abs(obj), 1.0))
            flat = s.model_eps is not None and model is not None and model <= s.model_eps
            if (cons_viol <= s.eps and not loose
                    and (small_dual or small_step or plateau or flat)):
                status = "optimal"
                break
            first_viol = history[0]["consensus_violation"]
            if (s.step_rule == "auto" and not damped
                    and cons_viol > max(first_viol, s.loose_above)):
                damped = True
                log.info("aladin: consensus %.1e above the first iteration's %.1e: damped "
                         "steps from here", cons_viol, first_viol)
            if damped:
                grew = cons_viol > prev_viol
                damp = max(damp / 2, s.step_min) if grew else min(damp * 2, 1.0)
            prev_viol = cons_viol
            history[-1]["step_size"] = damp  # the damping of this iteration's update
            a1, a2, a3 = s.alpha
            a2, a3 = a2 * damp, a3 * damp
            z = [zi + a1 * (y - zi) + a2 * d for zi, y, d in zip(z, ys, dy, strict=True)]
            lam = lam + a3 * (lam_qp - lam)
            if rho < s.rho_max:
                rho = min(rho * s.rho_factor, s.rho_max)
            if mu < s.mu_max:
                mu = min(mu * s.mu_factor, s.mu_max)
        seconds = time.perf_counter() - t_start
        return self._result(inp, steps, kappa, z, lam, rho, mu, status, message, it,
                            seconds, cons_viol, tuple(history))

