"""The service's settings, from the environment (pydantic-settings); the README lists each.

Every variable is ``DEMPC_<NAME>`` except ``DATABASE_URL``, the name every deployment tool
uses. Read once at start-up (by the command, ``app.cli.service``, or ``create_app``); tests
build their own. The validators refuse what the service cannot start with (a time zone that
does not exist, a database URL SQLAlchemy cannot use, bounds out of order) with a message for
``dempc`` to report under the variable's name.
"""

from __future__ import annotations

from importlib.util import find_spec
from typing import Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from pydantic import AliasChoices, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from solver.executors import EXECUTORS, ExecutorKind, where_agents_run

DEFAULT_TIMEZONE = "America/New_York"  # the shipped feeder's (lebanon13's) local time


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DEMPC_", extra="ignore")

    database_url: str = Field(
        "sqlite:///./dempc.db",
        validation_alias=AliasChoices("DATABASE_URL", "DEMPC_DATABASE_URL"),
        description="SQLAlchemy URL: sqlite:///./dempc.db or postgresql+psycopg://user@host/db",
    )
    feeder: str = Field(
        "lebanon13",
        description="The feeder: a shipped case name, or a MATPOWER .m / project JSON file",
    )
    timezone: str = Field(
        DEFAULT_TIMEZONE, description="The feeder's local time (settlement days, *_local)"
    )
    method: Literal["aladin", "centralized"] = Field(
        "aladin", description="How runs solve: aladin or centralized")
    horizon: int = Field(5, ge=1, le=288, description="T, intervals per run (t binding)")
    gate_lead_seconds: float = Field(
        60.0, ge=0, description="An interval's gate closes this long before it starts"
    )
    operator_client_id: str | None = Field(None, description="The first operator's client_id")
    operator_client_secret: str | None = Field(
        None, description="The first operator's client_secret (at least 16 characters)"
    )
    token_ttl_seconds: int = Field(3600, ge=60, description="Access-token lifetime")
    session_ttl_seconds: int = Field(
        8 * 3600, ge=60, description="How long a sign-in to the dashboard or portal lasts")
    rate_limit_per_minute: int = Field(
        600, ge=0, description="Requests per client per minute (0: no limit)"
    )
    max_body_bytes: int = Field(1_000_000, ge=1024, description="Larger request bodies: 413")
    max_json_depth: int = Field(32, ge=4, description="Deeper JSON nesting: 422")
    max_batch: int = Field(2000, ge=1, description="Most bids in one batch")
    webhook_private_networks: bool = Field(
        False, description="Let OpenADR subscriptions call back to loopback, private and "
        "link-local addresses (off: a participant cannot make the VTN call into the CCA's "
        "own network)")
    max_concurrent_requests: int = Field(
        32, ge=1, le=1000, description="Requests handled at once; more wait for a turn "
        "(each holds a database connection until its answer is sent)")
    scheduler: bool = Field(
        False, description="Run the 5-minute market clock in this process (dempc serve turns "
        "it on; --no-scheduler for an API-only process)")
    centralized_check: bool = Field(
        False, description="Also solve each ALADIN run centrally, to report its deviation")
    replay_wait_for: str = Field(
        "bids", description="At replay speed 0, what the clock waits for before each gate: "
        "a comma list of bids, prices, forecasts, measurements")
    executor: ExecutorKind = Field(
        "serial", description="How ALADIN's area agents run: serial (in the solving process), "
        "process (a worker process per area) or ray (a Ray actor per area: on the cluster of "
        "DEMPC_RAY_ADDRESS, else on a Ray started in this process)")
    ray_address: str | None = Field(
        None, description="A Ray cluster's address, e.g. ray://head:10001 or head:6379; with "
        "it the area agents run there (executor ray)")

    # The market's bounds (app.market.bounds applies them to every way in).
    offer_floor_usd_per_mwh: float = Field(
        -150.0, allow_inf_nan=False, description="Offer floor: no bid's marginal price "
        "(b, and b + 2 a p_flex) below it, $/MWh (ISO-NE's energy offer floor)")
    offer_cap_usd_per_mwh: float = Field(
        2000.0, allow_inf_nan=False, description="Offer cap: no bid's marginal price above "
        "it, $/MWh (FERC Order 831's hard cap); c_usd_per_h at most cap x p_flex_mw")
    p_flex_factor: float = Field(
        1.5, gt=0, allow_inf_nan=False, description="A bid's p_flex_mw is at most this "
        "times the largest load of its bus in the feeder's data")
    device_rating_factor: float = Field(
        1.0, gt=0, allow_inf_nan=False, description="A generator's or a battery's MW (and "
        "MVA) ratings at most this times the feeder's peak load; a battery's energy at most "
        "this times the peak load over 24 h")
    storage_value_usd_per_mwh: float | None = Field(
        None, allow_inf_nan=False, description="What a MWh left in a battery at the "
        "horizon's end is worth, $/MWh (the terminal value of a battery without a target); "
        "unset: the mean wholesale price of the run's horizon")
    wholesale_floor_usd_per_mwh: float = Field(
        -1000.0, allow_inf_nan=False, description="The lowest wholesale price accepted, "
        "$/MWh (wider than the offer range: shortage pricing and congestion)")
    wholesale_cap_usd_per_mwh: float = Field(
        10000.0, allow_inf_nan=False, description="The highest wholesale price accepted, "
        "$/MWh")
    participant_forecast_factor: float = Field(
        3.0, gt=0, allow_inf_nan=False, description="A participant's load forecast is at "
        "most this times its bus's largest load in the feeder's data (PV: its PV rating; "
        "Q: within +- this times the bus's largest |Q| or P)")
    operator_forecast_factor: float = Field(
        10.0, gt=0, allow_inf_nan=False, description="The operator's forecasts: as "
        "DEMPC_PARTICIPANT_FORECAST_FACTOR, with this factor")
    measurement_tolerance: float = Field(
        0.1, ge=0, allow_inf_nan=False, description="A measured state may lie outside its "
        "element's limits by this fraction of the limits' span (or of 1 MW / 1 p.u.h where "
        "the span is 0)")
    max_days_ahead: float = Field(
        7.0, gt=0, le=366, allow_inf_nan=False, description="Bids, forecasts, prices and "
        "runs at most this many days ahead of now")
    correction_window_days: float = Field(
        7.0, gt=0, le=366, allow_inf_nan=False, description="Meter readings (and their "
        "revisions) for intervals that ended at most this many days ago; a statement is "
        "final after it")
    penalty_factor: float = Field(
        0.5, ge=0, allow_inf_nan=False, description="A deviation from the instruction "
        "beyond its band costs this times |LMP| a MWh")
    penalty_band_fraction: float = Field(
        0.1, ge=0, allow_inf_nan=False, description="The band a deviation is free within: "
        "this fraction of |cleared MW| ...")
    penalty_band_floor_mw: float = Field(
        0.01, ge=0, allow_inf_nan=False, description="... and at least this many MW")
    degraded_after_fallbacks: int = Field(
        3, ge=1, description="This many runs in a row without the market method's own "
        "prices (fallbacks or failures) put the market in the degraded state")

    @model_validator(mode="after")
    def _ranges_ordered(self) -> Settings:
        for low, high in (("offer_floor_usd_per_mwh", "offer_cap_usd_per_mwh"),
                          ("wholesale_floor_usd_per_mwh", "wholesale_cap_usd_per_mwh")):
            if getattr(self, low) >= getattr(self, high):
                raise ValueError(f"DEMPC_{low.upper()} ({getattr(self, low)}) must be below "
                                 f"DEMPC_{high.upper()} ({getattr(self, high)})")
        return self

    @model_validator(mode="before")
    @classmethod
    def _where_agents_run(cls, data: Any) -> Any:
        # The executor rule (solver.agents.where_agents_run): DEMPC_RAY_ADDRESS alone means
        # executor ray, a blank one is none, an address goes only with executor ray. An
        # unknown executor is left to the field's own check.
        if not isinstance(data, dict) or data.get("executor") not in (None, *EXECUTORS):
            return data
        try:
            kind, address = where_agents_run(data.get("executor"), data.get("ray_address"))
        except ValueError as exc:
            raise ValueError(f"DEMPC_RAY_ADDRESS: {exc} (set DEMPC_EXECUTOR=ray, or leave "
                             "it unset)") from None
        return data | {"executor": kind, "ray_address": address}

    @field_validator("database_url")
    @classmethod
    def _database_url_usable(cls, url: str) -> str:
        # A URL SQLAlchemy can parse, of a dialect it knows, whose driver is installed.
        try:
            parsed = make_url(url)
        except ArgumentError:
            raise ValueError("not an SQLAlchemy URL (dialect+driver://user:password@host/"
                             "database, e.g. sqlite:///./dempc.db or "
                             "postgresql+psycopg://user@host/db)") from None
        shown = parsed.render_as_string(hide_password=True)
        try:
            dialect = parsed.get_dialect()
        except ArgumentError:  # NoSuchModuleError: no such dialect or driver
            raise ValueError(f"{shown}: SQLAlchemy has no dialect {parsed.drivername!r} "
                             "(sqlite:///FILE or postgresql+psycopg://...)") from None
        try:
            dialect.import_dbapi()
        except ImportError as exc:
            raise ValueError(f"{shown}: the driver of {parsed.drivername} is not installed "
                             f"(no module {exc.name or exc})") from None
        return url

    @field_validator("timezone")
    @classmethod
    def _timezone_exists(cls, name: str) -> str:
        try:
            ZoneInfo(name)
        except (ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"no time zone {name!r} (an IANA name, e.g. America/New_York)"
                             ) from None
        return name

    @field_validator("executor")
    @classmethod
    def _ray_installed(cls, executor: str) -> str:
        if executor == "ray" and find_spec("ray") is None:
            raise ValueError("DEMPC_EXECUTOR=ray (also implied by DEMPC_RAY_ADDRESS) needs Ray, "
                             "which is not installed: pip install 'dempc-market[ray]' (from a "
                             "source tree: pip install -e '.[ray]')")
        return executor

    @field_validator("ray_address")
    @classmethod
    def _ray_client_installed(cls, address: str | None) -> str | None:
        if isinstance(address, str) and address.startswith("ray://") and find_spec("grpc") is None:
            raise ValueError(f"{address} is a Ray Client address, which needs ray[client]: "
                             "pip install 'ray[client]' (or give the head's GCS address, "
                             "head:6379, from a machine that is a node of the cluster)")
        return address

