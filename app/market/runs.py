"""Reading runs: one of the feeder's by id, its latest, and a page of them newest first
(the runs' routes and the 409 that shows the interval's existing run)."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.enums import RunStatus
from app.market.errors import NotFound
from app.models import Run


def find(db: Session, feeder_id: str, run_id: int) -> Run | None:
    """The feeder's run ``run_id``, or None."""
    r = db.get(Run, run_id)
    return r if r is not None and r.feeder_id == feeder_id else None


def get(db: Session, feeder_id: str, run_id: int) -> Run:
    """The feeder's run ``run_id`` (NotFound otherwise)."""
    r = find(db, feeder_id, run_id)
    if r is None:
        raise NotFound(f"no run {run_id}")
    return r


def latest(db: Session, feeder_id: str) -> Run | None:
    """The feeder's most recently created run."""
    return db.scalar(select(Run).where(Run.feeder_id == feeder_id).order_by(Run.id.desc()))


def listing(db: Session, feeder_id: str, before: int, limit: int, start: datetime | None,
            end: datetime | None, status: RunStatus | None) -> list[Run]:
    """Up to ``limit`` runs newest first, with ids below ``before`` (0: from the newest), of
    intervals from ``start`` to before ``end``, of one status if given."""
    q = select(Run).where(Run.feeder_id == feeder_id)
    if before:
        q = q.where(Run.id < before)
    if start is not None:
        q = q.where(Run.interval_start >= start)
    if end is not None:
        q = q.where(Run.interval_start < end)
    if status is not None:
        q = q.where(Run.status == status)
    return list(db.scalars(q.order_by(Run.id.desc()).limit(limit)))
