"""The market's outbox: a row for every run that reaches its final state, written in the
same transaction as that state, so what is announced is exactly what was stored.

``GET /v1/stream`` serves the rows in id order (the ids are its SSE event ids, so a client
reconnecting with ``Last-Event-ID`` resumes after the last one it saw); the OpenADR view
calls its subscribers' webhooks from them."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from app.enums import FINAL
from app.models import MarketEvent, Run


def announce(db: Session, run: Run, now: datetime) -> None:
    """Record that ``run`` reached its final state (in the caller's transaction)."""
    assert run.status in FINAL, run.status
    db.add(MarketEvent(feeder_id=run.feeder_id, kind="run", run_id=run.id, at=now))


def latest_query(feeder_id: str) -> Select[tuple[int]]:
    return select(func.coalesce(func.max(MarketEvent.id), 0)).where(
        MarketEvent.feeder_id == feeder_id)


def latest(db: Session, feeder_id: str) -> int:
    """The id of the newest announcement (0 when there is none)."""
    return db.scalar(latest_query(feeder_id)) or 0


def after(db: Session, feeder_id: str, last_id: int, limit: int = 100
          ) -> list[tuple[MarketEvent, Run]]:
    """The announcements after ``last_id``, oldest first, with their runs."""
    rows = db.execute(select(MarketEvent, Run).join(Run, Run.id == MarketEvent.run_id).where(
        MarketEvent.feeder_id == feeder_id, MarketEvent.id > last_id,
    ).order_by(MarketEvent.id).limit(limit))
    return [(e, r) for e, r in rows]
