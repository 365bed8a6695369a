"""Meter readings (docs/market.md, "Meter readings"): what a participant's meter measured,
imported and exported kWh per 5-minute interval, posted by the participant for itself or by
the operator (a meter data system) for anyone, or from an OpenADR USAGE report; a reading of
15 or 60 minutes spread over its 5-minute intervals pro rata. Batches are all or nothing.
A reading for an interval that has one is a revision: the earlier one is kept, superseded,
and the new one takes the next version. Gaps: the binding intervals a participant was
settled in that have no reading (a missing reading is no delivery, never full delivery)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select, tuple_
from sqlalchemy.orm import Session

from app.auth import Principal
from app.clock import INTERVAL, intervals, iso
from app.feeder import Feeder
from app.market.bounds import Bounds, check_reading, meter_peak_mw
from app.market.errors import Conflict, Forbidden, Invalid, NotFound
from app.models import MeterReading, Participant, Settlement

MINUTES = (5, 15, 60)  # the reading intervals a meter may report
API, USAGE_REPORT = "api", "usage_report"  # MeterReading.source


@dataclass(frozen=True)
class ReadingIn:
    """A reading as posted: ``participant_id`` None means the poster itself."""

    interval_start: datetime
    import_kwh: float
    export_kwh: float
    interval_minutes: int = 5
    participant_id: int | None = None


def post(db: Session, feeder: Feeder, who: Principal, items: list[ReadingIn], now: datetime,
         bounds: Bounds, pointers: list[str], source: str = API,
         report_id: int | None = None) -> list[MeterReading]:
    """Check every reading (raises before anything is written), then store each as its
    5-minute rows, revising the current ones. ``pointers``: each reading's JSON pointer."""
    spread: list[tuple[Participant, datetime, float, float, int]] = []
    seen: dict[tuple[int, datetime], int] = {}
    for k, r in enumerate(items):
        where = pointers[k]
        p = _whose(db, feeder, who, r.participant_id, where)
        check(bounds, feeder, p, r, now, who.is_operator, where)
        n = r.interval_minutes // 5
        for t in intervals(r.interval_start, n):
            if (p.id, t) in seen:
                raise Invalid(f"participant {p.id}'s interval {iso(t)} is in this batch twice "
                              f"(readings {seen[(p.id, t)]} and {k})", f"{where}/interval_start")
            seen[(p.id, t)] = k
            spread.append((p, t, r.import_kwh / n, r.export_kwh / n, r.interval_minutes))
    return store(db, feeder, who, spread, now, source, report_id)


def usage(db: Session, feeder: Feeder, who: Principal, p: Participant,
          values: list[tuple[datetime, float, str]], now: datetime, bounds: Bounds,
          report_id: int) -> list[MeterReading]:
    """An OpenADR USAGE report's values (interval, kWh imported, the value's pointer), each
    of a 5-minute interval that has ended: checked as a posted reading's import (at most the
    correction window old, within its meter's range) and stored as readings of source
    ``usage_report``."""
    peak = meter_peak_mw(feeder, p.kind, p.bus, p.p_max_mw, p.charge_mw, p.discharge_mw)
    for t, kwh, pointer in values:
        if t + INTERVAL < now - bounds.correction_window:
            raise Invalid(f"interval {iso(t)} ended more than "
                          f"{bounds.correction_window / timedelta(days=1):g} days ago, outside "
                          "the correction window (DEMPC_CORRECTION_WINDOW_DAYS)", pointer)
        check_reading(bounds, peak, 5, kwh, False, "USAGE kWh", pointer)
    return store(db, feeder, who, [(p, t, kwh, 0.0, 5) for t, kwh, _ in values], now,
                 USAGE_REPORT, report_id)


def _whose(db: Session, feeder: Feeder, who: Principal, participant_id: int | None,
           where: str) -> Participant:
    """A participant posts its own readings; the operator names the participant."""
    pid = participant_id if participant_id is not None else who.participant_id
    if pid is None:
        raise Invalid("participant_id: required from the operator (whose meter it is)",
                      f"{where}/participant_id")
    if not who.is_operator and pid != who.participant_id:
        raise Forbidden("a participant posts its own meter readings only",
                        f"{where}/participant_id")
    p = db.get(Participant, pid)
    if p is None or p.feeder_id != feeder.id:
        raise Invalid(f"no participant {pid} on feeder {feeder.id}", f"{where}/participant_id")
    return p


def check(bounds: Bounds, feeder: Feeder, p: Participant, r: ReadingIn, now: datetime,
          operator: bool, where: str) -> None:
    """One reading: of 5, 15 or 60 minutes starting on that grid, over (else 409) and at most
    the correction window old, each kWh within its meter's range (``check_reading``)."""
    if r.interval_minutes not in MINUTES:
        raise Invalid(f"interval_minutes: one of {', '.join(map(str, MINUTES))}",
                      f"{where}/interval_minutes")
    step = timedelta(minutes=r.interval_minutes)
    if (r.interval_start - r.interval_start.replace(minute=0, second=0, microsecond=0)
            ) % step:
        raise Invalid(f"a {r.interval_minutes}-minute reading starts on its grid (every "
                      f"{r.interval_minutes} minutes from the hour)", f"{where}/interval_start")
    if r.interval_start + step > now:
        raise Conflict(f"the interval starting {iso(r.interval_start)} has not ended: a meter "
                       "reads after the fact", f"{where}/interval_start")
    if r.interval_start + step < now - bounds.correction_window:
        days = bounds.correction_window / timedelta(days=1)
        raise Invalid(f"interval {iso(r.interval_start)} ended more than {days:g} days ago, "
                      "outside the correction window (DEMPC_CORRECTION_WINDOW_DAYS)",
                      f"{where}/interval_start")
    peak = meter_peak_mw(feeder, p.kind, p.bus, p.p_max_mw, p.charge_mw, p.discharge_mw)
    for name in ("import_kwh", "export_kwh"):
        check_reading(bounds, peak, r.interval_minutes, getattr(r, name), operator, name,
                      f"{where}/{name}")


def store(db: Session, feeder: Feeder, who: Principal,
          spread: list[tuple[Participant, datetime, float, float, int]], now: datetime,
          source: str, report_id: int | None) -> list[MeterReading]:
    """The 5-minute rows (participant, interval, import kWh, export kWh, the posted
    interval's minutes): each a new version of its interval, the current one superseded."""
    keys = [(p.id, t) for p, t, *_ in spread]
    current = {(m.participant_id, m.interval_start): m for m in _current(db, keys)}
    rows = []
    for p, t, imp, exp, minutes in spread:
        old = current.get((p.id, t))
        if old is not None:
            old.superseded_at = now
        rows.append(MeterReading(
            feeder_id=feeder.id, participant_id=p.id, interval_start=t, import_kwh=imp,
            export_kwh=exp, interval_minutes=minutes,
            version=1 if old is None else old.version + 1, source=source,
            report_id=report_id, posted_by=who.client_id, created_at=now))
    db.flush()  # the superseded first: one current row per interval at any time
    db.add_all(rows)
    db.flush()
    return rows


def _current(db: Session, keys: Iterable[tuple[int, datetime]]) -> list[MeterReading]:
    keys = list(keys)
    out: list[MeterReading] = []
    for k in range(0, len(keys), 500):  # a bounded IN list
        chunk = keys[k:k + 500]
        out += db.scalars(select(MeterReading).where(
            tuple_(MeterReading.participant_id, MeterReading.interval_start).in_(chunk),
            MeterReading.superseded_at.is_(None)))
    return out


def listing(db: Session, feeder: Feeder, who: Principal, participant_id: int | None,
            start: datetime | None, end: datetime | None, all_versions: bool, after: int,
            limit: int) -> list[MeterReading]:
    """Readings by id; a participant sees its own only; the current versions unless
    ``all_versions``."""
    q = select(MeterReading).where(MeterReading.feeder_id == feeder.id, MeterReading.id > after)
    pid = participant_id if who.is_operator else who.participant_id
    if pid is not None:
        q = q.where(MeterReading.participant_id == pid)
    if start is not None:
        q = q.where(MeterReading.interval_start >= start)
    if end is not None:
        q = q.where(MeterReading.interval_start < end)
    if not all_versions:
        q = q.where(MeterReading.superseded_at.is_(None))
    return list(db.scalars(q.order_by(MeterReading.id).limit(limit)))


def get(db: Session, feeder: Feeder, who: Principal, reading_id: int) -> MeterReading:
    m = db.get(MeterReading, reading_id)
    if m is None or m.feeder_id != feeder.id or (
            not who.is_operator and m.participant_id != who.participant_id):
        raise NotFound(f"no meter reading {reading_id}")
    return m


def gaps(db: Session, feeder: Feeder, who: Principal, participant_id: int | None,
         start: datetime, end: datetime) -> dict[int, list[datetime]]:
    """Per participant, the binding intervals in [start, end) it was settled in without a
    current reading (a participant: its own)."""
    pid = participant_id if who.is_operator else who.participant_id
    q = select(Settlement.participant_id, Settlement.interval_start).where(
        Settlement.feeder_id == feeder.id, Settlement.interval_start >= start,
        Settlement.interval_start < end)
    r = select(MeterReading.participant_id, MeterReading.interval_start).where(
        MeterReading.feeder_id == feeder.id, MeterReading.superseded_at.is_(None),
        MeterReading.interval_start >= start, MeterReading.interval_start < end)
    if pid is not None:
        q, r = q.where(Settlement.participant_id == pid), r.where(
            MeterReading.participant_id == pid)
    read = {(p, t) for p, t in db.execute(r)}
    out: dict[int, list[datetime]] = {}
    for p, t in db.execute(q.order_by(Settlement.participant_id, Settlement.interval_start)):
        if (p, t) not in read:
            out.setdefault(p, []).append(t)
    return out

