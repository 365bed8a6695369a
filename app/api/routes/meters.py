"""Meter readings: post one or a batch (a participant its own, the operator anyone's), list
them (the current versions, or every version), and the gaps (settled intervals without one)."""

from __future__ import annotations

from datetime import timedelta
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
    Id,
    MeterGapOut,
    MeterGapsOut,
    MeterReadingBatchIn,
    MeterReadingBody,
    MeterReadingIn,
    MeterReadingOut,
    MeterReadingsOut,
    Page,
    Time,
)
from app.clock import floor_grid
from app.market import meters as svc
from app.market.bounds import Bounds
from app.market.errors import Invalid
from app.models import MeterReading

router = APIRouter(tags=["meter readings"])


def out(m: MeterReading, tz: object) -> MeterReadingOut:
    return MeterReadingOut(
        id=m.id, participant_id=m.participant_id, interval_start=m.interval_start,
        interval_start_local=local(m.interval_start, tz), import_kwh=m.import_kwh,
        export_kwh=m.export_kwh, interval_minutes=m.interval_minutes, version=m.version,
        current=m.superseded_at is None, source=m.source, posted_by=m.posted_by,
        created_at=m.created_at, superseded_at=m.superseded_at)


@router.post(
    "/meter-readings", status_code=201, response_model=MeterReadingsOut,
    operation_id="post_meter_readings", summary="Post meter readings",
    description="A participant posts its own meter's readings, the operator (a meter data "
    "system) anyone's (`participant_id`). One reading or `{\"readings\": [...]}`, all or "
    "nothing: imported and exported kWh over 5, 15 or 60 minutes (a longer reading is spread "
    "over its 5-minute intervals pro rata), each for an interval that has ended (else 409) "
    "and at most DEMPC_CORRECTION_WINDOW_DAYS old, within its meter's range. A reading for "
    "an interval that has one is a revision: the earlier one is kept (`current` false) and "
    "the new one takes the next `version`. The answer lists the 5-minute rows stored; "
    "`Location` is the first one's URL.",
    responses=errors(*AUTH_ERRORS, 409, 413, 422) | located(
        "The first row's URL, `/v1/meter-readings/{id}`", "/v1/meter-readings/31"),
)
def post(body: Annotated[MeterReadingBody, Body(openapi_examples=one_or_batch(
             MeterReadingIn, MeterReadingBatchIn))], db: DbDep, market: MarketDep,
         who: PrincipalDep,
         idempotency_key: Annotated[str | None, Header(max_length=255)] = None
         ) -> JSONResponse:
    items, prefix = ((body.readings, [f"/readings/{k}" for k in range(len(body.readings))])
                     if isinstance(body, MeterReadingBatchIn) else ([body], [""]))
    if len(items) > market.settings.max_batch:
        raise Invalid(f"at most {market.settings.max_batch} readings in one batch",
                      "/readings")
    now = market.clock.now()

    def produce() -> MeterReadingsOut:
        rows = svc.post(db, market.feeder, who, [
            svc.ReadingIn(r.interval_start, r.import_kwh, r.export_kwh, r.interval_minutes,
                          r.participant_id) for r in items], now, Bounds.of(market.settings),
            prefix)
        return MeterReadingsOut(readings=[out(m, market.feeder.tz) for m in rows])

    return idempotent(db, who, idempotency_key, body.model_dump(mode="json"), 201, now,
                      produce, lambda made: f"/v1/meter-readings/{made['readings'][0]['id']}")


@router.get("/meter-readings", response_model=Page[MeterReadingOut],
            operation_id="list_meter_readings", summary="List meter readings (one's own)",
            description="By id; the current versions unless `all_versions`. A participant "
            "sees its own; the operator everyone's, or one participant's (`participant_id`).",
            responses=errors(*AUTH_ERRORS, 422))
def listing(db: DbDep, market: MarketDep, who: PrincipalDep,
            participant_id: Annotated[Id | None, Query(
                description="One participant's (a participant: only its own, another's is "
                "403)")] = None,
            start: Annotated[Time | None, Query()] = None,
            end: Annotated[Time | None, Query()] = None,
            all_versions: bool = False,
            limit: Annotated[int, Query(ge=1, le=1000)] = 100,
            cursor: str | None = None) -> Page[MeterReadingOut]:
    rows = svc.listing(db, market.feeder, who, participant_scope(who, participant_id), start,
                       end, all_versions, cursor_of(cursor), limit)
    return Page[MeterReadingOut](**page(rows, limit, lambda m: out(m, market.feeder.tz)))


@router.get("/meter-readings/gaps", response_model=MeterGapsOut,
            operation_id="meter_reading_gaps", summary="Settled intervals without a reading",
            description="Per participant, the binding intervals in [start, end) it was "
            "settled in that have no reading: they count as no delivery. Default: the last "
            "day up to now. A participant sees its own.",
            responses=errors(*AUTH_ERRORS, 422))
def gaps(db: DbDep, market: MarketDep, who: PrincipalDep,
         participant_id: Annotated[Id | None, Query()] = None,
         start: Annotated[Time | None, Query()] = None,
         end: Annotated[Time | None, Query()] = None) -> MeterGapsOut:
    now = market.clock.now()
    end = end or floor_grid(now)
    start = start or end - timedelta(days=1)
    if start >= end:
        raise Invalid("start must be before end", "/start")
    found = svc.gaps(db, market.feeder, who, participant_scope(who, participant_id), start,
                     end)
    return MeterGapsOut(start=start, end=end, participants=[
        MeterGapOut(participant_id=p, intervals=ts) for p, ts in found.items()])


@router.get("/meter-readings/{reading_id}", response_model=MeterReadingOut,
            operation_id="get_meter_reading", summary="One meter reading",
            responses=errors(*AUTH_ERRORS, 404))
def one(reading_id: Id, db: DbDep, market: MarketDep, who: PrincipalDep) -> MeterReadingOut:
    return out(svc.get(db, market.feeder, who, reading_id), market.feeder.tz)
