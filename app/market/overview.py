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

from dataclasses import dataclass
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

Series = list[float | None]
TOTALS = ("demand_mw", "pv_mw", "virtual_generation_mw", "offered_mw", "net_load_mw",
          "import_mw", "other_generation_mw", "losses_mw", "storage_mw",
          "wholesale_usd_per_mwh")


@dataclass
class _Day:
    """The day's intervals, what is published for each, and the series being filled."""

    intervals: list[datetime]
    pos: dict[datetime, int]  # an interval's index in the day
    srcs: dict[datetime, Source]  # the run published for each interval that has one
    lmp: dict[int, Series]
    vm: dict[int, Series]
    totals: dict[str, Series]

    @property
    def runs(self) -> list[int]:
        return sorted({s.run.id for s in self.srcs.values()})

    def mine(self, run_id: int, t: datetime) -> bool:
        """Whether run ``run_id``'s row for interval ``t`` is the one published for it."""
        return self.srcs[t].run.id == run_id

    def add(self, key: str, t: datetime, value: float) -> None:
        k = self.pos[t]
        self.totals[key][k] = (self.totals[key][k] or 0.0) + value


def day_overview(db: Session, feeder: Feeder, day: date) -> dict[str, Any]:
    """The operator's day at a glance (the fields of ``GET /v1/overview``)."""
    start, end = day_bounds(day, feeder.tz)
    d = _empty_day(db, feeder, start, end)
    if d.runs:
        x_end = _bus_rows(db, d)
        _interval_rows(db, d)
        _generator_rows(db, d, feeder)
        _offered_rows(db, d)
        _recorded_inputs(db, d, feeder, x_end)
    _net_load(d)
    return {"day": day.isoformat(), "timezone": str(feeder.tz), "start": iso(start),
            "end": iso(end), "intervals": [iso(t) for t in d.intervals],
            "run_id": [s.run.id if (s := d.srcs.get(t)) else None for t in d.intervals],
            "binding": [s.binding if (s := d.srcs.get(t)) else None for t in d.intervals],
            "stale": [s.stale if (s := d.srcs.get(t)) else None for t in d.intervals],
            "buses": feeder.bus_ids,
            "lmp_usd_per_mwh": {str(b): v for b, v in d.lmp.items()},
            "vm_pu": {str(b): v for b, v in d.vm.items()}, **d.totals}


def _empty_day(db: Session, feeder: Feeder, start: datetime, end: datetime) -> _Day:
    """Every interval from ``start`` to ``end``, the published runs, every series None."""
    ts: list[datetime] = []
    t = start
    while t < end:
        ts.append(t)
        t += INTERVAL
    n = len(ts)
    return _Day(intervals=ts, pos={t: k for k, t in enumerate(ts)},
                srcs=sources(db, feeder.id, start, end),
                lmp={b: [None] * n for b in feeder.bus_ids},
                vm={b: [None] * n for b in feeder.bus_ids},
                totals={k: [None] * n for k in TOTALS})


def _bus_rows(db: Session, d: _Day) -> dict[tuple[int, datetime], dict[int, float]]:
    """LMPs and |V| per bus; returns the energy state at the end of each interval of each
    run, for the wanted intervals and the one before each (the storage term's x[k])."""
    wanted = list(d.srcs)
    before = sorted(set(wanted) | {t - INTERVAL for t in wanted})
    x_end: dict[tuple[int, datetime], dict[int, float]] = {}
    for r in db.execute(select(BusResult.run_id, BusResult.interval_start, BusResult.bus,
                               BusResult.lmp_usd_per_mwh, BusResult.vm_pu,
                               BusResult.energy_state_pu_h).where(
            BusResult.run_id.in_(d.runs), BusResult.interval_start.in_(before))):
        x_end.setdefault((r.run_id, r.interval_start), {})[r.bus] = r.energy_state_pu_h
        if r.interval_start in d.srcs and d.mine(r.run_id, r.interval_start):
            d.lmp[r.bus][d.pos[r.interval_start]] = r.lmp_usd_per_mwh
            d.vm[r.bus][d.pos[r.interval_start]] = r.vm_pu
    return x_end


def _interval_rows(db: Session, d: _Day) -> None:
    """Demand, losses and the virtual generation cleared."""
    for (row,) in db.execute(select(IntervalResult).where(
            IntervalResult.run_id.in_(d.runs), IntervalResult.interval_start.in_(list(d.srcs)))):
        if d.mine(row.run_id, row.interval_start):
            k = d.pos[row.interval_start]
            d.totals["demand_mw"][k], d.totals["losses_mw"][k] = row.demand_mw, row.losses_mw
            d.totals["virtual_generation_mw"][k] = row.virtual_generation_mw


def _generator_rows(db: Session, d: _Day, feeder: Feeder) -> None:
    """The substation's import (its price-following generators at the reference bus) and
    every other generator's output."""
    net = feeder.net
    substation = {str(g) for g, follows, bus in zip(
        net.gens.ids, net.gens.price_following, net.gens.bus, strict=True)
        if follows and bus in np.atleast_1d(net.refs)}
    for r in db.execute(select(GeneratorResult.run_id, GeneratorResult.interval_start,
                               GeneratorResult.generator, GeneratorResult.pg_mw).where(
            GeneratorResult.run_id.in_(d.runs),
            GeneratorResult.interval_start.in_(list(d.srcs)))):
        if d.mine(r.run_id, r.interval_start):
            key = "import_mw" if r.generator in substation else "other_generation_mw"
            d.add(key, r.interval_start, r.pg_mw)


def _offered_rows(db: Session, d: _Day) -> None:
    """What the bids offered, after the bus share, summed over the participants."""
    for r in db.execute(select(ClearedVirtualGeneration.run_id,
                               ClearedVirtualGeneration.interval_start,
                               ClearedVirtualGeneration.offered_mw).where(
            ClearedVirtualGeneration.run_id.in_(d.runs),
            ClearedVirtualGeneration.interval_start.in_(list(d.srcs)))):
        if d.mine(r.run_id, r.interval_start):
            d.add("offered_mw", r.interval_start, r.offered_mw)


def _recorded_inputs(db: Session, d: _Day, feeder: Feeder,
                     x_end: dict[tuple[int, datetime], dict[int, float]]) -> None:
    """From each run's recorded inputs: the storage term (its measured starting state for
    its first interval), the PV forecast and the wholesale price it used."""
    hours = INTERVAL.total_seconds() / 3600
    for run in db.scalars(select(Run).options(load_only(Run.id, Run.inputs))
                          .where(Run.id.in_(d.runs))):
        rec = run.inputs or {}
        x0 = {int(b): float(v) for b, v in
              rec.get("state", {}).get("energy_state_pu_h", {}).items()}
        for t, s in d.srcs.items():
            if s.run.id != run.id or (run.id, t) not in x_end:
                continue
            prev = x_end.get((run.id, t - INTERVAL), x0)
            now = x_end[(run.id, t)]
            if all(b in prev for b in now):
                d.totals["storage_mw"][d.pos[t]] = feeder.net.base_mva * sum(
                    now[b] - prev[b] for b in now) / hours
        for f in rec.get("forecasts", []):
            if f.get("quantity") != "pv_p_mw":
                continue
            k = _published(d.srcs, d.pos, f["interval_start"], run.id)
            if k is not None:
                d.totals["pv_mw"][k] = (d.totals["pv_mw"][k] or 0.0) + float(f["value"])
        for p in rec.get("wholesale_prices", []):
            k = _published(d.srcs, d.pos, p["interval_start"], run.id)
            if k is not None:
                d.totals["wholesale_usd_per_mwh"][k] = float(p["price_usd_per_mwh"])


def _net_load(d: _Day) -> None:
    """An interval with a run: no PV, offer or other generation is 0; net load = demand -
    PV - virtual generation."""
    out = d.totals
    for t, k in d.pos.items():
        if t not in d.srcs:
            continue
        for key in ("pv_mw", "offered_mw", "other_generation_mw"):
            if out[key][k] is None:
                out[key][k] = 0.0
        dem, pv, vg = out["demand_mw"][k], out["pv_mw"][k], out["virtual_generation_mw"][k]
        if dem is not None and vg is not None:
            out["net_load_mw"][k] = dem - pv - vg


def _published(srcs: dict[datetime, Source], pos: dict[datetime, int], t: str, run_id: int
               ) -> int | None:
    """The day's index of interval ``t`` if run ``run_id`` is what is published for it."""
    at = datetime.fromisoformat(t.replace("Z", "+00:00"))
    s = srcs.get(at)
    return pos[at] if s is not None and s.run.id == run_id else None
