"""The day simulation: the closed loop of one or more methods on the same day, side by side.

``simulate`` runs :func:`solver.mpc.run_mpc` for each method (each with its own plant, fed
the same seeded realizations) and ``summarize`` condenses the runs into the numbers the
paper reports: the cost deviation of the distributed solve from the centralized one, the
consensus violation, losses as a share of demand, virtual generation cleared, cost, time.
The files (series, summary, figures, index.html) are written by :mod:`solver.reports`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from solver.inputs import Profiles
from solver.mpc import MpcSettings, MpcStep, make_solver, run_mpc
from solver.network import Network

log = logging.getLogger("dempc.simulation")


@dataclass(frozen=True)
class MethodRun:
    method: str
    steps: tuple[MpcStep, ...]
    build_seconds: float  # compiling the NLPs (once)
    seconds: float  # the loop, solves and plant included

    def array(self, get: Callable[[MpcStep], Any]) -> np.ndarray:
        return np.array([get(s) for s in self.steps])


@dataclass(frozen=True)
class Simulation:
    net: Network
    prof: Profiles
    settings: MpcSettings
    runs: dict[str, MethodRun]

    @property
    def step_hours(self) -> float:
        return self.prof.step_minutes / 60.0


def simulate(
    net: Network,
    prof: Profiles,
    methods: tuple[str, ...],
    settings: MpcSettings,
    executor: str = "serial",
    ray_address: str | None = None,
    on_step: Callable[[str, MpcStep], None] | None = None,
    max_iter: int | None = None,
) -> Simulation:
    """Each method's closed loop. With the centralized method among them, a distributed
    run's every step is also solved centrally on the same inputs (its own state), so the
    cost deviation compares the solvers on one problem; that solve is not in its seconds."""
    runs: dict[str, MethodRun] = {}
    dt_h = prof.step_minutes / 60.0
    for method in methods:
        t0 = time.perf_counter()
        solver = make_solver(method, net, settings.horizon, dt_h, executor, ray_address,
                             max_iter)
        build = time.perf_counter() - t0
        reference = None
        if method != "centralized" and "centralized" in methods:
            reference = make_solver("centralized", net, settings.horizon, dt_h)
        try:
            t1 = time.perf_counter()
            steps = run_mpc(
                net, prof, solver, settings,
                None if on_step is None else (lambda rec, m=method: on_step(m, rec)),
                reference,
            )
            # The reference solves are not the method's time.
            loop = time.perf_counter() - t1 - sum(st.reference_seconds for st in steps)
            runs[method] = MethodRun(method, tuple(steps), build, loop)
        finally:
            solver.close()
            if reference is not None:
                reference.close()
        log.info("%s: %d steps in %.1f s", method, settings.steps, runs[method].seconds)
    return Simulation(net, prof, settings, runs)


def relative_cost_deviation(sim: Simulation, method: str) -> np.ndarray:
    """|J_method - J_centralized| / |J_centralized| per step, J_centralized solved on the
    method's own inputs (the same measured state)."""
    run = sim.runs[method]
    ref = run.array(lambda s: np.nan if s.reference_objective is None
                    else s.reference_objective)
    other = run.array(lambda s: s.result.objective)
    return np.abs(other - ref) / np.maximum(np.abs(ref), 1e-12)


def lmp_deviation(sim: Simulation, method: str) -> np.ndarray:
    """Per step, the largest |LMP_method - LMP_centralized| over buses and the horizon
    ($/MWh), the centralized LMPs solved on the method's own inputs (NaN without them)."""
    out = []
    for st in sim.runs[method].steps:
        ref = st.reference_lmp_usd_per_mwh
        own = st.result.lmp_usd_per_mwh
        out.append(np.nan if ref is None else float(np.nanmax(np.abs(own - ref))))
    return np.array(out)


def method_summary(sim: Simulation, run: MethodRun) -> dict[str, Any]:
    dt = sim.step_hours
    loss = run.array(lambda s: s.measurement.loss_pct)
    demand = run.array(lambda s: s.measurement.demand_mw)
    peak = int(np.argmax(demand))
    iters = run.array(lambda s: s.result.iterations)
    cons = run.array(lambda s: s.result.consensus_violation)
    return {
        "steps": len(run.steps),
        "failed_steps": int(np.sum(~run.array(lambda s: s.solved))),
        "fallback_steps": int(np.sum(run.array(lambda s: s.fallback))),
        "power_flow_failures": int(np.sum(~run.array(lambda s: s.measurement.converged))),
        # The plant at the realized demand: limits the plan kept, broken by forecast error.
        "max_voltage_violation_pu": float(np.max(run.array(
            lambda s: s.measurement.voltage_violation_pu))),
        "max_q_violation_mvar": float(np.max(run.array(lambda s: s.measurement.q_violation_mvar))),
        "max_flow_violation_mva": float(np.max(run.array(
            lambda s: s.measurement.flow_violation_mva))),
        "total_cost_usd": float(np.sum(run.array(lambda s: s.measurement.cost_usd_per_h)) * dt),
        "virtual_generation_mwh": float(
            np.sum(run.array(lambda s: s.measurement.pvg_mw.sum())) * dt
        ),
        "loss_pct_min": float(loss.min()),
        "loss_pct_max": float(loss.max()),
        "loss_pct_at_peak": float(loss[peak]),
        "peak_time": sim.prof.timestamps[run.steps[peak].k] or str(run.steps[peak].k),
        "peak_demand_mw": float(demand[peak]),
        "iterations_mean": float(iters.mean()),
        "iterations_max": int(iters.max()),
        "max_consensus_violation": float(np.max(cons)),
        "seconds": run.seconds,
        "build_seconds": run.build_seconds,
        "seconds_per_step": run.seconds / max(len(run.steps), 1),
    }


def summarize(sim: Simulation) -> dict[str, Any]:
    """summary.json: the paper's numbers, per method and for the comparison."""
    per = {m: method_summary(sim, r) for m, r in sim.runs.items()}
    first = next(iter(per.values()))
    distributed = [m for m in sim.runs if m != "centralized"]
    out: dict[str, Any] = {
        "case": sim.net.name,
        "date": (sim.prof.timestamps[0] or "")[:10],
        "steps": sim.settings.steps,
        "step_minutes": sim.prof.step_minutes,
        "settings": asdict(sim.settings),
        "methods": list(sim.runs),
        "max_relative_cost_deviation": None,
        "mean_relative_cost_deviation": None,
        "max_lmp_deviation_usd_per_mwh": None,
        "max_consensus_violation": max(
            (per[m]["max_consensus_violation"] for m in distributed), default=0.0
        ),
        "loss_pct_min": min(p["loss_pct_min"] for p in per.values()),
        "loss_pct_max": max(p["loss_pct_max"] for p in per.values()),
        "loss_pct_at_peak": first["loss_pct_at_peak"],
        "virtual_generation_mwh": first["virtual_generation_mwh"],
        "total_cost_usd": first["total_cost_usd"],
        "failed_steps": sum(p["failed_steps"] for p in per.values()),
        "seconds": {m: p["seconds"] for m, p in per.items()},
        "per_method": per,
    }
    if "centralized" in sim.runs and distributed:
        dev = np.concatenate([relative_cost_deviation(sim, m) for m in distributed])
        out["max_relative_cost_deviation"] = float(np.max(dev))
        out["mean_relative_cost_deviation"] = float(np.mean(dev))
        lmp = np.concatenate([lmp_deviation(sim, m) for m in distributed])
        out["max_lmp_deviation_usd_per_mwh"] = float(np.max(lmp))
    return out


def series_rows(sim: Simulation) -> list[dict[str, Any]]:
    """The time series, one row per (method, step): dispatch, LMPs per bus, virtual
    generation per participant, bus energy state, losses, iterations, consensus."""
    net = sim.net
    b, g, d = net.buses, net.gens, net.demand
    dev = {m: relative_cost_deviation(sim, m) for m in sim.runs
           if m != "centralized" and "centralized" in sim.runs}
    rows = []
    for m, run in sim.runs.items():
        for i, st in enumerate(run.steps):
            r, p, ms = st.result, st.plan, st.measurement
            row: dict[str, Any] = {
                "method": m, "step": st.step, "timestamp": st.timestamp,
                "status": r.status, "solved": st.solved, "fallback": st.fallback,
                "iterations": r.iterations, "consensus_violation": r.consensus_violation,
                "solve_seconds": st.seconds, "objective_usd_per_h": r.objective,
                "relative_cost_deviation": float(dev[m][i]) if m in dev else 0.0,
                "demand_p_mw": ms.demand_mw, "demand_q_mvar": float(ms.load_q_mvar.sum()),
                "solar_mw": float(ms.solar_p_mw.sum()),
                "net_load_mw": ms.demand_mw - float(ms.solar_p_mw.sum()) - float(ms.pvg_mw.sum()),
                "losses_mw": ms.losses_mw, "loss_pct": ms.loss_pct,
                "cost_usd_per_h": ms.cost_usd_per_h,
                "vg_available_mw": float(np.sum(
                    np.maximum(ms.load_p_mw[d.load], 0) * d.vg_max_fraction
                )) if d.n else 0.0,
                "power_flow_converged": ms.converged,
                "voltage_violation_pu": ms.voltage_violation_pu,
                "q_violation_mvar": ms.q_violation_mvar,
                "flow_violation_mva": ms.flow_violation_mva,
            }
            for j in range(g.n):
                row[f"pg_{g.ids[j]}_mw"] = float(ms.pg_mw[j])
                row[f"qg_{g.ids[j]}_mvar"] = float(ms.qg_mvar[j])
            for j in range(d.n):
                row[f"vg_{d.ids[j]}_mw"] = float(ms.pvg_mw[j])
            for j in range(b.n):
                bid = int(b.ids[j])
                row[f"lmp_{bid}_usd_per_mwh"] = float(p.lmp_usd_per_mwh[0, j])
                row[f"vm_{bid}_pu"] = float(ms.vm_pu[j])
                row[f"va_{bid}_deg"] = float(ms.va_deg[j])
                row[f"x_{bid}_pu_h"] = float(ms.x_pu_h[j])
            rows.append(row)
    return rows
