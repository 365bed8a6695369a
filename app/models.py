"""The tables (SQLAlchemy 2 typed models). Alembic's migrations in ``migrations/`` create them.

Times are UTC (:class:`UtcDateTime` stores naive UTC, returns aware UTC); intervals are
their start on the 5-minute grid. Every market table carries ``feeder_id`` so that several
feeders can share a database later without a migration. Money is :class:`Money` (exact
decimals); prices and bid coefficients are floats.
"""

from __future__ import annotations

from datetime import UTC, datetime
from decimal import Decimal
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    Numeric,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

from app.enums import BaselineMethod, ParticipantKind


class UtcDateTime(TypeDecorator[datetime]):
    """Aware UTC datetimes on every backend (SQLite keeps no offset)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime stored")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


class Money(TypeDecorator[Decimal]):
    """Exact decimal amounts: NUMERIC on PostgreSQL, text on SQLite (whose NUMERIC is a
    binary float)."""

    impl = String(40)
    cache_ok = True

    def load_dialect_impl(self, dialect: Dialect) -> Any:
        if dialect.name == "postgresql":
            return dialect.type_descriptor(Numeric(30, 12))
        return dialect.type_descriptor(String(40))

    def process_bind_param(self, value: Decimal | None, dialect: Dialect) -> Any:
        if value is None:
            return None
        value = Decimal(value).quantize(Decimal("1e-12"))
        return value if dialect.name == "postgresql" else str(value)

    def process_result_value(self, value: Any, dialect: Dialect) -> Decimal | None:
        return None if value is None else Decimal(str(value))


class Base(DeclarativeBase):
    pass


class Participant(Base):
    """A market participant at one bus: flexible demand (one controllable-demand resource of
    the EMPC), a generator or a battery (their ratings in the columns of their kind, null
    for the other kinds)."""

    __tablename__ = "participants"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100), index=True)
    name: Mapped[str] = mapped_column(String(200))
    bus: Mapped[int] = mapped_column(Integer)  # the case's bus number
    kind: Mapped[str] = mapped_column(String(40), default=ParticipantKind.FLEXIBLE_LOAD)
    # A generator's: its P and Q limits when it offers, its ramp limit (null: none).
    p_min_mw: Mapped[float | None] = mapped_column(Float, nullable=True)
    p_max_mw: Mapped[float | None] = mapped_column(Float, nullable=True)
    q_min_mvar: Mapped[float | None] = mapped_column(Float, nullable=True)
    q_max_mvar: Mapped[float | None] = mapped_column(Float, nullable=True)
    ramp_mw_per_h: Mapped[float | None] = mapped_column(Float, nullable=True)
    # A generator's or a battery's inverter rating, P^2 + Q^2 <= S^2 (null: none).
    s_max_mva: Mapped[float | None] = mapped_column(Float, nullable=True)
    # A battery's.
    energy_mwh: Mapped[float | None] = mapped_column(Float, nullable=True)
    soc_min_mwh: Mapped[float | None] = mapped_column(Float, nullable=True)
    soc_max_mwh: Mapped[float | None] = mapped_column(Float, nullable=True)
    charge_mw: Mapped[float | None] = mapped_column(Float, nullable=True)
    discharge_mw: Mapped[float | None] = mapped_column(Float, nullable=True)
    charge_efficiency: Mapped[float | None] = mapped_column(Float, nullable=True)
    discharge_efficiency: Mapped[float | None] = mapped_column(Float, nullable=True)
    soc_initial_mwh: Mapped[float | None] = mapped_column(Float, nullable=True)
    # How a flexible load's delivery is measured (the operator's choice; app.enums).
    baseline: Mapped[str] = mapped_column(String(20), default=BaselineMethod.X_OF_Y)
    enabled: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    disabled_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)


class Client(Base):
    """OAuth2 client credentials: an operator or one participant's devices."""

    __tablename__ = "clients"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    client_id: Mapped[str] = mapped_column(String(100), unique=True)
    secret_hash: Mapped[str] = mapped_column(String(128))
    scope: Mapped[str] = mapped_column(String(20))  # operator | participant
    participant_id: Mapped[int | None] = mapped_column(
        ForeignKey("participants.id"), nullable=True, index=True
    )
    enabled: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    secret_rotated_at: Mapped[datetime] = mapped_column(UtcDateTime)
    # The settings' operator: the digest of the DEMPC_OPERATOR_CLIENT_SECRET last applied, so
    # a start-up resets the secret only when that setting changed (not after a rotation).
    settings_secret_hash: Mapped[str | None] = mapped_column(String(128), nullable=True)


class Token(Base):
    """An issued access token, stored as its SHA-256 only."""

    __tablename__ = "tokens"
    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    client_pk: Mapped[int] = mapped_column(ForeignKey("clients.id"), index=True)
    scope: Mapped[str] = mapped_column(String(20))
    issued_at: Mapped[datetime] = mapped_column(UtcDateTime)
    expires_at: Mapped[datetime] = mapped_column(UtcDateTime)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)


class Bid(Base):
    """One accepted bid: for one interval, or standing (covers intervals with none);
    quadratic or in steps."""

    __tablename__ = "bids"
    __table_args__ = (Index("ix_bids_lookup", "participant_id", "interval_start"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100))
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"))
    interval_start: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    # A quadratic bid's curve and size; None for a step bid, which has ``segments`` instead:
    # [{"mw", "usd_per_mwh"}, ...], prices increasing.
    a_usd_per_mw2h: Mapped[float | None] = mapped_column(Float, nullable=True)
    b_usd_per_mwh: Mapped[float | None] = mapped_column(Float, nullable=True)
    c_usd_per_h: Mapped[float | None] = mapped_column(Float, nullable=True)
    p_flex_mw: Mapped[float | None] = mapped_column(Float, nullable=True)
    segments: Mapped[list[dict[str, float]] | None] = mapped_column(JSON, nullable=True)
    p_max_mw: Mapped[float | None] = mapped_column(Float, nullable=True)  # a generator's derate
    soc_target_mwh: Mapped[float | None] = mapped_column(Float, nullable=True)  # a battery's
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    replaced_by: Mapped[int | None] = mapped_column(Integer, nullable=True)
    withdrawn_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)


class Forecast(Base):
    """One forecast value: a bus's load P or Q or PV output for one interval."""

    __tablename__ = "forecasts"
    __table_args__ = (Index("ix_forecasts_lookup", "feeder_id", "bus", "quantity",
                            "interval_start"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100))
    bus: Mapped[int] = mapped_column(Integer)
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime)
    quantity: Mapped[str] = mapped_column(String(20))  # load_p_mw | load_q_mvar | pv_p_mw
    value: Mapped[float] = mapped_column(Float)
    participant_id: Mapped[int | None] = mapped_column(
        ForeignKey("participants.id"), nullable=True
    )  # None: the operator's
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)


class WholesalePrice(Base):
    __tablename__ = "wholesale_prices"
    __table_args__ = (Index("ix_wholesale_lookup", "feeder_id", "interval_start"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100))
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime)
    price_usd_per_mwh: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)


class Measurement(Base):
    """The feeder's measured state at the end of one interval (SCADA)."""

    __tablename__ = "measurements"
    __table_args__ = (Index("ix_measurements_lookup", "feeder_id", "interval_start"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100))
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime)
    # {bus number: p.u.h} and {generator id: MW}
    energy_state_pu_h: Mapped[dict[str, float]] = mapped_column(JSON)
    generator_p_mw: Mapped[dict[str, float]] = mapped_column(JSON)
    # {participant id: MWh} the batteries' states of charge (null: none measured)
    storage_soc_mwh: Mapped[dict[str, float] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)


class Run(Base):
    """One market clearing: interval ``interval_start`` binding, the rest advisory."""

    __tablename__ = "runs"
    # One run per feeder and interval (the exactly-once rule: of two processes creating it,
    # one fails), cancelled runs aside: the run that supersedes a cancelled one is the
    # interval's run.
    __table_args__ = (Index("uq_runs_interval", "feeder_id", "interval_start", unique=True,
                            sqlite_where=text("status <> 'cancelled'"),
                            postgresql_where=text("status <> 'cancelled'")),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100))
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime)
    horizon: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(20))  # queued running succeeded failed ...
    method: Mapped[str] = mapped_column(String(20))
    price_source: Mapped[str | None] = mapped_column(String(20), nullable=True)
    late: Mapped[bool] = mapped_column(Boolean, default=False)
    requested_by: Mapped[str | None] = mapped_column(String(100), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    started_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
    iterations: Mapped[int | None] = mapped_column(Integer, nullable=True)
    consensus_violation: Mapped[float | None] = mapped_column(Float, nullable=True)
    objective_usd_per_h: Mapped[float | None] = mapped_column(Float, nullable=True)
    solve_seconds: Mapped[float | None] = mapped_column(Float, nullable=True)
    build_seconds: Mapped[float | None] = mapped_column(Float, nullable=True)
    failure_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    solver_version: Mapped[str] = mapped_column(String(100))
    settings: Mapped[dict[str, Any]] = mapped_column(JSON)
    inputs: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    history: Mapped[list[dict[str, float]] | None] = mapped_column(JSON, nullable=True)
    # Each step of the fallback chain: {"step", "status", "reason", "seconds"}.
    attempts: Mapped[list[dict[str, Any]] | None] = mapped_column(JSON, nullable=True)
    # The centralized solve of the same inputs (DEMPC_CENTRALIZED_CHECK): its objective,
    # the relative deviation of the run's and the largest LMP difference.
    centralized_check: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    # A cancelled run: the run of its interval started after it (null: none yet).
    superseded_by: Mapped[int | None] = mapped_column(Integer, nullable=True)


class MarketState(Base):
    """Whether the operator has suspended the feeder's market, and why."""

    __tablename__ = "market_state"
    feeder_id: Mapped[str] = mapped_column(String(100), primary_key=True)
    suspended: Mapped[bool] = mapped_column(Boolean, default=False)
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    changed_at: Mapped[datetime] = mapped_column(UtcDateTime)
    changed_by: Mapped[str] = mapped_column(String(100))


class BusResult(Base):
    """Per run, interval and bus: |V|, angle, LMPs (P and Q), bus energy state."""

    __tablename__ = "bus_results"
    __table_args__ = (Index("ix_bus_results_interval", "interval_start", "bus"),)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime, primary_key=True)
    bus: Mapped[int] = mapped_column(Integer, primary_key=True)
    binding: Mapped[bool] = mapped_column(Boolean)
    vm_pu: Mapped[float] = mapped_column(Float)
    va_deg: Mapped[float] = mapped_column(Float)
    lmp_usd_per_mwh: Mapped[float] = mapped_column(Float)
    lmp_q_usd_per_mvarh: Mapped[float] = mapped_column(Float)
    energy_state_pu_h: Mapped[float] = mapped_column(Float)


class GeneratorResult(Base):
    __tablename__ = "generator_results"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime, primary_key=True)
    generator: Mapped[str] = mapped_column(String(100), primary_key=True)
    bus: Mapped[int] = mapped_column(Integer)
    binding: Mapped[bool] = mapped_column(Boolean)
    pg_mw: Mapped[float] = mapped_column(Float)
    qg_mvar: Mapped[float] = mapped_column(Float)


class IntervalResult(Base):
    """Per run and interval: feeder totals."""

    __tablename__ = "interval_results"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime, primary_key=True)
    binding: Mapped[bool] = mapped_column(Boolean)
    losses_mw: Mapped[float] = mapped_column(Float)
    demand_mw: Mapped[float] = mapped_column(Float)
    virtual_generation_mw: Mapped[float] = mapped_column(Float)


class ClearedVirtualGeneration(Base):
    """A participant's cleared demand response per run and interval."""

    __tablename__ = "cleared_virtual_generation"
    __table_args__ = (Index("ix_cleared_participant", "participant_id", "interval_start"),)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), primary_key=True)
    binding: Mapped[bool] = mapped_column(Boolean)
    bus: Mapped[int] = mapped_column(Integer)
    p_mw: Mapped[float] = mapped_column(Float)
    q_mvar: Mapped[float] = mapped_column(Float)
    offered_mw: Mapped[float] = mapped_column(Float)
    lmp_usd_per_mwh: Mapped[float] = mapped_column(Float)


class DeviceResult(Base):
    """A generator's or a battery's dispatch per run and interval: its P (out of the bus
    positive: a battery's discharge minus its charge), Q, and a battery's charge, discharge
    and state of charge at the interval's end."""

    __tablename__ = "device_results"
    __table_args__ = (Index("ix_device_participant", "participant_id", "interval_start"),)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), primary_key=True)
    kind: Mapped[str] = mapped_column(String(40))
    binding: Mapped[bool] = mapped_column(Boolean)
    bus: Mapped[int] = mapped_column(Integer)
    p_mw: Mapped[float] = mapped_column(Float)
    q_mvar: Mapped[float] = mapped_column(Float)
    offered_mw: Mapped[float | None] = mapped_column(Float, nullable=True)  # a generator's
    charge_mw: Mapped[float | None] = mapped_column(Float, nullable=True)
    discharge_mw: Mapped[float | None] = mapped_column(Float, nullable=True)
    soc_mwh: Mapped[float | None] = mapped_column(Float, nullable=True)
    lmp_usd_per_mwh: Mapped[float] = mapped_column(Float)


class Settlement(Base):
    """A binding interval's settlement of one participant (exact decimals, not rounded)."""

    __tablename__ = "settlements"
    __table_args__ = (
        UniqueConstraint("feeder_id", "participant_id", "interval_start",
                         name="uq_settlements_interval"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100))
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), index=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"))
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime)
    bid_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    lmp_usd_per_mwh: Mapped[float] = mapped_column(Float)
    virtual_generation_mw: Mapped[float] = mapped_column(Float)  # a flexible load's, else 0
    # Energy sold to the market (virtual generation, a generator's output, a battery's
    # discharge) and bought from it (a battery's charge), MW over the interval.
    p_out_mw: Mapped[float] = mapped_column(Float, default=0.0)
    p_in_mw: Mapped[float] = mapped_column(Float, default=0.0)
    payment_usd: Mapped[Decimal] = mapped_column(Money)
    cost_usd: Mapped[Decimal] = mapped_column(Money)
    surplus_usd: Mapped[Decimal] = mapped_column(Money)


class IdempotencyRecord(Base):
    """The first answer to a request with an ``Idempotency-Key``, replayed on a retry."""

    __tablename__ = "idempotency_keys"
    __table_args__ = (UniqueConstraint("client_pk", "key", name="uq_idempotency_key"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    client_pk: Mapped[int] = mapped_column(ForeignKey("clients.id"))
    key: Mapped[str] = mapped_column(String(255))
    request_hash: Mapped[str] = mapped_column(String(64))
    status_code: Mapped[int] = mapped_column(Integer)
    response: Mapped[Any] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)


class AuditEntry(Base):
    """An operator action (participants registered or disabled, secrets rotated, runs)."""

    __tablename__ = "audit_log"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = mapped_column(UtcDateTime)
    actor: Mapped[str] = mapped_column(String(100))
    action: Mapped[str] = mapped_column(String(60))
    subject: Mapped[str | None] = mapped_column(String(200), nullable=True)
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class MarketEvent(Base):
    """The market's outbox: one row when a run reaches its final state (succeeded, failed,
    missed, suspended, abandoned), written in the run's transaction. ``GET /v1/stream``
    serves these in id order (its event ids), OpenADR webhooks are called from them."""

    __tablename__ = "market_events"
    __table_args__ = (Index("ix_market_events_feeder", "feeder_id", "id"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100))
    kind: Mapped[str] = mapped_column(String(20))  # run
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    at: Mapped[datetime] = mapped_column(UtcDateTime)


class OadrSubscription(Base):
    """An OpenADR 3 subscription: the VEN's (or operator's) webhook for new objects."""

    __tablename__ = "oadr_subscriptions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100), index=True)
    client_pk: Mapped[int] = mapped_column(ForeignKey("clients.id"), index=True)
    participant_id: Mapped[int | None] = mapped_column(
        ForeignKey("participants.id"), nullable=True)  # None: an operator's
    client_name: Mapped[str] = mapped_column(String(200))
    program_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    # [{"objects": [...], "operations": [...], "callbackUrl": ..., "bearerToken": ...}]
    object_operations: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    targets: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    modified_at: Mapped[datetime] = mapped_column(UtcDateTime)


class OadrReport(Base):
    """An OpenADR 3 report a VEN posted, as it posted it (its usage also goes to
    :class:`UsageMeasurement`)."""

    __tablename__ = "oadr_reports"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100), index=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), index=True)
    event_id: Mapped[str] = mapped_column(String(128))
    body: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    modified_at: Mapped[datetime] = mapped_column(UtcDateTime)


class MeterReading(Base):
    """A participant's metered energy in one 5-minute interval: imported and exported kWh.
    A reading of a longer interval (15 or 60 minutes) is spread over its 5-minute intervals
    pro rata (``interval_minutes`` says what was posted). A later reading of an interval
    that has one is a revision: a new row with the next ``version``, the earlier one kept
    with ``superseded_at``. ``source``: ``api`` (POST /v1/meter-readings) or ``usage_report``
    (an OpenADR USAGE report, ``report_id``)."""

    __tablename__ = "meter_readings"
    __table_args__ = (
        UniqueConstraint("participant_id", "interval_start", "version",
                         name="uq_meter_reading_version"),
        Index("ix_meter_readings_lookup", "feeder_id", "participant_id", "interval_start"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    feeder_id: Mapped[str] = mapped_column(String(100))
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"))
    interval_start: Mapped[datetime] = mapped_column(UtcDateTime)
    import_kwh: Mapped[float] = mapped_column(Float)
    export_kwh: Mapped[float] = mapped_column(Float)
    interval_minutes: Mapped[int] = mapped_column(Integer)  # 5, or 15 / 60 spread pro rata
    version: Mapped[int] = mapped_column(Integer)  # 1, then each revision the next
    source: Mapped[str] = mapped_column(String(20))
    report_id: Mapped[int | None] = mapped_column(ForeignKey("oadr_reports.id"), nullable=True)
    posted_by: Mapped[str] = mapped_column(String(100))  # the client id
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    superseded_at: Mapped[datetime | None] = mapped_column(UtcDateTime, nullable=True)
