"""A local day of the feeder at a glance, for the operator's dashboard: per interval of the
day, what the market published (the latest good run covering it, binding or advisory, as
``results.sources`` decides) as aligned series, one value or None per interval.

- ``lmp_usd_per_mwh`` and ``vm_pu`` per bus;
- ``demand_mw`` (the load forecast the run used, before virtual generation), ``pv_mw``
  (the PV forecast it used), ``virtual_generation_mw`` (cleared) and ``offered_mw`` (the
  bids' offers after the bus share), ``net_load_mw`` = demand - PV - virtual generation;
- ``import_mw``: the substation's (the price-following generators at the reference bus),
  ``other_generation_mw`` (every other generator), ``losses_mw``;
- ``storage_mw``: what the buses' energy states take in over the interval (the P state
  equation's (x[k+1] - x[k]) / dT, in MW; negative when they give it back). x[k] is the
  run's own state at the end of the interval before, or its measured starting state;
- ``wholesale_usd_per_mwh``: the substation's price the run used.

So import + other generation = net load + losses + storage, to the solver's tolerance
(for an interval published from the previous run's plan, the fallback, the plan's own
starting state may differ from the run's measured one).
"""

from __future__ import annotations

from datetime import date, datetime
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, load_only

from app.clock import INTERVAL, iso
from app.feeder import Feeder
from app.market.results import Source, sources
from app.market.settlement import day_bounds
from app.models import (
    BusResult,
    ClearedVirtualGeneration,
    GeneratorResult,
    IntervalResult,
    Run,
)


def day_overview(db: Session, feeder: Feeder, day: date) -> dict[str, Any]:
    start, end = day_bounds(day, feeder.tz)
    ts: list[datetime] = []
    t = start
    while t < end:
        ts.append(t)
        t += INTERVAL
    pos = {t: k for k, t in enumerate(ts)}
    srcs: dict[datetime, Source] = sources(db, feeder.id, start, end)
    n = len(ts)

    def series() -> list[float | None]:
        return [None] * n

    buses = feeder.bus_ids
    lmp = {b: series() for b in buses}
    vm = {b: series() for b in buses}
    out: dict[str, list[Any]] = {k: series() for k in (
        "demand_mw", "pv_mw", "virtual_generation_mw", "offered_mw", "net_load_mw",
        "import_mw", "other_generation_mw", "losses_mw", "storage_mw",
        "wholesale_usd_per_mwh")}
    run_id: list[int | None] = [None] * n
    binding: list[bool | None] = [None] * n
    stale: list[bool | None] = [None] * n
    for t, s in srcs.items():
        k = pos[t]
        run_id[k], binding[k], stale[k] = s.run.id, s.binding, s.stale
    runs = sorted({s.run.id for s in srcs.values()})
    if runs:
        wanted = list(srcs)

        def mine(r: Any) -> bool:  # the row of the run published for its interval
            return srcs[r.interval_start].run.id == r.run_id

        # The energy state at the end of each interval of each run (and of the interval
        # before each wanted one: the storage term's x[k]).
        x_end: dict[tuple[int, datetime], dict[int, float]] = {}
        before = sorted(set(wanted) | {t - INTERVAL for t in wanted})
        for r in db.execute(select(BusResult.run_id, BusResult.interval_start, BusResult.bus,
                                   BusResult.lmp_usd_per_mwh, BusResult.vm_pu,
                                   BusResult.energy_state_pu_h).where(
                BusResult.run_id.in_(runs), BusResult.interval_start.in_(before))):
            x_end.setdefault((r.run_id, r.interval_start), {})[r.bus] = r.energy_state_pu_h
            if r.interval_start in srcs and mine(r):
                lmp[r.bus][pos[r.interval_start]] = r.lmp_usd_per_mwh
                vm[r.bus][pos[r.interval_start]] = r.vm_pu
        for r in db.execute(select(IntervalResult).where(
                IntervalResult.run_id.in_(runs), IntervalResult.interval_start.in_(wanted))):
            row = r[0]
            if mine(row):
                k = pos[row.interval_start]
                out["demand_mw"][k], out["losses_mw"][k] = row.demand_mw, row.losses_mw
                out["virtual_generation_mw"][k] = row.virtual_generation_mw
        substation = {str(g) for g, follows, bus in zip(
            feeder.net.gens.ids, feeder.net.gens.price_following, feeder.net.gens.bus,
            strict=True) if follows and bus in np.atleast_1d(feeder.net.refs)}
        for r in db.execute(select(GeneratorResult.run_id, GeneratorResult.interval_start,
                                   GeneratorResult.generator, GeneratorResult.pg_mw).where(
                GeneratorResult.run_id.in_(runs),
                GeneratorResult.interval_start.in_(wanted))):
            if mine(r):
                key = "import_mw" if r.generator in substation else "other_generation_mw"
                k = pos[r.interval_start]
                out[key][k] = (out[key][k] or 0.0) + r.pg_mw
        for r in db.execute(select(ClearedVirtualGeneration.run_id,
                                   ClearedVirtualGeneration.interval_start,
                                   ClearedVirtualGeneration.offered_mw).where(
                ClearedVirtualGeneration.run_id.in_(runs),
                ClearedVirtualGeneration.interval_start.in_(wanted))):
            if mine(r):
                k = pos[r.interval_start]
                out["offered_mw"][k] = (out["offered_mw"][k] or 0.0) + r.offered_mw
        # PV and the wholesale price: what each run's recorded inputs said.
        for run in db.scalars(select(Run).options(load_only(Run.id, Run.inputs))
                              .where(Run.id.in_(runs))):
            rec = run.inputs or {}
            x0 = {int(b): float(v) for b, v in
                  rec.get("state", {}).get("energy_state_pu_h", {}).items()}
            for t, s in srcs.items():
                if s.run.id != run.id or (run.id, t) not in x_end:
                    continue
                prev = x_end.get((run.id, t - INTERVAL), x0)
                now = x_end[(run.id, t)]
                if all(b in prev for b in now):
                    out["storage_mw"][pos[t]] = feeder.net.base_mva * sum(
                        now[b] - prev[b] for b in now) / (INTERVAL.total_seconds() / 3600)
            for f in rec.get("forecasts", []):
                if f.get("quantity") != "pv_p_mw":
                    continue
                k = _published(srcs, pos, f["interval_start"], run.id)
                if k is not None:
                    out["pv_mw"][k] = (out["pv_mw"][k] or 0.0) + float(f["value"])
            for p in rec.get("wholesale_prices", []):
                k = _published(srcs, pos, p["interval_start"], run.id)
                if k is not None:
                    out["wholesale_usd_per_mwh"][k] = float(p["price_usd_per_mwh"])
    for k in range(n):
        if run_id[k] is None:
            continue
        for key in ("pv_mw", "offered_mw", "other_generation_mw"):
            if out[key][k] is None:
                out[key][k] = 0.0
        d, pv, vg = out["demand_mw"][k], out["pv_mw"][k], out["virtual_generation_mw"][k]
        if d is not None and vg is not None:
            out["net_load_mw"][k] = d - pv - vg
    return {"day": day.isoformat(), "timezone": str(feeder.tz), "start": iso(start),
            "end": iso(end), "intervals": [iso(t) for t in ts], "run_id": run_id,
            "binding": binding, "stale": stale, "buses": buses,
            "lmp_usd_per_mwh": {str(b): v for b, v in lmp.items()},
            "vm_pu": {str(b): v for b, v in vm.items()}, **out}


def _published(srcs: dict[datetime, Source], pos: dict[datetime, int], t: str, run_id: int
               ) -> int | None:
    """The day's index of interval ``t`` if run ``run_id`` is what is published for it."""
    at = datetime.fromisoformat(t.replace("Z", "+00:00"))
    s = srcs.get(at)
    return pos[at] if s is not None and s.run.id == run_id else None
