"""Bids: post one or a batch (all-or-nothing, Idempotency-Key), list one's own, withdraw."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Header, Query
from fastapi.responses import JSONResponse

from app.api.common import (
    AUTH_ERRORS,
    cursor_of,
    errors,
    idempotent,
    local,
    located,
    one_or_batch,
    page,
    participant_scope,
)
from app.api.deps import DbDep, MarketDep, PrincipalDep
from app.api.schemas import (
    BidBatchIn,
    BidBody,
    BidIn,
    BidOut,
    BidsOut,
    BidStep,
    Id,
    Page,
    Time,
)
from app.market import bids as svc
from app.market.bounds import Bounds
from app.market.errors import Invalid
from app.models import Bid

router = APIRouter(tags=["bids"])


def out(b: Bid, tz: object) -> BidOut:
    steps = svc.steps_of(b)
    return BidOut(id=b.id, participant_id=b.participant_id, interval_start=b.interval_start,
                  interval_start_local=local(b.interval_start, tz),
                  standing=b.interval_start is None, a_usd_per_mw2h=b.a_usd_per_mw2h,
                  b_usd_per_mwh=b.b_usd_per_mwh, c_usd_per_h=b.c_usd_per_h,
                  p_flex_mw=b.p_flex_mw, segments=None if steps is None else [
                      BidStep(mw=x.mw, usd_per_mwh=x.usd_per_mwh) for x in steps],
                  p_max_mw=b.p_max_mw, soc_target_mwh=b.soc_target_mwh,
                  status=svc.status(b), created_at=b.created_at,
                  replaced_by=b.replaced_by, withdrawn_at=b.withdrawn_at)


def _to_market(b: BidIn, where: str) -> svc.BidIn:
    if b.standing == (b.interval_start is not None):
        raise Invalid("give interval_start, or standing=true for a standing bid (not both)",
                      f"{where}/interval_start")
    return svc.BidIn(b.interval_start, b.a_usd_per_mw2h, b.b_usd_per_mwh, b.c_usd_per_h,
                     b.p_flex_mw, None if b.segments is None else tuple(
                         svc.Step(x.mw, x.usd_per_mwh) for x in b.segments),
                     b.p_max_mw, b.soc_target_mwh)


@router.post(
    "/bids", status_code=201, response_model=BidsOut, operation_id="post_bids",
    summary="Post a bid or a batch",
    description="One bid, or `{\"bids\": [...]}` accepted all together or not at all. The "
    "fields are the participant's kind's: a flexible load's cost of giving up demand (A, B, "
    "C and `p_flex_mw`, or `segments`), a generator's cost of producing (A, B, C, or "
    "`segments` it sells at or above their prices; `p_max_mw` derates it), a battery's wear "
    "`b_usd_per_mwh` and optional `soc_target_mwh`; another kind's field is 422. A bid "
    "for an interval replaces the participant's earlier one for it; a standing bid replaces "
    "the earlier standing bid. Refused with 409 once the interval's gate has closed. With "
    "`Idempotency-Key`, a retry returns the first answer and stores nothing again. "
    "`Location` is the bid's URL (a batch: its first bid's).",
    responses=errors(*AUTH_ERRORS, 409, 413, 422) | located(
        "The bid's URL, `/v1/bids/{id}` (a batch: its first bid's)", "/v1/bids/17"),
)
def post(body: Annotated[BidBody, Body(openapi_examples=one_or_batch(BidIn, BidBatchIn))],
         db: DbDep, market: MarketDep,
         who: PrincipalDep,
         idempotency_key: Annotated[str | None, Header(max_length=255)] = None
         ) -> JSONResponse:
    items, prefix = ((body.bids, [f"/bids/{k}" for k in range(len(body.bids))])
                     if isinstance(body, BidBatchIn) else ([body], [""]))
    if len(items) > market.settings.max_batch:
        raise Invalid(f"at most {market.settings.max_batch} bids in one batch", "/bids")
    now = market.clock.now()

    def produce() -> BidsOut:
        bids = [_to_market(b, w) for b, w in zip(items, prefix, strict=True)]
        rows = svc.submit(db, market.feeder, who, bids, now,
                          market.settings.gate_lead_seconds, prefix,
                          Bounds.of(market.settings))
        return BidsOut(bids=[out(b, market.feeder.tz) for b in rows])

    return idempotent(db, who, idempotency_key, body.model_dump(mode="json"), 201, now,
                      produce, lambda made: f"/v1/bids/{made['bids'][0]['id']}")


@router.get("/bids", response_model=Page[BidOut], operation_id="list_bids",
            summary="List bids (one's own)",
            description="A participant sees its own bids; the operator every bid. `start` "
            "and `end` filter by interval (standing bids always match).",
            responses=errors(*AUTH_ERRORS, 422))
def listing(db: DbDep, market: MarketDep, who: PrincipalDep,
            start: Annotated[Time | None, Query()] = None,
            end: Annotated[Time | None, Query()] = None,
            status: Annotated[str | None, Query(pattern="^(active|replaced|withdrawn)$")] = None,
            participant_id: Annotated[Id | None, Query(
                description="One participant's (the operator; a participant: only its own, "
                "another's is 403)")] = None,
            limit: Annotated[int, Query(ge=1, le=1000)] = 100,
            cursor: str | None = None) -> Page[BidOut]:
    rows = svc.listing(db, who, cursor_of(cursor), limit, start, end,
                       participant_scope(who, participant_id), status)
    return Page[BidOut](**page(rows, limit, lambda b: out(b, market.feeder.tz)))


@router.get("/bids/{bid_id}", response_model=BidOut, operation_id="get_bid", summary="One bid",
            responses=errors(*AUTH_ERRORS, 404))
def one(bid_id: Id, db: DbDep, market: MarketDep, who: PrincipalDep) -> BidOut:
    return out(svc.get(db, who, bid_id), market.feeder.tz)


@router.delete("/bids/{bid_id}", response_model=BidOut, operation_id="withdraw_bid",
               summary="Withdraw a bid",
               description="Only before the interval's gate closes (else 409).",
               responses=errors(*AUTH_ERRORS, 404, 409))
def withdraw(bid_id: Id, db: DbDep, market: MarketDep, who: PrincipalDep) -> BidOut:
    b = svc.withdraw(db, market.feeder, who, bid_id, market.clock.now(),
                     market.settings.gate_lead_seconds)
    return out(b, market.feeder.tz)
