"""The market's state and clock: suspend and resume (operator), its health (degraded after a
run of fallbacks), what time it is."""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter
from sqlalchemy.orm import Session

from app.api.common import AUTH_ERRORS, errors, local
from app.api.deps import DbDep, MarketDep, OperatorDep, PrincipalDep
from app.api.schemas import ClockOut, MarketOut, ReasonIn
from app.clock import ReplayClock, SetClock
from app.market import state as svc
from app.market.bounds import Bounds
from app.market.gate import next_open
from app.runtime import Market

router = APIRouter(tags=["market"])


def _next_open(market: Market, db: Session, now: datetime) -> datetime | None:
    """The interval a bodiless POST /v1/runs clears now (``request_run``'s default)."""
    return next_open(db, market.feeder.id, now, market.settings.gate_lead_seconds,
                     Bounds.of(market.settings).max_ahead)


def _out(market: MarketDep, db: DbDep) -> MarketOut:
    s = svc.state(db, market.feeder.id)
    nxt = _next_open(market, db, market.clock.now())
    h = svc.health(db, market.feeder.id, market.settings.degraded_after_fallbacks)
    since = h.degraded_since
    return MarketOut(feeder_id=market.feeder.id, suspended=bool(s and s.suspended),
                     reason=s.reason if s else None, changed_at=s.changed_at if s else None,
                     changed_by=s.changed_by if s else None, next_open_interval=nxt,
                     next_open_interval_local=local(nxt, market.feeder.tz),
                     health=h.state, health_reason=h.reason,
                     fallbacks_in_a_row=h.fallbacks_in_a_row, degraded_since=since,
                     degraded_since_local=local(since, market.feeder.tz))


@router.get("/market", response_model=MarketOut, operation_id="get_market",
            summary="The market's state",
            description="Suspended or running (the operator's switch), and its health: "
            "`degraded` after a run of fallbacks (`DEMPC_DEGRADED_AFTER_FALLBACKS` runs in a "
            "row without the market method's own prices), with the reason; the operator's "
            "event stream announces each change as a `market` event, and `/metrics` has it "
            "as `dempc_market_degraded`.",
            responses=errors(*AUTH_ERRORS))
def get_market(market: MarketDep, db: DbDep, who: PrincipalDep) -> MarketOut:
    return _out(market, db)


@router.post("/market/suspend", response_model=MarketOut, operation_id="suspend_market",
             summary="Suspend the market "
             "(operator)", description="Until resumed, intervals are recorded as suspended and "
             "no prices are published as binding. The reason goes to the audit log.",
             responses=errors(*AUTH_ERRORS, 409, 413, 422))
def suspend(body: ReasonIn, market: MarketDep, db: DbDep, who: OperatorDep) -> MarketOut:
    svc.set_suspended(db, market.feeder.id, who, True, body.reason, market.clock.now())
    return _out(market, db)


@router.post("/market/resume", response_model=MarketOut, operation_id="resume_market",
             summary="Resume the market (operator)",
             responses=errors(*AUTH_ERRORS, 409, 413, 422))
def resume(body: ReasonIn, market: MarketDep, db: DbDep, who: OperatorDep) -> MarketOut:
    svc.set_suspended(db, market.feeder.id, who, False, body.reason, market.clock.now())
    return _out(market, db)


@router.get("/clock", response_model=ClockOut, operation_id="get_clock",
            summary="The market's clock",
            description="What time it is for the market (a replay runs on simulated time); "
            "devices read it to know which intervals are open.")
def clock(market: MarketDep, db: DbDep) -> ClockOut:
    c = market.clock
    kind = "replay" if isinstance(c, ReplayClock) else "stepped" if isinstance(
        c, SetClock) else "wall"
    now = c.now()
    nxt = _next_open(market, db, now)
    return ClockOut(now=now, now_local=local(now, market.feeder.tz), kind=kind,
                    speed=c.speed if isinstance(c, ReplayClock) else 0.0 if kind == "stepped"
                    else None, gate_lead_seconds=market.settings.gate_lead_seconds,
                    next_open_interval=nxt, next_open_interval_local=local(nxt, market.feeder.tz))
