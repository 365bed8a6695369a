"""The audit log of operator actions: writing an entry, and reading a page of them."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.models import AuditEntry


def audit(db: Session, actor: Principal | str, action: str, subject: str | None,
          now: datetime, detail: dict[str, Any] | None) -> None:
    name = actor if isinstance(actor, str) else actor.client_id
    db.add(AuditEntry(at=now, actor=name, action=action, subject=subject, detail=detail))


def entries(db: Session, after: int, limit: int, start: datetime | None,
            end: datetime | None) -> list[AuditEntry]:
    """Up to ``limit`` entries oldest first, with ids above ``after``, made from ``start`` to
    before ``end``."""
    q = select(AuditEntry).where(AuditEntry.id > after)
    if start is not None:
        q = q.where(AuditEntry.at >= start)
    if end is not None:
        q = q.where(AuditEntry.at < end)
    return list(db.scalars(q.order_by(AuditEntry.id).limit(limit)))
