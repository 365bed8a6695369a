"""The audit log of operator actions."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from app.auth import Principal
from app.models import AuditEntry


def audit(db: Session, actor: Principal | str, action: str, subject: str | None,
          now: datetime, detail: dict[str, Any] | None) -> None:
    name = actor if isinstance(actor, str) else actor.client_id
    db.add(AuditEntry(at=now, actor=name, action=action, subject=subject, detail=detail))
