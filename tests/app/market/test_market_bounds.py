"""The market's bounds (app.market.bounds): numbers no real resource, forecast, price or
measurement can have are refused, naming the field; as plain functions on a real database
session (SQLite and PostgreSQL) and again through HTTP. Before the bounds, each of these was
accepted (201) and broke the runs whose horizon covered it."""

from __future__ import annotations

from datetime import timedelta

import pytest
from market_api import STEP, T0, bid, market_client

from app.auth import Principal
from app.clock import iso
from app.market import bids as bids_svc
from app.market import forecasts as fc_svc
from app.market.bounds import Bounds
from app.market.errors import Invalid
from app.models import Bid, Forecast, Measurement, WholesalePrice


def _pointer(exc: pytest.ExceptionInfo) -> str:
    return exc.value.errors[0]["pointer"]


@pytest.fixture
def market(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url) as m:
        yield m


@pytest.fixture(scope="module")
def shared(tmp_path_factory, module_database_url):
    """One market for the refusals (each stores nothing: they count rows before and after)."""
    with market_client(tmp_path_factory.mktemp("bounds"), database_url=module_database_url,
                       rate_limit_per_minute=0) as m:
        yield m


def _count(m, model) -> int:
    with m.app.state.market.factory() as db:
        return db.query(model).count()


def test_the_bus_peaks_come_from_the_case_and_its_profiles(shared):
    f = shared.app.state.market.feeder
    assert f.peaks.load_p_mw[2] == pytest.approx(0.692441)  # the case's (profiles' max lower)
    assert f.peaks.load_p_mw[6] == pytest.approx(2.396503)  # the profiles' max (case 2.3456)
    assert f.peaks.pv_p_mw == {4: pytest.approx(0.3), 6: pytest.approx(0.3)}
    assert 0 not in f.peaks.load_p_mw  # no load at the substation bus


BAD_BIDS = [  # (field changed, value, pointer): each broke a run before the bounds
    ("b", 1e308, "/b_usd_per_mwh"),
    ("b", -1e17, "/b_usd_per_mwh"),
    ("b", -150.01, "/b_usd_per_mwh"),
    ("b", 2000.01, "/b_usd_per_mwh"),
    ("a", 1e300, "/a_usd_per_mw2h"),
    ("a", 13_000.0, "/a_usd_per_mw2h"),  # b + 2 a p_flex = 35 + 2600 > 2000 at 0.1 MW
    ("c", -1.0, "/c_usd_per_h"),
    ("c", 200.01, "/c_usd_per_h"),  # above cap x p_flex = 200 $/h
    ("p_flex_mw", 1000.0, "/p_flex_mw"),
    ("p_flex_mw", 1.5 * 0.692441 * 1.0001, "/p_flex_mw"),
]


@pytest.mark.parametrize(("field", "value", "pointer"), BAD_BIDS,
                         ids=[f"{f}={v:g}" for f, v, _ in BAD_BIDS])
def test_a_bid_outside_the_offer_bounds_is_refused(shared, field, value, pointer):
    """As a function on the database session, and through HTTP: 422 naming the field,
    nothing stored."""
    market = shared
    before = _count(market, Bid)
    p = market.register(bus=2)
    body = bid(T0) | {{"a": "a_usd_per_mw2h", "b": "b_usd_per_mwh", "c": "c_usd_per_h",
                       "p_flex_mw": "p_flex_mw"}[field]: value}
    mk = market.app.state.market
    who = Principal(0, p["client_id"], "participant", p["id"])
    with mk.factory() as db, pytest.raises(Invalid) as exc:
        bids_svc.submit(db, mk.feeder, who, [bids_svc.BidIn(
            T0, body["a_usd_per_mw2h"], body["b_usd_per_mwh"], body["c_usd_per_h"],
            body["p_flex_mw"])], mk.clock.now(), 60.0, [""], Bounds.of(mk.settings))
    assert _pointer(exc) == pointer
    r = market.client.post("/v1/bids", json={"bids": [bid(T0 + STEP), body]},
                           headers=market.login(p))
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["pointer"] == "/bids/1" + pointer
    assert _count(market, Bid) == before  # the batch is all-or-nothing


def test_a_bid_on_the_bounds_is_accepted_and_clears(market):
    """The floor at 0 MW, the cap at p_flex, p_flex at 1.5 x the bus's largest load, c at
    cap x p_flex: accepted, and the run succeeds."""
    p_flex = 1.5 * 0.692441
    a = (2000.0 + 150.0) / (2 * p_flex)
    p = market.register(bus=2)
    r = market.client.post("/v1/bids", json=bid(T0, a=a, b=-150.0, c=2000.0 * p_flex,
                                                 p_flex_mw=p_flex), headers=market.login(p))
    assert r.status_code == 201, r.text
    run = market.clear()
    assert run["status"] == "succeeded" and run["price_source"] == "aladin", run


def test_a_steep_curve_with_a_tiny_p_flex_is_bounded_over_1_kw(market):
    """p_flex 1e-300 MW does not let a reach 1e300: the marginal price is bounded over at
    least 1 kW, so a <= (cap - b) / 2 kW."""
    p = market.register(bus=2)
    h = market.login(p)
    r = market.client.post("/v1/bids", json=bid(T0, a=1e300, b=0.0, p_flex_mw=1e-300),
                           headers=h)
    assert r.status_code == 422 and r.json()["errors"][0]["pointer"] == "/a_usd_per_mw2h"
    r = market.client.post("/v1/bids", json=bid(T0, a=1e6, b=0.0, c=0.0, p_flex_mw=1e-300),
                           headers=h)
    assert r.status_code == 201, r.text


def test_bids_forecasts_and_prices_at_most_the_window_ahead(market):
    """DEMPC_MAX_DAYS_AHEAD (7): an interval a week and 5 minutes ahead is refused."""
    far = T0 + timedelta(days=7, minutes=5)
    p = market.register(bus=2)
    op = market.operator()
    for path, body, h in (
            ("/v1/bids", bid(far), market.login(p)),
            ("/v1/forecasts", {"interval_start": iso(far), "bus": 2, "load_p_mw": 0.4}, op),
            ("/v1/prices/wholesale", {"interval_start": iso(far), "price_usd_per_mwh": 40.0},
             op)):
        r = market.client.post(path, json=body, headers=h)
        assert r.status_code == 422, (path, r.text)
        assert r.json()["errors"][0]["pointer"] == "/interval_start"
        assert "DEMPC_MAX_DAYS_AHEAD" in r.json()["errors"][0]["detail"]
    r = market.client.post("/v1/bids", json=bid(T0 + timedelta(days=6)), headers=market.login(p))
    assert r.status_code == 201, r.text


BAD_FORECASTS = [  # (who, quantity, value)
    ("participant", "load_p_mw", 1000.0),  # 1,000 MW on a 10 MW feeder
    ("participant", "load_p_mw", 3 * 0.692441 * 1.001),
    ("participant", "load_q_mvar", -3 * 0.692441 * 1.001),
    ("operator", "load_p_mw", 1e300),
    ("operator", "load_p_mw", 10 * 0.692441 * 1.001),
    ("operator", "load_q_mvar", 1e300),
    ("operator", "pv_p_mw", 1e300),
]


@pytest.mark.parametrize(("who", "quantity", "value"), BAD_FORECASTS,
                         ids=[f"{w}-{q}={v:g}" for w, q, v in BAD_FORECASTS])
def test_a_forecast_outside_the_physical_range_is_refused(shared, who, quantity, value):
    market = shared
    before = _count(market, Forecast)
    bus = 6 if quantity == "pv_p_mw" else 2
    p = market.register(bus=bus)
    h = market.login(p) if who == "participant" else market.operator()
    body = {"interval_start": iso(T0), "bus": bus, quantity: value}
    mk = market.app.state.market
    principal = (Principal(0, p["client_id"], "participant", p["id"]) if who == "participant"
                 else Principal(0, "operator", "operator", None))
    with mk.factory() as db, pytest.raises(Invalid) as exc:
        fc_svc.post_forecasts(db, mk.feeder, principal, [fc_svc.ForecastIn(T0, bus, **{
            quantity: value})], mk.clock.now(), [""], Bounds.of(mk.settings))
    assert _pointer(exc) == "/" + quantity
    r = market.client.post("/v1/forecasts", json=body, headers=h)
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["pointer"] == "/" + quantity
    assert _count(market, Forecast) == before


@pytest.mark.parametrize("price", [1e300, -1e300, 10_000.01, -1000.01])
def test_a_wholesale_price_outside_the_sanity_range_is_refused(shared, price):
    market = shared
    before = _count(market, WholesalePrice)
    r = market.client.post("/v1/prices/wholesale", headers=market.operator(), json={
        "prices": [{"interval_start": iso(T0), "price_usd_per_mwh": 40.0},
                   {"interval_start": iso(T0 + STEP), "price_usd_per_mwh": price}]})
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["pointer"] == "/prices/1/price_usd_per_mwh"
    assert _count(market, WholesalePrice) == before
    for ok in (10_000.0, -1000.0):  # shortage pricing and negative prices are real
        r = market.client.post("/v1/prices/wholesale", headers=market.operator(), json={
            "interval_start": iso(T0), "price_usd_per_mwh": ok})
        assert r.status_code == 201, r.text


def _measurement(t, x=0.0001, p=4.0, bus=None, gen=None):
    return {"interval_start": iso(t),
            "buses": [{"bus": b, "energy_state_pu_h": x if bus in (None, b) else 0.0001}
                      for b in range(13)],
            "generators": [{"generator": "SUB", "p_mw": p if gen in (None, "SUB") else 4.0}]}


@pytest.mark.parametrize(("body", "pointer"), [
    (_measurement(T0 - 2 * STEP, x=1e300), "/buses/0/energy_state_pu_h"),
    # Bus 1 stores within [0, 0.0002] p.u.h: 10 % of that span beyond it is refused.
    (_measurement(T0 - 2 * STEP, x=0.0002 * 1.11, bus=1), "/buses/1/energy_state_pu_h"),
    (_measurement(T0 - 2 * STEP, x=-0.0002 * 0.11, bus=1), "/buses/1/energy_state_pu_h"),
    (_measurement(T0 - 2 * STEP, p=1e300), "/generators/0/p_mw"),
    (_measurement(T0 - 2 * STEP, p=10 + 1.31), "/generators/0/p_mw"),  # pmax + 10 % of 13
    (_measurement(T0 - timedelta(days=1, minutes=10)), "/interval_start"),
], ids=["energy-1e300", "energy-above", "energy-below", "p-1e300", "p-above", "two-days-old"])
def test_a_measurement_outside_its_limits_or_a_day_old_is_refused(shared, body, pointer):
    market = shared
    before = _count(market, Measurement)
    r = market.client.post("/v1/measurements", json=body, headers=market.operator())
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["pointer"] == pointer
    assert _count(market, Measurement) == before
    ok = _measurement(T0 - 2 * STEP, x=0.0002 * 1.09, p=-3 - 1.29, bus=1)  # within tolerance
    r = market.client.post("/v1/measurements", json=ok, headers=market.operator())
    assert r.status_code == 201, r.text


def test_the_operators_price_moving_inputs_are_audited(market):
    op = market.operator()
    assert market.client.post("/v1/forecasts", headers=op, json={
        "interval_start": iso(T0), "bus": 2, "load_p_mw": 0.5}).status_code == 201
    assert market.client.post("/v1/prices/wholesale", headers=op, json={"prices": [
        {"interval_start": iso(T0), "price_usd_per_mwh": 40.0},
        {"interval_start": iso(T0 + STEP), "price_usd_per_mwh": 45.0}]}).status_code == 201
    assert market.client.post("/v1/measurements", headers=op,
                              json=_measurement(T0 - 2 * STEP)).status_code == 201
    audit = market.client.get("/v1/audit", headers=op).json()["items"]
    by = {a["action"]: a for a in audit}
    assert set(by) == {"forecasts.post", "prices.post", "measurement.post"}
    assert all(a["actor"] == "operator" for a in audit)
    assert by["prices.post"]["detail"]["prices_usd_per_mwh"] == [40.0, 45.0]
    assert by["prices.post"]["detail"]["first_interval"] == iso(T0)
    assert by["forecasts.post"]["detail"]["buses"] == [2]
    assert by["measurement.post"]["detail"] == {"interval_start": iso(T0 - 2 * STEP)}


def test_the_openapi_document_shows_this_deployments_bounds(tmp_path):
    """Static bounds as minimum / maximum (the settings'), the per-bus rule in the text."""
    with market_client(tmp_path, offer_cap_usd_per_mwh=1000.0) as m:
        doc = m.client.get("/openapi.json").json()["components"]["schemas"]
    b = doc["BidIn"]["properties"]

    def number(field: dict) -> dict:  # a nullable field's bounds are on its number
        return next((x for x in field.get("anyOf", []) if x.get("type") == "number"), field)

    bb = number(b["b_usd_per_mwh"])
    assert (bb["minimum"], bb["maximum"]) == (-150.0, 1000.0)
    assert number(b["p_flex_mw"])["maximum"] == pytest.approx(1.5 * 2.396503)  # bus 6
    step = doc["BidStep"]["properties"]["usd_per_mwh"]
    assert (step["minimum"], step["maximum"]) == (-150.0, 1000.0)
    assert "DEMPC_P_FLEX_FACTOR" in b["p_flex_mw"]["description"]
    assert "DEMPC_MAX_DAYS_AHEAD" in b["interval_start"]["description"]
    w = doc["WholesalePriceIn"]["properties"]["price_usd_per_mwh"]
    assert (w["minimum"], w["maximum"]) == (-1000.0, 10000.0)
    q = doc["ForecastIn"]["properties"]["load_q_mvar"]
    num = next(s for s in q["anyOf"] if s.get("type") == "number")
    assert num["minimum"] == -num["maximum"] == pytest.approx(-10 * 2.396503)
