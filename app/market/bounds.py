"""The market's bounds: the numbers no real resource, forecast, price or measurement can
have are refused (Invalid, 422, naming the field) by one function per kind of input, which
every way in calls (the API, batches, OpenADR reports, the demo's devices over HTTP).

- **Bids** (offer bounds, as ISO markets have them): the marginal price of the bid's curve,
  ``b + 2 a P``, within [offer floor, offer cap] for every P in [0, max(p_flex_mw, 1 kW)] (so
  ``b`` and ``b + 2 a p_flex`` are; the 1 kW keeps ``a`` bounded when ``p_flex`` is tiny);
  ``a >= 0``; ``c`` within [0, cap x p_flex]; ``p_flex_mw`` at most ``p_flex_factor`` times
  the largest load of the bus in the feeder's data. A generator's curve the same over its
  ``p_max_mw``; steps' prices within the bounds and increasing; a battery's wear within
  [0, cap].
- **Ratings** of generators and batteries: MW and MVA at most ``device_rating_factor`` times
  the feeder's peak load (energy: over 24 h), efficiencies in (0, 1].
- **Forecasts**: load P within [0, factor x the bus's largest load], Q within +- factor x the
  larger of the bus's largest |Q| and P, PV within [0, factor x the bus's PV rating]; the
  factor is the participant's or (larger) the operator's.
- **Wholesale prices**: within [wholesale floor, wholesale cap], wider than the offer range.
- **Measurements**: of an interval that ended within the last day; each bus's energy state
  and each generator's P within its limits plus ``measurement_tolerance`` of their span; a
  battery's state of charge within [0, its capacity].
- **Meter readings** (posted, or OpenADR USAGE reports): imported and exported kWh within
  [0, factor x the meter's largest power x the interval] (a flexible load's bus's largest
  load or PV rating, a generator's p_max_mw, a battery's larger rating; the participant's
  factor or the operator's), of an interval that has ended, at most the correction window
  old.
- **The horizon window**: bids, forecasts, prices and runs at most ``max_days_ahead`` ahead.

The values are settings (``app.settings.Settings``: DEMPC_OFFER_CAP_USD_PER_MWH, ...); the
per-bus peaks come from the feeder's data (``app.feeder.Feeder.peaks``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta

from app.clock import INTERVAL, iso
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
    device_rating_factor: float
    wholesale_floor_usd_per_mwh: float
    wholesale_cap_usd_per_mwh: float
    participant_forecast_factor: float
    operator_forecast_factor: float
    measurement_tolerance: float
    max_ahead: timedelta
    correction_window: timedelta  # how old a meter reading may be

    @classmethod
    def of(cls, s: Settings) -> Bounds:
        return cls(s.offer_floor_usd_per_mwh, s.offer_cap_usd_per_mwh, s.p_flex_factor,
                   s.device_rating_factor, s.wholesale_floor_usd_per_mwh,
                   s.wholesale_cap_usd_per_mwh,
                   s.participant_forecast_factor, s.operator_forecast_factor,
                   s.measurement_tolerance, timedelta(days=s.max_days_ahead),
                   timedelta(days=s.correction_window_days))

    @property
    def a_max_usd_per_mw2h(self) -> float:
        """The steepest curve: from floor to cap over 1 kW."""
        return (self.offer_cap_usd_per_mwh - self.offer_floor_usd_per_mwh) / (2 * MIN_CURVE_MW)


def num(x: float) -> str:
    return f"{x:.6g}"


def within(value: float, low: float, high: float, what: str, pointer: str) -> None:
    if not (math.isfinite(value) and low <= value <= high):
        raise Invalid(f"{what} {num(value)} is outside [{num(low)}, {num(high)}]", pointer)


def check_ahead(b: Bounds, t: datetime, now: datetime, pointer: str) -> None:
    """An interval at most ``max_days_ahead`` after now."""
    if t > now + b.max_ahead:
        raise Invalid(f"interval {iso(t)} is more than {b.max_ahead.total_seconds() / 86400:g} "
                      "days ahead (DEMPC_MAX_DAYS_AHEAD)", pointer)


def check_bid(b: Bounds, feeder: Feeder, bus: int, a: float, b_: float, c: float,
              p_flex_mw: float, where: str) -> None:
    """A flexible load's bid: its curve and size within the offer bounds (``where``: the
    bid's pointer)."""
    p_max = b.p_flex_factor * feeder.peaks.load_p_mw.get(bus, 0.0)
    within(p_flex_mw, 0.0, p_max, f"p_flex_mw: bus {bus}'s largest load is "
            f"{num(feeder.peaks.load_p_mw.get(bus, 0.0))} MW, so at most {num(b.p_flex_factor)} x "
            "that (DEMPC_P_FLEX_FACTOR);", f"{where}/p_flex_mw")
    check_curve(b, a, b_, c, p_flex_mw, "p_flex", where)


def check_curve(b: Bounds, a: float, b_: float, c: float, size_mw: float, size: str,
                where: str) -> None:
    """A quadratic cost A P^2 + B P + C over [0, ``size_mw``] (``size``: the field that
    sizes it): its marginal price within the offer floor and cap, C within [0, cap x the
    size]."""
    floor, cap = b.offer_floor_usd_per_mwh, b.offer_cap_usd_per_mwh
    within(a, 0.0, b.a_max_usd_per_mw2h, "a_usd_per_mw2h (>= 0, and at most the offer range "
            "over 1 kW)", f"{where}/a_usd_per_mw2h")
    within(b_, floor, cap, "b_usd_per_mwh: the marginal price at 0 MW must be within the "
            "offer floor and cap (DEMPC_OFFER_FLOOR_USD_PER_MWH, DEMPC_OFFER_CAP_USD_PER_MWH);",
            f"{where}/b_usd_per_mwh")
    top = b_ + 2 * a * max(size_mw, MIN_CURVE_MW)
    if not (math.isfinite(top) and top <= cap):
        raise Invalid(f"the marginal price b + 2 a {size} ({num(top)} $/MWh, {size} taken as at "
                      f"least 1 kW) is above the offer cap {num(cap)} $/MWh "
                      "(DEMPC_OFFER_CAP_USD_PER_MWH)", f"{where}/a_usd_per_mw2h")
    within(c, 0.0, cap * size_mw, f"c_usd_per_h (within [0, offer cap x {size}_mw])",
            f"{where}/c_usd_per_h")


def check_steps(b: Bounds, steps: list[tuple[float, float]], where: str, max_steps: int,
                most_mw: float, why: str) -> None:
    """A step bid's steps (MW, $/MWh): 1 to ``max_steps`` of them, each of more than 0 MW,
    prices strictly increasing and within the offer floor and cap, the MW together at most
    ``most_mw`` (``why``: what sets it; ``where``: the bid's pointer)."""
    floor, cap = b.offer_floor_usd_per_mwh, b.offer_cap_usd_per_mwh
    if not 1 <= len(steps) <= max_steps:
        raise Invalid(f"segments: 1 to {max_steps} steps, got {len(steps)}",
                      f"{where}/segments")
    for j, (mw, price) in enumerate(steps):
        at = f"{where}/segments/{j}"
        if not (math.isfinite(mw) and mw > 0):
            raise Invalid(f"segments[{j}].mw: more than 0 MW, got {num(mw)}", f"{at}/mw")
        within(price, floor, cap, f"segments[{j}].usd_per_mwh: within the offer floor and cap "
                "(DEMPC_OFFER_FLOOR_USD_PER_MWH, DEMPC_OFFER_CAP_USD_PER_MWH);",
                f"{at}/usd_per_mwh")
        if j and not price > steps[j - 1][1]:
            raise Invalid(f"segments[{j}].usd_per_mwh: the steps' prices must increase "
                          f"strictly ({num(price)} after {num(steps[j - 1][1])})",
                          f"{at}/usd_per_mwh")
    # Their sum within rounding of the limit: 0.1 + 0.1 + 0.1 MW is a 0.3 MW rating's.
    within(math.fsum(mw for mw, _ in steps), 0.0, most_mw * (1 + 1e-12),
           f"segments: the steps' MW together: {why}", f"{where}/segments")


def flexible_step_limit(b: Bounds, feeder: Feeder, bus: int) -> tuple[float, str]:
    """The most a flexible load's steps offer together, and why."""
    peak = feeder.peaks.load_p_mw.get(bus, 0.0)
    return b.p_flex_factor * peak, (f"bus {bus}'s largest load is {num(peak)} MW, so at most "
                                    f"{num(b.p_flex_factor)} x that (DEMPC_P_FLEX_FACTOR);")


GENERATOR_RATINGS = ("p_min_mw", "p_max_mw", "q_min_mvar", "q_max_mvar", "ramp_mw_per_h",
                     "s_max_mva")
STORAGE_RATINGS = ("energy_mwh", "soc_min_mwh", "soc_max_mwh", "charge_mw", "discharge_mw",
                   "charge_efficiency", "discharge_efficiency", "soc_initial_mwh", "s_max_mva")
RATINGS = {"generator": GENERATOR_RATINGS, "storage": STORAGE_RATINGS}
REQUIRED = {"generator": ("p_max_mw",),
            "storage": ("energy_mwh", "charge_mw", "discharge_mw", "charge_efficiency",
                        "discharge_efficiency")}


def check_ratings(b: Bounds, feeder: Feeder, kind: str, given: dict[str, float | None]
                  ) -> dict[str, float | None]:
    """A participant's ratings for its kind (``given``: field -> value, None where not
    given), with the defaults filled in: a flexible load has none; a generator's MW, Mvar
    and MVA and a battery's MW and MVA at most ``device_rating_factor`` times the feeder's
    peak load, a battery's energy at most that over 24 h, efficiencies in (0, 1]. Invalid
    names the field."""
    allowed = RATINGS.get(kind, ())
    for name, v in given.items():
        if v is not None and name not in allowed:
            raise Invalid(f"{name}: a {kind} participant has no {name}"
                          + (f" (its fields: {', '.join(allowed)})" if allowed else ""),
                          f"/{name}")
    if not allowed:
        return {}
    r = {n: given.get(n) for n in allowed}
    for name in REQUIRED[kind]:
        if r[name] is None:
            raise Invalid(f"{name}: required for a {kind} participant", f"/{name}")
    f = b.device_rating_factor
    mw = f * feeder.peak_load_mw
    what = (f"the feeder's peak load is {num(feeder.peak_load_mw)} MW, so at most {num(f)} x "
            "that (DEMPC_DEVICE_RATING_FACTOR);")

    def rating(name: str, low: float, high: float, note: str = what) -> None:
        v = r[name]
        if v is not None:
            within(v, low, high, f"{name}: {note}", f"/{name}")

    if r["s_max_mva"] is not None:
        rating("s_max_mva", 0.0, mw)
        if r["s_max_mva"] <= 0:
            raise Invalid("s_max_mva: an inverter's rating is more than 0 MVA", "/s_max_mva")
    if kind == "generator":
        rating("p_max_mw", 0.0, mw)
        assert r["p_max_mw"] is not None
        if r["p_max_mw"] <= 0:
            raise Invalid("p_max_mw: a generator produces more than 0 MW at most", "/p_max_mw")
        r["p_min_mw"] = 0.0 if r["p_min_mw"] is None else r["p_min_mw"]
        rating("p_min_mw", 0.0, r["p_max_mw"], "at least 0 and at most p_max_mw;")
        r["q_min_mvar"] = 0.0 if r["q_min_mvar"] is None else r["q_min_mvar"]
        r["q_max_mvar"] = 0.0 if r["q_max_mvar"] is None else r["q_max_mvar"]
        rating("q_min_mvar", -mw, 0.0 if r["q_max_mvar"] < 0 else r["q_max_mvar"],
               f"at most q_max_mvar, and {what}")
        rating("q_max_mvar", r["q_min_mvar"], mw, f"at least q_min_mvar, and {what}")
        if r["ramp_mw_per_h"] is not None:
            rating("ramp_mw_per_h", 0.0, math.inf, "more than 0 MW/h;")
            if r["ramp_mw_per_h"] <= 0:
                raise Invalid("ramp_mw_per_h: more than 0 MW/h (leave it out: no limit)",
                              "/ramp_mw_per_h")
        return r
    for name in ("charge_mw", "discharge_mw"):
        rating(name, 0.0, mw)
        if r[name] == 0:
            raise Invalid(f"{name}: more than 0 MW", f"/{name}")
    rating("energy_mwh", 0.0, mw * 24, f"the feeder's peak load is {num(feeder.peak_load_mw)} "
           f"MW, so at most {num(f)} x that over 24 h (DEMPC_DEVICE_RATING_FACTOR);")
    e = r["energy_mwh"]
    assert e is not None
    if e <= 0:
        raise Invalid("energy_mwh: a battery holds more than 0 MWh", "/energy_mwh")
    for name in ("charge_efficiency", "discharge_efficiency"):
        rating(name, 0.0, 1.0, "an efficiency is in (0, 1];")
        if r[name] == 0:
            raise Invalid(f"{name}: in (0, 1], got 0", f"/{name}")
    r["soc_min_mwh"] = 0.0 if r["soc_min_mwh"] is None else r["soc_min_mwh"]
    rating("soc_min_mwh", 0.0, e, "within [0, energy_mwh];")
    r["soc_max_mwh"] = e if r["soc_max_mwh"] is None else r["soc_max_mwh"]
    rating("soc_max_mwh", r["soc_min_mwh"], e, "within [soc_min_mwh, energy_mwh];")
    assert r["soc_max_mwh"] is not None and r["soc_min_mwh"] is not None
    if r["soc_initial_mwh"] is None:
        r["soc_initial_mwh"] = (r["soc_min_mwh"] + r["soc_max_mwh"]) / 2
    rating("soc_initial_mwh", r["soc_min_mwh"], r["soc_max_mwh"],
           "within [soc_min_mwh, soc_max_mwh];")
    return r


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
    within(value, low, high, f"{quantity}: bus {bus} takes at most {num(f)} x {base} "
            f"({setting});", pointer)


def check_wholesale_price(b: Bounds, price_usd_per_mwh: float, pointer: str) -> None:
    within(price_usd_per_mwh, b.wholesale_floor_usd_per_mwh, b.wholesale_cap_usd_per_mwh,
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
        within(x, max(low, -size), min(high, size), f"energy_state_pu_h of bus {bus} "
                "(its limits plus DEMPC_MEASUREMENT_TOLERANCE of their span):",
                f"/buses/{k}/energy_state_pu_h")
    ids = list(net.gens.ids)
    for k, (g, p) in enumerate(gen_p.items()):
        if g not in ids:
            continue
        j = ids.index(g)
        low, high = _widened(float(net.gens.pmin_mw[j]), float(net.gens.pmax_mw[j]), tol, 1.0)
        within(p, max(low, -size), min(high, size), f"p_mw of generator {g!r} (its limits "
                "plus DEMPC_MEASUREMENT_TOLERANCE of their span):", f"/generators/{k}/p_mw")


def check_soc(soc_mwh: float, energy_mwh: float, pointer: str) -> None:
    """A battery's measured state of charge: within [0, its capacity]."""
    within(soc_mwh, 0.0, energy_mwh, "soc_mwh: a battery's state of charge is within [0, "
           "its energy_mwh]:", pointer)


def meter_peak_mw(feeder: Feeder, kind: str, bus: int, p_max_mw: float | None,
                  charge_mw: float | None, discharge_mw: float | None) -> float:
    """The largest power a participant's meter can see, MW: a flexible load's bus's largest
    load or PV rating, a generator's p_max_mw, a battery's larger rating."""
    if kind == "generator":
        return float(p_max_mw or 0.0)
    if kind == "storage":
        return float(max(charge_mw or 0.0, discharge_mw or 0.0))
    pk = feeder.peaks
    return max(pk.load_p_mw.get(bus, 0.0), pk.pv_p_mw.get(bus, 0.0))


def check_reading(b: Bounds, peak_mw: float, minutes: int, kwh: float, operator: bool,
                  what: str, pointer: str) -> None:
    """A meter reading's imported or exported kWh (``what``) over ``minutes``: within
    [0, factor x the meter's largest power (``meter_peak_mw``) x the interval], the factor
    the participant's or (larger) the operator's, as forecasts are bounded."""
    f = b.operator_forecast_factor if operator else b.participant_forecast_factor
    setting = "DEMPC_OPERATOR_FORECAST_FACTOR" if operator else \
        "DEMPC_PARTICIPANT_FORECAST_FACTOR"
    high = f * peak_mw * minutes / 60 * 1000
    within(kwh, 0.0, high, f"{what}: the meter's largest power is {num(peak_mw)} MW, so over "
           f"{minutes} minutes at most {num(f)} x that ({setting});", pointer)
