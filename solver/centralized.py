"""The centralized EMPC ACOPF: one IPOPT solve (CasADi ``nlpsol``, MUMPS) of the whole feeder.

The NLP is built once per (network, horizon, step) and reused across MPC steps; what
changes between steps (forecasts, bids, prices, x0, last set-points) are parameters and
bounds. Warm starts take a previous result's primal and dual solution.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from solver.formulation import EmpcModel, build_model
from solver.inputs import EmpcInputs
from solver.network import Network
from solver.results import EmpcResult, assemble

IPOPT_STATUS = {
    "Solve_Succeeded": "optimal",
    "Solved_To_Acceptable_Level": "optimal",
    "Infeasible_Problem_Detected": "infeasible",
    "Maximum_Iterations_Exceeded": "max_iterations",
}


@dataclass(frozen=True)
class IpoptSettings:
    tol: float = 1e-9
    max_iter: int = 500
    linear_solver: str = "mumps"
    print_level: int = 0
    scaling: str = "gradient-based"  # IPOPT nlp_scaling_method
    bound_relax: float = 0.0  # IPOPT bound_relax_factor: 0 keeps bounds exact (x limits are ~1e-4)

    def options(self, warm: bool, push: float = 1e-9) -> dict:
        """IPOPT's options through CasADi; ``warm``: start from the given primal-dual
        point, moved at most ``push`` (absolute and relative) into the bounds' interior."""
        opts = {
            "ipopt.tol": self.tol,
            "ipopt.max_iter": self.max_iter,
            "ipopt.linear_solver": self.linear_solver,
            "ipopt.print_level": self.print_level,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.mu_strategy": "adaptive",
            "ipopt.nlp_scaling_method": self.scaling,
            "ipopt.bound_relax_factor": self.bound_relax,
        }
        if warm:
            opts |= {
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": push,
                "ipopt.warm_start_bound_frac": push,
                "ipopt.warm_start_slack_bound_frac": push,
                "ipopt.warm_start_slack_bound_push": push,
                "ipopt.warm_start_mult_bound_push": push,
                "ipopt.mu_init": 1e-6,
            }
        return opts


@dataclass(frozen=True)
class WarmStart:
    y: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray


# IPOPT's "acceptable" levels (its acceptable_tol and a tight constraint violation): a
# solve that stops because its search direction fell below round-off at a point that
# meets them has converged as far as the arithmetic allows.
STALLED_INF_PR = 1e-8
STALLED_INF_DU = 1e-6


def ipopt_status(stats: dict) -> str:
    """Our status word for an IPOPT solve: "optimal" also when IPOPT stopped with
    Search_Direction_Becomes_Too_Small at a point within the acceptable levels (an
    ALADIN area at rho = 1e5 on case300 in 16 areas: primal infeasibility 1.6e-14, dual
    1.3e-10 against the 1e-10 asked, the barrier at its floor)."""
    word = str(stats.get("return_status", "unknown"))
    if word == "Search_Direction_Becomes_Too_Small":
        it = stats.get("iterations") or {}
        inf_pr, inf_du = it.get("inf_pr") or [np.inf], it.get("inf_du") or [np.inf]
        if inf_pr[-1] <= STALLED_INF_PR and inf_du[-1] <= STALLED_INF_DU:
            return "optimal"
    return IPOPT_STATUS.get(word, word)


class CentralizedSolver:
    """Compiled centralized EMPC for one network and horizon; call :meth:`solve` per step."""

    method = "centralized"

    def __init__(
        self, net: Network, T: int, dt_h: float, ipopt: IpoptSettings | None = None
    ) -> None:
        self.net = net
        self.model: EmpcModel = build_model(net, T, dt_h)
        ipopt = ipopt or IpoptSettings()
        m = self.model
        nlp = {"x": m.y, "p": m.p, "f": m.f, "g": m.g}
        self._nlp, self._ipopt = nlp, ipopt
        self._cold = ca.nlpsol("empc_cold", "ipopt", nlp, ipopt.options(warm=False))
        self._warm_solver: ca.Function | None = None

    @property
    def _warm(self) -> ca.Function:
        """The warm-start solver, built on first use (a single solve never needs it)."""
        if self._warm_solver is None:
            self._warm_solver = ca.nlpsol(
                "empc_warm", "ipopt", self._nlp, self._ipopt.options(warm=True)
            )
        return self._warm_solver

    def solve(self, inp: EmpcInputs, warm: WarmStart | EmpcResult | None = None) -> EmpcResult:
        m = self.model
        if inp.T != m.T or abs(inp.dt_h - m.dt_h) > 1e-12:
            raise ValueError(f"inputs have T={inp.T}, dt={inp.dt_h} h; solver built for {m.T}")
        if isinstance(warm, EmpcResult):
            warm = warm.warm
        lbx, ubx = m.bounds(inp)
        lbg, ubg = m.g_bounds(inp)
        args = dict(p=m.params(inp), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        t0 = time.perf_counter()
        if warm is not None:
            solver = self._warm
            args |= dict(x0=np.clip(warm.y, lbx, ubx), lam_g0=warm.lam_g, lam_x0=warm.lam_x)
        else:
            solver = self._cold
            args |= dict(x0=m.flat_start(inp))
        sol = solver(**args)
        seconds = time.perf_counter() - t0
        stats = solver.stats()
        status = ipopt_status(stats)
        if warm is not None and status != "optimal":  # a bad warm start: retry cold once
            sol = self._cold(**(args | dict(x0=m.flat_start(inp))))
            seconds = time.perf_counter() - t0
            stats = self._cold.stats()
            status = ipopt_status(stats)
        y = np.asarray(sol["x"]).ravel()
        lam_g = np.asarray(sol["lam_g"]).ravel()
        lay, rows = m.layout, m.rows
        return assemble(
            self.net,
            inp,
            status=status,
            method="centralized",
            objective=float(sol["f"]) * m.cost_scale,
            iterations=int(stats.get("iter_count", 0)),
            solve_seconds=seconds,
            consensus_violation=0.0,
            vm_pu=y[lay.vm],
            va_rad=y[lay.va],
            pg_pu=y[lay.pg],
            qg_pu=y[lay.qg],
            pvg_pu=m.vg_pu(y),
            x_pu_h=y[lay.x],
            lam_p=lam_g[rows.p_balance],
            lam_q=lam_g[rows.q_balance],
            cost_scale=m.cost_scale,
            message=str(stats.get("return_status", "")),
            warm=WarmStart(y=y, lam_g=lam_g, lam_x=np.asarray(sol["lam_x"]).ravel()),
            storage_pu=m.storage_pu(y),
            soc0_mwh=m.soc0_mwh(inp),
        )

    def close(self) -> None:
        """Nothing to release (the same interface as the distributed solvers)."""

    def __enter__(self) -> CentralizedSolver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def shifted(self, result: EmpcResult) -> WarmStart:
        """The MPC warm start for the next step: the solution moved one interval earlier."""
        w: WarmStart = result.warm
        return WarmStart(y=self.model.shift(w.y), lam_g=w.lam_g, lam_x=w.lam_x)
