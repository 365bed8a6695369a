"""A property of the market's bounds (Hypothesis): random finite floats across the whole
range of every numeric field of a bid, a forecast, a wholesale price and a measurement,
posted through HTTP. Every answer is 201 or 422 (never a 5xx), and every accepted set of
inputs gives a run that ends (succeeded, or failed with its fallback chain recorded), in
bounded time. Before the bounds, ``b_usd_per_mwh: 1e308`` was accepted and broke both
solvers, and ``-1e17`` ran ALADIN to its iteration limit."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from market_api import STEP, MarketClient, market_client

from app.clock import floor_grid, iso

RUN_WALL_LIMIT_S = 120.0  # a run that takes longer has hung (lebanon13 solves in ~1 s)


def number(low: float, high: float) -> st.SearchStrategy[float]:
    """Any finite float (most refused), a plausible one (mostly accepted; drawn most
    often), or an edge."""
    plausible = st.floats(low, high, allow_nan=False)
    return st.one_of(st.floats(allow_nan=False, allow_infinity=False), plausible, plausible,
                     plausible, plausible,
                     st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 1e-300, 1e300, -1e300,
                                      1.7976931348623157e308, low, high]))


@pytest.fixture(scope="module")
def market(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    with market_client(tmp_path_factory.mktemp("property"), rate_limit_per_minute=0) as m:
        p = m.register(bus=6)  # a load bus with PV
        yield {"m": m, "op": m.operator(), "p": m.login(p), "k": 0}


def _post(m: MarketClient, path: str, body: dict[str, Any], headers: dict[str, str]) -> bool:
    r = m.client.post(path, json=body, headers=headers)
    assert r.status_code in (201, 422), (path, body, r.status_code, r.text)
    if r.status_code == 422:
        assert r.json()["errors"][0]["pointer"], r.text  # names the field
    return r.status_code == 201


@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(bid=st.one_of(  # a whole plausible bid half the time, else any number per field
           st.tuples(st.floats(0, 400), st.floats(-150, 1500), st.floats(0, 50),
                     st.floats(0, 3.5)),
           st.tuples(number(0, 400), number(-200, 2500), number(0, 100), number(0, 4))),
       load_p=number(0, 30), load_q=number(-20, 20), pv=number(0, 4), price=number(-1500, 12000),
       x=number(-0.001, 0.001), pg=number(-5, 12))
@example(bid=(40.0, 35.0, 0.0, 0.2), load_p=2.0, load_q=1.0, pv=0.2, price=60.0, x=0.0001,
         pg=4.0)  # all accepted
@example(bid=(1e300, -1e17, -1.0, 1000.0), load_p=1e300, load_q=-1e300, pv=1e300,
         price=1e300, x=1e300, pg=1e300)  # all refused
def test_any_finite_numbers_are_201_or_422_and_every_run_ends(
        market: dict[str, Any], bid: tuple[float, float, float, float], load_p: float,
        load_q: float, pv: float, price: float, x: float, pg: float) -> None:
    a, b, c, p_flex = bid
    m: MarketClient = market["m"]
    op, part = market["op"], market["p"]
    clock = m.clock
    t = floor_grid(clock.now() + STEP)  # the next open interval (the clock is 90 s before it)
    accepted = [
        _post(m, "/v1/bids", {"interval_start": iso(t), "a_usd_per_mw2h": a,
                              "b_usd_per_mwh": b, "c_usd_per_h": c, "p_flex_mw": p_flex}, part),
        _post(m, "/v1/forecasts", {"interval_start": iso(t), "bus": 6, "load_p_mw": load_p,
                                   "load_q_mvar": load_q, "pv_p_mw": pv}, op),
        _post(m, "/v1/prices/wholesale", {"interval_start": iso(t),
                                          "price_usd_per_mwh": price}, op),
        _post(m, "/v1/measurements", {
            "interval_start": iso(t - 2 * STEP),
            "buses": [{"bus": k, "energy_state_pu_h": x if k == 6 else 0.0}
                      for k in range(13)],
            "generators": [{"generator": "SUB", "p_mw": pg}]}, op),
    ]
    _run_ends(m, op, t)
    market["k"] += 1
    market.setdefault("accepted", []).append(accepted)
    clock.advance(STEP)


def test_the_property_ran_on_accepted_and_refused_inputs(market: dict[str, Any]) -> None:
    """The draws above were neither all refused nor all accepted: each kind of input (bid,
    forecast, price, measurement) was accepted into runs and refused. (The draws depend on
    where the test file lies, so the counts differ between checkouts: the bounds are loose.
    The two explicit examples, all accepted and all refused, are always among them.)"""
    seen = market.get("accepted", [])
    assert len(seen) >= 20
    for kind in range(4):
        took = sum(x[kind] for x in seen)
        print(f"input {kind}: {took} of {len(seen)} accepted")
        assert 3 <= took <= len(seen) - 1, (kind, took, len(seen))


def _run_ends(m: MarketClient, op: dict[str, str], t: Any) -> dict[str, Any]:
    """Clear interval t: the run ends in bounded time, the chain it took recorded, with
    prices a market can publish (finite, within a wide sanity range) or failed with its
    reason and no prices."""
    r = m.client.post("/v1/runs", json={"interval_start": iso(t)}, headers=op)
    assert r.status_code == 202, r.text
    start = time.monotonic()
    run = m.wait(r.json()["id"], timeout_s=RUN_WALL_LIMIT_S)
    assert time.monotonic() - start < RUN_WALL_LIMIT_S
    assert run["status"] in ("succeeded", "failed") and run["attempts"], run
    if run["status"] == "failed":
        assert run["price_source"] == "none" and run["failure_reason"]
    else:
        prices = m.client.get("/v1/prices", headers=op, params={
            "run_id": run["id"]}).json()["items"]
        assert prices and all(abs(x["lmp_usd_per_mwh"]) < 1e6 for x in prices), run
    return run


def _steps(draw_mw: list[float], draw_price: list[float], ordered: bool) -> list[dict]:
    prices = sorted(draw_price) if ordered else draw_price
    return [{"mw": w, "usd_per_mwh": p} for w, p in zip(draw_mw, prices, strict=False)]


@settings(max_examples=15, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(mw=st.lists(number(0, 0.4), min_size=0, max_size=12),
       price=st.lists(number(-150, 2000), min_size=0, max_size=12), ordered=st.booleans())
@example(mw=[0.05, 0.1], price=[30.0, 80.0], ordered=True)  # accepted
@example(mw=[0.05, -0.1], price=[80.0, 30.0], ordered=False)  # refused
def test_any_step_bid_is_201_or_422_and_its_run_ends(market: dict[str, Any], mw: list[float],
                                                      price: list[float], ordered: bool
                                                      ) -> None:
    """Random steps (any count, any finite MW and price, in order or not) through HTTP: 201
    or 422 naming the field, and the run of the interval ends with finite prices or failed
    with its chain recorded."""
    m: MarketClient = market["m"]
    op, part = market["op"], market["p"]
    t = floor_grid(m.clock.now() + STEP)
    ok = _post(m, "/v1/bids", {"interval_start": iso(t), "segments": _steps(mw, price, ordered)},
               part)
    _run_ends(m, op, t)
    market.setdefault("steps_accepted", []).append(ok)
    m.clock.advance(STEP)


def test_the_step_property_ran_on_accepted_and_refused_steps(market: dict[str, Any]) -> None:
    seen = market.get("steps_accepted", [])
    assert len(seen) >= 10
    assert 1 <= sum(seen) <= len(seen) - 1, seen


@pytest.fixture(scope="module")
def devices(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A market with a flexible load, a generator (bus 4) and a battery (bus 9)."""
    with market_client(tmp_path_factory.mktemp("devices"), rate_limit_per_minute=0) as m:
        op = m.operator()
        load = m.register(bus=6)
        made = {}
        for body in ({"name": "g", "bus": 4, "kind": "generator", "p_min_mw": 0.02,
                      "p_max_mw": 0.3, "q_min_mvar": -0.1, "q_max_mvar": 0.1},
                     {"name": "b", "bus": 9, "kind": "storage", "energy_mwh": 0.5,
                      "charge_mw": 0.25, "discharge_mw": 0.25, "charge_efficiency": 0.9,
                      "discharge_efficiency": 0.9}):
            r = m.client.post("/v1/participants", json=body, headers=op)
            assert r.status_code == 201, r.text
            made[body["kind"]] = r.json()
        assert _post(m, "/v1/bids", {"standing": True, "a_usd_per_mw2h": 40.0,
                                     "b_usd_per_mwh": 35.0, "c_usd_per_h": 0.0,
                                     "p_flex_mw": 0.1}, m.login(load))
        yield {"m": m, "op": op, "g": m.login(made["generator"]),
               "b": m.login(made["storage"]), "b_id": made["storage"]["id"]}


@settings(max_examples=15, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(offer=st.one_of(
           st.tuples(number(0, 400), number(-200, 2500), number(0, 100), number(0, 0.4)),
           st.lists(st.tuples(number(0, 0.2), number(-150, 2000)), min_size=1, max_size=4)),
       wear=number(-5, 2500), target=st.one_of(st.none(), number(0, 0.6)),
       soc=number(-0.1, 0.7))
@example(offer=(20.0, 40.0, 0.0, 0.25), wear=2.0, target=0.2, soc=0.3)  # accepted
@example(offer=[(0.1, 50.0), (0.1, 40.0)], wear=-1.0, target=0.55, soc=0.6)  # refused
def test_any_generator_offer_and_battery_bid_are_201_or_422_and_the_run_ends(
        devices: dict[str, Any], offer: Any, wear: float, target: float | None,
        soc: float) -> None:
    """A generator's quadratic offer with a derate, or its steps; a battery's wear and
    target; a measured state of charge: 201 or 422 naming the field, and the run ends with
    finite prices or failed with its chain recorded."""
    m: MarketClient = devices["m"]
    op = devices["op"]
    t = floor_grid(m.clock.now() + STEP)
    if isinstance(offer, tuple):
        a, b, c, p_max = offer
        body: dict[str, Any] = {"a_usd_per_mw2h": a, "b_usd_per_mwh": b, "c_usd_per_h": c,
                                "p_max_mw": p_max}
    else:
        body = {"segments": [{"mw": w, "usd_per_mwh": p} for w, p in offer]}
    took = (_post(m, "/v1/bids", {"interval_start": iso(t)} | body, devices["g"]),
            _post(m, "/v1/bids", {"interval_start": iso(t), "b_usd_per_mwh": wear} | (
                {} if target is None else {"soc_target_mwh": target}), devices["b"]),
            _post(m, "/v1/measurements", {
        "interval_start": iso(t - 2 * STEP),
        "buses": [{"bus": k, "energy_state_pu_h": 0.0} for k in range(13)],
        "generators": [{"generator": "SUB", "p_mw": 4.0}],
        "storage": [{"participant_id": devices["b_id"], "soc_mwh": soc}]}, op))
    devices.setdefault("took", []).append(took)
    run = _run_ends(m, op, t)
    devices.setdefault("succeeded", []).append(run["status"] == "succeeded")
    m.clock.advance(STEP)


def test_the_device_property_ran_runs_that_succeeded(devices: dict[str, Any]) -> None:
    """Every accepted device input is solvable (the bounds leave nothing a solve cannot
    take): every run of the property above succeeded."""
    seen = devices.get("succeeded", [])
    assert len(seen) >= 10 and all(seen), seen
    for kind in range(3):  # each of the offer, the bid, the measurement taken and refused
        took = [x[kind] for x in devices["took"]]
        assert any(took) and not all(took), (kind, took)
