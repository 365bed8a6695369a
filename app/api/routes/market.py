"""The market's state and clock: suspend and resume (operator), its health (degraded after a
run of fallbacks), what time it is."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.orm import Session

from app.api.common import AUTH_ERRORS, errors, local
from app.api.deps import DbDep, MarketDep, OperatorDep, PrincipalDep
from app.api.schemas import Strict
from app.clock import ReplayClock, SetClock
from app.market import state as svc
from app.market.bounds import Bounds
from app.market.gate import next_open
from app.runtime import Market

router = APIRouter(tags=["market"])


class ReasonIn(Strict):
    reason: str = Field(min_length=1, max_length=500, pattern=r"^[^\x00]*$",
                        examples=["feeder maintenance at bus 6"])

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"reason": "feeder maintenance at bus 6"}]})


NEXT_OPEN = ("The next open interval, the one a bodiless `POST /v1/runs` clears: the first "
             "whose gate time is ahead and that has no run yet (still taking bids), UTC; "
             "null if every interval up to `DEMPC_MAX_DAYS_AHEAD` days ahead has a run")
NEXT_OPEN_LOCAL = "The same in the feeder's local time (`DEMPC_TIMEZONE`)"
HEALTH = ("`degraded` once the latest `DEMPC_DEGRADED_AFTER_FALLBACKS` runs (default 3) in a "
          "row all went without the market method's own prices (they fell back to a "
          "centralized solve or the previous plan, or failed with no prices); `ok` again "
          "with the next run priced by the market's method. Independent of `suspended`")
HEALTH_REASON = ("Why the market is degraded: how many runs in a row, since when, and the "
                 "latest run's price source or failure; null when `ok`")
FALLBACKS_IN_A_ROW = ("The latest runs in a row without the market method's own prices "
                      "(may be above 0 while still `ok`, below the threshold); 0 after a "
                      "good run")
DEGRADED_SINCE = ("The binding interval of the first run of the fallbacks that degraded "
                  "the market, UTC; null when `ok`")


class MarketOut(BaseModel):
    feeder_id: str
    suspended: bool
    reason: str | None
    changed_at: datetime | None
    changed_by: str | None
    next_open_interval: datetime | None = Field(description=NEXT_OPEN)
    next_open_interval_local: datetime | None = Field(description=NEXT_OPEN_LOCAL)
    health: Literal["ok", "degraded"] = Field(description=HEALTH)
    health_reason: str | None = Field(description=HEALTH_REASON)
    fallbacks_in_a_row: int = Field(ge=0, description=FALLBACKS_IN_A_ROW)
    degraded_since: datetime | None = Field(description=DEGRADED_SINCE)
    degraded_since_local: datetime | None = Field(description=NEXT_OPEN_LOCAL)

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "feeder_id": "lebanon13", "suspended": True, "reason": "feeder maintenance at bus 6",
        "changed_at": "2026-07-15T14:50:00Z", "changed_by": "operator",
        "next_open_interval": "2026-07-15T15:00:00Z",
        "next_open_interval_local": "2026-07-15T11:00:00-04:00",
        "health": "degraded", "health_reason": "3 runs in a row without the aladin method's "
        "own prices since 2026-07-15T14:35:00Z; the latest, run 41 (2026-07-15T14:45:00Z): "
        "prices from previous_plan", "fallbacks_in_a_row": 3,
        "degraded_since": "2026-07-15T14:35:00Z",
        "degraded_since_local": "2026-07-15T10:35:00-04:00"}]})


class ClockOut(BaseModel):
    now: datetime
    now_local: datetime
    kind: Literal["wall", "replay", "stepped"] = Field(
        description="wall: real time; replay: simulated, `speed` x real time; stepped: "
        "simulated, moved gate to gate as runs publish (replay at speed 0)")
    speed: float | None
    gate_lead_seconds: float
    next_open_interval: datetime | None = Field(description=NEXT_OPEN)
    next_open_interval_local: datetime | None = Field(description=NEXT_OPEN_LOCAL)

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "now": "2026-07-15T14:58:30Z", "now_local": "2026-07-15T10:58:30-04:00",
        "kind": "replay", "speed": 60.0, "gate_lead_seconds": 60.0,
        "next_open_interval": "2026-07-15T15:00:00Z",
        "next_open_interval_local": "2026-07-15T11:00:00-04:00"}]})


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
