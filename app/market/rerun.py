"""Reproduce a run: solve its stored inputs again and compare with its stored prices."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.clock import intervals, iso
from app.feeder import Feeder
from app.market import inputs as run_inputs
from app.market.errors import Invalid, NotFound
from app.models import BusResult, ClearedVirtualGeneration, Run
from solver.mpc import make_solver


def rerun(db: Session, feeder: Feeder, run_id: int, method: str | None = None
          ) -> dict[str, Any]:
    """Solve run ``run_id``'s inputs (cold start) and report the largest differences from
    its stored LMPs ($/MWh) and cleared virtual generation (MW)."""
    run = db.get(Run, run_id)
    if run is None or run.feeder_id != feeder.id:
        raise NotFound(f"no run {run_id}")
    if run.inputs is None:
        raise Invalid(f"run {run_id} ({run.status}) has no recorded inputs")
    method = method or run.method
    net, inp = run_inputs.to_empc(feeder, run.inputs)
    solver = make_solver(method, net, inp.T, inp.dt_h)
    try:
        res = solver.solve(inp)
    finally:
        solver.close()
    out: dict[str, Any] = {"run_id": run.id, "interval_start": iso(run.interval_start),
                           "stored_status": run.status, "method": method,
                           "status": res.status, "iterations": res.iterations,
                           "objective_usd_per_h": res.objective,
                           "stored_objective_usd_per_h": run.objective_usd_per_h}
    if run.status != "succeeded":
        return out | {"max_lmp_difference_usd_per_mwh": None,
                      "max_virtual_generation_difference_mw": None}
    ts = intervals(run.interval_start, run.horizon)
    col = {int(b): j for j, b in enumerate(net.buses.ids)}
    lmp_diff = 0.0
    for r in db.scalars(select(BusResult).where(BusResult.run_id == run.id)):
        k = ts.index(r.interval_start)
        lmp_diff = max(lmp_diff, abs(float(res.lmp_usd_per_mwh[k, col[r.bus]])
                                     - r.lmp_usd_per_mwh))
    part = {p["participant_id"]: j for j, p in enumerate(run.inputs["participants"])}
    vg_diff = 0.0
    for v in db.scalars(select(ClearedVirtualGeneration).where(
            ClearedVirtualGeneration.run_id == run.id)):
        k = ts.index(v.interval_start)
        vg_diff = max(vg_diff, abs(float(res.pvg_mw[k, part[v.participant_id]]) - v.p_mw))
    return out | {"max_lmp_difference_usd_per_mwh": float(lmp_diff),
                  "max_virtual_generation_difference_mw": float(vg_diff),
                  "objective_difference_usd_per_h": float(
                      np.abs(res.objective - (run.objective_usd_per_h or np.nan)))}
