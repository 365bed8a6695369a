"""Request and response bodies (Pydantic v2): strict, finite numbers, units in the names,
ISO 8601 times with an offset, interval starts on the 5-minute grid."""

from __future__ import annotations

import base64
from datetime import date, datetime
from decimal import Decimal
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    PlainSerializer,
    Tag,
    field_validator,
)
from pydantic.fields import FieldInfo

from app.auth import MIN_SECRET_LENGTH
from app.clock import on_grid
from app.enums import BaselineMethod, ParticipantKind, RunStatus
from app.market.bids import MAX_STEPS
from app.timestamps import MAX_YEAR, MIN_YEAR, Time


def _day(v: date) -> date:
    if not MIN_YEAR <= v.year <= MAX_YEAR:
        raise ValueError(f"the year must be within {MIN_YEAR}..{MAX_YEAR}")
    return v


def _grid(v: datetime) -> datetime:
    if not on_grid(v):
        raise ValueError("interval starts are on the 5-minute grid (:00, :05, ...; 0 seconds)")
    return v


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


# ------------------------------------------------------------------------ examples
# What the OpenAPI document shows (and the generated clients' docs): one consistent story,
# a participant at bus 6 bidding for 11:00 EDT on the shipped day, its run and settlement.
# FastAPI leaves every null out of the document (examples included), so a field that an
# example has as null must not be required, or the example would not fit its schema
# (tests/app/api/test_openapi.py checks that every example fits).

_T0, _T0_LOCAL = "2026-07-15T15:00:00Z", "2026-07-15T11:00:00-04:00"
_NOW = "2026-07-15T14:52:03Z"


def _examples(*examples: dict[str, Any]) -> ConfigDict:
    return ConfigDict(json_schema_extra={"examples": list(examples)})


# ------------------------------------------------------------------------ auth


class TokenRequest(BaseModel):
    """The OAuth2 client-credentials form (RFC 6749 4.4): or send client_id and
    client_secret as HTTP Basic credentials."""

    grant_type: str = Field(description="client_credentials", examples=["client_credentials"])
    client_id: str | None = Field(None, examples=["participant-3-3fa2c9d1"])
    client_secret: str | None = Field(None, examples=["m-QIbsD6bnqim9NN6XQk6mMpRf0iFl5SK"])

    model_config = _examples({"grant_type": "client_credentials",
                              "client_id": "participant-3-3fa2c9d1",
                              "client_secret": "m-QIbsD6bnqim9NN6XQk6mMpRf0iFl5SK"})


class TokenOut(BaseModel):
    access_token: str
    token_type: Literal["Bearer"] = "Bearer"
    expires_in: int = Field(description="Seconds until the token expires")
    scope: Literal["operator", "participant"]

    model_config = _examples({"access_token": "FiuKVk7oYMxgcQb5KMyZBm1Fday-rS1OANtkAPvP33E",
                              "token_type": "Bearer", "expires_in": 3600,
                              "scope": "participant"})


class SecretRotationIn(Strict):
    """The caller's own secret, replaced: the current one proves that the caller is the
    client (not only someone holding one of its tokens)."""

    current_secret: str = Field(min_length=1, max_length=1000,
                                description="The client secret in use now",
                                examples=["m-QIbsD6bnqim9NN6XQk6mMpRf0iFl5SK"])
    new_secret: str | None = Field(
        None, min_length=MIN_SECRET_LENGTH, max_length=200, pattern=r"^[\x21-\x7e]+$",
        description=f"The new secret, {MIN_SECRET_LENGTH} or more visible ASCII characters; "
        "leave it out for a generated one (256 random bits: the better choice)",
        examples=["a-long-secret-of-my-own-0042"])

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"current_secret": "m-QIbsD6bnqim9NN6XQk6mMpRf0iFl5SK"},
        {"current_secret": "m-QIbsD6bnqim9NN6XQk6mMpRf0iFl5SK",
         "new_secret": "a-long-secret-of-my-own-0042"}]})


class ClientSecretOut(BaseModel):
    client_id: str
    scope: Literal["operator", "participant"]
    client_secret: str = Field(description="Shown this once; only its hash is stored")

    model_config = _examples({"client_id": "participant-3-3fa2c9d1", "scope": "participant",
                              "client_secret": "Jx2vQ0bTqL5hW9sYc3nR8kD1fG7mZ4aE6uP0oI2yV5w"})


# ------------------------------------------------------------------------ participants


def _rating(description: str, unit_example: float | None = None) -> Any:
    return Field(None, description=description,
                 examples=[] if unit_example is None else [unit_example])


class Ratings(BaseModel):
    """A generator's or a battery's ratings (null for the other kinds)."""

    # A generator's
    p_min_mw: Finite | None = _rating("A generator's least output while it offers, MW "
                                      "(default 0; no unit commitment: without an offer it "
                                      "is off)", 0.0)
    p_max_mw: Finite | None = _rating("A generator's most output, MW (required for one)", 0.3)
    q_min_mvar: Finite | None = _rating("A generator's least reactive power, Mvar (default "
                                        "0)", -0.1)
    q_max_mvar: Finite | None = _rating("A generator's most reactive power, Mvar (default "
                                        "0)", 0.1)
    ramp_mw_per_h: Finite | None = _rating("A generator's ramp limit up and down, MW/h (null: "
                                           "none)", 3.0)
    s_max_mva: Finite | None = _rating("A generator's or a battery's inverter rating: P^2 + "
                                       "Q^2 <= S^2, MVA (null: none; a battery without one "
                                       "has no reactive power)", 0.3)
    # A battery's
    energy_mwh: Finite | None = _rating("A battery's capacity, MWh (required for one)", 0.5)
    soc_min_mwh: Finite | None = _rating("Its least state of charge, MWh (default 0)", 0.05)
    soc_max_mwh: Finite | None = _rating("Its most state of charge, MWh (default "
                                         "energy_mwh)", 0.5)
    charge_mw: Finite | None = _rating("Its most charging power, MW (required)", 0.25)
    discharge_mw: Finite | None = _rating("Its most discharging power, MW (required)", 0.25)
    charge_efficiency: Finite | None = _rating("eta_c in (0, 1] (required)", 0.95)
    discharge_efficiency: Finite | None = _rating("eta_d in (0, 1] (required)", 0.95)
    soc_initial_mwh: Finite | None = _rating("Its state of charge until the first "
                                             "measurement, MWh (default: the middle of "
                                             "soc_min_mwh .. soc_max_mwh)", 0.25)


RATING_FIELDS = tuple(Ratings.model_fields)


class ParticipantIn(Ratings):
    name: str = Field(min_length=1, max_length=200, pattern=r"^[^\x00-\x1f\x7f]+$",
                      examples=["Lebanon High School"], description="No control characters")
    bus: BodyId = Field(description="The case's bus number: a flexible load's must have "
                        "load; a generator's or a battery's is any bus but the substation's",
                        examples=[2])
    kind: ParticipantKind = ParticipantKind.FLEXIBLE_LOAD

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"name": "Lebanon High School", "bus": 2, "kind": "flexible_load"},
                     {"name": "Co-op battery", "bus": 9, "kind": "storage",
                      "energy_mwh": 0.5, "charge_mw": 0.25, "discharge_mw": 0.25,
                      "charge_efficiency": 0.95, "discharge_efficiency": 0.95,
                      "soc_min_mwh": 0.05},
                     {"name": "Hospital CHP", "bus": 7, "kind": "generator", "p_min_mw": 0.05,
                      "p_max_mw": 0.3, "q_min_mvar": -0.1, "q_max_mvar": 0.15}]})


_PARTICIPANT = {"id": 3, "name": "Lebanon High School", "bus": 6, "kind": "flexible_load",
                "enabled": True, "client_id": "participant-3-3fa2c9d1",
                "created_at": "2026-07-15T14:40:12Z", "disabled_at": None}


class ParticipantOut(Ratings):
    id: int
    name: str
    bus: int
    kind: ParticipantKind
    baseline: BaselineMethod = Field(BaselineMethod.X_OF_Y, description="How its delivery "
                                     "is measured (a flexible load's; the operator's choice)")
    enabled: bool
    client_id: str
    created_at: datetime
    disabled_at: datetime | None = None

    model_config = _examples(_PARTICIPANT)


class ParticipantCredentials(ParticipantOut):
    client_secret: str = Field(description="Shown this once; only its hash is stored")

    model_config = _examples(_PARTICIPANT | {
        "client_secret": "m-QIbsD6bnqim9NN6XQk6mMpRf0iFl5SK"})


class DisableIn(Strict):
    reason: str | None = Field(None, max_length=500, pattern=r"^[^\x00]*$")

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"reason": "moved out of the CCA's territory"}]})


class EnableIn(DisableIn):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"reason": "back in the CCA's territory"}]})


def _patched(field: str) -> Any:
    """``ParticipantIn``'s field, optional: a patch's members follow registration's rules."""
    return FieldInfo.merge_field_infos(ParticipantIn.model_fields[field], default=None)


def _patch_schema(schema: dict[str, Any]) -> None:
    for member in schema["properties"].values():
        member.pop("default", None)  # left out means unchanged, not null (null is refused)
    schema["examples"] = [{"name": "Lebanon High School (gym)"}, {"bus": 6},
                          {"baseline": "meter_before"}]


class ParticipantPatch(Strict):
    """A JSON merge patch (RFC 7396) of a participant: the members sent change, those left
    out stay; null would remove a member, and a participant keeps both, so it is refused."""

    name: str = _patched("name")
    bus: int = _patched("bus")
    baseline: BaselineMethod = Field(
        None, description="How a flexible load's delivery is measured: x_of_y (the default: "
        "the X highest of the last Y like days, adjusted), meter_before (the interval before "
        "the dispatch), declared (its own forecast at gate closure); the operator's choice")

    model_config = ConfigDict(extra="forbid", json_schema_extra=_patch_schema)

    @field_validator("name", "bus", "baseline", mode="before")
    @classmethod
    def _kept(cls, v: Any) -> Any:
        if v is None:
            raise ValueError("a participant always has one: null (remove) is refused")
        return v


# ------------------------------------------------------------------------ bids

_BID_EXAMPLE = {"interval_start": "2026-07-15T15:00:00Z", "a_usd_per_mw2h": 40.7,
                "b_usd_per_mwh": 39.2, "c_usd_per_h": 0.0, "p_flex_mw": 0.065}


class BidStep(Strict):
    """One step of a step bid: the MW given up once the price reaches its price."""

    mw: Finite = Field(description="MW of virtual generation, more than 0", examples=[0.05])
    usd_per_mwh: Finite = Field(description="Its price, $/MWh: the steps' prices increase "
                                "strictly", examples=[40.0])

    model_config = ConfigDict(extra="forbid")


_STEP_BID_EXAMPLE = {"interval_start": "2026-07-15T15:00:00Z", "segments": [
    {"mw": 0.03, "usd_per_mwh": 40.0}, {"mw": 0.02, "usd_per_mwh": 65.0}]}


_GENERATOR_BID_EXAMPLE = {"interval_start": "2026-07-15T15:00:00Z", "a_usd_per_mw2h": 30.0,
                          "b_usd_per_mwh": 55.0, "c_usd_per_h": 2.0, "p_max_mw": 0.25}
_STORAGE_BID_EXAMPLE = {"standing": True, "b_usd_per_mwh": 4.0}


class BidIn(Strict):
    """One bid, for one interval or standing (every interval without one), in the form of
    the participant's kind. A flexible load: the virtual-generation cost A P^2 + B P + C ($/h,
    P in MW) and the most it gives up (all four fields), or up to 10 price-quantity steps
    (``segments``), not both. A generator: its cost of producing P (A, B, C) or steps it sells,
    optionally derated by ``p_max_mw``. A battery: its wear ``b_usd_per_mwh`` and optionally
    ``soc_target_mwh``."""

    interval_start: IntervalStart | None = Field(
        None, description="The interval (UTC, on the 5-minute grid); omit with standing=true")
    standing: bool = Field(False, strict=True,
                           description="A standing bid covers intervals with none")
    a_usd_per_mw2h: NonNegative | None = Field(
        None, description="A, $/MW^2h, >= 0 (a convex cost, as the formulation's A[k] >= 0); "
        "a quadratic bid's")
    b_usd_per_mwh: Finite | None = Field(None, description="B, $/MWh; a quadratic bid's")
    c_usd_per_h: Finite | None = Field(None, description="C, $/h; a quadratic bid's")
    p_flex_mw: NonNegative | None = Field(
        None, description="The most it gives up in the interval, MW; a quadratic bid's")
    segments: list[BidStep] | None = Field(
        None, min_length=1, max_length=MAX_STEPS, description="A step bid instead of the "
        "quadratic fields: a flexible load gives up step j's MW once the price reaches step "
        "j's price (the steps' MW together are what it offers); a generator sells step j at "
        "or above its price")
    p_max_mw: NonNegative | None = Field(
        None, description="A generator's derate for the interval: at most this much, MW "
        "(within its p_min_mw .. p_max_mw)")
    soc_target_mwh: NonNegative | None = Field(
        None, description="A battery's: its state of charge at the interval's end at least "
        "this, MWh (as far as its ratings reach from its measured state)")

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [_BID_EXAMPLE, _STEP_BID_EXAMPLE, _GENERATOR_BID_EXAMPLE,
                     _STORAGE_BID_EXAMPLE]})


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
    a_usd_per_mw2h: float | None = Field(description="A quadratic bid's (null: a step bid)")
    b_usd_per_mwh: float | None
    c_usd_per_h: float | None
    p_flex_mw: float | None
    segments: list[BidStep] | None = Field(None, description="A step bid's steps (null: a "
                                           "quadratic bid)")
    p_max_mw: float | None = Field(None, description="A generator's derate (null: none)")
    soc_target_mwh: float | None = Field(None, description="A battery's target (null: none)")
    status: Literal["active", "replaced", "withdrawn"]
    created_at: datetime
    replaced_by: int | None = None
    withdrawn_at: datetime | None = None

    model_config = _examples({
        "id": 17, "participant_id": 3, "interval_start": _T0,
        "interval_start_local": _T0_LOCAL, "standing": False, "a_usd_per_mw2h": 40.7,
        "b_usd_per_mwh": 39.2, "c_usd_per_h": 0.0, "p_flex_mw": 0.065, "segments": None,
        "status": "active", "created_at": _NOW, "replaced_by": None, "withdrawn_at": None})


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
    forecasts: list[ForecastIn] = Field(min_length=1, description="All accepted or none")

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"forecasts": [
        {"interval_start": "2026-07-15T15:00:00Z", "bus": 2, "load_p_mw": 0.41,
         "load_q_mvar": 0.29},
        {"interval_start": "2026-07-15T15:00:00Z", "bus": 6, "pv_p_mw": 0.12}]}]})


class ForecastOut(BaseModel):
    id: int
    interval_start: datetime
    interval_start_local: datetime
    bus: int
    quantity: Literal["load_p_mw", "load_q_mvar", "pv_p_mw"]
    value: float
    participant_id: int | None = Field(description="null: posted by the operator")
    created_at: datetime

    model_config = _examples({
        "id": 41, "interval_start": _T0, "interval_start_local": _T0_LOCAL, "bus": 2,
        "quantity": "load_p_mw", "value": 0.41, "participant_id": 3, "created_at": _NOW})


class ForecastsOut(BaseModel):
    forecasts: list[ForecastOut]


class WholesalePriceIn(Strict):
    interval_start: IntervalStart
    price_usd_per_mwh: Finite

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"interval_start": "2026-07-15T15:00:00Z", "price_usd_per_mwh": 52.3}]})


class WholesalePriceBatchIn(Strict):
    prices: list[WholesalePriceIn] = Field(min_length=1, description="All accepted or none")

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"prices": [
        {"interval_start": "2026-07-15T15:00:00Z", "price_usd_per_mwh": 52.3},
        {"interval_start": "2026-07-15T15:05:00Z", "price_usd_per_mwh": 57.3}]}]})


class WholesalePriceOut(BaseModel):
    id: int
    interval_start: datetime
    interval_start_local: datetime
    price_usd_per_mwh: float
    created_at: datetime

    model_config = _examples({"id": 8, "interval_start": _T0,
                              "interval_start_local": _T0_LOCAL, "price_usd_per_mwh": 52.3,
                              "created_at": _NOW})


class WholesalePricesOut(BaseModel):
    prices: list[WholesalePriceOut]


class BusStateIn(Strict):
    bus: BodyId
    energy_state_pu_h: Finite


class GeneratorStateIn(Strict):
    generator: str = Field(max_length=100)
    p_mw: Finite


class StorageStateIn(Strict):
    participant_id: BodyId = Field(description="A storage participant of this feeder")
    soc_mwh: Finite = Field(description="Its state of charge, MWh", examples=[0.31])


class MeasurementIn(Strict):
    """The feeder's state at the end of interval ``interval_start`` (every bus, every
    generator of the feeder's own; any batteries')."""

    interval_start: IntervalStart
    buses: list[BusStateIn] = Field(min_length=1)
    generators: list[GeneratorStateIn] = Field(min_length=1)
    storage: list[StorageStateIn] = Field(
        [], description="Batteries' measured states of charge (optional: a battery without "
        "one keeps its state carried through the binding plans)")

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"interval_start": "2026-07-15T14:55:00Z",
         "buses": [{"bus": 0, "energy_state_pu_h": 0.0}],
         "generators": [{"generator": "SUB", "p_mw": 4.2}]}]})


class MeasurementOut(BaseModel):
    id: int
    interval_start: datetime
    interval_start_local: datetime
    energy_state_pu_h: dict[str, float] = Field(description="Per bus (the bus number as "
                                                 "a string)")
    generator_p_mw: dict[str, float] = Field(description="Per generator")
    storage_soc_mwh: dict[str, float] = Field(
        {}, description="Per storage participant (its id as a string), MWh")
    created_at: datetime

    model_config = _examples({
        "id": 5, "interval_start": "2026-07-15T14:55:00Z",
        "interval_start_local": "2026-07-15T10:55:00-04:00",
        "energy_state_pu_h": {"0": 0.0, "1": 0.0002}, "generator_p_mw": {"SUB": 4.2},
        "created_at": "2026-07-15T15:00:04Z"})


# ------------------------------------------------------------------------ runs


class RunIn(Strict):
    interval_start: IntervalStart | None = Field(
        None, description="Default: the next interval whose gate is still open")

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"interval_start": "2026-07-15T15:00:00Z"}]})


_RUN = {
    "id": 12, "feeder_id": "lebanon13", "interval_start": _T0,
    "interval_start_local": _T0_LOCAL, "binding_interval": _T0,
    "advisory_intervals": ["2026-07-15T15:05:00Z", "2026-07-15T15:10:00Z",
                           "2026-07-15T15:15:00Z", "2026-07-15T15:20:00Z"],
    "horizon": 5, "status": "succeeded", "method": "aladin", "price_source": "aladin",
    "late": False, "created_at": "2026-07-15T14:59:00Z", "started_at": "2026-07-15T14:59:00Z",
    "finished_at": "2026-07-15T14:59:01Z", "iterations": 13, "consensus_violation": 3.1e-10,
    "objective_usd_per_h": 1756.59, "solve_seconds": 0.37, "build_seconds": 0.0,
    "fallback": False,
    "attempts": [{"step": "aladin", "status": "optimal", "iterations": 13, "seconds": 0.6}],
    "solver_version": "dempc-market 0.1.0; casadi 3.8.2",
    "settings": {"method": "aladin", "horizon": 5, "gate_lead_seconds": 60.0,
                 "warm_start_from_run_id": 11}}


class RunOut(BaseModel):
    id: int
    feeder_id: str
    interval_start: datetime = Field(description="The binding interval t")
    interval_start_local: datetime
    binding_interval: datetime
    advisory_intervals: list[datetime]
    horizon: int
    status: RunStatus = Field(
        description="queued, running; succeeded (prices published, see price_source), failed "
        "(none: the fallback chain ran out), missed (no run before the interval began), "
        "abandoned (still open when its interval ended), suspended (the market was), "
        "cancelled (by the operator; see superseded_by)")
    method: str
    price_source: str | None = Field(description="Where the prices came from: the market's "
                                     "method (aladin), centralized, previous_plan; none for a "
                                     "run that published none (failed, abandoned, cancelled)")
    late: bool
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    iterations: int | None
    consensus_violation: float | None
    objective_usd_per_h: float | None
    solve_seconds: float | None
    build_seconds: float | None
    failure_reason: str | None = Field(None, description="Why it failed; null unless failed")
    fallback: bool = Field(description="true: the prices are not the market method's own "
                           "(a centralized solve or the previous plan; see attempts)")
    attempts: list[dict[str, Any]] = Field(
        description="Each step of the fallback chain: step, status, reason, seconds")
    centralized_check: dict[str, Any] | None = Field(
        None, description="The centralized solve of the same inputs, when the service checks: its "
        "objective, relative_deviation and max_lmp_deviation_usd_per_mwh")
    solver_version: str
    settings: dict[str, Any]
    superseded_by: int | None = Field(
        None, description="A cancelled run: the run of its interval started after it")

    model_config = _examples(_RUN)


class CancelIn(Strict):
    reason: str = Field(min_length=1, max_length=500, pattern=r"^[^\x00]*$",
                        description="Why (stored with the run and in the audit log)")

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"reason": "the solve hung on a Ray node that went away"}]})


class RunInputsOut(BaseModel):
    run_id: int
    inputs: dict[str, Any] | None = Field(
        description="Every bid, forecast, price and state value the run used and its source")

    model_config = _examples({"run_id": 12, "inputs": {
        "intervals": [_T0, "2026-07-15T15:05:00Z"], "dt_h": 0.0833333333,
        "participants": [{"participant_id": 3, "bus": 6, "name": "Lebanon High School"}],
        "bids": [{"interval_start": _T0, "participant_id": 3, "bus": 6, "bid_id": 17,
                  "source": "interval", "a_usd_per_mw2h": 40.7, "b_usd_per_mwh": 39.2,
                  "c_usd_per_h": 0.0, "p_flex_mw": 0.065, "offered_mw": 0.065}],
        "forecasts": [{"interval_start": _T0, "bus": 2, "quantity": "load_p_mw",
                       "value": 0.6736, "source": "profile"}],
        "wholesale_prices": [{"interval_start": _T0, "price_usd_per_mwh": 52.3,
                              "source": "posted", "price_id": 8}],
        "state": {"source": "previous_plan", "carried_through_run_ids": [],
                  "energy_state_pu_h": {"0": 0.0}, "generator_p_mw": {"SUB": 5.7}}}})


class RunHistoryOut(BaseModel):
    run_id: int
    method: str
    iterations: list[dict[str, float | None]]

    model_config = _examples({"run_id": 12, "method": "aladin", "iterations": [
        {"iteration": 1.0, "objective": 1040.78, "consensus_violation": 0.0594,
         "dual_residual": 4.08, "rho": 100.0, "mu": 1000.0, "step_norm": 1.28,
         "step_size": 1.0}]})


# ------------------------------------------------------------------------ results


class PriceOut(BaseModel):
    interval_start: datetime
    interval_start_local: datetime
    bus: int
    lmp_usd_per_mwh: float
    lmp_q_usd_per_mvarh: float
    binding: bool = Field(description="true: the run that cleared this interval (settled)")
    run_id: int
    stale: bool = Field(description="true: a newer run for this interval failed or could "
                        "not clear it (missed, abandoned, cancelled, or the market suspended); "
                        "these are the last good run's prices")

    model_config = _examples({
        "interval_start": _T0, "interval_start_local": _T0_LOCAL, "bus": 6,
        "lmp_usd_per_mwh": 62.108, "lmp_q_usd_per_mvarh": 2.543, "binding": True, "run_id": 12,
        "stale": False})


_BUS = {"bus": 6, "vm_pu": 0.9436, "va_deg": -3.012, "energy_state_pu_h": 0.0002}
_GENERATOR = {"generator": "SUB", "bus": 0, "pg_mw": 5.7006, "qg_mvar": 3.5908}
_VG = {"participant_id": 3, "bus": 6, "p_mw": 0.065, "q_mvar": 0.0372, "offered_mw": 0.065,
       "lmp_usd_per_mwh": 62.108}


class BusDispatchOut(BaseModel):
    bus: int
    vm_pu: float
    va_deg: float
    energy_state_pu_h: float

    model_config = _examples(_BUS)


class GeneratorDispatchOut(BaseModel):
    generator: str
    bus: int
    pg_mw: float
    qg_mvar: float

    model_config = _examples(_GENERATOR)


class VirtualGenerationOut(BaseModel):
    participant_id: int
    bus: int
    p_mw: float = Field(description="The cleared virtual generation (demand given up), MW")
    q_mvar: float
    offered_mw: float = Field(description="What the bid offered after the bus's share, MW")
    lmp_usd_per_mwh: float

    model_config = _examples(_VG)


_PARTICIPANT_DISPATCH = {"participant_id": 3, "kind": "flexible_load", "bus": 6,
                         "lmp_usd_per_mwh": 62.108, "virtual_generation_mw": 0.065,
                         "offered_mw": 0.065}


class ParticipantDispatchOut(BaseModel):
    """One participant's cleared response in an interval, with the quantities of its kind
    (null for the others): a flexible load's virtual generation and what it offered; a
    generator's P and Q and what it offered; a battery's charge, discharge, Q, its net P
    (discharge - charge) and its state of charge at the interval's end."""

    participant_id: int
    kind: ParticipantKind
    bus: int
    lmp_usd_per_mwh: float = Field(description="The price at its bus")
    virtual_generation_mw: float | None = Field(
        description="A flexible load's cleared virtual generation (demand given up), MW")
    offered_mw: float | None = Field(
        description="What a flexible load (after the bus's share) or a generator offered, MW")
    p_mw: float | None = Field(None, description="A generator's output, a battery's "
                               "discharge - charge, MW")
    q_mvar: float | None = Field(None, description="A generator's or a battery's Q, Mvar")
    charge_mw: float | None = Field(None, description="A battery's charging, MW")
    discharge_mw: float | None = Field(None, description="A battery's discharging, MW")
    soc_mwh: float | None = Field(None, description="A battery's state of charge at the "
                                  "interval's end, MWh")

    model_config = _examples(_PARTICIPANT_DISPATCH, {
        "participant_id": 8, "kind": "storage", "bus": 9, "lmp_usd_per_mwh": 71.2,
        "virtual_generation_mw": None, "offered_mw": None, "p_mw": 0.25, "q_mvar": 0.0,
        "charge_mw": 0.0, "discharge_mw": 0.25, "soc_mwh": 0.2281})


class DispatchOut(BaseModel):
    interval_start: datetime
    interval_start_local: datetime
    run_id: int
    binding: bool
    stale: bool
    losses_mw: float | None = None
    demand_mw: float | None = None
    buses: list[BusDispatchOut] = Field([], description="The operator's view only")
    generators: list[GeneratorDispatchOut] = Field([], description="The operator's view only")
    virtual_generation: list[VirtualGenerationOut]
    participants: list[ParticipantDispatchOut] = Field(
        [], description="Each participant's cleared response, of every kind, with its "
        "kind's quantities (the operator: all; a participant: its own)")

    model_config = _examples({
        "interval_start": _T0, "interval_start_local": _T0_LOCAL, "run_id": 12,
        "binding": True, "stale": False, "losses_mw": 0.2299, "demand_mw": 5.8171,
        "buses": [_BUS], "generators": [_GENERATOR], "virtual_generation": [_VG],
        "participants": [_PARTICIPANT_DISPATCH]})


class SettlementIntervalOut(BaseModel):
    interval_start: datetime
    interval_start_local: datetime
    run_id: int
    bid_id: int | None
    lmp_usd_per_mwh: float
    virtual_generation_mw: float = Field(description="A flexible load's (0 for the others)")
    p_out_mw: float = Field(0.0, description="What it sold: virtual generation, a "
                            "generator's output, a battery's discharge, MW")
    p_in_mw: float = Field(0.0, description="What it bought: a battery's charge, MW")
    payment_usd: Amount = Field(description="LMP x (P_out - P_in) x 5/60 h, unrounded "
                                "(negative: the participant pays)")
    cost_usd: Amount = Field(description="Its bid's cost of P_out x 5/60 h: A P^2 + B P + C "
                             "(steps: the area under them), a battery's wear B x P_out")
    surplus_usd: Amount

    model_config = _examples({
        "interval_start": _T0, "interval_start_local": _T0_LOCAL, "run_id": 12, "bid_id": 17,
        "lmp_usd_per_mwh": 62.108, "virtual_generation_mw": 0.065, "p_out_mw": 0.065,
        "p_in_mw": 0.0, "payment_usd": "0.336418333333", "cost_usd": "0.226662819444",
        "surplus_usd": "0.109755513889"})


class ParticipantStatementOut(BaseModel):
    participant_id: int
    name: str
    kind: ParticipantKind = ParticipantKind.FLEXIBLE_LOAD
    intervals: list[SettlementIntervalOut]
    virtual_generation_mwh: Amount
    energy_out_mwh: Amount = Field(Decimal(0), description="What it sold over the day, MWh")
    energy_in_mwh: Amount = Field(Decimal(0), description="What it bought over the day, MWh")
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

    model_config = _examples({
        "day": "2026-07-15", "timezone": "America/New_York", "start": "2026-07-15T04:00:00Z",
        "end": "2026-07-16T04:00:00Z", "hours": 24.0, "participants": [{
            "participant_id": 3, "name": "Lebanon High School", "intervals": [{
                "interval_start": _T0, "interval_start_local": _T0_LOCAL, "run_id": 12,
                "bid_id": 17, "lmp_usd_per_mwh": 62.108, "virtual_generation_mw": 0.065,
                "p_out_mw": 0.065, "p_in_mw": 0.0, "payment_usd": "0.336418333333",
                "cost_usd": "0.226662819444", "surplus_usd": "0.109755513889"}],
            "kind": "flexible_load", "virtual_generation_mwh": "0.005416666667",
            "energy_out_mwh": "0.005416666667", "energy_in_mwh": "0.000000000000",
            "payment_usd": "0.34",
            "cost_usd": "0.23", "surplus_usd": "0.11"}],
        "payment_usd": "0.34", "cost_usd": "0.23", "surplus_usd": "0.11"})


class HealthOut(BaseModel):
    status: Literal["ok", "unavailable"]
    database: bool
    solver: bool
    feeder: str
    detail: str | None = None

    model_config = _examples({"status": "ok", "database": True, "solver": True,
                              "feeder": "lebanon13", "detail": None})


# ------------------------------------------------------------------------ optional bodies


class _NullAsOmitted:
    """``Annotated[Model | None, _NullAsOmitted()]``: an optional body that also takes JSON
    null (as no body), documented as the model alone. OpenAPI says optional with the request
    body's ``required: false``; a ``null`` alternative in the schema besides makes clients
    (openapi-python-client) send their "unset" marker as the body when it is left out."""

    def __get_pydantic_json_schema__(self, schema: Any, handler: Any) -> Any:
        out = handler(schema)
        alternatives = [s for s in out.get("anyOf", []) if s.get("type") != "null"]
        return alternatives[0] if len(alternatives) == 1 else out


RunBody = Annotated[RunIn | None, _NullAsOmitted()]
DisableBody = Annotated[DisableIn | None, _NullAsOmitted()]
EnableBody = Annotated[EnableIn | None, _NullAsOmitted()]


# ------------------------------------------------------------------------ meter readings

_READING = {"interval_start": "2026-07-15T14:55:00Z", "interval_minutes": 5,
            "import_kwh": 41.5, "export_kwh": 0.0}


class MeterReadingIn(Strict):
    """A meter's imported and exported energy over one interval of 5, 15 or 60 minutes (a
    longer one is spread over its 5-minute intervals pro rata)."""

    participant_id: BodyId | None = Field(
        None, description="Whose meter: the operator names it; a participant omits it (or "
        "gives its own)")
    interval_start: Time = Field(description="The interval's start, on its grid (every "
                                 "interval_minutes from the hour); the interval has ended")
    interval_minutes: Literal[5, 15, 60] = Field(5, description="The reading's interval")
    import_kwh: NonNegative = Field(description="Energy taken from the feeder, kWh")
    export_kwh: NonNegative = Field(0.0, description="Energy put into the feeder, kWh")

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [_READING]})


class MeterReadingBatchIn(Strict):
    readings: list[MeterReadingIn] = Field(min_length=1, description="All accepted or none")

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"readings": [
        _READING, _READING | {"interval_start": "2026-07-15T14:00:00Z",
                              "interval_minutes": 60, "import_kwh": 480.0}]}]})


class MeterReadingOut(BaseModel):
    """One 5-minute interval's reading (a version of it)."""

    id: int
    participant_id: int
    interval_start: datetime
    interval_start_local: datetime
    import_kwh: float
    export_kwh: float
    interval_minutes: int = Field(description="The posted reading's interval (15 or 60: "
                                  "this is its share, pro rata)")
    version: int = Field(description="1, and each revision the next")
    current: bool = Field(description="False: a later version revised it")
    source: Literal["api", "usage_report"]
    posted_by: str
    created_at: datetime
    superseded_at: datetime | None = None

    model_config = _examples(_READING | {
        "id": 31, "participant_id": 3, "interval_start_local": "2026-07-15T10:55:00-04:00",
        "version": 1, "current": True, "source": "api", "posted_by": "participant-3-3fa2c9d1",
        "created_at": "2026-07-15T15:01:10Z", "superseded_at": None})


class MeterReadingsOut(BaseModel):
    readings: list[MeterReadingOut]


class MeterGapOut(BaseModel):
    participant_id: int
    intervals: list[datetime] = Field(description="Binding intervals it was settled in "
                                      "without a reading (counted as no delivery)")


class MeterGapsOut(BaseModel):
    start: datetime
    end: datetime
    participants: list[MeterGapOut]

    model_config = _examples({"start": "2026-07-15T04:00:00Z", "end": "2026-07-16T04:00:00Z",
                              "participants": [{"participant_id": 3, "intervals": [
                                  "2026-07-15T15:00:00Z"]}]})


# ------------------------------------------------------------------------ one or a batch


def _one_or_batch(key: str) -> Discriminator:
    """A body is a batch when it has the batch's list key, else a single item: so errors
    name the fields of the shape that was sent, not of both."""
    return Discriminator(lambda v: "Batch" if isinstance(v, dict) and key in v else "One")


BidBody = Annotated[Annotated[BidIn, Tag("One")] | Annotated[BidBatchIn, Tag("Batch")],
                    _one_or_batch("bids")]
ForecastBody = Annotated[Annotated[ForecastIn, Tag("One")]
                         | Annotated[ForecastBatchIn, Tag("Batch")], _one_or_batch("forecasts")]
MeterReadingBody = Annotated[Annotated[MeterReadingIn, Tag("One")]
                             | Annotated[MeterReadingBatchIn, Tag("Batch")],
                             _one_or_batch("readings")]
WholesalePriceBody = Annotated[Annotated[WholesalePriceIn, Tag("One")]
                               | Annotated[WholesalePriceBatchIn, Tag("Batch")],
                               _one_or_batch("prices")]


# ------------------------------------------------------------------------ feeder and overview

class BusOut(BaseModel):
    bus: int
    area: int = Field(description="The control area (an ALADIN agent) the bus belongs to")
    x: float = Field(description="One-line diagram column, from the topology (tidy tree)")
    y: int = Field(description="One-line diagram row: branches from the substation")
    parent: int | None = Field(None, description="The bus it hangs from in the diagram's tree")
    substation: bool
    load_mw: float = Field(description="The case's nominal load at the bus")
    pv_mw: float = Field(description="The PV capacity at the bus")


class BranchOut(BaseModel):
    from_bus: int
    to_bus: int
    tie_line: bool = Field(description="It joins two control areas")


class FeederParticipantOut(BaseModel):
    participant_id: int
    name: str
    bus: int


class FeederOut(BaseModel):
    feeder_id: str
    base_mva: float
    areas: list[int]
    buses: list[BusOut]
    branches: list[BranchOut]
    participants: list[FeederParticipantOut] = Field(
        description="Enabled participants (a participant sees only itself)")

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "feeder_id": "lebanon13", "base_mva": 10.0, "areas": [1, 2],
        "buses": [{"bus": 0, "area": 1, "x": 1.75, "y": 0, "parent": None,
                   "substation": True, "load_mw": 0.0, "pv_mw": 0.0},
                  {"bus": 4, "area": 1, "x": 1.75, "y": 1, "parent": 0,
                   "substation": False, "load_mw": 0.0, "pv_mw": 0.3}],
        "branches": [{"from_bus": 0, "to_bus": 4, "tie_line": False},
                     {"from_bus": 4, "to_bus": 5, "tie_line": True}],
        "participants": [{"participant_id": 3, "name": "Lebanon High School", "bus": 6}]}]})


Series = list[float | None]


class OverviewOut(BaseModel):
    day: date
    timezone: str
    start: str = Field(description="The local day's first interval, UTC")
    end: str = Field(description="The end of the local day, UTC (23 or 25 hours on DST days)")
    intervals: list[str] = Field(description="Every interval of the day; the series align")
    run_id: list[int | None] = Field(description="The run published for each (None: none)")
    binding: list[bool | None] = Field(description="Cleared by its run (else advisory)")
    stale: list[bool | None] = Field(description="A newer run for the interval failed")
    buses: list[int]
    lmp_usd_per_mwh: dict[str, Series] = Field(description="Per bus")
    vm_pu: dict[str, Series] = Field(description="|V| per bus")
    demand_mw: Series = Field(description="Load forecast used, before virtual generation")
    pv_mw: Series = Field(description="PV forecast used")
    virtual_generation_mw: Series = Field(description="Cleared, all participants")
    offered_mw: Series = Field(description="Offered by the bids, after the bus share")
    net_load_mw: Series = Field(description="demand - PV - virtual generation")
    import_mw: Series = Field(description="The substation's import")
    other_generation_mw: Series = Field(description="Every generator but the substation")
    losses_mw: Series
    storage_mw: Series = Field(description="Taken in by the buses' energy states (the P state "
                               "equation's (x[k+1] - x[k]) / dT); import + other generation = "
                               "net load + losses + storage")
    wholesale_usd_per_mwh: Series = Field(description="The substation's price used")

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "day": "2026-07-15", "timezone": "America/New_York", "start": "2026-07-15T04:00:00Z",
        "end": "2026-07-16T04:00:00Z",
        "intervals": ["2026-07-15T15:00:00Z", "2026-07-15T15:05:00Z"],
        "run_id": [42, None], "binding": [True, None], "stale": [False, None],
        "buses": [0, 6], "lmp_usd_per_mwh": {"0": [41.2, None], "6": [44.9, None]},
        "vm_pu": {"0": [1.0, None], "6": [0.981, None]}, "demand_mw": [3.91, None],
        "pv_mw": [0.62, None], "virtual_generation_mw": [0.12, None],
        "offered_mw": [0.7, None], "net_load_mw": [3.17, None], "import_mw": [3.22, None],
        "other_generation_mw": [0.0, None], "losses_mw": [0.05, None],
        "storage_mw": [0.0, None],
        "wholesale_usd_per_mwh": [41.2, None]}]})


# ------------------------------------------------------------------------ audit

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


# ------------------------------------------------------------------------ market and clock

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
