"""What the operator (and participants, for their own bus) tell the market: forecasts, the
wholesale price, measurements; each created one readable at its ``Location``."""

from __future__ import annotations

from typing import Annotated, TypeVar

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
)
from app.api.deps import DbDep, MarketDep, OperatorDep, PrincipalDep
from app.api.schemas import (
    ForecastBatchIn,
    ForecastBody,
    ForecastIn,
    ForecastOut,
    ForecastsOut,
    Id,
    MeasurementIn,
    MeasurementOut,
    Page,
    Time,
    WholesalePriceBatchIn,
    WholesalePriceBody,
    WholesalePriceIn,
    WholesalePriceOut,
    WholesalePricesOut,
)
from app.market import forecasts as svc
from app.market.bounds import Bounds
from app.market.errors import Invalid
from app.models import Forecast, Measurement, WholesalePrice

router = APIRouter(tags=["forecasts, prices and measurements"])


def _fout(f: Forecast, tz: object) -> ForecastOut:
    return ForecastOut(id=f.id, interval_start=f.interval_start,
                       interval_start_local=local(f.interval_start, tz), bus=f.bus,
                       quantity=f.quantity, value=f.value, participant_id=f.participant_id,
                       created_at=f.created_at)


@router.post(
    "/forecasts", status_code=201, response_model=ForecastsOut, operation_id="post_forecasts",
    summary="Post load and PV forecasts per bus",
    description="The operator forecasts any bus; a participant only its own bus (used where "
    "the operator posted none for that bus and interval). One forecast or "
    "`{\"forecasts\": [...]}`, all-or-nothing; each value is one forecast (a quantity of a "
    "bus and interval). `Location` is the first one's URL.",
    responses=errors(*AUTH_ERRORS, 409, 413, 422) | located(
        "The first forecast's URL, `/v1/forecasts/{id}`", "/v1/forecasts/41"),
)
def post_forecasts(body: Annotated[ForecastBody, Body(
                       openapi_examples=one_or_batch(ForecastIn, ForecastBatchIn))],
                   db: DbDep,
                   market: MarketDep, who: PrincipalDep,
                   idempotency_key: Annotated[str | None, Header(max_length=255)] = None
                   ) -> JSONResponse:
    items, prefix = ((body.forecasts, [f"/forecasts/{k}" for k in range(len(body.forecasts))])
                     if isinstance(body, ForecastBatchIn) else ([body], [""]))
    now = market.clock.now()

    def produce() -> ForecastsOut:
        rows = svc.post_forecasts(db, market.feeder, who, [svc.ForecastIn(
            f.interval_start, f.bus, f.load_p_mw, f.load_q_mvar, f.pv_p_mw) for f in items],
            now, prefix, Bounds.of(market.settings))
        return ForecastsOut(forecasts=[_fout(f, market.feeder.tz) for f in rows])

    return idempotent(db, who, idempotency_key, body.model_dump(mode="json"), 201, now,
                      produce, lambda made: f"/v1/forecasts/{made['forecasts'][0]['id']}")


@router.get("/forecasts", response_model=Page[ForecastOut], operation_id="list_forecasts",
            summary="List posted forecasts",
            responses=errors(*AUTH_ERRORS, 422))
def list_forecasts(db: DbDep, market: MarketDep, who: PrincipalDep,
                   start: Annotated[Time | None, Query()] = None,
                   end: Annotated[Time | None, Query()] = None, bus: Id | None = None,
                   limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                   cursor: str | None = None) -> Page[ForecastOut]:
    rows = svc.list_forecasts(db, market.feeder, who, cursor_of(cursor), limit, start, end, bus)
    return Page[ForecastOut](**page(rows, limit, lambda f: _fout(f, market.feeder.tz)))


@router.get("/forecasts/{forecast_id}", response_model=ForecastOut, operation_id="get_forecast",
            summary="One posted forecast (a participant: its own)",
            responses=errors(*AUTH_ERRORS, 404))
def one_forecast(forecast_id: Id, db: DbDep, market: MarketDep, who: PrincipalDep
                 ) -> ForecastOut:
    return _fout(svc.get_forecast(db, market.feeder, who, forecast_id), market.feeder.tz)


def _pout(r: WholesalePrice, tz: object) -> WholesalePriceOut:
    return WholesalePriceOut(id=r.id, interval_start=r.interval_start,
                             interval_start_local=local(r.interval_start, tz),
                             price_usd_per_mwh=r.price_usd_per_mwh, created_at=r.created_at)


def _mout(m: Measurement, tz: object) -> MeasurementOut:
    return MeasurementOut(id=m.id, interval_start=m.interval_start,
                          interval_start_local=local(m.interval_start, tz),
                          energy_state_pu_h=m.energy_state_pu_h,
                          generator_p_mw=m.generator_p_mw,
                          storage_soc_mwh=m.storage_soc_mwh or {}, created_at=m.created_at)


@router.get("/prices/wholesale", response_model=Page[WholesalePriceOut],
            operation_id="list_wholesale_prices",
            summary="List posted wholesale prices", responses=errors(*AUTH_ERRORS, 422))
def list_prices(db: DbDep, market: MarketDep, who: PrincipalDep,
                start: Annotated[Time | None, Query()] = None,
                end: Annotated[Time | None, Query()] = None,
                limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                cursor: str | None = None) -> Page[WholesalePriceOut]:
    rows = svc.list_prices(db, market.feeder, cursor_of(cursor), limit, start, end)
    return Page[WholesalePriceOut](**page(rows, limit, lambda r: _pout(r, market.feeder.tz)))


@router.get("/prices/wholesale/{price_id}", response_model=WholesalePriceOut,
            operation_id="get_wholesale_price", summary="One posted wholesale price",
            responses=errors(*AUTH_ERRORS, 404))
def one_price(price_id: Id, db: DbDep, market: MarketDep, who: PrincipalDep
              ) -> WholesalePriceOut:
    return _pout(svc.get_price(db, market.feeder, price_id),
                 market.feeder.tz)


@router.get("/measurements", response_model=Page[MeasurementOut],
            operation_id="list_measurements",
            summary="List posted measurements (operator)", responses=errors(*AUTH_ERRORS, 422))
def list_measurements(db: DbDep, market: MarketDep, who: OperatorDep,
                      start: Annotated[Time | None, Query()] = None,
                      end: Annotated[Time | None, Query()] = None,
                      limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                      cursor: str | None = None) -> Page[MeasurementOut]:
    rows = svc.list_measurements(db, market.feeder, cursor_of(cursor), limit, start, end)
    return Page[MeasurementOut](**page(rows, limit, lambda m: _mout(m, market.feeder.tz)))


@router.get("/measurements/{measurement_id}", response_model=MeasurementOut,
            operation_id="get_measurement", summary="One posted measurement (operator)",
            responses=errors(*AUTH_ERRORS, 404))
def one_measurement(measurement_id: Id, db: DbDep, market: MarketDep, who: OperatorDep
                    ) -> MeasurementOut:
    return _mout(svc.get_measurement(db, market.feeder, measurement_id),
                 market.feeder.tz)


@router.post(
    "/prices/wholesale", status_code=201, response_model=WholesalePricesOut,
    operation_id="post_wholesale_prices",
    summary="Post the wholesale price at the substation (operator)",
    description="What the substation import costs per interval; the import's marginal cost "
    "in the runs that clear those intervals. `Location` is the (first) price's URL.",
    responses=errors(*AUTH_ERRORS, 409, 413, 422) | located(
        "The first price's URL, `/v1/prices/wholesale/{id}`", "/v1/prices/wholesale/8"),
)
def post_prices(body: Annotated[WholesalePriceBody, Body(
                    openapi_examples=one_or_batch(WholesalePriceIn, WholesalePriceBatchIn))],
                db: DbDep,
                market: MarketDep, who: OperatorDep,
                idempotency_key: Annotated[str | None, Header(max_length=255)] = None
                ) -> JSONResponse:
    items, prefix = ((body.prices, [f"/prices/{k}" for k in range(len(body.prices))])
                     if isinstance(body, WholesalePriceBatchIn) else ([body], [""]))
    now = market.clock.now()
    tz = market.feeder.tz

    def produce() -> WholesalePricesOut:
        rows = svc.post_prices(db, market.feeder, who, [(p.interval_start, p.price_usd_per_mwh)
                                                        for p in items], now, prefix,
                               Bounds.of(market.settings))
        return WholesalePricesOut(prices=[_pout(r, tz) for r in rows])

    return idempotent(db, who, idempotency_key, body.model_dump(mode="json"), 201, now,
                      produce, lambda made: f"/v1/prices/wholesale/{made['prices'][0]['id']}")


K = TypeVar("K", int, str)


def _once(items: list[tuple[K, float]], what: str, at: str, field: str) -> dict[K, float]:
    """Each key once (Invalid at the second: ``at``/k/``field``)."""
    out: dict[K, float] = {}
    for k, (key, value) in enumerate(items):
        if key in out:
            raise Invalid(f"{what} {key!r} appears twice", f"{at}/{k}/{field}")
        out[key] = value
    return out


@router.post(
    "/measurements", status_code=201, response_model=MeasurementOut,
    operation_id="post_measurement",
    summary="Post the measured state at the end of an interval (operator)",
    description="Every bus's energy state and every generator's P at the end of "
    "`interval_start` (SCADA), and optionally batteries' states of charge (`storage`: "
    "storage participants of this feeder, each within [0, its energy_mwh]). Runs start from "
    "the latest one, carried forward through the binding plans since.",
    responses=errors(*AUTH_ERRORS, 409, 413, 422) | located(
        "The measurement's URL, `/v1/measurements/{id}`", "/v1/measurements/5"),
)
def post_measurement(body: MeasurementIn, db: DbDep, market: MarketDep, who: OperatorDep,
                     idempotency_key: Annotated[str | None, Header(max_length=255)] = None
                     ) -> JSONResponse:
    now = market.clock.now()
    energy = _once([(b.bus, b.energy_state_pu_h) for b in body.buses], "bus", "/buses",
                   "bus")
    gens = _once([(g.generator, g.p_mw) for g in body.generators], "generator",
                 "/generators", "generator")
    soc = _once([(x.participant_id, x.soc_mwh) for x in body.storage], "participant",
                "/storage", "participant_id")

    def produce() -> MeasurementOut:
        m = svc.post_measurement(db, market.feeder, who, body.interval_start, energy, gens,
                                 now, Bounds.of(market.settings), soc)
        return _mout(m, market.feeder.tz)

    return idempotent(db, who, idempotency_key, body.model_dump(mode="json"), 201, now,
                      produce, lambda made: f"/v1/measurements/{made['id']}")
