"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from app.api.deps import MarketDep
from app.api.schemas import HealthOut

router = APIRouter(tags=["health"])


def _check(market: MarketDep) -> HealthOut:
    try:
        with market.factory() as db:
            db.execute(text("SELECT 1"))
        database, detail = True, None
    except Exception as exc:
        database, detail = False, f"database unreachable: {type(exc).__name__}"
    solver = market.feeder.net.n_bus > 0 and not market.closed
    ok = database and solver
    return HealthOut(status="ok" if ok else "unavailable", database=database, solver=solver,
                     feeder=market.feeder.id, detail=detail)


@router.get("/healthz", response_model=HealthOut, operation_id="check_liveness",
            summary="Liveness: database and solver",
            responses={503: {"model": HealthOut, "description": "Not healthy"}})
def healthz(market: MarketDep) -> JSONResponse:
    h = _check(market)
    return JSONResponse(h.model_dump(), status_code=200 if h.status == "ok" else 503)


@router.get("/readyz", response_model=HealthOut, operation_id="check_readiness",
            summary="Readiness: able to take requests",
            responses={503: {"model": HealthOut, "description": "Not ready"}})
def readyz(market: MarketDep) -> JSONResponse:
    return healthz(market)
