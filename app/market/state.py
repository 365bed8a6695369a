"""The market's state: the operator suspends and resumes it (with a reason, audited); and its
health: ``degraded`` after a run of fallbacks (runs in a row without the market method's own
prices), with the reason."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session, load_only

from app.auth import Principal
from app.clock import iso
from app.enums import RunStatus
from app.market.audit import audit
from app.market.errors import Conflict
from app.models import MarketState, Run

# The runs that were meant to publish prices: each either did so by its own method, or fell
# back (a centralized solve, the previous plan) or failed (no prices).
_CLEARING = (RunStatus.SUCCEEDED, RunStatus.FAILED, RunStatus.ABANDONED)
HEALTH_WINDOW = 288  # at most a day of runs is looked back over


def state(db: Session, feeder_id: str) -> MarketState | None:
    return db.get(MarketState, feeder_id)


def suspended(db: Session, feeder_id: str) -> bool:
    s = db.get(MarketState, feeder_id)
    return s is not None and s.suspended


def set_suspended(db: Session, feeder_id: str, actor: Principal, on: bool, reason: str,
                  now: datetime) -> MarketState:
    """Suspend (``on``) or resume; Conflict if it already is so."""
    s = db.get(MarketState, feeder_id)
    if (s is not None and s.suspended) == on:
        raise Conflict(f"the market is already {'suspended' if on else 'running'}")
    if s is None:
        s = MarketState(feeder_id=feeder_id)
        db.add(s)
    s.suspended, s.reason, s.changed_at, s.changed_by = on, reason, now, actor.client_id
    audit(db, actor, "market.suspend" if on else "market.resume", f"market/{feeder_id}",
          now, {"reason": reason})
    db.flush()
    return s


@dataclass(frozen=True)
class Health:
    degraded: bool
    fallbacks_in_a_row: int  # the latest runs without the market method's own prices
    since: datetime | None  # the binding interval of the first of them
    reason: str | None  # why (null when healthy)

    @property
    def state(self) -> str:
        return "degraded" if self.degraded else "ok"

    @property
    def degraded_since(self) -> datetime | None:
        """``since`` while degraded (a shorter run of fallbacks has none to show)."""
        return self.since if self.degraded else None


def _fell_back(r: Run) -> bool:
    return r.status != RunStatus.SUCCEEDED or r.price_source != r.method


def health(db: Session, feeder_id: str, threshold: int) -> Health:
    """Degraded once the latest ``threshold`` clearing runs (or more) in a row all fell back
    or failed (DEMPC_DEGRADED_AFTER_FALLBACKS); healthy again with the next run priced by the
    market's method."""
    runs = list(db.scalars(select(Run).options(load_only(
        Run.id, Run.interval_start, Run.status, Run.method, Run.price_source,
        Run.failure_reason)).where(Run.feeder_id == feeder_id, Run.status.in_(_CLEARING))
        .order_by(Run.interval_start.desc()).limit(HEALTH_WINDOW)))
    row = []
    for r in runs:
        if not _fell_back(r):
            break
        row.append(r)
    if len(row) < threshold or not row:
        return Health(False, len(row), row[-1].interval_start if row else None, None)
    last = row[0]
    what = (f"prices from {last.price_source}" if last.status == RunStatus.SUCCEEDED
            else f"{last.status}, no prices")
    reason = (f"{len(row)} runs in a row without the {last.method} method's own prices "
              f"since {iso(row[-1].interval_start)}; the latest, run {last.id} "
              f"({iso(last.interval_start)}): {what}")
    if last.failure_reason:
        reason += f" ({last.failure_reason})"
    return Health(True, len(row), row[-1].interval_start, reason[:1000])
