"""The market's bounds in the OpenAPI document: ``minimum``/``maximum`` where a bound is the
same for every bus (the deployment's settings), the rule in the field's description where it
depends on the bus. ``app.market.bounds`` is what enforces them; this only documents them."""

from __future__ import annotations

from typing import Any

from app.feeder import Feeder
from app.market.bounds import MIN_CURVE_MW, Bounds


def _field(doc: dict[str, Any], schema: str, name: str, note: str,
           minimum: float | None = None, maximum: float | None = None) -> None:
    props = doc.get("components", {}).get("schemas", {}).get(schema, {}).get("properties", {})
    field = props.get(name)
    if field is None:
        return
    # A nullable field is anyOf [number, null]: the bound goes on the number.
    target = next((s for s in field.get("anyOf", []) if s.get("type") == "number"), field)
    if minimum is not None:
        target["minimum"] = minimum
    if maximum is not None:
        target["maximum"] = maximum
    field["description"] = (field.get("description", "") + ". " + note).lstrip(". ")


def document_bounds(doc: dict[str, Any], b: Bounds, feeder: Feeder) -> None:
    floor, cap = b.offer_floor_usd_per_mwh, b.offer_cap_usd_per_mwh
    pk = feeder.peaks
    top_load = max(pk.load_p_mw.values(), default=0.0)
    top_q = max([*pk.load_q_mvar.values(), top_load], default=0.0)
    top_pv = max(pk.pv_p_mw.values(), default=0.0)
    days = f"{b.max_ahead.total_seconds() / 86400:g}"
    _field(doc, "BidIn", "b_usd_per_mwh", f"Within the offer floor and cap [{floor:g}, {cap:g}] "
           "(DEMPC_OFFER_FLOOR_USD_PER_MWH, DEMPC_OFFER_CAP_USD_PER_MWH); a battery's wear "
           "within [0, the cap]", floor, cap)
    _field(doc, "BidIn", "a_usd_per_mw2h", f"The marginal price b + 2 a P stays at most the cap "
           f"for P up to max(p_flex_mw, {MIN_CURVE_MW * 1000:g} kW)", 0.0, b.a_max_usd_per_mw2h)
    _field(doc, "BidIn", "c_usd_per_h", f"Within [0, {cap:g} x p_flex_mw] (the offer cap "
           "times the offered MW; a generator's: times its p_max_mw)", 0.0)
    _field(doc, "BidIn", "p_flex_mw", f"At most {b.p_flex_factor:g} x the largest load of the "
           "participant's bus in the feeder's data (DEMPC_P_FLEX_FACTOR; GET /v1/feeder lists "
           "the buses)", 0.0, b.p_flex_factor * top_load)
    _field(doc, "BidIn", "interval_start", f"At most {days} days ahead (DEMPC_MAX_DAYS_AHEAD)")
    _field(doc, "BidIn", "segments", f"The steps' MW together at most {b.p_flex_factor:g} x the "
           "largest load of the participant's bus (DEMPC_P_FLEX_FACTOR); a generator's within "
           "its p_min_mw and p_max_mw")
    _field(doc, "BidStep", "usd_per_mwh", f"Within the offer floor and cap [{floor:g}, {cap:g}] "
           "(DEMPC_OFFER_FLOOR_USD_PER_MWH, DEMPC_OFFER_CAP_USD_PER_MWH)", floor, cap)
    device = b.device_rating_factor * feeder.peak_load_mw
    _field(doc, "BidStep", "mw", f"More than 0; a flexible load's steps together at most "
           f"{b.p_flex_factor:g} x the largest load of its bus, a generator's at most its "
           "p_max_mw", None, max(b.p_flex_factor * top_load, device))
    _field(doc, "BidIn", "p_max_mw", "Within the generator's p_min_mw and p_max_mw", 0.0,
           device)
    _field(doc, "BidIn", "soc_target_mwh", "Within the battery's soc_min_mwh and soc_max_mwh",
           0.0, device * 24)
    rating = (f"At most {b.device_rating_factor:g} x the feeder's peak load "
              f"({feeder.peak_load_mw:g} MW; DEMPC_DEVICE_RATING_FACTOR)")
    for name in ("p_max_mw", "p_min_mw", "s_max_mva", "charge_mw", "discharge_mw"):
        _field(doc, "ParticipantIn", name, rating, 0.0, device)
    for name in ("q_min_mvar", "q_max_mvar"):
        _field(doc, "ParticipantIn", name, rating.replace("At most", "Within +-"), -device,
               device)
    _field(doc, "ParticipantIn", "ramp_mw_per_h", "More than 0", 0.0)
    for name in ("energy_mwh", "soc_min_mwh", "soc_max_mwh", "soc_initial_mwh"):
        _field(doc, "ParticipantIn", name, rating + " over 24 h", 0.0, device * 24)
    for name in ("charge_efficiency", "discharge_efficiency"):
        _field(doc, "ParticipantIn", name, "In (0, 1]", 0.0, 1.0)
    _field(doc, "StorageStateIn", "soc_mwh", "Within [0, the battery's energy_mwh]", 0.0,
           device * 24)
    fo, fp = b.operator_forecast_factor, b.participant_forecast_factor
    per_bus = (f"(a participant: {fp:g} x, DEMPC_PARTICIPANT_FORECAST_FACTOR; the operator: "
               f"{fo:g} x, DEMPC_OPERATOR_FORECAST_FACTOR)")
    _field(doc, "ForecastIn", "load_p_mw", f"Within [0, factor x the bus's largest load] "
           f"{per_bus}", 0.0, fo * top_load)
    _field(doc, "ForecastIn", "load_q_mvar", "Within +- factor x the larger of the bus's "
           f"largest |Q| and P {per_bus}", -fo * top_q, fo * top_q)
    _field(doc, "ForecastIn", "pv_p_mw", f"Within [0, factor x the bus's PV rating] {per_bus}",
           0.0, fo * top_pv)
    _field(doc, "ForecastIn", "interval_start", f"At most {days} days ahead")
    _field(doc, "WholesalePriceIn", "price_usd_per_mwh",
           f"Within [{b.wholesale_floor_usd_per_mwh:g}, {b.wholesale_cap_usd_per_mwh:g}] "
           "(DEMPC_WHOLESALE_FLOOR_USD_PER_MWH, DEMPC_WHOLESALE_CAP_USD_PER_MWH)",
           b.wholesale_floor_usd_per_mwh, b.wholesale_cap_usd_per_mwh)
    _field(doc, "WholesalePriceIn", "interval_start", f"At most {days} days ahead")
    tol = f"{b.measurement_tolerance:g}"
    _field(doc, "BusStateIn", "energy_state_pu_h", "Within the bus's energy-state limits, "
           f"widened by {tol} of their span (DEMPC_MEASUREMENT_TOLERANCE)")
    _field(doc, "GeneratorStateIn", "p_mw", f"Within the generator's P limits, widened by {tol} "
           "of their span (DEMPC_MEASUREMENT_TOLERANCE)")
    _field(doc, "MeasurementIn", "interval_start", "An interval that has ended, within the "
           "last day")
