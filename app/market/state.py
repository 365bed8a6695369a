"""The market's state: the operator suspends and resumes it (with a reason, audited)."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy.orm import Session

from app.auth import Principal
from app.market.audit import audit
from app.market.errors import Conflict
from app.models import MarketState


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
