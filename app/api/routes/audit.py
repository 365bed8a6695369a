"""The audit log of operator actions (operator)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.common import AUTH_ERRORS, cursor_of, errors, page
from app.api.deps import DbDep, OperatorDep
from app.api.schemas import AuditOut, Page, Time
from app.market.audit import entries

router = APIRouter(tags=["audit"])


@router.get("/audit", response_model=Page[AuditOut], operation_id="list_audit_entries",
            summary="The audit log (operator)",
            description="Participants registered, disabled, secrets rotated, runs requested: "
            "who did what, when.", responses=errors(*AUTH_ERRORS, 422))
def audit_log(db: DbDep, who: OperatorDep, start: Annotated[Time | None, Query()] = None,
              end: Annotated[Time | None, Query()] = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 100,
              cursor: str | None = None) -> Page[AuditOut]:
    rows = entries(db, cursor_of(cursor), limit, start, end)
    return Page[AuditOut](**page(rows, limit, lambda r: AuditOut(
        id=r.id, at=r.at, actor=r.actor, action=r.action, subject=r.subject, detail=r.detail)))
