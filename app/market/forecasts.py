"""What the operator (and participants, for their own bus) post about the feeder: load and PV
forecasts per bus, the wholesale price at the substation, and measured states."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.clock import INTERVAL, iso
from app.enums import ParticipantKind
from app.feeder import Feeder
from app.market.audit import audit
from app.market.bounds import (
    Bounds,
    check_ahead,
    check_forecast,
    check_measurement,
    check_soc,
    check_wholesale_price,
)
from app.market.errors import Conflict, Forbidden, Invalid, NotFound
from app.models import Forecast, Measurement, Participant, WholesalePrice

QUANTITIES = ("load_p_mw", "load_q_mvar", "pv_p_mw")


@dataclass(frozen=True)
class ForecastIn:
    interval_start: datetime
    bus: int
    load_p_mw: float | None = None
    load_q_mvar: float | None = None
    pv_p_mw: float | None = None


def _not_past(t: datetime, now: datetime, where: str, bounds: Bounds) -> None:
    if t + INTERVAL <= now:
        raise Conflict(f"interval {iso(t)} is over: a forecast of it can no longer be used",
                       f"{where}/interval_start")
    check_ahead(bounds, t, now, f"{where}/interval_start")


def _span(ts: list[datetime]) -> dict[str, str | int]:
    return {"count": len(ts), "first_interval": iso(min(ts)), "last_interval": iso(max(ts))}


def post_forecasts(db: Session, feeder: Feeder, who: Principal, items: list[ForecastIn],
                   now: datetime, pointer_prefix: list[str], bounds: Bounds) -> list[Forecast]:
    """Store every value or none, each within its bus's range (``app.market.bounds``). A
    participant forecasts only its own bus; the operator's forecasts are audited."""
    own_bus = None
    if not who.is_operator:
        p = db.get(Participant, who.participant_id)
        if p is None or not p.enabled:
            raise Forbidden("this participant is disabled")
        own_bus = p.bus
    load_buses = {int(feeder.net.buses.ids[i]) for i in feeder.net.loads.bus}
    solar_buses = set(feeder.solar_buses)
    rows = []
    for k, f in enumerate(items):
        where = pointer_prefix[k]
        if f.bus not in feeder.bus_ids:
            raise Invalid(f"bus {f.bus} is not a bus of feeder {feeder.id}", f"{where}/bus")
        if own_bus is not None and f.bus != own_bus:
            raise Forbidden(f"a participant forecasts only its own bus ({own_bus})",
                            f"{where}/bus")
        values = {q: getattr(f, q) for q in QUANTITIES if getattr(f, q) is not None}
        if not values:
            raise Invalid("a forecast needs at least one of " + ", ".join(QUANTITIES),
                          where or "/")
        for q in ("load_p_mw", "load_q_mvar"):
            if q in values and f.bus not in load_buses:
                raise Invalid(f"bus {f.bus} has no load", f"{where}/{q}")
        if "pv_p_mw" in values and f.bus not in solar_buses:
            raise Invalid(f"bus {f.bus} has no PV (PV buses: "
                          f"{', '.join(map(str, sorted(solar_buses))) or 'none'})",
                          f"{where}/pv_p_mw")
        _not_past(f.interval_start, now, where, bounds)
        for q, v in values.items():
            check_forecast(bounds, feeder, f.bus, q, float(v), who.is_operator, f"{where}/{q}")
            rows.append(Forecast(feeder_id=feeder.id, bus=f.bus, interval_start=f.interval_start,
                                 quantity=q, value=float(v), participant_id=who.participant_id,
                                 created_at=now))
    db.add_all(rows)
    db.flush()
    if who.is_operator:
        audit(db, who, "forecasts.post", f"feeder/{feeder.id}", now,
              _span([f.interval_start for f in items]) | {
                  "forecast_ids": [r.id for r in rows],
                  "buses": sorted({f.bus for f in items})})
    return rows


def post_prices(db: Session, feeder: Feeder, who: Principal,
                items: list[tuple[datetime, float]], now: datetime, pointer_prefix: list[str],
                bounds: Bounds) -> list[WholesalePrice]:
    """Store every wholesale price or none, each within the sanity range; audited."""
    rows = []
    for k, (t, price) in enumerate(items):
        _not_past(t, now, pointer_prefix[k], bounds)
        check_wholesale_price(bounds, float(price), f"{pointer_prefix[k]}/price_usd_per_mwh")
        rows.append(WholesalePrice(feeder_id=feeder.id, interval_start=t,
                                   price_usd_per_mwh=float(price), created_at=now))
    db.add_all(rows)
    db.flush()
    audit(db, who, "prices.post", f"feeder/{feeder.id}", now,
          _span([t for t, _ in items]) | {"price_ids": [r.id for r in rows],
                                          "prices_usd_per_mwh": [float(p) for _, p in items]})
    return rows


def post_measurement(db: Session, feeder: Feeder, who: Principal, t: datetime,
                     energy: dict[int, float], gen_p: dict[str, float], now: datetime,
                     bounds: Bounds, soc: dict[int, float] | None = None) -> Measurement:
    """The state at the end of interval t: every bus's energy state, every generator's P,
    and any batteries' states of charge (``soc``: storage participant id -> MWh), of an
    interval that ended within the last day and within the elements' limits plus the
    tolerance; audited."""
    check_measurement(bounds, feeder, t, energy, gen_p, now)
    soc = soc or {}
    for k, (pid, v) in enumerate(soc.items()):
        p = db.get(Participant, pid)
        if p is None or p.feeder_id != feeder.id or p.kind != ParticipantKind.STORAGE:
            raise Invalid(f"participant {pid} is not a storage participant of feeder "
                          f"{feeder.id}", f"/storage/{k}/participant_id")
        assert p.energy_mwh is not None
        check_soc(v, p.energy_mwh, f"/storage/{k}/soc_mwh")
    buses, gens = feeder.bus_ids, list(feeder.net.gens.ids)
    for k, b in enumerate(energy):
        if b not in buses:
            raise Invalid(f"bus {b} is not a bus of feeder {feeder.id}", f"/buses/{k}/bus")
    missing = [b for b in buses if b not in energy]
    if missing:
        raise Invalid(f"no energy state for bus {missing[0]} (every bus is needed)", "/buses")
    for k, g in enumerate(gen_p):
        if g not in gens:
            raise Invalid(f"no generator {g!r} (generators: {', '.join(gens)})",
                          f"/generators/{k}/generator")
    missing_g = [g for g in gens if g not in gen_p]
    if missing_g:
        raise Invalid(f"no P for generator {missing_g[0]!r} (every generator is needed)",
                      "/generators")
    m = Measurement(feeder_id=feeder.id, interval_start=t,
                    energy_state_pu_h={str(b): float(energy[b]) for b in buses},
                    generator_p_mw={g: float(gen_p[g]) for g in gens},
                    storage_soc_mwh={str(p): float(v) for p, v in soc.items()} or None,
                    created_at=now)
    db.add(m)
    db.flush()
    audit(db, who, "measurement.post", f"measurement/{m.id}", now,
          {"interval_start": iso(t)})
    return m


def get_forecast(db: Session, feeder: Feeder, who: Principal, forecast_id: int) -> Forecast:
    """One posted forecast of the feeder; a participant sees only its own (NotFound else)."""
    f = db.get(Forecast, forecast_id)
    if f is None or f.feeder_id != feeder.id or (
            not who.is_operator and f.participant_id != who.participant_id):
        raise NotFound(f"no forecast {forecast_id}")
    return f


def get_price(db: Session, feeder: Feeder, price_id: int) -> WholesalePrice:
    """One posted wholesale price of the feeder (NotFound otherwise)."""
    r = db.get(WholesalePrice, price_id)
    if r is None or r.feeder_id != feeder.id:
        raise NotFound(f"no wholesale price {price_id}")
    return r


def get_measurement(db: Session, feeder: Feeder, measurement_id: int) -> Measurement:
    """One posted measurement of the feeder (NotFound otherwise)."""
    m = db.get(Measurement, measurement_id)
    if m is None or m.feeder_id != feeder.id:
        raise NotFound(f"no measurement {measurement_id}")
    return m


def list_forecasts(db: Session, feeder: Feeder, who: Principal, after: int, limit: int,
                   start: datetime | None, end: datetime | None, bus: int | None
                   ) -> list[Forecast]:
    q = select(Forecast).where(Forecast.feeder_id == feeder.id, Forecast.id > after)
    if not who.is_operator:
        q = q.where(Forecast.participant_id == who.participant_id)
    if start is not None:
        q = q.where(Forecast.interval_start >= start)
    if end is not None:
        q = q.where(Forecast.interval_start < end)
    if bus is not None:
        q = q.where(Forecast.bus == bus)
    return list(db.scalars(q.order_by(Forecast.id).limit(limit)))


def list_prices(db: Session, feeder: Feeder, after: int, limit: int, start: datetime | None,
                end: datetime | None) -> list[WholesalePrice]:
    q = select(WholesalePrice).where(WholesalePrice.feeder_id == feeder.id,
                                     WholesalePrice.id > after)
    if start is not None:
        q = q.where(WholesalePrice.interval_start >= start)
    if end is not None:
        q = q.where(WholesalePrice.interval_start < end)
    return list(db.scalars(q.order_by(WholesalePrice.id).limit(limit)))


def list_measurements(db: Session, feeder: Feeder, after: int, limit: int,
                      start: datetime | None, end: datetime | None) -> list[Measurement]:
    q = select(Measurement).where(Measurement.feeder_id == feeder.id, Measurement.id > after)
    if start is not None:
        q = q.where(Measurement.interval_start >= start)
    if end is not None:
        q = q.where(Measurement.interval_start < end)
    return list(db.scalars(q.order_by(Measurement.id).limit(limit)))
