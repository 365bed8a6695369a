"""The one result type of an EMPC solve (centralized, ALADIN or ADMM) and its JSON form."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from solver.inputs import EmpcInputs
from solver.network import Network, branch_flows


@dataclass(frozen=True)
class EmpcResult:
    """Arrays are (T, ...) per interval; MW, Mvar, p.u., degrees, $/MWh, p.u.·h."""

    status: str  # "optimal", "infeasible", "max_iterations" or the solver's word
    method: str
    objective: float  # the paper's J: sum over intervals of the hourly cost rates ($/h)
    iterations: int
    solve_seconds: float
    consensus_violation: float
    vm_pu: np.ndarray  # (T, n_bus)
    va_deg: np.ndarray
    lmp_usd_per_mwh: np.ndarray  # (T, n_bus) from the P state-equation multipliers
    lmp_q_usd_per_mvarh: np.ndarray  # (T, n_bus) from the Q balance multipliers
    pg_mw: np.ndarray  # (T, n_gen)
    qg_mvar: np.ndarray
    pvg_mw: np.ndarray  # (T, n_dc) virtual generation cleared
    qvg_mvar: np.ndarray
    x_pu_h: np.ndarray  # (T + 1, n_bus) bus energy state, x[0] = measured
    pf_mw: np.ndarray  # (T, n_branch) flows at the from / to ends
    qf_mvar: np.ndarray
    pt_mw: np.ndarray
    qt_mvar: np.ndarray
    losses_mw: np.ndarray  # (T,) series + charging losses of all branches
    demand_mw: np.ndarray  # (T,) stochastic demand forecast, before virtual generation
    history: tuple[dict[str, float], ...] = ()
    message: str = ""
    warm: Any = field(default=None, compare=False, repr=False)  # solver-specific warm start
    # The batteries' (``Network.storage``; (T, 0) without): MW charged, discharged, Mvar,
    # and the state of charge (T + 1, n), soc[0] = measured, MWh.
    storage_charge_mw: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    storage_discharge_mw: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    storage_q_mvar: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    storage_soc_mwh: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def ok(self) -> bool:
        return self.status == "optimal"

    @property
    def T(self) -> int:
        return int(self.vm_pu.shape[0])

    def loss_pct(self) -> np.ndarray:
        return 100.0 * self.losses_mw / np.maximum(self.demand_mw, 1e-9)

    def to_dict(self, net: Network) -> dict[str, Any]:
        """The CLI's JSON contract (bus ids are the case's own numbers)."""
        b = net.buses
        periods = []
        for k in range(self.T):
            periods.append(
                {
                    "bus": [
                        {
                            "id": int(b.ids[i]),
                            "area": int(b.area[i]),
                            "vm_pu": float(self.vm_pu[k, i]),
                            "va_deg": float(self.va_deg[k, i]),
                            "lmp_usd_per_mwh": float(self.lmp_usd_per_mwh[k, i]),
                            "lmp_q_usd_per_mvarh": float(self.lmp_q_usd_per_mvarh[k, i]),
                            "energy_state_pu_h": float(self.x_pu_h[k + 1, i]),
                        }
                        for i in range(b.n)
                    ],
                    "gen": [
                        {
                            "id": net.gens.ids[g],
                            "bus": int(b.ids[net.gens.bus[g]]),
                            "pg_mw": float(self.pg_mw[k, g]),
                            "qg_mvar": float(self.qg_mvar[k, g]),
                        }
                        for g in range(net.gens.n)
                    ],
                    "virtual_generation": [
                        {
                            "id": net.demand.ids[d],
                            "bus": int(b.ids[net.demand.bus[d]]),
                            "p_mw": float(self.pvg_mw[k, d]),
                            "q_mvar": float(self.qvg_mvar[k, d]),
                        }
                        for d in range(net.demand.n)
                    ],
                    "losses_mw": float(self.losses_mw[k]),
                    "demand_mw": float(self.demand_mw[k]),
                }
            )
        return json_safe({
            "status": self.status,
            "method": self.method,
            "objective": float(self.objective),
            "iterations": int(self.iterations),
            "consensus_violation": float(self.consensus_violation),
            "solve_seconds": float(self.solve_seconds),
            "message": self.message,
            "periods": periods,
        })


def json_safe(obj: Any) -> Any:
    """NaN and infinities (e.g. prices of a failed solve) as null, so the JSON is strict."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def assemble(
    net: Network,
    inp: EmpcInputs,
    *,
    status: str,
    method: str,
    objective: float,
    iterations: int,
    solve_seconds: float,
    consensus_violation: float,
    vm_pu: np.ndarray,
    va_rad: np.ndarray,
    pg_pu: np.ndarray,
    qg_pu: np.ndarray,
    pvg_pu: np.ndarray,
    x_pu_h: np.ndarray,
    lam_p: np.ndarray,
    lam_q: np.ndarray,
    cost_scale: float,
    history: tuple[dict[str, float], ...] = (),
    message: str = "",
    warm: Any = None,
    storage_pu: tuple[np.ndarray, ...] | None = None,
    soc0_mwh: np.ndarray | None = None,
) -> EmpcResult:
    """Build a result from per-unit solution arrays and the balance-row multipliers.

    The multiplier of bus i's P state equation is d(J/cost_scale)/d(fixed injection in p.u.),
    so the LMP = -lambda * cost_scale / base_mva in $/MWh (J sums $/h rates, so an extra MW
    in interval k costs dJ/dP $/MWh).
    """
    base = net.base_mva
    va_deg = np.rad2deg(va_rad)
    pf, qf, pt, qt = branch_flows(net, vm_pu, va_deg)
    pvg_mw = pvg_pu * base
    T, ns = vm_pu.shape[0], 0 if net.storage is None else net.storage.n
    ch, dis, q, soc = storage_pu if storage_pu is not None else (np.zeros((T, ns)),) * 4
    soc0 = np.zeros(ns) if soc0_mwh is None else np.asarray(soc0_mwh, float)
    return EmpcResult(
        status=status,
        method=method,
        objective=objective,
        iterations=iterations,
        solve_seconds=solve_seconds,
        consensus_violation=consensus_violation,
        vm_pu=vm_pu,
        va_deg=va_deg,
        lmp_usd_per_mwh=-lam_p * cost_scale / base,
        lmp_q_usd_per_mvarh=-lam_q * cost_scale / base,
        pg_mw=pg_pu * base,
        qg_mvar=qg_pu * base,
        pvg_mw=pvg_mw,
        qvg_mvar=pvg_mw * net.demand.tan_phi,
        x_pu_h=np.vstack([inp.x0_pu_h, x_pu_h]),
        pf_mw=pf,
        qf_mvar=qf,
        pt_mw=pt,
        qt_mvar=qt,
        losses_mw=(pf + pt).sum(axis=1),
        demand_mw=inp.load_p_mw.sum(axis=1),
        history=history,
        message=message,
        warm=warm,
        storage_charge_mw=ch * base,
        storage_discharge_mw=dis * base,
        storage_q_mvar=q * base,
        storage_soc_mwh=np.vstack([soc0, soc * base]),
    )
