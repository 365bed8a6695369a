"""Gate closure: which intervals still take bids, and which interval a run clears.

Interval t's gate closes at t - lead (``DEMPC_GATE_LEAD_SECONDS``) or when its run starts,
whichever comes first; past intervals are closed. A run the operator cancelled does not
count: its interval can be run again (until the interval ends), and that run supersedes it.
A run clears, by default, the next open interval (``next_open``): the first whose gate time
is ahead of the clock and that has no run yet, at most DEMPC_MAX_DAYS_AHEAD ahead.
"""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.clock import INTERVAL, floor_grid
from app.enums import RunStatus
from app.models import Run


def gate_time(t: datetime, lead_s: float) -> datetime:
    return t - timedelta(seconds=lead_s)


def run_for(db: Session, feeder_id: str, t: datetime) -> Run | None:
    """Interval t's run (a cancelled one does not count)."""
    return db.scalar(select(Run).where(Run.feeder_id == feeder_id, Run.interval_start == t,
                                       Run.status != RunStatus.CANCELLED))


def cancelled_runs(db: Session, feeder_id: str, t: datetime) -> list[Run]:
    return list(db.scalars(select(Run).where(
        Run.feeder_id == feeder_id, Run.interval_start == t, Run.status == RunStatus.CANCELLED)))


def gate_open(db: Session, feeder_id: str, t: datetime, now: datetime, lead_s: float) -> bool:
    return t not in closed(db, feeder_id, [t], now, lead_s)


def closed(db: Session, feeder_id: str, ts: list[datetime], now: datetime, lead_s: float
           ) -> set[datetime]:
    """Which of the intervals ``ts`` have a closed gate (one query for the lot)."""
    out = {t for t in ts if now >= gate_time(t, lead_s)}
    rest = [t for t in ts if t not in out]
    if rest:
        out |= set(db.scalars(select(Run.interval_start).where(
            Run.feeder_id == feeder_id, Run.interval_start.in_(rest),
            Run.status != RunStatus.CANCELLED)))
    return out


def next_open_interval(now: datetime, lead_s: float) -> datetime:
    """The first interval whose gate time is still ahead of ``now``, by the clock alone
    (``next_open`` also skips the intervals that have a run)."""
    t = floor_grid(now + timedelta(seconds=lead_s))
    while gate_time(t, lead_s) <= now:
        t += INTERVAL
    return t


def next_open(db: Session, feeder_id: str, now: datetime, lead_s: float,
              max_ahead: timedelta | None = None) -> datetime | None:
    """The next open interval, the one a run clears by default: the first whose gate time
    is ahead of ``now`` and that has no run (a run closes its interval's gate). None if
    every interval up to ``now + max_ahead`` has a run."""
    t = next_open_interval(now, lead_s)
    last = None if max_ahead is None else now + max_ahead
    q = select(Run.interval_start).where(Run.feeder_id == feeder_id, Run.interval_start >= t,
                                         Run.status != RunStatus.CANCELLED)
    if last is not None:
        q = q.where(Run.interval_start <= last)
    taken = set(db.scalars(q))
    while t in taken:
        t += INTERVAL
    return t if last is None or t <= last else None
