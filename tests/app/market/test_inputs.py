"""The inputs of a run (``app.market.inputs.resolve``, what the clearing gathers for a run's
horizon) from hand-made rows on a real database session, on SQLite and PostgreSQL (one
database per module and kind, each test in a transaction rolled back at its end). The rules
(docs/market.md, "Inputs of a run"):

- load P, Q and PV per bus and interval: the operator's latest posted value (``posted``);
  else the latest of the active participants' for that bus (``participant``); else the
  shipped profile (``profile``); else the latest value posted for an earlier interval
  (``persisted``); else the case's nominal value (``case``). Only rows created at or
  before the run's start (``as_of``) count;
- the wholesale price: posted; else the profile; else persistence; else the case's (the
  substation's c1, 40 $/MWh for lebanon13);
- each participant's bid: the interval bid, else the standing bid, else none; it may give
  up min(p_flex_mw, its share of the bus's forecast load, in proportion to p_flex_mw);
- the state at the start of t: the latest measurement carried forward through the binding
  plans of the succeeded runs since, else the last succeeded run's plan, else zero; no
  set-point of t - 1 known: no ramp limit (None).

The expected values are written out: the shipped profile's numbers are those of the rows
11:00 and 11:05 EDT of solver/data/lebanon13/profiles_2026-07-15.csv (T0 is 11:00 EDT), the
case's those of solver/data/lebanon13/lebanon13.json."""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest
from conftest import default_bounds
from market_api import STEP, T0
from sqlalchemy.orm import Session

from app.auth import Principal
from app.clock import iso
from app.feeder import load_feeder
from app.market import bids as bids_svc
from app.market.clearing import new_run
from app.market.inputs import resolve, to_empc
from app.market.participants import active, disable, edit, register
from app.models import (
    BusResult,
    Forecast,
    GeneratorResult,
    Measurement,
    Participant,
    Run,
    WholesalePrice,
)
from app.settings import DEFAULT_TIMEZONE

FEEDER = load_feeder("lebanon13", DEFAULT_TIMEZONE)
NO_PROFILES = replace(FEEDER, profiles=None)  # as a MATPOWER feeder: no shipped day
OPERATOR = Principal(0, "operator", "operator", None)
LEAD = 60.0
GATE = datetime(2026, 7, 15, 14, 59, tzinfo=UTC)  # T0's gate: the run's start (as_of)
T_1 = datetime(2026, 7, 15, 14, 50, tzinfo=UTC)
T_2 = datetime(2026, 7, 15, 14, 52, tzinfo=UTC)
LATE = GATE + timedelta(seconds=1)  # after the run started
BUSES = list(range(13))
BOUNDS = default_bounds()

# The shipped profile at 11:00 and 11:05 EDT: (bus, quantity) -> value; L1..L7 are at buses
# 2, 3, 6, 9, 10, 11, 12, PV1 and PV2 at 4 and 6.
PROFILE_T0 = {
    (2, "load_p_mw"): 0.673582, (2, "load_q_mvar"): 0.488347,
    (3, "load_p_mw"): 0.626256, (3, "load_q_mvar"): 0.402369,
    (6, "load_p_mw"): 2.338202, (6, "load_q_mvar"): 1.339074,
    (9, "load_p_mw"): 0.267738, (9, "load_q_mvar"): 0.125994,
    (10, "load_p_mw"): 0.192474, (10, "load_q_mvar"): 0.129319,
    (11, "load_p_mw"): 0.281287, (11, "load_q_mvar"): 0.249849,
    (12, "load_p_mw"): 1.437593, (12, "load_q_mvar"): 0.787862,
    (4, "pv_p_mw"): 0.190728, (6, "pv_p_mw"): 0.234710,
}
PROFILE_T1 = {(2, "load_p_mw"): 0.677138, (2, "load_q_mvar"): 0.490925,
              (9, "load_p_mw"): 0.267654, (4, "pv_p_mw"): 0.237009, (6, "pv_p_mw"): 0.103388}
PRICE_PROFILE = {T0: 57.778328, T0 + STEP: 57.331808, T0 + 2 * STEP: 60.688447}
# The case's nominal values (no profiles).
CASE = {(2, "load_p_mw"): 0.692441, (2, "load_q_mvar"): 0.50202,
        (6, "load_p_mw"): 2.345643, (4, "pv_p_mw"): 0.3, (6, "pv_p_mw"): 0.3}
CASE_PRICE = 40.0  # the substation's (generator SUB's) c1




# ------------------------------------------------------------------------ helpers


def _participant(db: Session, bus: int) -> Participant:
    p, _, _ = register(db, FEEDER, OPERATOR, f"bus {bus}", bus, "flexible_load",
                       T_1 - timedelta(hours=1))
    return p


def _principal(p: Participant) -> Principal:
    return Principal(0, f"participant-{p.id}", "participant", p.id)


def _forecast(db: Session, bus: int, value: float, created: datetime,
              who: Participant | None = None, t: datetime = T0,
              quantity: str = "load_p_mw") -> Forecast:
    """A forecast row as the market stores one (who None: the operator's)."""
    row = Forecast(feeder_id=FEEDER.id, bus=bus, interval_start=t, quantity=quantity,
                   value=value, participant_id=None if who is None else who.id,
                   created_at=created)
    db.add(row)
    db.flush()
    return row


def _price(db: Session, t: datetime, price: float, created: datetime) -> WholesalePrice:
    row = WholesalePrice(feeder_id=FEEDER.id, interval_start=t, price_usd_per_mwh=price,
                         created_at=created)
    db.add(row)
    db.flush()
    return row


def _resolve(db: Session, T: int = 1, feeder=FEEDER, as_of: datetime = GATE) -> dict[str, Any]:
    return resolve(db, feeder, active(db, FEEDER), T0, T, as_of)


def _rec(inputs: dict[str, Any], bus: int, quantity: str, t: datetime = T0) -> dict[str, Any]:
    (r,) = [f for f in inputs["forecasts"] if f["bus"] == bus and f["quantity"] == quantity
            and f["interval_start"] == iso(t)]
    return r


def _source(inputs: dict[str, Any], bus: int, quantity: str, t: datetime = T0
            ) -> tuple[str, float, int | None]:
    r = _rec(inputs, bus, quantity, t)
    return r["source"], r["value"], r["forecast_id"]


def _prices(inputs: dict[str, Any]) -> list[tuple[str, float, int | None]]:
    return [(p["source"], p["price_usd_per_mwh"], p["price_id"])
            for p in inputs["wholesale_prices"]]


# ------------------------------------------------------------------------ defaults


def test_with_nothing_posted_every_value_is_the_shipped_profiles(db):
    inp = _resolve(db, T=2)
    assert inp["intervals"] == ["2026-07-15T15:00:00Z", "2026-07-15T15:05:00Z"]
    assert inp["dt_h"] == 5 / 60 and inp["as_of"] == "2026-07-15T14:59:00Z"
    assert inp["participants"] == [] and inp["bids"] == []
    # 7 load buses x (P, Q) + 2 PV buses, per interval.
    assert len(inp["forecasts"]) == 2 * 16
    got = {(f["bus"], f["quantity"]): (f["source"], f["value"], f["forecast_id"])
           for f in inp["forecasts"] if f["interval_start"] == iso(T0)}
    assert got == {k: ("profile", v, None) for k, v in PROFILE_T0.items()}
    for (bus, q), v in PROFILE_T1.items():
        assert _source(inp, bus, q, T0 + STEP) == ("profile", v, None)
    assert _prices(inp) == [("profile", 57.778328, None), ("profile", 57.331808, None)]
    assert inp["state"] == {"source": "initial", "measurement_id": None,
                            "carried_through_run_ids": [],
                            "energy_state_pu_h": {str(b): 0.0 for b in BUSES},
                            "generator_p_mw": {"SUB": None}}


def test_without_profiles_nothing_posted_is_the_cases_nominal_values(db):
    inp = _resolve(db, T=2, feeder=NO_PROFILES)
    for t in (T0, T0 + STEP):
        for (bus, q), v in CASE.items():
            assert _source(inp, bus, q, t) == ("case", v, None)
    assert _prices(inp) == [("case", CASE_PRICE, None)] * 2


def test_without_profiles_the_latest_earlier_interval_persists(db):
    """Bus 2's load: the operator's 0.41 for 14:50, a participant's 0.42 for 14:55 (posted
    earlier than the operator's): 15:00 and 15:05 take 0.42, the latest interval's. Once
    15:00 has a posted value, 15:00 takes it and 15:05 persists it."""
    p = _participant(db, 2)
    op = _forecast(db, 2, 0.41, T_2, t=T0 - 2 * STEP)
    mine = _forecast(db, 2, 0.42, T_1, p, t=T0 - STEP)
    pv = _forecast(db, 6, 0.2, T_1, t=T0 - 2 * STEP, quantity="pv_p_mw")
    inp = _resolve(db, T=2, feeder=NO_PROFILES)
    assert [_source(inp, 2, "load_p_mw", t) for t in (T0, T0 + STEP)] == [
        ("persisted", 0.42, mine.id)] * 2
    assert _source(inp, 6, "pv_p_mw", T0 + STEP) == ("persisted", 0.2, pv.id)
    assert _source(inp, 2, "load_q_mvar") == ("case", 0.50202, None)  # another quantity
    now = _forecast(db, 2, 0.5, T_2, t=T0)
    inp = _resolve(db, T=2, feeder=NO_PROFILES)
    assert _source(inp, 2, "load_p_mw", T0) == ("posted", 0.5, now.id)
    assert _source(inp, 2, "load_p_mw", T0 + STEP) == ("persisted", 0.5, now.id)
    # A disabled participant's values persist no more than they count.
    disable(db, FEEDER, OPERATOR, p.id, T_2)
    db.delete(now)
    db.flush()
    inp = _resolve(db, T=1, feeder=NO_PROFILES)
    assert _source(inp, 2, "load_p_mw") == ("persisted", 0.41, op.id)


# ------------------------------------------------------------------------ forecasts

# (rows: (who, value, created, interval offset in steps, quantity), expected source, value,
# the index of the row it comes from or None). who: "op" the operator, "p" and "p2" two
# participants at bus 2, "off" a participant at bus 2 that was disabled.
PRECEDENCE = {
    "nothing": ([], "profile", 0.673582, None),
    "participant": ([("p", 0.5, T_1)], "participant", 0.5, 0),
    "participant-newer": ([("p", 0.5, T_1), ("p", 0.55, T_2)], "participant", 0.55, 1),
    "another-participant-at-the-bus-later": ([("p", 0.5, T_2), ("p2", 0.52, T_2)],
                                             "participant", 0.52, 1),
    "operator-beats-a-newer-participant": ([("op", 0.4, T_1), ("p", 0.55, T_2)],
                                           "posted", 0.4, 0),
    "operator-newer": ([("op", 0.4, T_1), ("op", 0.45, T_2)], "posted", 0.45, 1),
    "operator-same-instant-the-later-row": ([("op", 0.4, T_1), ("op", 0.45, T_1)],
                                            "posted", 0.45, 1),
    "operator-at-as-of-exactly": ([("p", 0.5, T_1), ("op", 0.4, GATE)], "posted", 0.4, 1),
    "operator-after-the-run-started": ([("p", 0.5, T_1), ("op", 0.4, LATE)],
                                       "participant", 0.5, 0),
    "participant-after-the-run-started": ([("p", 0.5, LATE)], "profile", 0.673582, None),
    "disabled-participant": ([("off", 0.5, T_1)], "profile", 0.673582, None),
    "another-interval": ([("op", 0.4, T_1, 1), ("p", 0.5, T_1, -1)], "profile", 0.673582,
                         None),
    "another-quantity": ([("op", 0.3, T_1, 0, "load_q_mvar")], "profile", 0.673582, None),
}


@pytest.mark.parametrize(("rows", "source", "value", "row"), PRECEDENCE.values(),
                         ids=PRECEDENCE.keys())
def test_which_forecast_a_run_takes(db, rows, source, value, row):
    """Bus 2's load P at 15:00 for the run that started at 14:59."""
    who = {"op": None, "p": _participant(db, 2), "p2": _participant(db, 2),
           "off": _participant(db, 2)}
    made = []
    for spec in rows:
        kind, v, created, *rest = spec
        k = rest[0] if rest else 0
        q = rest[1] if len(rest) > 1 else "load_p_mw"
        made.append(_forecast(db, 2, v, created, who[kind], T0 + k * STEP, q))
    disable(db, FEEDER, OPERATOR, who["off"].id, T_2)
    inp = _resolve(db)
    assert _source(inp, 2, "load_p_mw") == (source, value,
                                            None if row is None else made[row].id)


def test_each_bus_and_quantity_is_resolved_on_its_own(db):
    p6 = _participant(db, 6)
    op = _forecast(db, 2, 0.4, T_1)
    pv = _forecast(db, 6, 0.2, T_1, p6, quantity="pv_p_mw")
    q6 = _forecast(db, 6, 1.1, T_2, quantity="load_q_mvar")
    inp = _resolve(db)
    assert _source(inp, 2, "load_p_mw") == ("posted", 0.4, op.id)
    assert _source(inp, 6, "pv_p_mw") == ("participant", 0.2, pv.id)
    assert _source(inp, 6, "load_q_mvar") == ("posted", 1.1, q6.id)
    for bus, q in ((2, "load_q_mvar"), (3, "load_p_mw"), (6, "load_p_mw"), (4, "pv_p_mw")):
        assert _source(inp, bus, q) == ("profile", PROFILE_T0[(bus, q)], None)


def test_a_participant_moved_to_another_bus_no_longer_forecasts_its_former_bus(db):
    p = _participant(db, 2)
    _forecast(db, 2, 0.5, T_1, p)
    edit(db, FEEDER, OPERATOR, p.id, T_2, bus=3)
    inp = _resolve(db)
    assert _source(inp, 2, "load_p_mw") == ("profile", 0.673582, None)


# ------------------------------------------------------------------------ prices


def test_the_wholesale_price_a_run_takes(db):
    """15:00: two posted prices, the later (-20 $/MWh, a negative price) wins; 15:05: its
    only posted price came after the run started, so the profile's; 15:10: with profiles,
    nothing persists from an earlier interval, so the profile's."""
    _price(db, T0, 50.0, T_1)
    later = _price(db, T0, -20.0, T_2)
    _price(db, T0 + STEP, 70.0, LATE)
    inp = _resolve(db, T=3)
    assert _prices(inp) == [("posted", -20.0, later.id),
                            ("profile", PRICE_PROFILE[T0 + STEP], None),
                            ("profile", PRICE_PROFILE[T0 + 2 * STEP], None)]
    assert [p["interval_start"] for p in inp["wholesale_prices"]] == inp["intervals"]


def test_without_profiles_the_price_persists_from_the_latest_earlier_interval(db):
    old = _price(db, T0 - STEP, 33.0, T_1)
    inp = _resolve(db, T=2, feeder=NO_PROFILES)
    assert _prices(inp) == [("persisted", 33.0, old.id), ("persisted", 33.0, old.id)]
    now = _price(db, T0, 0.0, T_2)  # a zero price is a price
    inp = _resolve(db, T=2, feeder=NO_PROFILES)
    assert _prices(inp) == [("posted", 0.0, now.id), ("persisted", 0.0, now.id)]
    assert _prices(_resolve(db, T=1, feeder=NO_PROFILES, as_of=T_1)) == [
        ("persisted", 33.0, old.id)]  # as of 14:50 the 0 $/MWh was not posted
    assert _prices(_resolve(db, T=1, feeder=NO_PROFILES, as_of=T_1 - timedelta(1))) == [
        ("case", CASE_PRICE, None)]


# ------------------------------------------------------------------------ bids


def test_each_participants_bid_and_what_it_may_give_up(db):
    """Bus 2: A (an interval bid for 15:00 of 0.1 MW, a standing bid of 0.05 MW); bus 6: B
    and C (standing bids of 0.4 and 0.2 MW) share the operator's forecast of 0.3 MW in
    proportion, 0.2 and 0.1 MW; bus 9: D (standing, 0.4 MW) may give up only its bus's load,
    0.25 MW posted at 15:00 and the profile's 0.267654 MW at 15:05; bus 3: E, no bid."""
    a, b, c, d, e = (_participant(db, bus) for bus in (2, 6, 6, 9, 3))

    def post(p: Participant, t: datetime | None, a_: float, b_: float, c_: float, flex: float
             ) -> int:
        (bid,) = bids_svc.submit(db, FEEDER, _principal(p), [bids_svc.BidIn(
            t, a_, b_, c_, flex)], T_1, LEAD, [""], BOUNDS)
        return bid.id

    a_t0 = post(a, T0, 40.0, 35.0, 0.0, 0.1)
    a_std = post(a, None, 10.0, 50.0, 0.02, 0.05)
    b_std, c_std = post(b, None, 0.0, 1.0, 0.0, 0.4), post(c, None, 2.0, 3.0, 0.0, 0.2)
    d_std = post(d, None, 0.0, 20.0, 0.0, 0.4)
    for k in range(2):
        _forecast(db, 6, 0.3, T_1, t=T0 + k * STEP)
    _forecast(db, 9, 0.25, T_1)
    inp = _resolve(db, T=2)
    assert inp["participants"] == [{"participant_id": p.id, "bus": p.bus, "name": p.name,
                                   "kind": "flexible_load"}
                                   for p in (a, b, c, d, e)]
    recs = {(r["participant_id"], r["interval_start"]): r for r in inp["bids"]}
    assert len(inp["bids"]) == 10
    assert recs[(a.id, iso(T0))] == {
        "interval_start": iso(T0), "participant_id": a.id, "bus": 2, "bid_id": a_t0,
        "source": "interval", "a_usd_per_mw2h": 40.0, "b_usd_per_mwh": 35.0,
        "c_usd_per_h": 0.0, "p_flex_mw": 0.1, "offered_mw": 0.1, "segments": None}
    assert recs[(a.id, iso(T0 + STEP))] == {
        "interval_start": iso(T0 + STEP), "participant_id": a.id, "bus": 2, "bid_id": a_std,
        "source": "standing", "a_usd_per_mw2h": 10.0, "b_usd_per_mwh": 50.0,
        "c_usd_per_h": 0.02, "p_flex_mw": 0.05, "offered_mw": 0.05, "segments": None}
    assert recs[(e.id, iso(T0))] == {
        "interval_start": iso(T0), "participant_id": e.id, "bus": 3, "bid_id": None,
        "source": "none", "a_usd_per_mw2h": 0.0, "b_usd_per_mwh": 0.0, "c_usd_per_h": 0.0,
        "p_flex_mw": 0.0, "offered_mw": 0.0, "segments": None}
    expected = {  # (participant, interval): (bid, source, offered MW)
        (b.id, T0): (b_std, "standing", 0.2), (c.id, T0): (c_std, "standing", 0.1),
        (b.id, T0 + STEP): (b_std, "standing", 0.2),
        (c.id, T0 + STEP): (c_std, "standing", 0.1),
        (d.id, T0): (d_std, "standing", 0.25), (d.id, T0 + STEP): (d_std, "standing", 0.267654),
        (e.id, T0 + STEP): (None, "none", 0.0),
    }
    for (pid, t), (bid_id, source, offered) in expected.items():
        r = recs[(pid, iso(t))]
        assert (r["bid_id"], r["source"]) == (bid_id, source), (pid, t)
        assert r["offered_mw"] == pytest.approx(offered, abs=1e-12), (pid, t)


def test_a_bid_accepted_after_the_run_started_is_not_in_its_inputs(db):
    a = _participant(db, 2)
    bids_svc.submit(db, FEEDER, _principal(a), [bids_svc.BidIn(None, 0.0, 1.0, 0.0, 0.1)],
                    LATE, LEAD, [""], BOUNDS)
    (rec,) = _resolve(db)["bids"]
    assert (rec["source"], rec["bid_id"], rec["offered_mw"]) == ("none", None, 0.0)


# ------------------------------------------------------------------------ the state


def _measurement(db: Session, t: datetime, energy: dict[int, float], sub_mw: float,
                 created: datetime = T_1) -> Measurement:
    m = Measurement(feeder_id=FEEDER.id, interval_start=t,
                    energy_state_pu_h={str(b): energy.get(b, 0.0) for b in BUSES},
                    generator_p_mw={"SUB": sub_mw}, created_at=created)
    db.add(m)
    db.flush()
    return m


def _plan(db: Session, t: datetime, status: str, x0: dict[int, float], x1: dict[int, float],
          sub_mw: float) -> Run:
    """A run of interval t whose record starts from ``x0`` and whose binding plan ends at
    ``x1`` with the substation at ``sub_mw``."""
    run = new_run(db, FEEDER, "scheduler", t - timedelta(minutes=1), LEAD, "centralized", 5, t)
    run.status = status
    run.inputs = {"state": {"energy_state_pu_h": {str(b): x0.get(b, 0.0) for b in BUSES}}}
    for b in BUSES:
        db.add(BusResult(run_id=run.id, interval_start=t, bus=b, binding=True, vm_pu=1.0,
                         va_deg=0.0, lmp_usd_per_mwh=40.0, lmp_q_usd_per_mvarh=0.0,
                         energy_state_pu_h=x1.get(b, 0.0)))
    db.add(GeneratorResult(run_id=run.id, interval_start=t, generator="SUB", bus=0,
                           binding=True, pg_mw=sub_mw, qg_mvar=0.0))
    db.flush()
    return run


def _energy(inp: dict[str, Any]) -> dict[int, float]:
    """The state's non-zero bus energies."""
    return {int(b): v for b, v in inp["state"]["energy_state_pu_h"].items() if v != 0.0}


def test_the_state_is_the_latest_measurement(db):
    """Measured at the end of 14:50 (t - 2): bus 1 at 0.00012 p.u.h, bus 4 at 0.00005, the
    substation at 4 MW. No set-point of 14:55 (t - 1) is known: no ramp limit. A later
    measurement posted after the run started is not used."""
    _measurement(db, T0 - 3 * STEP, {1: 0.9}, 9.0)
    m = _measurement(db, T0 - 2 * STEP, {1: 0.00012, 4: 0.00005}, 4.0)
    _measurement(db, T0 - 2 * STEP, {1: 0.5}, 5.0, created=LATE)
    inp = _resolve(db)
    assert {k: v for k, v in inp["state"].items() if k != "energy_state_pu_h"} == {
        "source": "measured", "measurement_id": m.id, "carried_through_run_ids": [],
        "generator_p_mw": {"SUB": None}}
    assert _energy(inp) == {1: 0.00012, 4: 0.00005}


def test_the_measurement_is_carried_forward_through_the_plans_since(db):
    """Measured at the end of 14:50; the run of 14:55 (t - 1) planned bus 1 from 0.0001 to
    0.00015 and bus 4 from 0 to 0.00002, the substation at 4.2 MW: bus 1 is 0.00012 +
    0.00005 = 0.00017, bus 4 is 0.00005 + 0.00002 = 0.00007, and 4.2 MW is t - 1's set-point.
    The run of 14:50 (the measured interval itself) is not carried through."""
    m = _measurement(db, T0 - 2 * STEP, {1: 0.00012, 4: 0.00005}, 4.0)
    _plan(db, T0 - 2 * STEP, "succeeded", {}, {1: 0.5, 4: 0.5}, 9.0)
    r = _plan(db, T0 - STEP, "succeeded", {1: 0.0001}, {1: 0.00015, 4: 0.00002}, 4.2)
    inp = _resolve(db)
    st = inp["state"]
    assert (st["source"], st["measurement_id"], st["carried_through_run_ids"]) == (
        "measured_carried_forward", m.id, [r.id])
    assert st["generator_p_mw"] == {"SUB": 4.2}
    assert _energy(inp) == {1: pytest.approx(0.00017, abs=1e-15),
                            4: pytest.approx(0.00007, abs=1e-15)}


@pytest.mark.parametrize("good_at", [2, 1], ids=["t-2", "t-1"])
def test_without_a_measurement_the_state_is_the_last_succeeded_plan(db, good_at):
    """No measurement: the binding plan of the latest succeeded run (a failed run's is not
    one); its set-point is t - 1's only if that run cleared t - 1."""
    good = _plan(db, T0 - good_at * STEP, "succeeded", {}, {3: 0.0003}, 3.5)
    if good_at == 2:
        _plan(db, T0 - STEP, "failed", {}, {3: 9.9}, 9.9)
    _plan(db, T0 - 3 * STEP, "succeeded", {}, {3: 0.1}, 1.0)
    inp = _resolve(db)
    st = inp["state"]
    assert (st["source"], st["measurement_id"], st["carried_through_run_ids"]) == (
        "previous_plan", None, [good.id])
    assert _energy(inp) == {3: 0.0003}
    assert st["generator_p_mw"] == {"SUB": None if good_at == 2 else 3.5}


# ------------------------------------------------------------------------ to the solver


def test_to_empc_hands_the_chosen_values_to_the_solver(db):
    """The record's numbers, arranged per interval, load and participant: bus 2's posted
    load (0.4 MW, the case's only load there), the posted price, the bid's coefficients and
    its offered MW as the cap; the unknown set-point is NaN (no ramp limit)."""
    a = _participant(db, 2)
    bids_svc.submit(db, FEEDER, _principal(a), [bids_svc.BidIn(T0, 40.0, 35.0, 0.5, 0.1)],
                    T_1, LEAD, [""], BOUNDS)
    _forecast(db, 2, 0.4, T_1)
    _price(db, T0, 45.0, T_1)
    net, inp = to_empc(FEEDER, _resolve(db, T=2))
    assert net.demand.n == 1 and int(net.buses.ids[net.demand.bus[0]]) == 2
    l1 = int(FEEDER.loads_at(2)[0])
    assert inp.load_p_mw[:, l1].tolist() == [0.4, 0.677138]
    assert inp.price_usd_per_mwh.tolist() == [45.0, 57.331808]
    assert inp.bid_a[:, 0].tolist() == [40.0, 0.0]
    assert inp.bid_b[:, 0].tolist() == [35.0, 0.0]
    assert inp.bid_c[:, 0].tolist() == [0.5, 0.0]
    assert inp.vg_max_mw[:, 0].tolist() == [0.1, 0.0]
    assert inp.x0_pu_h.tolist() == [0.0] * 13
    assert np.isnan(inp.pg_prev_mw).all() and inp.pg_prev_mw.shape == (1,)
