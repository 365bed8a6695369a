"""The audit log of operator actions (operator)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict
from sqlalchemy import select

from app.api.common import AUTH_ERRORS, cursor_of, errors, page
from app.api.deps import DbDep, OperatorDep
from app.api.schemas import Page, Time
from app.models import AuditEntry

router = APIRouter(tags=["audit"])


class AuditOut(BaseModel):
    id: int
    at: datetime
    actor: str
    action: str
    subject: str | None
    detail: dict[str, Any] | None

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 1, "at": "2026-07-15T14:40:12Z", "actor": "operator",
        "action": "participant.register", "subject": "participant/3",
        "detail": {"name": "Lebanon High School", "bus": 6,
                   "client_id": "participant-3-3fa2c9d1"}}]})


@router.get("/audit", response_model=Page[AuditOut], operation_id="list_audit_entries",
            summary="The audit log (operator)",
            description="Participants registered, disabled, secrets rotated, runs requested: "
            "who did what, when.", responses=errors(*AUTH_ERRORS, 422))
def audit_log(db: DbDep, who: OperatorDep, start: Annotated[Time | None, Query()] = None,
              end: Annotated[Time | None, Query()] = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 100,
              cursor: str | None = None) -> Page[AuditOut]:
    q = select(AuditEntry).where(AuditEntry.id > cursor_of(cursor))
    if start is not None:
        q = q.where(AuditEntry.at >= start)
    if end is not None:
        q = q.where(AuditEntry.at < end)
    rows = list(db.scalars(q.order_by(AuditEntry.id).limit(limit)))
    return Page[AuditOut](**page(rows, limit, lambda r: AuditOut(
        id=r.id, at=r.at, actor=r.actor, action=r.action, subject=r.subject, detail=r.detail)))
