"""Area agents for ALADIN / ADMM and the executors that run them.

An :class:`AreaAgent` owns one control area's compiled local NLP (built from the same
formulation code as the centralized problem) and its sensitivity functions; only numpy
vectors and scipy sparse matrices travel between an agent and the coordinator, so an agent
can live in this process (``serial``), in a worker process (``process``) or in a Ray actor
(``ray``), and the iterates are the same on each.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from solver import condense
from solver.centralized import IpoptSettings, ipopt_status
from solver.executors import where_agents_run
from solver.formulation import EmpcModel, build_model
from solver.inputs import EmpcInputs
from solver.network import Network

log = logging.getLogger("dempc.aladin")


@dataclass(frozen=True)
class AgentSpec:
    """Everything an agent needs to build itself (picklable)."""

    area: int
    net: Network
    buses: np.ndarray  # global bus indices the area owns
    T: int
    dt_h: float
    ipopt: IpoptSettings
    loose_tol: float | None = None  # IPOPT's tol of the warm solves asked to be loose


@dataclass(frozen=True)
class LocalStep:
    """One local solve and the sensitivities at its solution."""

    area: int
    status: str
    ipopt_message: str
    iterations: int
    seconds: float
    y: np.ndarray
    f: float  # local objective f_i(y) in $/h (without the augmented terms)
    grad: np.ndarray  # gradient of the scaled f_i
    hess: sp.csc_matrix  # Hessian of the local Lagrangian f_i + kappa' h_i
    jac: sp.csr_matrix  # Jacobian of the constraints g (the coordinator picks the active
    # rows and bounds itself)
    g: np.ndarray  # constraint values g(y)
    lam_g: np.ndarray


class _ToScipy:
    """A CasADi output of fixed sparsity as a scipy CSC matrix: the pattern's index arrays
    are read once, each value only copies the nonzeros."""

    def __init__(self, s: ca.Sparsity) -> None:
        self.row = np.asarray(s.row(), dtype=np.int32)
        self.colind = np.asarray(s.colind(), dtype=np.int32)
        self.shape = (s.size1(), s.size2())

    def __call__(self, m: ca.DM) -> sp.csc_matrix:
        return sp.csc_matrix((np.asarray(m.nonzeros()), self.row, self.colind), shape=self.shape)


class AreaAgent:
    """One control area: local NLP ``f_i + lam' A_i y + rho/2 ||y - z||^2_S`` and sensitivities."""

    def __init__(self, spec: AgentSpec, consensus: sp.csr_matrix, sigma: np.ndarray) -> None:
        self.spec = spec
        # Costs in $/h; the coordinator's cost scale enters as the parameter w = 1 / scale.
        m: EmpcModel = build_model(spec.net, spec.T, spec.dt_h, spec.buses)
        self.model = m
        self.consensus = sp.csr_matrix(consensus)  # A_i restricted to the area's rows
        n, mc = m.layout.n, consensus.shape[0]
        lam = ca.SX.sym("lam", mc)
        z = ca.SX.sym("z", n)
        rho = ca.SX.sym("rho")
        w = ca.SX.sym("w")
        f_scaled = w * m.f
        a_dm = ca.DM(ca.Sparsity(mc, n, self.consensus.tocsc().indptr.tolist(),
                                 self.consensus.tocsc().indices.tolist()),
                     self.consensus.tocsc().data.tolist())
        dev = m.y - z
        aug = f_scaled + ca.dot(lam, ca.mtimes(a_dm, m.y)) + rho / 2 * ca.sum1(
            ca.DM(sigma) * dev**2
        )
        nlp = {"x": m.y, "p": ca.vertcat(m.p, w, lam, z, rho), "f": aug, "g": m.g}
        ip = spec.ipopt
        # The cold solves (an ALADIN solve's first, and a warm one's retry) with the
        # monotone barrier update: with the adaptive one (the centralized solve's), one
        # area of case2869pegase in 16 graph areas took 187 IPOPT iterations (1.1 s at
        # T = 1, 37 s at T = 5, the slowest area by 10x) where the others took 7-16;
        # monotone, 19 (the others 9-17). case1354pegase and case300 in 8 areas and the
        # 1,000-bus feeder: 0-8 iterations more or fewer an area.
        self._cold = ca.nlpsol(f"area{spec.area}", "ipopt", nlp,
                               ip.options(warm=False) | {"ipopt.mu_strategy": "monotone"})
        self._warm = ca.nlpsol(f"area{spec.area}w", "ipopt", nlp, ip.options(warm=True))
        # A loose solve starts from a point off the new problem's optimum (the shifted last
        # MPC step, or a local solution before the coordinator's step): pushed 1e-9 into
        # the bounds' interior, IPOPT's first steps were cut to 1e-3 by the fraction to
        # the boundary. At 0.1 loose_tol, the lebanon13 day's first local solves of a step
        # took 8.5 IPOPT iterations instead of 12.2 (96 steps).
        self._loose = None if spec.loose_tol is None else ca.nlpsol(
            f"area{spec.area}l", "ipopt", nlp,
            ip.options(warm=True, push=0.1 * spec.loose_tol) | {"ipopt.tol": spec.loose_tol},
        )
        kappa = ca.SX.sym("kappa", m.g.numel())
        hess, _ = ca.hessian(f_scaled + ca.dot(kappa, m.g), m.y)
        self._sens = ca.Function(
            "sens",
            [m.y, ca.vertcat(m.p, w), kappa],
            [m.f, ca.gradient(f_scaled, m.y), ca.jacobian(m.g, m.y), hess, m.g],
        )
        self._jac_csc, self._hess_csc = (_ToScipy(self._sens.sparsity_out(i)) for i in (2, 3))
        self._objective = ca.Function("f", [m.y, ca.vertcat(m.p, w)], [m.f])
        self._g = ca.Function("g", [m.y, ca.vertcat(m.p, w)], [m.g])
        self._p = np.zeros(m.n_p)
        self._bounds: tuple[np.ndarray, ...] = ()
        # The consensus variables: each area row's column and sign (rows in order).
        coo = self.consensus.tocoo()
        order = np.argsort(coo.row, kind="stable")
        self._cons_col, self._cons_sign = coo.col[order], coo.data[order]
        self._work: tuple[np.ndarray, np.ndarray] | None = None  # the last working set
        self._full: LocalStep | None = None
        self._qp: condense.AreaBlock | None = None
        self._ipm: condense.AreaQp | None = None
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # -- per MPC step ---------------------------------------------------------------
    def set_inputs(self, inp: EmpcInputs, cost_scale: float, warm: bool = False) -> np.ndarray:
        """Take the step's data and cost scale; returns the flat start of the local variables.
        ``warm`` (the next MPC step): the first local solve starts warm from the last one,
        shifted one interval earlier with its multipliers kept, as the centralized solver's
        MPC warm start does (measured on the lebanon13 day: a cold first solve took 16 of
        IPOPT's iterations, 45 % of all the local iterations); else it starts cold."""
        m = self.model
        self._p = np.r_[m.params(inp), 1.0 / cost_scale]
        self._bounds = (*m.bounds(inp), *m.g_bounds(inp))
        if warm and self._last is not None:
            y, lam_g, lam_x = self._last
            self._last = (m.shift(y), m.shift_rows(lam_g), m.shift(lam_x))
        else:
            self._last = None
        return m.flat_start(inp)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._bounds[0], self._bounds[1]

    def shift(self, y: np.ndarray) -> np.ndarray:
        return self.model.shift(y)

    # -- per iteration --------------------------------------------------------------
    def step(
        self, lam: np.ndarray, z: np.ndarray, rho: float, sensitivities: bool = True,
        light: bool = False, loose: bool = False,
        duals: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> LocalStep:
        """The local NLP at (lam, z, rho); ``sensitivities=False`` (ADMM) skips the Jacobian
        and Hessian, leaving them empty; ``light`` keeps them here (the condensed
        coordinator's areas use them themselves) and returns the step without them;
        ``loose``: a warm solve to the spec's ``loose_tol`` (where it has one).

        A warm solve starts at z, the coordinator's point (y + dy after a full step), with
        the last local solution's multipliers, or with ``duals``: the coordination QP's
        multipliers of the area's rows g and of its variable bounds. From the QP's
        primal-dual point (a Newton step of the coupled problem) the lebanon13 day (96
        steps) took 4.3 IPOPT iterations per local solve instead of 6.3 (with only the
        QP's multipliers of g, 6.1; from the last local solution and its multipliers, 7.1
        before the loose solves' larger push)."""
        lbx, ubx, lbg, ubg = self._bounds
        args: dict[str, Any] = dict(
            p=np.r_[self._p, lam, z, rho], x0=np.clip(z, lbx, ubx),
            lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg,
        )
        t0 = time.perf_counter()
        if self._last is not None:
            lg0, lx0 = duals if duals is not None else self._last[1:]
            solver = self._loose if loose and self._loose is not None else self._warm
            args |= dict(lam_g0=lg0, lam_x0=lx0)
        else:
            solver = self._cold
        sol = solver(**args)
        stats = solver.stats()
        status = ipopt_status(stats)
        # A failed warm solve: again cold from z, then warm from the last local solution
        # and its multipliers, a point of the same feasible set (only the objective has
        # moved), where a z far off it may not be (IPOPT then reports the area infeasible:
        # case2869pegase on a random partition into 5 areas at T = 5, after a coordinator
        # step of 4 p.u.).
        if status != "optimal" and self._last is not None:
            retries = [("cold from z", self._cold, {}),
                       ("warm from its last solution", self._warm,
                        dict(x0=self._last[0], lam_g0=self._last[1], lam_x0=self._last[2]))]
            for how, solver, start in retries:
                args |= start
                sol = solver(**args)
                stats = solver.stats()
                status = ipopt_status(stats)
                log.info("area %s: the local NLP again, %s: %s", self.spec.area, how, status)
                if status == "optimal":
                    break
        seconds = time.perf_counter() - t0
        y = np.asarray(sol["x"]).ravel()
        lam_g = np.asarray(sol["lam_g"]).ravel()
        lam_x = np.asarray(sol["lam_x"]).ravel()
        self._last = (y, lam_g, lam_x)
        f, grad, jac, hess, g_val = self._sens(y, self._p, lam_g) if sensitivities else (
            self._objective(y, self._p), np.zeros(0), ca.DM(0, 0), ca.DM(0, 0), np.zeros(0)
        )
        full = LocalStep(
            area=self.spec.area,
            status=status,
            ipopt_message=str(stats.get("return_status", "")),
            iterations=int(stats.get("iter_count", 0)),
            seconds=seconds,
            y=y,
            f=float(f),
            grad=np.asarray(grad).ravel(),
            hess=self._hess_csc(hess) if sensitivities else sp.csc_matrix((0, 0)),
            jac=self._jac_csc(jac).tocsr() if sensitivities else sp.csr_matrix((0, 0)),
            g=np.asarray(g_val).ravel(),
            lam_g=lam_g,
        )
        self._full = full
        if not light:
            return full
        empty = sp.csc_matrix((0, 0))
        return replace(full, hess=empty, jac=sp.csr_matrix(empty))

    def constraints(self, y: np.ndarray) -> np.ndarray:
        """The area's constraint values g(y) at a point (the coordinator's second-order
        correction)."""
        return np.asarray(self._g(y, self._p)).ravel()

    def convexified_hessian(
        self, how: str, floor: float
    ) -> tuple[sp.csc_matrix, sp.csc_matrix, float]:
        """The last step's Hessian made positive definite by ``how`` ("flip", "dominant",
        "shift"), for the full coordination QP: (s, u, seconds) with s + u u' the
        convexified Hessian (``condense.flip_split`` for "flip", else u of 0 columns).
        Done here, in parallel with the other areas: the flips' eigendecompositions were
        15 % of case1354pegase's run at T = 1 when the coordinator did them."""
        t0 = time.perf_counter()
        h = self._full.hess
        if how == "flip":
            s, u = condense.flip_split(h, floor)
        else:
            s = sp.csc_matrix(condense.convexified(h, how, floor))
            u = sp.csc_matrix((h.shape[0], 0))
        return s, u, time.perf_counter() - t0

    def full_step(self) -> LocalStep:
        """The last step with its Jacobian and Hessian (after a ``light`` one)."""
        return self._full

    # -- the coordination QP's block, condensed here (``solver.condense``) ------------
    def qp_begin(self, convexify: str | None, floor: float, active_tol: float) -> None:
        """The area's block of the coordination QP at the last step (Hessian made positive
        definite by ``convexify``: "flip", "dominant", "shift" or None), starting from the
        area's last working set."""
        st = self._full
        self._qp = condense.AreaBlock(
            condense.convexified(st.hess, convexify, floor),
            st.jac, st.grad, st.g, st.y, self._bounds, self._cons_col, self._cons_sign,
            self._work, active_tol,
        )

    def ipm_begin(self, convexify: str | None, floor: float) -> tuple[float, int]:
        """The area's block of the coordination QP for the interior-point coordinator
        (``condense.AreaQp``), its Hessian made positive definite by ``convexify``
        ("flip", "dominant", "shift" or None); returns its starting complementarity (sum, count)."""
        st = self._full
        h = condense.convexified(st.hess, convexify, floor)
        self._ipm = condense.AreaQp(h, st.jac, st.grad, st.g, st.y, self._bounds,
                                    self._cons_col, self._cons_sign, st.lam_g, self._last[2])
        return self._ipm.complementarity()

    def ipm_factor(
        self, alpha: float | None, lam_qp: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float, float]:
        """Take the last direction with step ``alpha`` (if any), then factor and condense
        the next Newton block: (S, A (y + dy), residual, seconds)."""
        t0 = time.perf_counter()
        if alpha is not None:
            self._ipm.take(alpha)
        s, ay, resid = self._ipm.factor(lam_qp)
        return s, ay, resid, time.perf_counter() - t0

    def ipm_rhs(self, target: float, corrector: bool) -> tuple[np.ndarray, float]:
        t0 = time.perf_counter()
        au = self._ipm.rhs(target, corrector)
        return au, time.perf_counter() - t0

    def ipm_direction(self, eff: np.ndarray) -> tuple[float, float, float, float, float]:
        """(alpha, c0, c1, c2, seconds): see ``condense.AreaQp.direction``."""
        t0 = time.perf_counter()
        out = self._ipm.direction(eff)
        return (*out, time.perf_counter() - t0)

    def ipm_result(self) -> tuple[np.ndarray, np.ndarray]:
        """The interior point's step and multipliers; its working set becomes the area's
        (the polishing round's start)."""
        self._work = self._ipm.working_set()
        return self._ipm.result()

    def qp_condense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        t0 = time.perf_counter()
        s, ay, au = self._qp.condense()
        return s, ay, au, time.perf_counter() - t0

    def qp_expand(self, eff: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, float]:
        t0 = time.perf_counter()
        dy, kappa, settled = self._qp.expand(eff)
        if settled:
            self._work = self._qp.work
        return dy, kappa, settled, time.perf_counter() - t0


# ----------------------------------------------------------------------------- executors


class SerialExecutor:
    """Agents in this process, solved one after another."""

    def __init__(self, builders: list[tuple[AgentSpec, sp.csr_matrix, np.ndarray]]) -> None:
        self.agents = [AreaAgent(*b) for b in builders]

    def call(self, method: str, args: list[tuple]) -> list[Any]:
        return [getattr(a, method)(*x) for a, x in zip(self.agents, args, strict=True)]

    def close(self) -> None:
        self.agents = []


def _worker(conn: Any, builder: tuple) -> None:
    agent = AreaAgent(*builder)
    conn.send("ready")
    while True:
        msg = conn.recv()
        if msg is None:
            break
        method, args = msg
        try:
            conn.send(("ok", getattr(agent, method)(*args)))
        except Exception as exc:  # reported to the coordinator, which raises it
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
    conn.close()


class ProcessExecutor:
    """One worker process per area (spawned), talking over pipes."""

    def __init__(self, builders: list[tuple[AgentSpec, sp.csr_matrix, np.ndarray]]) -> None:
        ctx = mp.get_context("spawn")
        self.conns, self.procs = [], []
        # One thread per worker (one per area, already in parallel), set in the environment
        # the workers start with: their BLAS reads it as numpy is imported, before _worker.
        threads = os.environ.get("OMP_NUM_THREADS")
        os.environ["OMP_NUM_THREADS"] = threads or "1"
        try:
            for b in builders:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child, b), daemon=True)
                proc.start()
                self.conns.append(parent)
                self.procs.append(proc)
        finally:
            if threads is None:
                del os.environ["OMP_NUM_THREADS"]
        for c in self.conns:
            c.recv()

    def call(self, method: str, args: list[tuple]) -> list[Any]:
        for c, a in zip(self.conns, args, strict=True):
            c.send((method, a))
        out = []
        for c in self.conns:
            kind, value = c.recv()
            if kind == "error":
                raise RuntimeError(f"area agent failed: {value}")
            out.append(value)
        return out

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(None)
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
        self.conns, self.procs = [], []


class RayExecutor:
    """One Ray actor per area; a local Ray instance unless an address is given."""

    def __init__(
        self, builders: list[tuple[AgentSpec, sp.csr_matrix, np.ndarray]], address: str | None
    ) -> None:
        import ray

        self.ray = ray
        if not ray.is_initialized():
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=max(2, os.cpu_count() or 2), include_dashboard=False,
                         log_to_driver=False)
        actor = ray.remote(num_cpus=0)(AreaAgent)
        self.actors = [actor.remote(*b) for b in builders]

    def call(self, method: str, args: list[tuple]) -> list[Any]:
        refs = [getattr(a, method).remote(*x) for a, x in zip(self.actors, args, strict=True)]
        return self.ray.get(refs)

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []


def make_executor(
    kind: str,
    builders: list[tuple[AgentSpec, sp.csr_matrix, np.ndarray]],
    ray_address: str | None = None,
) -> SerialExecutor | ProcessExecutor | RayExecutor:
    """The executor of ``kind`` (``where_agents_run``'s rule) running an agent per builder."""
    kind, address = where_agents_run(kind, ray_address)
    if kind == "serial":
        return SerialExecutor(builders)
    if kind == "process":
        return ProcessExecutor(builders)
    return RayExecutor(builders, address)
