"""ADMM over the same decomposition as ALADIN: the baseline the paper compares against.

Consensus ADMM (Boyd et al. 2011, sec. 7) on the copies and owners of the boundary
voltages, with the ALADIN area agents' local step unchanged:

    y_i     = argmin f_i(y_i) + lam' A_i y_i + rho/2 ||y_i - z_i||^2      (each area)
    z       = argmin sum ||y_i - z_i||^2  s.t.  sum A_i z_i = 0          (projection)
            = y - A' w,  w = (A A')^-1 A y
    lam     = lam + rho w

so ``lam`` stays the consensus-row multiplier that ALADIN uses. rho is fixed by default;
residual balancing (Boyd et al. sec. 3.4.1: rho x2 when the consensus violation is 10x the
dual residual, /2 the other way) is an option, slower on these cases. Prices are the local
problems' multipliers of the P state equations.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as spla

from solver.centralized import IpoptSettings
from solver.distributed import AladinWarm, DistributedSolver
from solver.inputs import EmpcInputs
from solver.network import Network
from solver.results import EmpcResult

log = logging.getLogger("dempc.admm")


@dataclass(frozen=True)
class AdmmSettings:
    rho0: float = 1e2  # in the scaled cost units of the local problems (as ALADIN's rho)
    balance: bool = False  # residual balancing of rho (slower here: rho drifts down)
    balance_ratio: float = 10.0
    balance_factor: float = 2.0
    rho_min: float = 1e-2
    rho_max: float = 1e7
    eps: float = 1e-6  # consensus violation (max abs, p.u./rad)
    dual_eps: float = 1e-6  # dual residual rho ||z - z_prev||_inf (scaled cost units)
    max_iter: int = 1000
    cost_scale: float | None = None
    ipopt: IpoptSettings = field(
        default_factory=lambda: IpoptSettings(tol=1e-10, bound_relax=0.0)
    )


class AdmmSolver(DistributedSolver):
    """Compiled distributed EMPC solved by ADMM (the same agents and executors as ALADIN)."""

    method = "admm"

    def __init__(
        self,
        net: Network,
        T: int,
        dt_h: float,
        settings: AdmmSettings | None = None,
        executor: str = "serial",
        ray_address: str | None = None,
        cost_scale: float | None = None,
    ) -> None:
        self.settings = s = settings or AdmmSettings()
        super().__init__(net, T, dt_h, s.ipopt, executor, ray_address, cost_scale or s.cost_scale,
                         sigma_uncoupled=0.0)
        a = self.consensus
        self._aat = spla.splu((a @ a.T).tocsc())  # one factorization for every projection
        self._sizes = np.cumsum([0] + [m.layout.n for m in self.part.models])
        self._cols = np.unique(a.tocoo().col)  # the coupled variables (copies and owners)

    def solve(self, inp: EmpcInputs, warm: AladinWarm | EmpcResult | None = None) -> EmpcResult:
        s, p = self.settings, self.part
        if isinstance(warm, EmpcResult):
            warm = warm.warm
        t_start = time.perf_counter()
        starts = self._begin(inp)
        if warm is not None:
            z = [zi.copy() for zi in warm.z]
            lam = warm.lam * (warm.cost_scale / self.cost_scale)
            rho = warm.rho
        else:
            z, lam, rho = starts, np.zeros(p.n_cons), s.rho0
        z = self._project(np.concatenate(z))[0]
        history: list[dict[str, float]] = []
        status, message = "max_iterations", ""
        steps = []
        cons_viol = np.inf
        it = 0
        for it in range(1, s.max_iter + 1):
            t0 = time.perf_counter()
            args = [(lam[self.rows_of[i]], self._split(z)[i], rho, False)
                    for i in range(len(p.areas))]
            steps = self.pool.call("step", args)
            t_local = time.perf_counter() - t0
            if any(st.status != "optimal" for st in steps):
                status, message = "local_failure", self._local_failure(steps, it)
                log.warning(message)
                break
            y = np.concatenate([st.y for st in steps])
            t1 = time.perf_counter()
            z_new, w = self._project(y)
            t_proj = time.perf_counter() - t1
            cons_viol = float(np.max(np.abs(self.consensus @ y))) if p.n_cons else 0.0
            dz = float(np.max(np.abs(z_new - z)[self._cols])) if self._cols.size else 0.0
            dual = rho * dz
            obj = sum(st.f for st in steps)
            history.append(
                dict(
                    iteration=it, objective=obj, consensus_violation=cons_viol,
                    dual_residual=dual, rho=rho, step_norm=dz,
                    local_seconds=t_local, qp_seconds=t_proj,
                    local_max_seconds=max(st.seconds for st in steps),
                    communication_seconds=self._communication_seconds(t_local, steps),
                )
            )
            log.info("admm it %d obj %.8g cons %.2e dual %.2e rho %.3g", it, obj, cons_viol,
                     dual, rho)
            lam = lam + rho * w
            z = z_new
            if cons_viol <= s.eps and dual <= s.dual_eps:
                status = "optimal"
                break
            if s.balance:
                if cons_viol > s.balance_ratio * dual:
                    rho = min(rho * s.balance_factor, s.rho_max)
                elif dual > s.balance_ratio * cons_viol:
                    rho = max(rho / s.balance_factor, s.rho_min)
        seconds = time.perf_counter() - t_start
        kappa = [st.lam_g for st in steps] if status != "local_failure" else []
        return self._result(inp, steps, kappa, list(self._split(z)), lam, rho, np.nan, status,
                            message, it, seconds, cons_viol, tuple(history))

    def _project(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The closest point to y with consensus (sum A_i z_i = 0), and w = (A A')^-1 A y."""
        w = self._aat.solve(self.consensus @ y) if self.part.n_cons else np.zeros(0)
        return y - self.consensus.T @ w, w

    def _split(self, z: np.ndarray) -> list[np.ndarray]:
        return [z[self._sizes[i] : self._sizes[i + 1]] for i in range(len(self.part.models))]
