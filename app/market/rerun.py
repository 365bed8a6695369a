"""Reproduce a run: solve its stored inputs again and compare with its stored prices.

Only a run whose stored prices came from a solve of its inputs can be reproduced: one that
failed, was missed or is still to come has none, and one priced from the previous run's plan
(``price_source`` previous_plan) has prices no solve of its inputs gave; ``rerun`` refuses
those (``Invalid``). A re-solve that does not succeed reports no difference (None).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.clock import intervals, iso
from app.enums import PriceSource, RunStatus
from app.feeder import Feeder
from app.market import inputs as run_inputs
from app.market.clearing import device_rows
from app.market.errors import Invalid, NotFound
from app.models import BusResult, ClearedVirtualGeneration, DeviceResult, Run
from solver.mpc import make_solver


def rerun(db: Session, feeder: Feeder, run_id: int, method: str | None = None
          ) -> dict[str, Any]:
    """Solve run ``run_id``'s inputs (cold start) with ``method`` (default: the method its
    stored prices came from) and report the largest differences from its stored LMPs
    ($/MWh), cleared virtual generation (MW) and generators' and batteries' dispatch (MW,
    Mvar, MWh); ``solved`` says whether the re-solve
    succeeded (without it the differences are None)."""
    run = db.get(Run, run_id)
    if run is None or run.feeder_id != feeder.id:
        raise NotFound(f"no run {run_id}")
    if run.status != RunStatus.SUCCEEDED:
        raise Invalid(f"run {run_id} ({run.status}) has no stored prices to compare with")
    if run.price_source == PriceSource.PREVIOUS_PLAN:
        raise Invalid(f"run {run_id}'s prices are the previous run's plan shifted "
                      "(price_source previous_plan), not a solve of its inputs: there is "
                      "nothing to reproduce")
    if run.inputs is None:
        raise Invalid(f"run {run_id} ({run.status}) has no recorded inputs")
    stored = list(db.scalars(select(BusResult).where(BusResult.run_id == run.id)))
    if not stored:
        raise Invalid(f"run {run_id} ({run.status}) has no stored prices to compare with")
    method = method or run.price_source or run.method
    net, inp = run_inputs.to_empc(feeder, run.inputs)
    solver = make_solver(method, net, inp.T, inp.dt_h)
    try:
        res = solver.solve(inp)
    finally:
        solver.close()
    out: dict[str, Any] = {"run_id": run.id, "interval_start": iso(run.interval_start),
                           "stored_status": run.status, "stored_price_source": run.price_source,
                           "method": method, "status": res.status, "solved": res.ok,
                           "iterations": res.iterations, "objective_usd_per_h": res.objective,
                           "stored_objective_usd_per_h": run.objective_usd_per_h}
    if not res.ok:  # its numbers are no solution: no difference to report
        return out | {"max_lmp_difference_usd_per_mwh": None,
                      "max_virtual_generation_difference_mw": None,
                      "max_device_difference_mw": None,
                      "objective_difference_usd_per_h": None}
    ts = intervals(run.interval_start, run.horizon)
    col = {int(b): j for j, b in enumerate(net.buses.ids)}
    # np.max, not max(): a NaN price is a difference, never hidden as 0.
    lmp_diff = np.max([abs(float(res.lmp_usd_per_mwh[ts.index(r.interval_start), col[r.bus]])
                           - r.lmp_usd_per_mwh) for r in stored])
    part = {p["participant_id"]: j for j, p in enumerate(run_inputs.of_kind(
        run.inputs["participants"], run_inputs.FLEX))}
    vg_diff = np.max([0.0] + [
        abs(float(res.pvg_mw[ts.index(v.interval_start), part[v.participant_id]]) - v.p_mw)
        for v in db.scalars(select(ClearedVirtualGeneration).where(
            ClearedVirtualGeneration.run_id == run.id))])
    # The generators' and batteries' dispatch: P, Q, charge, discharge, state of charge.
    bids = {(b["interval_start"], b["participant_id"]): b for b in run.inputs["bids"]}
    again = {(d.interval_start, d.participant_id): d for k, t in enumerate(ts)
             for d in device_rows(run.inputs["participants"], res, net, k, t, run.id, bids)}
    fields = ("p_mw", "q_mvar", "charge_mw", "discharge_mw", "soc_mwh")
    dev_diff = np.max([0.0] + [
        abs((getattr(again[(d.interval_start, d.participant_id)], f) or 0.0)
            - (getattr(d, f) or 0.0))
        for d in db.scalars(select(DeviceResult).where(DeviceResult.run_id == run.id))
        for f in fields])
    return out | {"max_lmp_difference_usd_per_mwh": float(lmp_diff),
                  "max_virtual_generation_difference_mw": float(vg_diff),
                  "max_device_difference_mw": float(dev_diff),
                  "objective_difference_usd_per_h": float(
                      np.abs(res.objective - (run.objective_usd_per_h or np.nan)))}
