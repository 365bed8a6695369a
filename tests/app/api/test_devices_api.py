"""Generators and batteries through HTTP: registered by the operator with their ratings,
bidding in their kind's form, cleared with the flexible loads in one run, each a best
response to its bus's price, shown per kind in GET /v1/dispatch, settled as paid for what it
sold and paying for what it bought, a battery's state of charge measured (POST
/v1/measurements) or carried through the binding plans."""

from __future__ import annotations

import time
from decimal import Decimal

import pytest
from market_api import STEP, T0, bid, market_client

from app.clock import iso

BATTERY = {"name": "battery", "bus": 9, "kind": "storage", "energy_mwh": 0.5,
           "soc_min_mwh": 0.05, "charge_mw": 0.25, "discharge_mw": 0.25,
           "charge_efficiency": 0.95, "discharge_efficiency": 0.95, "soc_initial_mwh": 0.3}
GENERATOR = {"name": "chp", "bus": 4, "kind": "generator", "p_min_mw": 0.02,
             "p_max_mw": 0.3, "q_min_mvar": -0.1, "q_max_mvar": 0.1}
STEPPED = {"name": "diesel", "bus": 7, "kind": "generator", "p_max_mw": 0.2}


def _register(m, body):
    r = m.client.post("/v1/participants", json=body, headers=m.operator())
    assert r.status_code == 201, r.text
    return r.json()


def _post(m, p, body):
    r = m.client.post("/v1/bids", json=body, headers=m.login(p))
    assert r.status_code == 201, r.text
    return r.json()["bids"][0]


def _binding_row(m, run_id: int, kind: str) -> dict:
    """The run's binding dispatch row of its one participant of ``kind``."""
    (d,) = m.client.get("/v1/dispatch", params={"run_id": run_id, "binding": "true"},
                        headers=m.operator()).json()["items"]
    (row,) = [r for r in d["participants"] if r["kind"] == kind]
    return row


def _a_battery_cleared(m) -> tuple[dict, dict, dict, dict]:
    """A flexible load at bus 6 and the battery, standing bids, T0 cleared: the load, the
    battery, the run and the battery's binding row."""
    load, bat = m.register(bus=6), _register(m, BATTERY)
    _post(m, load, bid(None))
    _post(m, bat, {"standing": True, "b_usd_per_mwh": 1.0})
    run = m.clear()
    assert run["status"] == "succeeded", run["failure_reason"]
    return load, bat, run, _binding_row(m, run["id"], "storage")


def test_a_market_of_every_kind_clears_each_as_a_best_response(tmp_path):
    """A flexible load at bus 6, a generator at bus 4 with a quadratic offer (about 72
    $/MWh at bus 4 at 11:00 EDT: 2 a P + b = LMP inside its limits), a generator at bus 7
    selling two steps (40 $ taken, 150 $ not) and a battery at bus 9 bidding its wear. One
    centralized run clears them all."""
    with market_client(tmp_path, method="centralized") as m:
        load = m.register(bus=6)
        gen, stepped, bat = (_register(m, b) for b in (GENERATOR, STEPPED, BATTERY))
        assert gen["kind"] == "generator" and gen["p_max_mw"] == 0.3
        assert gen["ramp_mw_per_h"] is None and bat["soc_max_mwh"] == 0.5
        _post(m, load, bid(T0))
        g = _post(m, gen, {"interval_start": iso(T0), "a_usd_per_mw2h": 100.0,
                           "b_usd_per_mwh": 50.0, "c_usd_per_h": 0.5})
        assert g["p_flex_mw"] is None and g["p_max_mw"] is None
        steps = [{"mw": 0.05, "usd_per_mwh": 40.0}, {"mw": 0.1, "usd_per_mwh": 150.0}]
        _post(m, stepped, {"interval_start": iso(T0), "segments": steps})
        b = _post(m, bat, {"standing": True, "b_usd_per_mwh": 2.0})
        assert b["b_usd_per_mwh"] == 2.0 and b["a_usd_per_mw2h"] is None
        run = m.clear()
        assert run["status"] == "succeeded", run["failure_reason"]
        op = m.operator()
        window = {"start": iso(T0), "end": iso(T0 + STEP), "run_id": run["id"]}
        lmp = {p["bus"]: p["lmp_usd_per_mwh"] for p in m.client.get(
            "/v1/prices", params=window, headers=op).json()["items"]}
        (d,) = m.client.get("/v1/dispatch", params=window, headers=op).json()["items"]
        rows = {r["participant_id"]: r for r in d["participants"]}
        assert [r["kind"] for r in d["participants"]] == [
            "flexible_load", "generator", "generator", "storage"]
        # Only the flexible load has virtual generation; the case's generator list is the
        # case's alone.
        assert [v["participant_id"] for v in d["virtual_generation"]] == [load["id"]]
        assert [x["generator"] for x in d["generators"]] == ["SUB"]
        g_row = rows[gen["id"]]
        assert g_row["virtual_generation_mw"] is None and g_row["offered_mw"] == 0.3
        p = g_row["p_mw"]
        assert 0.02 + 1e-3 < p < 0.3 - 1e-3, g_row  # between its limits
        assert 2 * 100.0 * p + 50.0 == pytest.approx(lmp[4], abs=1e-3)
        s_row = rows[stepped["id"]]
        assert lmp[7] > 40.5 and lmp[7] < 149.5
        assert s_row["p_mw"] == pytest.approx(0.05, abs=1e-5)  # the 40 $ step, not the 150
        st = rows[bat["id"]]
        assert st["charge_mw"] * st["discharge_mw"] < 1e-8
        assert st["p_mw"] == pytest.approx(st["discharge_mw"] - st["charge_mw"])
        soc = 0.3 + (0.95 * st["charge_mw"] - st["discharge_mw"] / 0.95) * 5 / 60
        assert st["soc_mwh"] == pytest.approx(soc, abs=1e-7)
        # A participant sees its own row only.
        mine = m.client.get("/v1/dispatch", params=window, headers=m.login(gen)).json()
        assert [r["participant_id"] for r in mine["items"][0]["participants"]] == [gen["id"]]
        # Settlement: paid LMP x P_out, paying LMP x P_in, by hand.
        statement = m.client.get("/v1/settlements", params={"day": "2026-07-15"},
                                 headers=op).json()
        by = {r["participant_id"]: r for r in statement["participants"]}
        (gi,) = by[gen["id"]]["intervals"]
        assert by[gen["id"]]["kind"] == "generator" and gi["virtual_generation_mw"] == 0.0
        assert gi["p_out_mw"] == pytest.approx(p) and gi["p_in_mw"] == 0.0
        assert float(gi["payment_usd"]) == pytest.approx(lmp[4] * p / 12, abs=1e-9)
        assert float(gi["cost_usd"]) == pytest.approx((100 * p * p + 50 * p + 0.5) / 12,
                                                      abs=1e-9)
        (si,) = by[stepped["id"]]["intervals"]
        assert float(si["cost_usd"]) == pytest.approx(0.05 * 40.0 / 12, abs=1e-7)
        (bi,) = by[bat["id"]]["intervals"]
        assert (bi["p_out_mw"], bi["p_in_mw"]) == pytest.approx(
            (st["discharge_mw"], st["charge_mw"]))
        assert Decimal(bi["payment_usd"]) == pytest.approx(
            Decimal(repr(lmp[9])) * Decimal(repr(st["p_mw"])) / 12, abs=Decimal("1e-9"))
        assert float(bi["cost_usd"]) == pytest.approx(2.0 * st["discharge_mw"] / 12, abs=1e-9)
        csv = m.client.get("/v1/settlements", params={"day": "2026-07-15", "format": "csv"},
                           headers=op).text
        assert "p_out_mw,p_in_mw" in csv.splitlines()[0]


def test_a_batterys_state_is_measured_or_carried_through_the_plans(tmp_path):
    """With no measurement the next run starts the battery where the last binding plan left
    it; a posted measurement of its state of charge replaces that; a measurement naming a
    participant that is no battery, or a state outside [0, energy_mwh], is 422."""
    with market_client(tmp_path, method="centralized") as m:
        load, bat, run1, row = _a_battery_cleared(m)
        op = m.operator()
        m.clock.advance(STEP)
        run2 = m.clear()
        assert run2["status"] == "succeeded", run2["failure_reason"]
        inputs = m.client.get(f"/v1/runs/{run2['id']}/inputs", headers=op).json()["inputs"]
        assert inputs["state"]["storage"][str(bat["id"])] == {
            "soc_mwh": pytest.approx(row["soc_mwh"]), "source": "previous_plan"}
        # A measurement at the end of T0 + 5 min (posted once it has ended): the battery at
        # 0.12 MWh. The next run (of T0 + 15 min: no run cleared T0 + 10 min) starts there.
        m.clock.advance(2 * STEP)
        state = {"interval_start": iso(T0 + STEP),
                 "buses": [{"bus": b, "energy_state_pu_h": 0.0} for b in range(13)],
                 "generators": [{"generator": "SUB", "p_mw": 4.0}]}
        for bad, pointer in (([{"participant_id": load["id"], "soc_mwh": 0.1}],
                              "/storage/0/participant_id"),
                             ([{"participant_id": bat["id"], "soc_mwh": 0.6}],
                              "/storage/0/soc_mwh")):
            r = m.client.post("/v1/measurements", json=state | {"storage": bad}, headers=op)
            assert r.status_code == 422, r.text
            assert r.json()["errors"][0]["pointer"] == pointer, r.json()
        r = m.client.post("/v1/measurements", json=state | {"storage": [
            {"participant_id": bat["id"], "soc_mwh": 0.12}]}, headers=op)
        assert r.status_code == 201, r.text
        assert r.json()["storage_soc_mwh"] == {str(bat["id"]): 0.12}
        run3 = m.clear()
        assert run3["status"] == "succeeded", run3["failure_reason"]
        inputs = m.client.get(f"/v1/runs/{run3['id']}/inputs", headers=op).json()["inputs"]
        assert inputs["state"]["storage"][str(bat["id"])] == {"soc_mwh": 0.12,
                                                             "source": "measured"}


def test_registration_and_bids_of_another_kinds_form_are_422_naming_the_field(tmp_path):
    with market_client(tmp_path) as m:
        op = m.operator()
        for body, pointer in ((GENERATOR | {"bus": 0}, "/bus"),
                              (BATTERY | {"charge_efficiency": 1.5}, "/charge_efficiency"),
                              ({"name": "x", "bus": 2, "energy_mwh": 1.0}, "/energy_mwh"),
                              (GENERATOR | {"p_max_mw": "0.3"}, "/p_max_mw")):
            r = m.client.post("/v1/participants", json=body, headers=op)
            assert r.status_code == 422, r.text
            assert r.json()["errors"][0]["pointer"] == pointer, r.json()
        gen, bat = _register(m, GENERATOR), _register(m, BATTERY)
        for who, body, pointer in (
                (gen, bid(T0), "/p_flex_mw"),
                (bat, bid(T0), "/a_usd_per_mw2h"),
                (bat, {"interval_start": iso(T0), "b_usd_per_mwh": 1.0,
                       "soc_target_mwh": 0.01}, "/soc_target_mwh")):
            r = m.client.post("/v1/bids", json=body, headers=m.login(who))
            assert r.status_code == 422, r.text
            assert r.json()["errors"][0]["pointer"] == pointer, r.json()


def test_a_generator_runs_at_least_p_min_while_it_offers_and_is_off_without_an_offer(tmp_path):
    """An offer at 500 $/MWh, far above the market's price, for T0 only: in T0 it runs at
    its p_min_mw (no unit commitment: offering means running), in the other intervals of
    the horizon, without an offer, it is off (P = Q = 0) though its p_min_mw is 0.1."""
    with market_client(tmp_path, method="centralized") as m:
        load = m.register(bus=6)
        gen = _register(m, GENERATOR | {"p_min_mw": 0.1})
        _post(m, load, bid(None))
        _post(m, gen, {"interval_start": iso(T0), "a_usd_per_mw2h": 0.0,
                       "b_usd_per_mwh": 500.0, "c_usd_per_h": 0.0})
        run = m.clear()
        assert run["status"] == "succeeded", run["failure_reason"]
        rows = [[r for r in x["participants"] if r["kind"] == "generator"][0]
                for x in m.client.get("/v1/dispatch", params={"run_id": run["id"]},
                                      headers=m.operator()).json()["items"]]
        assert [r["offered_mw"] for r in rows] == [0.3, 0.0, 0.0, 0.0, 0.0]
        assert rows[0]["p_mw"] == pytest.approx(0.1, abs=1e-6)
        for r in rows[1:]:
            assert abs(r["p_mw"]) < 1e-7 and abs(r["q_mvar"]) < 1e-7, r


def test_a_rerun_of_a_run_with_every_kind_reproduces_its_prices_and_dispatch(tmp_path):
    """``dempc rerun``'s function on a run with a flexible load, a generator's step offer and
    a battery: the same prices, virtual generation and devices' dispatch from its record."""
    from app.db import session_factory
    from app.market.rerun import rerun

    with market_client(tmp_path, method="centralized") as m:
        load = m.register(bus=6)
        stepped, bat = _register(m, STEPPED), _register(m, BATTERY)
        _post(m, load, {"standing": True, "segments": [{"mw": 0.05, "usd_per_mwh": 60.0},
                                                        {"mw": 0.05, "usd_per_mwh": 90.0}]})
        _post(m, stepped, {"standing": True, "segments": [{"mw": 0.1, "usd_per_mwh": 45.0}]})
        _post(m, bat, {"standing": True, "b_usd_per_mwh": 2.0, "soc_target_mwh": 0.2})
        run = m.clear()
        assert run["status"] == "succeeded", run["failure_reason"]
        market = m.app.state.market
        with session_factory(market.factory.kw["bind"])() as db:
            rep = rerun(db, market.feeder, run["id"])
    assert rep["solved"] and rep["max_lmp_difference_usd_per_mwh"] < 1e-6, rep
    assert rep["max_virtual_generation_difference_mw"] < 1e-6
    assert rep["max_device_difference_mw"] < 1e-6


def test_a_measurement_without_the_battery_keeps_it_where_the_plans_left_it(tmp_path):
    """SCADA's measurement of the feeder without the battery's state of charge: the next run
    starts the battery where the binding plan left it, not at its initial state."""
    with market_client(tmp_path, method="centralized") as m:
        load, bat, run1, row = _a_battery_cleared(m)
        op = m.operator()
        assert abs(row["soc_mwh"] - 0.3) > 1e-3  # it moved in T0
        m.clock.advance(2 * STEP)  # T0 has ended
        r = m.client.post("/v1/measurements", headers=op, json={
            "interval_start": iso(T0),
            "buses": [{"bus": b, "energy_state_pu_h": 0.0} for b in range(13)],
            "generators": [{"generator": "SUB", "p_mw": 4.0}]})
        assert r.status_code == 201, r.text
        run2 = m.clear()
        assert run2["status"] == "succeeded", run2["failure_reason"]
        inputs = m.client.get(f"/v1/runs/{run2['id']}/inputs", headers=op).json()["inputs"]
        assert inputs["state"]["source"] == "measured"
        assert inputs["state"]["storage"][str(bat["id"])] == {
            "soc_mwh": pytest.approx(row["soc_mwh"]), "source": "previous_plan"}


def test_aladin_clears_a_market_of_every_kind_as_the_centralized_solve_does(tmp_path):
    """The market's method (ALADIN, each area's agent owning its own devices: the
    generators at buses 4 (area 1) and 7 (area 2), the battery at 9 (area 2)) with the
    centralized check on: within 1e-6 of the centralized objective and 1e-3 $/MWh of its
    LMPs."""
    with market_client(tmp_path, method="aladin", centralized_check=True) as m:
        load = m.register(bus=2)
        gen, stepped, bat = (_register(m, b) for b in (GENERATOR, STEPPED, BATTERY))
        _post(m, load, {"standing": True, "segments": [{"mw": 0.05, "usd_per_mwh": 50.0},
                                                        {"mw": 0.05, "usd_per_mwh": 80.0}]})
        _post(m, gen, {"standing": True, "a_usd_per_mw2h": 100.0, "b_usd_per_mwh": 50.0,
                       "c_usd_per_h": 0.0})
        _post(m, stepped, {"standing": True, "segments": [{"mw": 0.1, "usd_per_mwh": 45.0}]})
        _post(m, bat, {"standing": True, "b_usd_per_mwh": 2.0})
        run = m.clear()
        assert run["status"] == "succeeded" and run["price_source"] == "aladin", run
        deadline = time.monotonic() + 60
        while run["centralized_check"] is None and time.monotonic() < deadline:
            time.sleep(0.2)  # the check follows the publication
            run = m.client.get(f"/v1/runs/{run['id']}", headers=m.operator()).json()
        check = run["centralized_check"]
        assert check["status"] == "optimal", check
        assert check["relative_deviation"] < 1e-6, check
        assert check["max_lmp_deviation_usd_per_mwh"] < 1e-3, check
