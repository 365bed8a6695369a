"""Settlement of binding intervals (docs/market.md), in exact decimals.

payment = LMP(bus, t) x (P_out - P_in) x 5/60 h: what the CCA pays for what the participant
sold (a flexible load's virtual generation, a generator's output, a battery's discharge) less
what it bought (a battery's charge);
cost = the participant's own valuation from its bid, x 5/60 h: a flexible load's or a
generator's A P^2 + B P + C (a step bid's: the area under its steps up to P, cheapest first),
a battery's wear B x its discharge;
surplus = payment - cost. Interval amounts are kept unrounded; a day statement sums them and
rounds each total to the cent (half up) only there.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import date, datetime, time, timedelta
from decimal import ROUND_HALF_UP, Decimal
from zoneinfo import ZoneInfo

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.market.bids import taken
from app.models import Participant, Settlement
from app.settings import Settings

HOURS = Decimal(5) / Decimal(60)
CENT = Decimal("0.01")
STORED = Decimal("1e-12")  # interval amounts are kept to 1e-12 $ (the Money column's scale)


def dec(x: float) -> Decimal:
    """A float's shortest decimal (its repr), not its binary expansion."""
    return Decimal(repr(float(x)))


@dataclass(frozen=True)
class Amounts:
    payment_usd: Decimal
    cost_usd: Decimal
    surplus_usd: Decimal


def interval_amounts(lmp_usd_per_mwh: float, vg_mw: float, a: float | None, b: float | None,
                     c: float | None, steps: list[dict[str, float]] | None = None) -> Amounts:
    """One binding interval's amounts for a quadratic bid (A, B, C) or a step bid
    (``steps``: [{"mw", "usd_per_mwh"}, ...], prices increasing)."""
    p = dec(vg_mw)
    payment = (dec(lmp_usd_per_mwh) * p * HOURS).quantize(STORED)
    if steps:
        rate = step_cost_usd_per_h(p, steps)
    else:
        assert a is not None and b is not None and c is not None
        rate = dec(a) * p * p + dec(b) * p + dec(c)
    cost = (rate * HOURS).quantize(STORED)
    return Amounts(payment, cost, payment - cost)


def storage_amounts(lmp_usd_per_mwh: float, charge_mw: float, discharge_mw: float,
                    wear_usd_per_mwh: float) -> Amounts:
    """A battery's binding interval: paid for its discharge, paying for its charge, its
    wear on what it discharged."""
    payment = (dec(lmp_usd_per_mwh) * (dec(discharge_mw) - dec(charge_mw)) * HOURS
               ).quantize(STORED)
    cost = (dec(wear_usd_per_mwh) * dec(discharge_mw) * HOURS).quantize(STORED)
    return Amounts(payment, cost, payment - cost)


@dataclass(frozen=True)
class PenaltySettings:
    """The penalty for deviating from the instruction beyond a band: ``factor`` x |LMP| x
    the MW outside max(``band_fraction`` x |cleared|, ``band_floor_mw``) x 5/60 h."""

    factor: float
    band_fraction: float
    band_floor_mw: float

    @classmethod
    def of(cls, s: Settings) -> PenaltySettings:
        return cls(s.penalty_factor, s.penalty_band_fraction, s.penalty_band_floor_mw)


@dataclass(frozen=True)
class DeliveryLine:
    """A binding interval's settlement on metered delivery (exact decimals): what was
    cleared, the baseline (a flexible load's; None for the other kinds, or when none could
    be had), what the meter read (None: no reading), what was delivered, and the money."""

    cleared_mw: Decimal
    baseline_mw: Decimal | None
    metered_mw: Decimal | None
    delivered_mw: Decimal
    rt_usd: Decimal
    penalty_usd: Decimal
    total_usd: Decimal


def metered_mw(kind: str, import_kwh: float, export_kwh: float) -> Decimal:
    """A 5-minute reading as MW over the interval: a flexible load's net import, a
    generator's or a battery's net export."""
    net = dec(import_kwh) - dec(export_kwh)
    mw = net / Decimal(1000) / HOURS
    return mw if kind == "flexible_load" else -mw


def delivery_line(kind: str, lmp_usd_per_mwh: float, cleared_mw: float,
                  baseline_mw: float | None, reading: tuple[float, float] | None,
                  s: PenaltySettings) -> DeliveryLine:
    """One participant's binding interval: a flexible load delivered baseline - metered
    where it was dispatched (cleared > 0), else 0 (performance is measured only when
    dispatched); a generator or a battery delivered what its meter exported net. A missing
    reading (``reading`` None: (import kWh, export kWh)) is no delivery, never full
    delivery, and so is a dispatched flexible load without a baseline.
    rt = LMP x delivered x 5/60 h; penalty = factor x |LMP| x max(0, |delivered - cleared| -
    band) x 5/60 h with band = max(band_fraction x |cleared|, band_floor_mw); total = rt -
    penalty. Amounts kept to 1e-12 $."""
    lmp, cleared = dec(lmp_usd_per_mwh), dec(cleared_mw)
    metered = None if reading is None else metered_mw(kind, *reading)
    base = None if baseline_mw is None or kind != "flexible_load" else dec(baseline_mw)
    if metered is None:
        delivered = Decimal(0)
    elif kind == "flexible_load":
        delivered = base - metered if cleared > 0 and base is not None else Decimal(0)
    else:
        delivered = metered
    rt = (lmp * delivered * HOURS).quantize(STORED)
    band = max(dec(s.band_fraction) * abs(cleared), dec(s.band_floor_mw))
    outside = max(Decimal(0), abs(delivered - cleared) - band)
    penalty = (dec(s.factor) * abs(lmp) * outside * HOURS).quantize(STORED)
    return DeliveryLine(cleared, base, metered, delivered, rt, penalty, rt - penalty)


def step_cost_usd_per_h(p_mw: Decimal, steps: list[dict[str, float]]) -> Decimal:
    """The area under a step curve from 0 to ``p_mw``: each step's price times the MW of it
    taken, the cheapest first ($/h)."""
    cut = taken([dec(x["mw"]) for x in steps], p_mw)
    return sum((mw * dec(x["usd_per_mwh"]) for mw, x in zip(cut, steps, strict=True)),
               Decimal(0))


def cents(x: Decimal) -> Decimal:
    return x.quantize(CENT, rounding=ROUND_HALF_UP)


def day_bounds(day: date, tz: ZoneInfo) -> tuple[datetime, datetime]:
    """The local day's start and end in UTC (23 or 25 hours apart on the DST days)."""
    from app.clock import to_utc

    start = datetime.combine(day, time(0), tzinfo=tz)
    end = datetime.combine(day + timedelta(days=1), time(0), tzinfo=tz)
    return to_utc(start), to_utc(end)


def statement(db: Session, feeder_id: str, tz: ZoneInfo, day: date,
              participant_id: int | None) -> dict:
    """Per participant and binding interval of the local day, with day totals."""
    start, end = day_bounds(day, tz)
    q = select(Settlement).where(Settlement.feeder_id == feeder_id,
                                 Settlement.interval_start >= start,
                                 Settlement.interval_start < end)
    if participant_id is not None:
        q = q.where(Settlement.participant_id == participant_id)
    rows = list(db.scalars(q.order_by(Settlement.participant_id, Settlement.interval_start)))
    who = {p.id: p for p in db.scalars(select(Participant).where(
        Participant.id.in_({r.participant_id for r in rows})))}
    per: dict[int, list[Settlement]] = {}
    for r in rows:
        per.setdefault(r.participant_id, []).append(r)
    parts = []
    for pid, rs in per.items():
        parts.append({
            "participant_id": pid, "name": who[pid].name if pid in who else "",
            "kind": who[pid].kind if pid in who else "flexible_load", "intervals": rs,
            "virtual_generation_mwh": (sum(dec(r.virtual_generation_mw) for r in rs)
                                       * HOURS).quantize(STORED),
            "energy_out_mwh": (sum(dec(r.p_out_mw) for r in rs) * HOURS).quantize(STORED),
            "energy_in_mwh": (sum(dec(r.p_in_mw) for r in rs) * HOURS).quantize(STORED),
            "payment_usd": cents(sum((r.payment_usd for r in rs), Decimal(0))),
            "cost_usd": cents(sum((r.cost_usd for r in rs), Decimal(0))),
            "surplus_usd": cents(sum((r.surplus_usd for r in rs), Decimal(0))),
        })
    return {
        "day": day, "start": start, "end": end,
        "hours": (end - start).total_seconds() / 3600.0,
        "participants": parts,
        "payment_usd": cents(sum((r.payment_usd for r in rows), Decimal(0))),
        "cost_usd": cents(sum((r.cost_usd for r in rows), Decimal(0))),
        "surplus_usd": cents(sum((r.surplus_usd for r in rows), Decimal(0))),
    }
