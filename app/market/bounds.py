"""The market's bounds: the numbers no real resource, forecast, price or measurement can
have are refused (Invalid, 422, naming the field) by one function per kind of input, which
every way in calls (the API, batches, OpenADR reports, the demo's devices over HTTP).

- **Bids** (offer bounds, as ISO markets have them): the marginal price of the bid's curve,
  ``b + 2 a P``, within [offer floor, offer cap] for every P in [0, max(p_flex_mw, 1 kW)] (so
  ``b`` and ``b + 2 a p_flex`` are; the 1 kW keeps ``a`` bounded when ``p_flex`` is tiny);
  ``a >= 0``; ``c`` within [0, cap x p_flex]; ``p_flex_mw`` at most ``p_flex_factor`` times
  the largest load of the bus in the feeder's data.
- **Forecasts**: load P within [0, factor x the bus's largest load], Q within +- factor x the
  larger of the bus's largest |Q| and P, PV within [0, factor x the bus's PV rating]; the
  factor is the participant's or (larger) the operator's.
- **Wholesale prices**: within [wholesale floor, wholesale cap], wider than the offer range.
- **Measurements**: of an interval that ended within the last day; each bus's energy state
  and each generator's P within its limits plus ``measurement_tolerance`` of their span.
- **USAGE reports** (OpenADR): kWh of one interval within [0, participant factor x the bus's
  largest load x 5 min].
- **The horizon window**: bids, forecasts, prices and runs at most ``max_days_ahead`` ahead.

The values are settings (``app.settings.Settings``: DEMPC_OFFER_CAP_USD_PER_MWH, ...); the
per-bus peaks come from the feeder's data (``app.feeder.Feeder.peaks``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta

from app.clock import DT_H, INTERVAL, iso
from app.feeder import Feeder
from app.market.errors import Conflict, Invalid
from app.settings import Settings

MIN_CURVE_MW = 0.001  # the marginal price is bounded over at least 1 kW of the curve
MEASUREMENT_WINDOW = timedelta(days=1)


@dataclass(frozen=True)
class Bounds:
    offer_floor_usd_per_mwh: float
    offer_cap_usd_per_mwh: float
    p_flex_factor: float
    wholesale_floor_usd_per_mwh: float
    wholesale_cap_usd_per_mwh: float
    participant_forecast_factor: float
    operator_forecast_factor: float
    measurement_tolerance: float
    max_ahead: timedelta

    @classmethod
    def of(cls, s: Settings) -> Bounds:
        return cls(s.offer_floor_usd_per_mwh, s.offer_cap_usd_per_mwh, s.p_flex_factor,
                   s.wholesale_floor_usd_per_mwh, s.wholesale_cap_usd_per_mwh,
                   s.participant_forecast_factor, s.operator_forecast_factor,
                   s.measurement_tolerance, timedelta(days=s.max_days_ahead))

    @property
    def a_max_usd_per_mw2h(self) -> float:
        """The steepest curve: from floor to cap over 1 kW."""
        return (self.offer_cap_usd_per_mwh - self.offer_floor_usd_per_mwh) / (2 * MIN_CURVE_MW)


def _g(x: float) -> str:
    return f"{x:.6g}"


def _within(value: float, low: float, high: float, what: str, pointer: str) -> None:
    if not (math.isfinite(value) and low <= value <= high):
        raise Invalid(f"{what} {_g(value)} is outside [{_g(low)}, {_g(high)}]", pointer)


def check_ahead(b: Bounds, t: datetime, now: datetime, pointer: str) -> None:
    """An interval at most ``max_days_ahead`` after now."""
    if t > now + b.max_ahead:
        raise Invalid(f"interval {iso(t)} is more than {b.max_ahead.total_seconds() / 86400:g} "
                      "days ahead (DEMPC_MAX_DAYS_AHEAD)", pointer)


def check_bid(b: Bounds, feeder: Feeder, bus: int, a: float, b_: float, c: float,
              p_flex_mw: float, where: str) -> None:
    """A bid's curve and size within the offer bounds (``where``: the bid's pointer)."""
    floor, cap = b.offer_floor_usd_per_mwh, b.offer_cap_usd_per_mwh
    p_max = b.p_flex_factor * feeder.peaks.load_p_mw.get(bus, 0.0)
    _within(p_flex_mw, 0.0, p_max, f"p_flex_mw: bus {bus}'s largest load is "
            f"{_g(feeder.peaks.load_p_mw.get(bus, 0.0))} MW, so at most {_g(b.p_flex_factor)} x "
            "that (DEMPC_P_FLEX_FACTOR);", f"{where}/p_flex_mw")
    _within(a, 0.0, b.a_max_usd_per_mw2h, "a_usd_per_mw2h (>= 0, and at most the offer range "
            "over 1 kW)", f"{where}/a_usd_per_mw2h")
    _within(b_, floor, cap, "b_usd_per_mwh: the marginal price at 0 MW must be within the "
            "offer floor and cap (DEMPC_OFFER_FLOOR_USD_PER_MWH, DEMPC_OFFER_CAP_USD_PER_MWH);",
            f"{where}/b_usd_per_mwh")
    top = b_ + 2 * a * max(p_flex_mw, MIN_CURVE_MW)
    if not (math.isfinite(top) and top <= cap):
        raise Invalid(f"the marginal price b + 2 a p_flex ({_g(top)} $/MWh, p_flex taken as at "
                      f"least 1 kW) is above the offer cap {_g(cap)} $/MWh "
                      "(DEMPC_OFFER_CAP_USD_PER_MWH)", f"{where}/a_usd_per_mw2h")
    _within(c, 0.0, cap * p_flex_mw, "c_usd_per_h (within [0, offer cap x p_flex_mw])",
            f"{where}/c_usd_per_h")


def check_steps(b: Bounds, feeder: Feeder, bus: int, steps: list[tuple[float, float]],
                where: str, max_steps: int) -> None:
    """A step bid's steps (MW, $/MWh): 1 to ``max_steps`` of them, each of more than 0 MW,
    prices strictly increasing and within the offer floor and cap, the MW together at most
    what ``p_flex_mw`` may be (``where``: the bid's pointer)."""
    floor, cap = b.offer_floor_usd_per_mwh, b.offer_cap_usd_per_mwh
    if not 1 <= len(steps) <= max_steps:
        raise Invalid(f"segments: 1 to {max_steps} steps, got {len(steps)}",
                      f"{where}/segments")
    for j, (mw, price) in enumerate(steps):
        at = f"{where}/segments/{j}"
        if not (math.isfinite(mw) and mw > 0):
            raise Invalid(f"segments[{j}].mw: more than 0 MW, got {_g(mw)}", f"{at}/mw")
        _within(price, floor, cap, f"segments[{j}].usd_per_mwh: within the offer floor and cap "
                "(DEMPC_OFFER_FLOOR_USD_PER_MWH, DEMPC_OFFER_CAP_USD_PER_MWH);",
                f"{at}/usd_per_mwh")
        if j and not price > steps[j - 1][1]:
            raise Invalid(f"segments[{j}].usd_per_mwh: the steps' prices must increase "
                          f"strictly ({_g(price)} after {_g(steps[j - 1][1])})",
                          f"{at}/usd_per_mwh")
    p_max = b.p_flex_factor * feeder.peaks.load_p_mw.get(bus, 0.0)
    _within(sum(mw for mw, _ in steps), 0.0, p_max, f"segments: the steps' MW together: bus "
            f"{bus}'s largest load is {_g(feeder.peaks.load_p_mw.get(bus, 0.0))} MW, so at most "
            f"{_g(b.p_flex_factor)} x that (DEMPC_P_FLEX_FACTOR);", f"{where}/segments")


def check_forecast(b: Bounds, feeder: Feeder, bus: int, quantity: str, value: float,
                   operator: bool, pointer: str) -> None:
    """A load (P, Q) or PV forecast of one bus within its physical range."""
    f = b.operator_forecast_factor if operator else b.participant_forecast_factor
    setting = "DEMPC_OPERATOR_FORECAST_FACTOR" if operator else \
        "DEMPC_PARTICIPANT_FORECAST_FACTOR"
    pk = feeder.peaks
    if quantity == "load_p_mw":
        low, high, base = 0.0, f * pk.load_p_mw.get(bus, 0.0), "its largest load"
    elif quantity == "load_q_mvar":
        q = max(pk.load_q_mvar.get(bus, 0.0), pk.load_p_mw.get(bus, 0.0))
        low, high, base = -f * q, f * q, "the larger of its largest |Q| and P"
    else:
        low, high, base = 0.0, f * pk.pv_p_mw.get(bus, 0.0), "its PV rating"
    _within(value, low, high, f"{quantity}: bus {bus} takes at most {_g(f)} x {base} "
            f"({setting});", pointer)


def check_wholesale_price(b: Bounds, price_usd_per_mwh: float, pointer: str) -> None:
    _within(price_usd_per_mwh, b.wholesale_floor_usd_per_mwh, b.wholesale_cap_usd_per_mwh,
            "price_usd_per_mwh (DEMPC_WHOLESALE_FLOOR_USD_PER_MWH, "
            "DEMPC_WHOLESALE_CAP_USD_PER_MWH):", pointer)


def _widened(low: float, high: float, tol: float, unit: float) -> tuple[float, float]:
    span = high - low if math.isfinite(high - low) and high > low else unit
    return low - tol * span, high + tol * span


def check_measurement(b: Bounds, feeder: Feeder, t: datetime, energy: dict[int, float],
                      gen_p: dict[str, float], now: datetime) -> None:
    """A measured state: of an interval that ended within the last day, each value within
    its element's limits plus the tolerance (the dicts in the body's order)."""
    if t + INTERVAL > now:
        raise Conflict(f"interval {iso(t)} has not ended yet", "/interval_start")
    if t + INTERVAL < now - MEASUREMENT_WINDOW:
        raise Invalid(f"interval {iso(t)} ended more than a day ago: a measurement is of an "
                      "interval that ended within the last day", "/interval_start")
    net, tol = feeder.net, b.measurement_tolerance
    # A limit the data leaves open (inf) is bounded by the feeder's size.
    size = max(b.operator_forecast_factor * sum(feeder.peaks.load_p_mw.values()), 1.0)
    for k, (bus, x) in enumerate(energy.items()):
        if bus not in feeder.bus_ids:
            continue  # the caller names an unknown bus
        i = net.bus_index(bus)
        low, high = _widened(float(net.buses.energy_min_pu_h[i]),
                             float(net.buses.energy_max_pu_h[i]), tol, 1.0)
        _within(x, max(low, -size), min(high, size), f"energy_state_pu_h of bus {bus} "
                "(its limits plus DEMPC_MEASUREMENT_TOLERANCE of their span):",
                f"/buses/{k}/energy_state_pu_h")
    ids = list(net.gens.ids)
    for k, (g, p) in enumerate(gen_p.items()):
        if g not in ids:
            continue
        j = ids.index(g)
        low, high = _widened(float(net.gens.pmin_mw[j]), float(net.gens.pmax_mw[j]), tol, 1.0)
        _within(p, max(low, -size), min(high, size), f"p_mw of generator {g!r} (its limits "
                "plus DEMPC_MEASUREMENT_TOLERANCE of their span):", f"/generators/{k}/p_mw")


def check_usage(b: Bounds, feeder: Feeder, bus: int, kwh: float, pointer: str) -> None:
    """A metered USAGE of one 5-minute interval at a participant's bus."""
    high = b.participant_forecast_factor * feeder.peaks.load_p_mw.get(bus, 0.0) * DT_H * 1000
    _within(kwh, 0.0, high, f"USAGE kWh: bus {bus}'s largest load over 5 minutes times "
            f"{_g(b.participant_forecast_factor)} (DEMPC_PARTICIPANT_FORECAST_FACTOR) is the "
            "most;", pointer)
