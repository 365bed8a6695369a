"""Step bids (``segments``: up to 10 price-quantity steps instead of the quadratic fields):
refused where they break the market's bounds, naming the field; stored and read back; in a
run's inputs cut to the participant's share of its bus's load, cheapest first; cleared as a
best response to the bus's price; settled at the area under the steps. As market functions on
a real session (SQLite and PostgreSQL) and through HTTP."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from decimal import Decimal

import pytest
from conftest import default_bounds
from market_api import STEP, T0, bid, market_client

from app.auth import Principal
from app.clock import iso
from app.feeder import load_feeder
from app.market import bids as svc
from app.market.errors import Invalid
from app.market.inputs import offered_steps, resolve
from app.market.participants import register
from app.market.settlement import interval_amounts
from app.settings import DEFAULT_TIMEZONE

FEEDER = load_feeder("lebanon13", DEFAULT_TIMEZONE)
OPERATOR = Principal(0, "operator", "operator", None)
BOUNDS = default_bounds()
NOW = datetime(2026, 7, 15, 14, 50, tzinfo=UTC)
LEAD = 60.0
S = svc.Step


def _participant(db, bus: int = 6) -> Principal:
    p, client, _ = register(db, FEEDER, OPERATOR, f"bus {bus}", bus, "flexible_load",
                            NOW - timedelta(hours=1))
    return Principal(client.id, client.client_id, "participant", p.id)


def _submit(db, who: Principal, *bids: svc.BidIn) -> list:
    return svc.submit(db, FEEDER, who, list(bids), NOW, LEAD, [f"/bids/{k}"
                                                                for k in range(len(bids))],
                      BOUNDS)


def _refused(db, who: Principal, b: svc.BidIn) -> Invalid:
    with pytest.raises(Invalid) as err:
        _submit(db, who, b)
    return err.value


# ------------------------------------------------------------------------ the bounds


@pytest.mark.parametrize(("bid_in", "pointer", "words"), [
    (svc.BidIn(T0, 40.0, 35.0, 0.0, 0.1, (S(0.1, 40.0),)), "/bids/0/segments",
     "not both"),
    (svc.BidIn(T0, None, None, None, 0.1), "/bids/0/a_usd_per_mw2h", "required"),
    (svc.BidIn(T0, 40.0, 35.0, None, 0.1), "/bids/0/c_usd_per_h", "required"),
    (svc.BidIn(T0, segments=()), "/bids/0/segments", "1 to 10 steps, got 0"),
    (svc.BidIn(T0, segments=tuple(S(0.01, 10.0 + j) for j in range(11))),
     "/bids/0/segments", "1 to 10 steps, got 11"),
    (svc.BidIn(T0, segments=(S(0.1, 40.0), S(0.1, 40.0))),
     "/bids/0/segments/1/usd_per_mwh", "increase strictly"),
    (svc.BidIn(T0, segments=(S(0.1, 40.0), S(0.1, 30.0))),
     "/bids/0/segments/1/usd_per_mwh", "increase strictly"),
    (svc.BidIn(T0, segments=(S(0.1, 2000.5),)), "/bids/0/segments/0/usd_per_mwh",
     "outside [-150, 2000]"),
    (svc.BidIn(T0, segments=(S(0.1, -150.5),)), "/bids/0/segments/0/usd_per_mwh",
     "outside [-150, 2000]"),
    (svc.BidIn(T0, segments=(S(0.0, 40.0),)), "/bids/0/segments/0/mw", "more than 0"),
    (svc.BidIn(T0, segments=(S(-0.1, 40.0),)), "/bids/0/segments/0/mw", "more than 0"),
    # bus 6's largest load is 2.396503 MW: the steps together at most 1.5 x that
    (svc.BidIn(T0, segments=(S(2.0, 40.0), S(1.6, 50.0))), "/bids/0/segments",
     "at most 1.5 x that"),
])
def test_a_step_bid_outside_the_bounds_is_refused_naming_the_field(db, bid_in, pointer,
                                                                    words):
    e = _refused(db, _participant(db), bid_in)
    assert e.errors[0]["pointer"] == pointer and words in e.detail, (e.errors, e.detail)


def test_the_largest_step_bid_within_the_bounds_is_accepted(db):
    steps = tuple(S(0.35, -150.0 + 200.0 * j) for j in range(10))  # 3.5 MW <= 3.59 MW
    (b,) = _submit(db, _participant(db), svc.BidIn(T0, segments=steps))
    assert svc.steps_of(b) == list(steps)
    assert (b.a_usd_per_mw2h, b.b_usd_per_mwh, b.c_usd_per_h, b.p_flex_mw) == (None,) * 4


# ------------------------------------------------------------------------ the run's inputs


def test_a_runs_inputs_cut_the_steps_to_the_share_of_the_bus_cheapest_first(db):
    """Two participants at bus 9 (its forecast load at 11:00 EDT, the profile's, L): a step
    bid of 0.1 + 0.2 MW and a quadratic bid of 0.1 MW share it in proportion to their offers
    (0.3 : 0.1): the step bid may give up 0.75 L (about 0.2008 MW), all of its 40 $ step and
    0.75 L - 0.1 MW of its 70 $ one."""
    a, q = _participant(db, 9), _participant(db, 9)
    _submit(db, a, svc.BidIn(T0, segments=(S(0.1, 40.0), S(0.2, 70.0))))
    _submit(db, q, svc.BidIn(T0, 10.0, 30.0, 0.0, 0.1))
    from app.market.participants import active

    rec = resolve(db, FEEDER, active(db, FEEDER), T0, 1, NOW)
    (load,) = [f["value"] for f in rec["forecasts"] if (f["bus"], f["quantity"]) == (
        9, "load_p_mw")]
    assert load == pytest.approx(0.267738, abs=1e-6)  # the shipped profile's 11:00 row
    by = {b["participant_id"]: b for b in rec["bids"]}
    sa = by[a.participant_id]
    assert sa["segments"] == [{"mw": 0.1, "usd_per_mwh": 40.0}, {"mw": 0.2, "usd_per_mwh": 70.0}]
    assert sa["p_flex_mw"] == pytest.approx(0.3)
    assert sa["offered_mw"] == pytest.approx(0.75 * load, abs=1e-6)
    assert [x["mw"] for x in sa["offered_segments"]] == pytest.approx(
        [0.1, 0.75 * load - 0.1], abs=1e-6)
    assert by[q.participant_id]["offered_mw"] == pytest.approx(0.25 * load, abs=1e-6)
    assert "offered_segments" not in by[q.participant_id]


def test_offered_steps_keep_the_cheapest_and_drop_what_is_past_the_offer():
    steps = [{"mw": 0.1, "usd_per_mwh": 10.0}, {"mw": 0.1, "usd_per_mwh": 20.0},
             {"mw": 0.1, "usd_per_mwh": 30.0}]
    assert [x["mw"] for x in offered_steps(steps, 0.15)] == pytest.approx([0.1, 0.05, 0.0])
    assert [x["mw"] for x in offered_steps(steps, 1.0)] == pytest.approx([0.1, 0.1, 0.1])
    assert [x["mw"] for x in offered_steps(steps, 0.0)] == [0.0, 0.0, 0.0]


# ------------------------------------------------------------------------ settlement


def test_a_step_bids_cost_is_the_area_under_its_steps():
    """Steps 0.03 MW at 40 $/MWh, 0.02 MW at 65 $/MWh; 0.04 MW cleared at 70 $/MWh: cost
    (0.03 x 40 + 0.01 x 65) / 12 = 1.85 / 12 $, payment 70 x 0.04 / 12 = 2.8 / 12 $."""
    steps = [{"mw": 0.03, "usd_per_mwh": 40.0}, {"mw": 0.02, "usd_per_mwh": 65.0}]
    amt = interval_amounts(70.0, 0.04, None, None, None, steps)
    assert amt.cost_usd == Decimal("0.154166666667")
    assert amt.payment_usd == Decimal("0.233333333333")
    assert amt.surplus_usd == amt.payment_usd - amt.cost_usd
    whole = interval_amounts(70.0, 0.05, None, None, None, steps)  # both steps: 2.5 / 12
    assert whole.cost_usd == Decimal("0.208333333333")
    assert interval_amounts(70.0, 0.0, None, None, None, steps).cost_usd == 0


# ------------------------------------------------------------------------ through HTTP


def test_step_bids_clear_as_best_responses_and_settle_at_their_area(tmp_path):
    """Three participants bid steps around the prices of the market (about 72-76 $/MWh at
    11:00 EDT): each step below its bus's LMP clears whole, none above it; the settlement's
    cost is the area under what cleared; GET /v1/bids shows the steps; a rerun reproduces
    the prices."""
    with market_client(tmp_path, method="centralized") as m:
        parts = [m.register(bus=b) for b in (2, 6, 10)]
        steps = [[{"mw": 0.02, "usd_per_mwh": 20.0 + 5 * j},
                  {"mw": 0.03, "usd_per_mwh": 55.0 + 5 * j},
                  {"mw": 0.05, "usd_per_mwh": 150.0}] for j in range(3)]
        for p, st in zip(parts, steps, strict=True):
            r = m.client.post("/v1/bids", json={"interval_start": iso(T0), "segments": st},
                              headers=m.login(p))
            assert r.status_code == 201, r.text
            (out,) = r.json()["bids"]
            assert out["segments"] == st and out["a_usd_per_mw2h"] is None
            assert out["p_flex_mw"] is None
        run = m.clear()
        assert run["status"] == "succeeded", run["failure_reason"]
        op = m.operator()
        disp = m.client.get("/v1/dispatch", params={"start": iso(T0), "end": iso(T0 + STEP),
                                                    "run_id": run["id"]}, headers=op).json()
        prices = m.client.get("/v1/prices", params={"start": iso(T0), "end": iso(T0 + STEP),
                                                    "run_id": run["id"]}, headers=op).json()
        lmp = {p["bus"]: p["lmp_usd_per_mwh"] for p in prices["items"]}
        vg = {v["participant_id"]: v["p_mw"] for v in disp["items"][0]["virtual_generation"]}
        # The per-kind list: every participant, its kind and its kind's quantities.
        rows = disp["items"][0]["participants"]
        assert [(r["participant_id"], r["kind"]) for r in rows] == [
            (p["id"], "flexible_load") for p in parts]
        assert {r["participant_id"]: r["virtual_generation_mw"] for r in rows} == vg
        mine = m.client.get("/v1/dispatch", params={"start": iso(T0), "end": iso(T0 + STEP)},
                            headers=m.login(parts[1])).json()["items"][0]["participants"]
        assert [r["participant_id"] for r in mine] == [parts[1]["id"]]
        for p, st in zip(parts, steps, strict=True):
            below = [x for x in st if x["usd_per_mwh"] < lmp[p["bus"]] - 0.5]
            assert all(abs(x["usd_per_mwh"] - lmp[p["bus"]]) > 0.5 for x in st)
            assert vg[p["id"]] == pytest.approx(sum(x["mw"] for x in below), abs=1e-6)
            assert len(below) == 2  # the two cheap steps, never the 150 $ one
        statement = m.client.get("/v1/settlements", params={"day": "2026-07-15"},
                                 headers=op).json()
        rows = {r["participant_id"]: r for r in statement["participants"]}
        for p, st in zip(parts, steps, strict=True):
            area = sum(x["mw"] * x["usd_per_mwh"] for x in st[:2]) / 12
            assert float(rows[p["id"]]["cost_usd"]) == pytest.approx(area, abs=0.006)
        inputs = m.client.get(f"/v1/runs/{run['id']}/inputs", headers=op).json()["inputs"]
        assert all(b["segments"] for b in inputs["bids"] if b["interval_start"] == iso(T0))
        # Standing step bids and quadratic bids in one market: the next run clears too.
        r = m.client.post("/v1/bids", json=bid(T0 + STEP), headers=m.login(parts[0]))
        assert r.status_code == 201
        r = m.client.post("/v1/bids", json={"standing": True, "segments": steps[1]},
                          headers=m.login(parts[1]))
        assert r.status_code == 201, r.text
        m.clock.advance(STEP)
        run2 = m.clear()
        assert run2["status"] == "succeeded", run2["failure_reason"]
        both = m.client.post("/v1/bids", json=bid(T0 + 3 * STEP) | {"segments": steps[0]},
                             headers=m.login(parts[0]))
        assert both.status_code == 422
        assert both.json()["errors"][0]["pointer"] == "/segments"
    from app.db import make_engine, session_factory
    from app.market.rerun import rerun

    engine = make_engine(m.settings.database_url)
    with session_factory(engine)() as db:
        rep = rerun(db, FEEDER, run["id"])
    engine.dispose()
    assert rep["solved"] and rep["max_lmp_difference_usd_per_mwh"] <= 1e-6
