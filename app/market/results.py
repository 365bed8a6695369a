"""What the market publishes, read back: for each interval the prices and dispatch of the
latest succeeded run that covers it (binding if that run cleared it, else advisory), and
whether a newer run for it failed or could not clear it (``stale``: the last good run's
numbers still served: after a failed, missed, abandoned or cancelled run, or while the
market is suspended); and one run's prices and dispatch for one participant."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, load_only

from app.clock import INTERVAL
from app.enums import FINAL, ParticipantKind, RunStatus
from app.models import (
    BusResult,
    ClearedVirtualGeneration,
    DeviceResult,
    GeneratorResult,
    IntervalResult,
    Participant,
    Run,
)

MAX_HORIZON = 288
# A run in any final state (app.enums.FINAL) for an interval that an earlier plan covers
# makes that plan's numbers stale there unless it succeeded (a newer run failed, or no run
# could clear it: missed, abandoned, cancelled, or the market suspended).


@dataclass(frozen=True)
class Source:
    run: Run
    binding: bool
    stale: bool


def sources(db: Session, feeder_id: str, start: datetime, end: datetime,
            run_id: int | None = None) -> dict[datetime, Source]:
    """Interval -> the run whose numbers are published for it (or, with ``run_id``, that
    run's own numbers for each interval it solved)."""
    if run_id is not None:
        r = db.get(Run, run_id)
        if r is None or r.feeder_id != feeder_id or r.status != RunStatus.SUCCEEDED:
            return {}
        ts = [r.interval_start + k * INTERVAL for k in range(r.horizon)]
        return {t: Source(r, k == 0, False) for k, t in enumerate(ts) if start <= t < end}
    # Only the columns needed: a run's inputs (every bid and forecast it used) are large.
    runs = list(db.scalars(select(Run).options(load_only(
        Run.id, Run.interval_start, Run.horizon, Run.status)).where(
        Run.feeder_id == feeder_id, Run.interval_start < end,
        Run.interval_start > start - MAX_HORIZON * INTERVAL,
        Run.status.in_(FINAL),
    ).order_by(Run.interval_start)))
    out: dict[datetime, Source] = {}
    newest_any: dict[datetime, Run] = {}
    for r in runs:
        for k in range(r.horizon):
            t = r.interval_start + k * INTERVAL
            if not start <= t < end:
                continue
            newest_any[t] = r
            if r.status == RunStatus.SUCCEEDED:
                out[t] = Source(r, k == 0, False)
    for t, s in list(out.items()):
        newer = newest_any[t]
        if newer.id != s.run.id and newer.interval_start > s.run.interval_start:
            out[t] = Source(s.run, s.binding, True)
    return dict(sorted(out.items()))


def _in(srcs: dict[datetime, Source], binding: bool | None) -> dict[datetime, Source]:
    return {t: s for t, s in srcs.items() if binding is None or s.binding == binding}


def prices(db: Session, feeder_id: str, start: datetime, end: datetime, bus: int | None,
           binding: bool | None, run_id: int | None = None) -> list[tuple[Any, Source]]:
    """(row, source) per interval and bus, ordered so; a row has ``interval_start``,
    ``bus``, ``lmp_usd_per_mwh`` and ``lmp_q_usd_per_mvarh`` (one query for the window)."""
    srcs = _in(sources(db, feeder_id, start, end, run_id), binding)
    if not srcs:
        return []
    q = select(BusResult.run_id, BusResult.interval_start, BusResult.bus,
               BusResult.lmp_usd_per_mwh, BusResult.lmp_q_usd_per_mvarh).where(
        BusResult.run_id.in_(sorted({s.run.id for s in srcs.values()})),
        BusResult.interval_start.in_(list(srcs)))
    if bus is not None:
        q = q.where(BusResult.bus == bus)
    rows = [r for r in db.execute(q) if srcs[r.interval_start].run.id == r.run_id]
    rows.sort(key=lambda r: (r.interval_start, r.bus))
    return [(r, srcs[r.interval_start]) for r in rows]


@dataclass(frozen=True)
class IntervalDispatch:
    t: datetime
    source: Source
    totals: IntervalResult | None
    buses: list[BusResult]
    generators: list[GeneratorResult]
    virtual_generation: list[ClearedVirtualGeneration]
    devices: list[DeviceResult]  # the generators' and batteries'


def dispatch(db: Session, feeder_id: str, start: datetime, end: datetime,
             binding: bool | None, participant_id: int | None, run_id: int | None = None
             ) -> list[IntervalDispatch]:
    """Per interval; for a participant (``participant_id``) only its own cleared response."""
    out = []
    for t, s in _in(sources(db, feeder_id, start, end, run_id), binding).items():
        vg = select(ClearedVirtualGeneration).where(
            ClearedVirtualGeneration.run_id == s.run.id,
            ClearedVirtualGeneration.interval_start == t)
        dev = select(DeviceResult).where(DeviceResult.run_id == s.run.id,
                                         DeviceResult.interval_start == t)
        if participant_id is not None:
            vg = vg.where(ClearedVirtualGeneration.participant_id == participant_id)
            dev = dev.where(DeviceResult.participant_id == participant_id)
            out.append(IntervalDispatch(t, s, None, [], [], list(db.scalars(vg)),
                                        list(db.scalars(dev))))
            continue
        out.append(IntervalDispatch(
            t, s, db.get(IntervalResult, (s.run.id, t)),
            list(db.scalars(select(BusResult).where(BusResult.run_id == s.run.id,
                                                    BusResult.interval_start == t)
                            .order_by(BusResult.bus))),
            list(db.scalars(select(GeneratorResult).where(
                GeneratorResult.run_id == s.run.id, GeneratorResult.interval_start == t))),
            list(db.scalars(vg.order_by(ClearedVirtualGeneration.participant_id))),
            list(db.scalars(dev.order_by(DeviceResult.participant_id))),
        ))
    return out


def default_window(now: datetime) -> tuple[datetime, datetime]:
    """Without start/end: from the current interval through the next two hours."""
    from app.clock import floor_grid

    t = floor_grid(now)
    return t, t + timedelta(hours=2)


def of_participant(db: Session, run_id: int, participant: Participant
                   ) -> tuple[list[BusResult], list[ClearedVirtualGeneration | DeviceResult]]:
    """A run's prices at the participant's bus and its cleared response by interval: a
    flexible load's virtual generation, a generator's or a battery's dispatch (what the
    participant's event stream sends of each run)."""
    prices = list(db.scalars(select(BusResult).where(
        BusResult.run_id == run_id, BusResult.bus == participant.bus
    ).order_by(BusResult.interval_start)))
    table = (ClearedVirtualGeneration if participant.kind == ParticipantKind.FLEXIBLE_LOAD
             else DeviceResult)
    rows: list[ClearedVirtualGeneration | DeviceResult] = list(db.scalars(select(table).where(
        table.run_id == run_id, table.participant_id == participant.id,
    ).order_by(table.interval_start)))
    return prices, rows
