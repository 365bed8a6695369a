"""Generators and batteries as participants, as market functions on a real session (SQLite and
PostgreSQL): registration with their ratings (any bus but the substation's, each rating
within the market's bounds, naming the field), their bids (a generator's cost, quadratic or
steps, optionally derated; a battery's wear and target; another kind's field refused), what a
run's inputs take of them (a generator without an offer off, a battery without a bid idle,
the battery's state of charge and what a stored MWh is worth), and their settlement worked
out by hand. lebanon13's substation is bus 0; its peak load is 6 MW (the case's nominal
total; its shipped profiles stay below it)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from decimal import Decimal

import numpy as np
import pytest
from conftest import default_bounds
from market_api import T0

from app.auth import Principal
from app.feeder import load_feeder
from app.market import bids as svc
from app.market.errors import Invalid
from app.market.inputs import resolve, solver_key, to_empc
from app.market.participants import active, register
from app.market.settlement import interval_amounts, storage_amounts
from app.settings import DEFAULT_TIMEZONE

FEEDER = load_feeder("lebanon13", DEFAULT_TIMEZONE)
OPERATOR = Principal(0, "operator", "operator", None)
BOUNDS = default_bounds()
NOW = datetime(2026, 7, 15, 14, 50, tzinfo=UTC)
LEAD = 60.0
S = svc.Step
BATTERY = {"energy_mwh": 0.5, "charge_mw": 0.25, "discharge_mw": 0.25,
           "charge_efficiency": 0.95, "discharge_efficiency": 0.9}
GENERATOR = {"p_min_mw": 0.05, "p_max_mw": 0.3, "q_min_mvar": -0.1, "q_max_mvar": 0.15}


def _register(db, kind: str, bus: int, **ratings):
    return register(db, FEEDER, OPERATOR, f"{kind} at {bus}", bus, kind,
                    NOW - timedelta(hours=1), BOUNDS, ratings)


def _who(p, client) -> Principal:
    return Principal(client.id, client.client_id, "participant", p.id)


def _device(db, kind: str, bus: int, **ratings) -> tuple:
    p, client, _ = _register(db, kind, bus, **ratings)
    return p, _who(p, client)


def _submit(db, who: Principal, *bids: svc.BidIn) -> list:
    return svc.submit(db, FEEDER, who, list(bids), NOW, LEAD,
                      [f"/bids/{k}" for k in range(len(bids))], BOUNDS)


def test_the_feeders_peak_load_and_substation():
    assert FEEDER.substation_buses == [0]
    assert FEEDER.peak_load_mw == pytest.approx(6.0)  # the case nominal total


# ------------------------------------------------------------------------ registration


@pytest.mark.parametrize(("kind", "bus", "ratings", "pointer", "words"), [
    ("generator", 0, GENERATOR, "/bus", "substation"),
    ("storage", 0, BATTERY, "/bus", "substation"),
    ("generator", 99, GENERATOR, "/bus", "not a bus"),
    ("flexible_load", 2, {"p_max_mw": 0.3}, "/p_max_mw", "no p_max_mw"),
    ("generator", 1, {"energy_mwh": 1.0, "p_max_mw": 0.3}, "/energy_mwh", "no energy_mwh"),
    ("storage", 9, {"p_max_mw": 0.3} | BATTERY, "/p_max_mw", "no p_max_mw"),
    ("generator", 1, {"p_min_mw": 0.1}, "/p_max_mw", "required"),
    ("generator", 1, {"p_max_mw": 0.0}, "/p_max_mw", "more than 0"),
    ("generator", 1, {"p_max_mw": 50.0}, "/p_max_mw", "DEMPC_DEVICE_RATING_FACTOR"),
    ("generator", 1, {"p_max_mw": 0.3, "p_min_mw": 0.4}, "/p_min_mw", "at most p_max_mw"),
    ("generator", 1, {"p_max_mw": 0.3, "q_min_mvar": 0.2, "q_max_mvar": 0.1},
     "/q_min_mvar", "at most q_max_mvar"),
    ("generator", 1, {"p_max_mw": 0.3, "ramp_mw_per_h": 0.0}, "/ramp_mw_per_h",
     "more than 0"),
    ("generator", 1, {"p_max_mw": 0.3, "s_max_mva": 0.0}, "/s_max_mva", "more than 0"),
    ("storage", 9, {k: v for k, v in BATTERY.items() if k != "energy_mwh"}, "/energy_mwh",
     "required"),
    ("storage", 9, BATTERY | {"charge_efficiency": 0.0}, "/charge_efficiency", "(0, 1]"),
    ("storage", 9, BATTERY | {"discharge_efficiency": 1.2}, "/discharge_efficiency",
     "(0, 1]"),
    ("storage", 9, BATTERY | {"charge_mw": 0.0}, "/charge_mw", "more than 0"),
    ("storage", 9, BATTERY | {"discharge_mw": 40.0}, "/discharge_mw",
     "DEMPC_DEVICE_RATING_FACTOR"),
    ("storage", 9, BATTERY | {"energy_mwh": 1000.0}, "/energy_mwh", "over 24 h"),
    ("storage", 9, BATTERY | {"soc_max_mwh": 0.6}, "/soc_max_mwh", "energy_mwh"),
    ("storage", 9, BATTERY | {"soc_min_mwh": 0.3, "soc_max_mwh": 0.2}, "/soc_max_mwh",
     "soc_min_mwh"),
    ("storage", 9, BATTERY | {"soc_initial_mwh": 0.51}, "/soc_initial_mwh", "soc_max_mwh"),
])
def test_ratings_outside_the_bounds_are_refused_naming_the_field(db, kind, bus, ratings,
                                                                 pointer, words):
    with pytest.raises(Invalid) as err:
        _register(db, kind, bus, **ratings)
    assert err.value.errors[0]["pointer"] == pointer, err.value.errors
    assert words in err.value.detail, err.value.detail


def test_a_generator_and_a_battery_register_at_buses_without_load_with_defaults(db):
    """Bus 1 has no load (no flexible load can sit there); a generator and a battery can.
    Left out: a generator's p_min and Q limits 0, no ramp limit or inverter rating; a
    battery's soc limits 0 .. energy_mwh, its initial state their middle."""
    g, _ = _device(db, "generator", 1, p_max_mw=0.3)
    assert (g.p_min_mw, g.p_max_mw, g.q_min_mvar, g.q_max_mvar, g.ramp_mw_per_h,
            g.s_max_mva) == (0.0, 0.3, 0.0, 0.0, None, None)
    b, _ = _device(db, "storage", 1, **BATTERY)
    assert (b.soc_min_mwh, b.soc_max_mwh, b.soc_initial_mwh) == (0.0, 0.5, 0.25)
    assert g.energy_mwh is None and b.p_max_mw is None
    with pytest.raises(Invalid, match="no load"):
        _register(db, "flexible_load", 1)


# ------------------------------------------------------------------------ bids


@pytest.mark.parametrize(("kind", "bid_in", "pointer", "words"), [
    ("generator", svc.BidIn(T0, 10.0, 40.0, 0.0, 0.1), "/bids/0/p_flex_mw", "no p_flex_mw"),
    ("generator", svc.BidIn(T0, 10.0, 40.0, None), "/bids/0/c_usd_per_h", "required"),
    ("generator", svc.BidIn(T0, 10.0, 40.0, 0.0, p_max_mw=0.31), "/bids/0/p_max_mw",
     "within its p_min_mw and p_max_mw"),
    ("generator", svc.BidIn(T0, 10.0, 40.0, 0.0, p_max_mw=0.01), "/bids/0/p_max_mw",
     "within its p_min_mw and p_max_mw"),
    ("generator", svc.BidIn(T0, 10.0, 40.0, 0.0, soc_target_mwh=0.1),
     "/bids/0/soc_target_mwh", "no soc_target_mwh"),
    ("generator", svc.BidIn(T0, 10.0, segments=(S(0.1, 40.0),)), "/bids/0/segments",
     "not both"),
    ("generator", svc.BidIn(T0, segments=(S(0.2, 40.0), S(0.2, 50.0))), "/bids/0/segments",
     "p_max_mw"),
    ("generator", svc.BidIn(T0, segments=(S(0.01, 40.0), S(0.02, 50.0))), "/bids/0/segments",
     "below the generator's p_min_mw"),
    ("generator", svc.BidIn(T0, 0.0, 2500.0, 0.0), "/bids/0/b_usd_per_mwh", "offer floor"),
    ("generator", svc.BidIn(T0, 5000.0, 40.0, 0.0), "/bids/0/a_usd_per_mw2h", "offer cap"),
    ("storage", svc.BidIn(T0), "/bids/0/b_usd_per_mwh", "required"),
    ("storage", svc.BidIn(T0, b_usd_per_mwh=-1.0), "/bids/0/b_usd_per_mwh", "wear"),
    ("storage", svc.BidIn(T0, 1.0, 2.0), "/bids/0/a_usd_per_mw2h", "no a_usd_per_mw2h"),
    ("storage", svc.BidIn(T0, b_usd_per_mwh=2.0, segments=(S(0.1, 40.0),)),
     "/bids/0/segments", "no segments"),
    ("storage", svc.BidIn(T0, b_usd_per_mwh=2.0, soc_target_mwh=0.55),
     "/bids/0/soc_target_mwh", "soc_max_mwh"),
    ("flexible_load", svc.BidIn(T0, 40.0, 35.0, 0.0, 0.1, p_max_mw=0.1), "/bids/0/p_max_mw",
     "no p_max_mw"),
])
def test_a_devices_bid_outside_its_kinds_form_is_refused_naming_the_field(db, kind, bid_in,
                                                                         pointer, words):
    ratings = {"generator": GENERATOR, "storage": BATTERY, "flexible_load": {}}[kind]
    _, who = _device(db, kind, 9, **ratings)
    with pytest.raises(Invalid) as err:
        _submit(db, who, bid_in)
    assert err.value.errors[0]["pointer"] == pointer, err.value.errors
    assert words in err.value.detail, err.value.detail


def test_a_runs_inputs_take_each_kinds_offer_and_the_batterys_state(db):
    """A generator offers for T0 derated to 0.2 MW and has no offer for T0 + 5 min (off);
    a step-offering generator offers 0.1 + 0.15 MW; a battery has a standing bid with a
    target. The record has each device's ratings, its offer, the battery's initial state
    (the middle of its limits) and the value of a stored MWh (the mean wholesale price of
    the horizon)."""
    g, gw = _device(db, "generator", 4, **GENERATOR)
    s, sw = _device(db, "generator", 7, p_max_mw=0.3)
    b, bw = _device(db, "storage", 9, **BATTERY, soc_min_mwh=0.05)
    _submit(db, gw, svc.BidIn(T0, 20.0, 45.0, 1.0, p_max_mw=0.2))
    _submit(db, sw, svc.BidIn(None, segments=(S(0.1, 30.0), S(0.15, 60.0))))
    _submit(db, bw, svc.BidIn(None, b_usd_per_mwh=3.0, soc_target_mwh=0.2))
    rec = resolve(db, FEEDER, active(db, FEEDER), T0, 2, NOW)
    parts = {p["participant_id"]: p for p in rec["participants"]}
    assert parts[g.id]["kind"] == "generator"
    assert parts[g.id]["ratings"] == {"p_min_mw": 0.05, "p_max_mw": 0.3, "q_min_mvar": -0.1,
                                      "q_max_mvar": 0.15, "ramp_mw_per_h": None,
                                      "s_max_mva": None}
    assert parts[b.id]["ratings"]["soc_initial_mwh"] == pytest.approx(0.275)
    bids = {(x["participant_id"], x["interval_start"]): x for x in rec["bids"]}
    t0, t1 = rec["intervals"]
    assert bids[(g.id, t0)]["offered_mw"] == 0.2 and bids[(g.id, t0)]["source"] == "interval"
    assert bids[(g.id, t1)]["source"] == "none" and bids[(g.id, t1)]["offered_mw"] == 0.0
    assert bids[(s.id, t1)]["offered_mw"] == pytest.approx(0.25)
    assert bids[(b.id, t0)]["b_usd_per_mwh"] == 3.0
    assert bids[(b.id, t0)]["soc_target_mwh"] == 0.2
    assert rec["state"]["storage"] == {str(b.id): {"soc_mwh": 0.275, "source": "initial"}}
    mean = np.mean([p["price_usd_per_mwh"] for p in rec["wholesale_prices"]])
    assert rec["storage_value"] == {"usd_per_mwh": pytest.approx(mean),
                                    "source": "mean_wholesale_price"}
    # The solver's problem: the two generators after the case's, the battery, the offers.
    net, inp = to_empc(FEEDER, rec)
    assert net.gens.ids[-2:] == ("B0", "B1") and net.storage is not None
    o = inp.gen_offers
    assert o is not None
    np.testing.assert_array_equal(o.on, [[True, True], [False, True]])
    np.testing.assert_allclose(o.p_max_mw, [[0.2, 0.25], [0.0, 0.25]])
    np.testing.assert_allclose(o.p_min_mw, [[0.05, 0.0], [0.0, 0.0]])
    assert o.seg_mw is not None and o.seg_mw[0, 1, :2].tolist() == [0.1, 0.15]
    st = inp.storage
    assert st is not None and st.soc0_mwh.tolist() == [0.275]
    np.testing.assert_allclose(st.soc_target_mwh, [[0.2], [0.2]])
    # What is above the target keeps its value (the target is a floor, not a price).
    assert st.value_usd_per_mwh.tolist() == [pytest.approx(mean)]
    key = solver_key(rec["participants"])
    assert [d[0] for d in key.devices] == ["generator", "generator", "storage"]


def test_a_setting_values_stored_energy(db):
    _, bw = _device(db, "storage", 9, **BATTERY)
    _submit(db, bw, svc.BidIn(None, b_usd_per_mwh=3.0))
    rec = resolve(db, FEEDER, active(db, FEEDER), T0, 2, NOW, storage_value_usd_per_mwh=12.5)
    assert rec["storage_value"] == {"usd_per_mwh": 12.5, "source": "setting"}
    _, inp = to_empc(FEEDER, rec)
    assert inp.storage is not None and inp.storage.value_usd_per_mwh.tolist() == [12.5]
    assert inp.storage.available.tolist() == [[True], [True]]


def test_a_battery_without_a_bid_is_idle(db):
    _device(db, "storage", 9, **BATTERY)
    rec = resolve(db, FEEDER, active(db, FEEDER), T0, 2, NOW)
    _, inp = to_empc(FEEDER, rec)
    assert inp.storage is not None and not inp.storage.available.any()


# ------------------------------------------------------------------------ settlement


def test_a_batterys_settlement_by_hand():
    """Charging 0.2 MW at 20 $/MWh: it pays 20 x 0.2 / 12 = 1/3 $ (payment -0.333...), no
    wear; discharging 0.24 MW at 90 $/MWh with wear 3: paid 90 x 0.24 / 12 = 1.8 $, cost
    3 x 0.24 / 12 = 0.06 $."""
    ch = storage_amounts(20.0, 0.2, 0.0, 3.0)
    assert ch.payment_usd == Decimal("-0.333333333333") and ch.cost_usd == 0
    assert ch.surplus_usd == ch.payment_usd
    dis = storage_amounts(90.0, 0.0, 0.24, 3.0)
    assert (dis.payment_usd, dis.cost_usd) == (Decimal("1.8"), Decimal("0.06"))
    assert dis.surplus_usd == Decimal("1.74")


def test_a_generators_settlement_by_hand():
    """0.25 MW at 70 $/MWh, its cost 20 P^2 + 45 P + 1 $/h: paid 70 x 0.25 / 12 =
    1.458333...; cost (1.25 + 11.25 + 1) / 12 = 1.125 $."""
    amt = interval_amounts(70.0, 0.25, 20.0, 45.0, 1.0)
    assert amt.payment_usd == Decimal("1.458333333333")
    assert amt.cost_usd == Decimal("1.125")
