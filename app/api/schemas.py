"""Request and response bodies (Pydantic v2): strict, finite numbers, units in the names,
ISO 8601 times with an offset, interval starts on the 5-minute grid."""

from __future__ import annotations

import base64
import re
from datetime import date, datetime
from decimal import Decimal
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    PlainSerializer,
    Tag,
)

from app.clock import on_grid, to_utc

_ISO = re.compile(r"^\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}")
MIN_YEAR, MAX_YEAR = 1900, 9000  # far from datetime's limits, so no shift can overflow


def _iso_text(v: Any) -> Any:
    if isinstance(v, datetime):
        return v
    if not isinstance(v, str) or not _ISO.match(v):
        raise ValueError("expected an ISO 8601 date-time string, e.g. 2026-07-15T15:00:00Z")
    return v


def _aware(v: datetime) -> datetime:
    if v.tzinfo is None:
        raise ValueError("the time needs a UTC offset (Z or +HH:MM)")
    if not MIN_YEAR <= v.year <= MAX_YEAR:
        raise ValueError(f"the year must be within {MIN_YEAR}..{MAX_YEAR}")
    return to_utc(v)


def _day(v: date) -> date:
    if not MIN_YEAR <= v.year <= MAX_YEAR:
        raise ValueError(f"the year must be within {MIN_YEAR}..{MAX_YEAR}")
    return v


def _grid(v: datetime) -> datetime:
    if not on_grid(v):
        raise ValueError("interval starts are on the 5-minute grid (:00, :05, ...; 0 seconds)")
    return v


Time = Annotated[datetime, BeforeValidator(_iso_text), AfterValidator(_aware)]
# Exact decimal amounts as JSON strings in fixed-point notation ("0.000000000000", not "0E-12").
Amount = Annotated[Decimal, PlainSerializer(lambda d: format(d, "f"), return_type=str,
                                            when_used="json")]
IntervalStart = Annotated[Time, AfterValidator(_grid)]
Day = Annotated[date, AfterValidator(_day)]
Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
# Ids and bus numbers as every database stores them: the models' Integer columns are 32-bit
# signed on PostgreSQL (a larger value in a query is an "integer out of range" error there,
# not an empty result); in paths and queries, and (strict: a JSON integer, not a string) in
# bodies.
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
Id = Annotated[int, Field(ge=INT32_MIN, le=INT32_MAX)]
BodyId = Annotated[int, Field(strict=True, ge=INT32_MIN, le=INT32_MAX)]
NonNegative = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    items: list[T]
    next_cursor: str | None = Field(
        None, description="Pass as `cursor` for the next page; null on the last page"
    )


def encode_cursor(last_id: int) -> str:
    return base64.urlsafe_b64encode(f"id:{last_id}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str | None) -> int:
    """0 for the first page; ValueError for a cursor this service did not make."""
    if not cursor:
        return 0
    try:
        text = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        kind, value = text.split(":")
        if kind != "id" or not value.isdigit() or int(value) > INT32_MAX:
            raise ValueError
        return int(value)
    except Exception:
        raise ValueError("not a cursor from this API") from None


# ------------------------------------------------------------------------ auth


class TokenOut(BaseModel):
    access_token: str
    token_type: Literal["Bearer"] = "Bearer"
    expires_in: int = Field(description="Seconds until the token expires")
    scope: str


# ------------------------------------------------------------------------ participants


class ParticipantIn(Strict):
    name: str = Field(min_length=1, max_length=200, pattern=r"^[^\x00-\x1f\x7f]+$",
                      examples=["Lebanon High School"], description="No control characters")
    bus: BodyId = Field(description="The case's bus number; it must have load", examples=[2])
    kind: Literal["flexible_load"] = "flexible_load"

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"name": "Lebanon High School", "bus": 2, "kind": "flexible_load"}]})


class ParticipantOut(BaseModel):
    id: int
    name: str
    bus: int
    kind: str
    enabled: bool
    client_id: str
    created_at: datetime
    disabled_at: datetime | None = None


class ParticipantCredentials(ParticipantOut):
    client_secret: str = Field(description="Shown this once; only its hash is stored")


class DisableIn(Strict):
    reason: str | None = Field(None, max_length=500, pattern=r"^[^\x00]*$")


# ------------------------------------------------------------------------ bids

_BID_EXAMPLE = {"interval_start": "2026-07-15T15:00:00Z", "a_usd_per_mw2h": 40.7,
                "b_usd_per_mwh": 39.2, "c_usd_per_h": 0.0, "p_flex_mw": 0.065}


class BidIn(Strict):
    """One bid: the virtual-generation cost A P^2 + B P + C ($/h, P in MW) and the most
    the participant gives up, for one interval or standing (every interval without one)."""

    interval_start: IntervalStart | None = Field(
        None, description="The interval (UTC, on the 5-minute grid); omit with standing=true")
    standing: bool = Field(False, strict=True,
                           description="A standing bid covers intervals with none")
    a_usd_per_mw2h: Finite = Field(description="A, $/MW^2h")
    b_usd_per_mwh: Finite = Field(description="B, $/MWh")
    c_usd_per_h: Finite = Field(description="C, $/h")
    p_flex_mw: NonNegative = Field(description="The most it gives up in the interval, MW")

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [_BID_EXAMPLE]})


class BidBatchIn(Strict):
    bids: list[BidIn] = Field(min_length=1, description="All accepted or none")

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"bids": [_BID_EXAMPLE, _BID_EXAMPLE | {
            "interval_start": "2026-07-15T15:05:00Z"}]}]})


class BidOut(BaseModel):
    id: int
    participant_id: int
    interval_start: datetime | None
    interval_start_local: datetime | None
    standing: bool
    a_usd_per_mw2h: float
    b_usd_per_mwh: float
    c_usd_per_h: float
    p_flex_mw: float
    status: Literal["active", "replaced", "withdrawn"]
    created_at: datetime
    replaced_by: int | None = None
    withdrawn_at: datetime | None = None


class BidsOut(BaseModel):
    bids: list[BidOut]


# ------------------------------------------------------------------------ forecasts etc.


class ForecastIn(Strict):
    """Forecasts of one bus for one interval: its load (P, Q) and/or its PV output."""

    interval_start: IntervalStart
    bus: BodyId
    load_p_mw: NonNegative | None = None
    load_q_mvar: Finite | None = None
    pv_p_mw: NonNegative | None = None

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"interval_start": "2026-07-15T15:00:00Z", "bus": 2, "load_p_mw": 0.41,
         "load_q_mvar": 0.29}]})


class ForecastBatchIn(Strict):
    forecasts: list[ForecastIn] = Field(min_length=1)


class ForecastOut(BaseModel):
    id: int
    interval_start: datetime
    interval_start_local: datetime
    bus: int
    quantity: Literal["load_p_mw", "load_q_mvar", "pv_p_mw"]
    value: float
    participant_id: int | None = Field(description="null: posted by the operator")
    created_at: datetime


class ForecastsOut(BaseModel):
    forecasts: list[ForecastOut]


class WholesalePriceIn(Strict):
    interval_start: IntervalStart
    price_usd_per_mwh: Finite

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"interval_start": "2026-07-15T15:00:00Z", "price_usd_per_mwh": 52.3}]})


class WholesalePriceBatchIn(Strict):
    prices: list[WholesalePriceIn] = Field(min_length=1)


class WholesalePriceOut(BaseModel):
    id: int
    interval_start: datetime
    interval_start_local: datetime
    price_usd_per_mwh: float
    created_at: datetime


class WholesalePricesOut(BaseModel):
    prices: list[WholesalePriceOut]


class BusStateIn(Strict):
    bus: BodyId
    energy_state_pu_h: Finite


class GeneratorStateIn(Strict):
    generator: str = Field(max_length=100)
    p_mw: Finite


class MeasurementIn(Strict):
    """The feeder's state at the end of interval ``interval_start`` (every bus, every
    generator)."""

    interval_start: IntervalStart
    buses: list[BusStateIn] = Field(min_length=1)
    generators: list[GeneratorStateIn] = Field(min_length=1)

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"interval_start": "2026-07-15T14:55:00Z",
         "buses": [{"bus": 0, "energy_state_pu_h": 0.0}],
         "generators": [{"generator": "SUB", "p_mw": 4.2}]}]})


class MeasurementOut(BaseModel):
    id: int
    interval_start: datetime
    interval_start_local: datetime
    energy_state_pu_h: dict[str, float]
    generator_p_mw: dict[str, float]
    created_at: datetime


# ------------------------------------------------------------------------ runs


class RunIn(Strict):
    interval_start: IntervalStart | None = Field(
        None, description="Default: the next interval whose gate is still open")


class RunOut(BaseModel):
    id: int
    feeder_id: str
    interval_start: datetime = Field(description="The binding interval t")
    interval_start_local: datetime
    binding_interval: datetime
    advisory_intervals: list[datetime]
    horizon: int
    status: Literal["queued", "running", "succeeded", "failed", "missed", "abandoned",
                    "suspended"]
    method: str
    price_source: str | None
    late: bool
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    iterations: int | None
    consensus_violation: float | None
    objective_usd_per_h: float | None
    solve_seconds: float | None
    build_seconds: float | None
    failure_reason: str | None
    fallback: bool = Field(description="true: the prices are not the market method's own "
                           "(a centralized solve or the previous plan; see attempts)")
    attempts: list[dict[str, Any]] = Field(
        description="Each step of the fallback chain: step, status, reason, seconds")
    centralized_check: dict[str, Any] | None = Field(
        description="The centralized solve of the same inputs, when the service checks: its "
        "objective, relative_deviation and max_lmp_deviation_usd_per_mwh")
    solver_version: str
    settings: dict[str, Any]


class RunInputsOut(BaseModel):
    run_id: int
    inputs: dict[str, Any] | None = Field(
        description="Every bid, forecast, price and state value the run used and its source")


class RunHistoryOut(BaseModel):
    run_id: int
    method: str
    iterations: list[dict[str, float | None]]


# ------------------------------------------------------------------------ results


class PriceOut(BaseModel):
    interval_start: datetime
    interval_start_local: datetime
    bus: int
    lmp_usd_per_mwh: float
    lmp_q_usd_per_mvarh: float
    binding: bool = Field(description="true: the run that cleared this interval (settled)")
    run_id: int
    stale: bool = Field(description="true: a newer run for this interval failed; these are "
                                    "the last good run's prices")


class BusDispatchOut(BaseModel):
    bus: int
    vm_pu: float
    va_deg: float
    energy_state_pu_h: float


class GeneratorDispatchOut(BaseModel):
    generator: str
    bus: int
    pg_mw: float
    qg_mvar: float


class VirtualGenerationOut(BaseModel):
    participant_id: int
    bus: int
    p_mw: float
    q_mvar: float
    offered_mw: float
    lmp_usd_per_mwh: float


class DispatchOut(BaseModel):
    interval_start: datetime
    interval_start_local: datetime
    run_id: int
    binding: bool
    stale: bool
    losses_mw: float | None = None
    demand_mw: float | None = None
    buses: list[BusDispatchOut] = []
    generators: list[GeneratorDispatchOut] = []
    virtual_generation: list[VirtualGenerationOut]


class SettlementIntervalOut(BaseModel):
    interval_start: datetime
    interval_start_local: datetime
    run_id: int
    bid_id: int | None
    lmp_usd_per_mwh: float
    virtual_generation_mw: float
    payment_usd: Amount
    cost_usd: Amount
    surplus_usd: Amount


class ParticipantStatementOut(BaseModel):
    participant_id: int
    name: str
    intervals: list[SettlementIntervalOut]
    virtual_generation_mwh: Amount
    payment_usd: Amount = Field(description="Day total, rounded to the cent")
    cost_usd: Amount
    surplus_usd: Amount


class StatementOut(BaseModel):
    day: str
    timezone: str
    start: datetime
    end: datetime
    hours: float = Field(description="24, or 23 / 25 on the DST days")
    participants: list[ParticipantStatementOut]
    payment_usd: Amount
    cost_usd: Amount
    surplus_usd: Amount


class HealthOut(BaseModel):
    status: Literal["ok", "unavailable"]
    database: bool
    solver: bool
    feeder: str
    detail: str | None = None


# ------------------------------------------------------------------------ one or a batch


def _one_or_batch(key: str) -> Discriminator:
    """A body is a batch when it has the batch's list key, else a single item: so errors
    name the fields of the shape that was sent, not of both."""
    return Discriminator(lambda v: "Batch" if isinstance(v, dict) and key in v else "One")


BidBody = Annotated[Annotated[BidIn, Tag("One")] | Annotated[BidBatchIn, Tag("Batch")],
                    _one_or_batch("bids")]
ForecastBody = Annotated[Annotated[ForecastIn, Tag("One")]
                         | Annotated[ForecastBatchIn, Tag("Batch")], _one_or_batch("forecasts")]
WholesalePriceBody = Annotated[Annotated[WholesalePriceIn, Tag("One")]
                               | Annotated[WholesalePriceBatchIn, Tag("Batch")],
                               _one_or_batch("prices")]
