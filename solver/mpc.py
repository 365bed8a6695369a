"""The receding-horizon loop: one EMPC controller for any method, and the plant it drives.

Each step (do-mpc's controller/simulator split): read the measured state (last applied
generator set-points, bus energy state), take the forecasts and bids of the next T
intervals, solve, apply interval 0 to the plant, and shift the solution one interval as
the next warm start. A step whose solve fails is recorded as failed and the plant gets the
fallback: the previous plan shifted one interval.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from solver.inputs import EmpcInputs, Profiles, window
from solver.network import Network
from solver.plant import Measurement, Plant, PlantSettings
from solver.results import EmpcResult

log = logging.getLogger("dempc.mpc")

METHODS = ("centralized", "aladin", "admm")


class EmpcSolver(Protocol):
    method: str

    def solve(self, inp: EmpcInputs, warm: Any = None) -> EmpcResult: ...

    def shifted(self, result: EmpcResult) -> Any: ...

    def close(self) -> None: ...


def make_solver(
    method: str,
    net: Network,
    T: int,
    dt_h: float,
    executor: str = "serial",
    ray_address: str | None = None,
    max_iter: int | None = None,
) -> EmpcSolver:
    """A compiled solver of ``method`` (centralized, aladin or admm) for this network."""
    if method == "centralized":
        from solver.centralized import CentralizedSolver

        return CentralizedSolver(net, T, dt_h)
    if method == "aladin":
        from solver.aladin import AladinSettings, AladinSolver

        s = AladinSettings()
        s = replace(s, max_iter=max_iter) if max_iter else s
        return AladinSolver(net, T, dt_h, s, executor, ray_address)
    if method == "admm":
        from solver.admm import AdmmSettings, AdmmSolver

        a = AdmmSettings()
        a = replace(a, max_iter=max_iter) if max_iter else a
        return AdmmSolver(net, T, dt_h, a, executor, ray_address)
    raise ValueError(f"unknown method {method!r} ({', '.join(METHODS)})")


@dataclass(frozen=True)
class MpcSettings:
    """The paper's defaults: 5-minute steps (the profiles'), a 25-minute horizon, one day."""

    horizon: int = 5
    steps: int = 288
    start: int = 0  # profile interval of the first step
    forecast_error: float = 0.0  # relative std of realized load and solar vs the forecast
    seed: int = 0


@dataclass(frozen=True)
class MpcStep:
    step: int
    k: int  # profile interval
    timestamp: str
    solved: bool  # the solve met its stopping criteria
    fallback: bool  # the plant got the previous plan shifted
    result: EmpcResult  # the solve (the last iterate if it failed)
    plan: EmpcResult  # what the plant applied (interval 0)
    measurement: Measurement
    seconds: float  # wall time of the step's solve
    reference_objective: float | None = None  # the reference solver's J on the same inputs
    reference_seconds: float = 0.0
    reference_lmp_usd_per_mwh: np.ndarray | None = None  # (T, n_bus) of the reference solve


def shift_plan(plan: EmpcResult) -> EmpcResult:
    """The plan one interval later (last interval repeated): the fallback of a failed step."""

    def sh(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a[1:], a[-1:]]) if a.shape[0] > 1 else a

    return replace(
        plan, vm_pu=sh(plan.vm_pu), va_deg=sh(plan.va_deg), pg_mw=sh(plan.pg_mw),
        qg_mvar=sh(plan.qg_mvar), pvg_mw=sh(plan.pvg_mw), qvg_mvar=sh(plan.qvg_mvar),
        x_pu_h=sh(plan.x_pu_h), lmp_usd_per_mwh=sh(plan.lmp_usd_per_mwh),
        lmp_q_usd_per_mvarh=sh(plan.lmp_q_usd_per_mvarh),
    )


def run_mpc(
    net: Network,
    prof: Profiles,
    solver: EmpcSolver,
    settings: MpcSettings,
    on_step: Callable[[MpcStep], None] | None = None,
    reference: EmpcSolver | None = None,
) -> list[MpcStep]:
    """Run the closed loop for ``settings.steps`` steps; returns one record per step.

    ``reference`` (the centralized solver, for a distributed run) also solves every step's
    inputs, so the cost deviation compares the two solvers on the very same problem."""
    plant = Plant(net, prof, PlantSettings(settings.forecast_error, settings.seed))
    x0 = np.zeros(net.n_bus)
    pg_prev = np.full(net.gens.n, np.nan)  # no ramp limit on the very first interval
    prev: EmpcResult | None = None
    prev_plan: EmpcResult | None = None
    ref_prev: Any = None
    out: list[MpcStep] = []
    for i in range(settings.steps):
        k = (settings.start + i) % prof.n
        inp = window(net, prof, k, settings.horizon, x0, pg_prev)
        warm = solver.shifted(prev) if prev is not None else None
        t0 = time.perf_counter()
        try:
            res = solver.solve(inp, warm)
        except Exception as exc:  # a numerical breakdown is a failed step, not a crash
            log.warning("step %d: %s failed: %s", i, solver.method, exc)
            if prev_plan is None:
                raise
            res = replace(prev_plan, status="error", message=str(exc))
        seconds = time.perf_counter() - t0
        ref_obj, ref_lmp, t_ref = None, None, time.perf_counter()
        if reference is not None:
            ref_res = reference.solve(inp, ref_prev)
            ref_prev = reference.shifted(ref_res) if ref_res.ok else None
            ref_obj = ref_res.objective if ref_res.ok else float("nan")
            ref_lmp = ref_res.lmp_usd_per_mwh if ref_res.ok else None
        t_ref = time.perf_counter() - t_ref
        solved = res.ok
        if solved or prev_plan is None:
            plan, fallback = res, False
        else:
            plan, fallback = shift_plan(prev_plan), True
            log.warning("step %d (%s): %s %s; applying the previous plan shifted", i,
                        prof.timestamps[k] or k, res.status, res.message)
        meas = plant.measure(k, plan, inp)
        rec = MpcStep(step=i, k=k, timestamp=prof.timestamps[k], solved=solved,
                      fallback=fallback, result=res, plan=plan, measurement=meas,
                      seconds=seconds, reference_objective=ref_obj, reference_seconds=t_ref,
                      reference_lmp_usd_per_mwh=ref_lmp)
        out.append(rec)
        if on_step is not None:
            on_step(rec)
        x0, pg_prev = meas.x_pu_h, meas.pg_mw
        prev = res if solved else None
        prev_plan = plan
    return out
