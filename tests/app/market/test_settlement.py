"""Settlement (``app.market.settlement`` and the clearing's settlement of binding intervals)
against amounts computed by hand, on a real database session, on SQLite and PostgreSQL.

The rules (docs/market.md, "Settlement"), binding intervals only:
- payment = LMP(bus of i, t) x VG x 5/60 h; cost = (A VG^2 + B VG + C) x 5/60 h from i's bid;
  surplus = payment - cost; a participant without an offer for t gets no row;
- exact decimals: a float is taken as its shortest decimal (its repr); interval amounts are
  kept to 1e-12 $; a day statement (the feeder's local day) sums them and rounds each total
  to the cent, half up, only there.

Each expected amount below is worked out in its comment; 5/60 h is 1/12 h."""

from __future__ import annotations

from datetime import UTC, date, datetime, timedelta
from decimal import Decimal
from fractions import Fraction
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from conftest import default_bounds
from market_api import STEP, T0
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.clock import SetClock
from app.db import make_engine, session_factory, upgrade
from app.feeder import load_feeder
from app.market import bids as bids_svc
from app.market.clearing import (
    ClearingEngine,
    execute_run,
    new_run,
    persist_results,
    shift_previous_plan,
)
from app.market.inputs import resolve
from app.market.participants import active, register
from app.market.settlement import cents, day_bounds, interval_amounts, statement
from app.models import (
    BusResult,
    ClearedVirtualGeneration,
    GeneratorResult,
    IntervalResult,
    Participant,
    Run,
    Settlement,
)
from app.settings import DEFAULT_TIMEZONE
from solver.results import EmpcResult

FEEDER = load_feeder("lebanon13", DEFAULT_TIMEZONE)
TZ = ZoneInfo("America/New_York")
OPERATOR = Principal(0, "operator", "operator", None)
LEAD = 60.0
GATE = datetime(2026, 7, 15, 14, 59, tzinfo=UTC)  # T0's gate: its run starts
T_1 = datetime(2026, 7, 15, 14, 50, tzinfo=UTC)
BUSES = list(range(13))
BOUNDS = default_bounds()
D = Decimal




def _participant(db: Session, bus: int) -> Participant:
    p, _, _ = register(db, FEEDER, OPERATOR, f"bus {bus}", bus, "flexible_load",
                       T_1 - timedelta(hours=1))
    return p


def _bid(db: Session, p: Participant, t: datetime | None, a: float, b: float, c: float,
         p_flex_mw: float) -> int:
    who = Principal(0, f"participant-{p.id}", "participant", p.id)
    (bid,) = bids_svc.submit(db, FEEDER, who, [bids_svc.BidIn(t, a, b, c, p_flex_mw)], T_1,
                             LEAD, [""], BOUNDS)
    return bid.id


def _settlements(db: Session) -> dict[tuple[int, datetime], Settlement]:
    db.flush()
    return {(s.participant_id, s.interval_start): s for s in db.scalars(select(Settlement))}


def _amounts(s: Settlement) -> tuple[Decimal, Decimal, Decimal]:
    return s.payment_usd, s.cost_usd, s.surplus_usd


# ------------------------------------------------------------------------ one interval


AMOUNTS = {  # (LMP, VG, a, b, c) -> (payment, cost, surplus), each x 5/60 h = / 12
    # 40 x 0.1 / 12 = 0.3333...; (40 x 0.01 + 35 x 0.1) / 12 = 3.9 / 12 = 0.325
    "simple": ((40.0, 0.1, 40.0, 35.0, 0.0), ("0.333333333333", "0.325", "0.008333333333")),
    # A negative LMP pays the participant less than nothing: -30 x 0.05 / 12 = -0.125;
    # cost 1 x 0.05 / 12 = 0.0041666... -> 0.004166666667
    "negative-lmp": ((-30.0, 0.05, 0.0, 1.0, 0.0),
                     ("-0.125", "0.004166666667", "-0.129166666667")),
    # 0 $/MWh pays nothing; cost (10 x 0.04 + 20 x 0.2 + 1.2) / 12 = 5.6 / 12 = 0.4666...
    "zero-lmp": ((0.0, 0.2, 10.0, 20.0, 1.2), ("0", "0.466666666667", "-0.466666666667")),
    # No VG: the bid's C still counts, 6 / 12 = 0.5
    "no-vg": ((57.0, 0.0, 40.0, 35.0, 6.0), ("0", "0.5", "-0.5")),
    # 57.778328 x 0.123456 = 7.133081261568, / 12 = 0.594423438464 exactly
    "profile-price": ((57.778328, 0.123456, 0.0, 0.0, 0.0),
                      ("0.594423438464", "0", "0.594423438464")),
    # A negative b (the offer floor is -150): cost -150 x 2 / 12 = -25; payment
    # 10,000 x 2 / 12 = 1666.6666... -> 1666.666666666667
    "negative-b": ((10000.0, 2.0, 0.0, -150.0, 0.0),
                   ("1666.666666666667", "-25", "1691.666666666667")),
    # The float's shortest decimal: 1234.56 x 1000 / 12 = 102880 exactly (the binary
    # expansion of 1234.56, 1234.5599999999999454..., would give 102879.999999999995)
    "shortest-decimal": ((1234.56, 1000.0, 0.0, 0.0, 0.0), ("102880", "0", "102880")),
}


@pytest.mark.parametrize(("args", "expected"), AMOUNTS.values(), ids=AMOUNTS.keys())
def test_interval_amounts_by_hand(args, expected):
    got = interval_amounts(*args)
    assert (got.payment_usd, got.cost_usd, got.surplus_usd) == tuple(D(x) for x in expected)
    for x in (got.payment_usd, got.cost_usd, got.surplus_usd):
        assert x.as_tuple().exponent == -12  # kept to 1e-12 $, not rounded to the cent


@pytest.mark.parametrize(("exact", "rounded"), [
    ("0.125", "0.13"),  # half up (half-even would give 0.12)
    ("0.135", "0.14"),
    ("0.124999999999", "0.12"),
    ("2.675", "2.68"),
    ("0.004999999999", "0.00"),
    ("-0.125", "-0.13"),  # half away from zero
    ("-0.005", "-0.01"),
    ("1666.666666666667", "1666.67"),
])
def test_cents_round_half_up(exact, rounded):
    got = cents(D(exact))
    assert got == D(rounded) and str(got) == rounded


@pytest.mark.parametrize(("day", "start", "end", "hours"), [
    (date(2026, 7, 15), datetime(2026, 7, 15, 4, tzinfo=UTC),
     datetime(2026, 7, 16, 4, tzinfo=UTC), 24),
    (date(2026, 3, 8), datetime(2026, 3, 8, 5, tzinfo=UTC),  # EST -> EDT: 23 hours
     datetime(2026, 3, 9, 4, tzinfo=UTC), 23),
    (date(2026, 11, 1), datetime(2026, 11, 1, 4, tzinfo=UTC),  # EDT -> EST: 25 hours
     datetime(2026, 11, 2, 5, tzinfo=UTC), 25),
])
def test_a_settlement_day_is_the_feeders_local_day(day, start, end, hours):
    got = day_bounds(day, TZ)
    assert got == (start, end)
    assert (got[1] - got[0]) == timedelta(hours=hours)


# ------------------------------------------------------------------------ the clearing's


def _result(T: int, lmp: np.ndarray, pvg: np.ndarray) -> EmpcResult:
    """A solve's result with the LMPs and cleared VG given (the rest zero or flat)."""
    nb, nbr = len(BUSES), FEEDER.net.branches.f.size
    z = np.zeros
    return EmpcResult(status="optimal", method="centralized", objective=0.0, iterations=1,
                      solve_seconds=0.0, consensus_violation=0.0, vm_pu=np.ones((T, nb)),
                      va_deg=z((T, nb)), lmp_usd_per_mwh=lmp, lmp_q_usd_per_mvarh=z((T, nb)),
                      pg_mw=z((T, 1)), qg_mvar=z((T, 1)), pvg_mw=pvg, qvg_mvar=z(pvg.shape),
                      x_pu_h=z((T + 1, nb)), pf_mw=z((T, nbr)), qf_mvar=z((T, nbr)),
                      pt_mw=z((T, nbr)), qt_mvar=z((T, nbr)), losses_mw=z(T), demand_mw=z(T))


def test_a_solved_runs_binding_interval_is_settled_by_hand(db):
    """A (bus 2) bids (40, 35, 0) for 15:00, B (bus 6) stands at (0, 1, 0.5), C (bus 9) has
    no bid. The solve gives LMPs of 30 $/MWh at bus 2 and -20 at bus 6 at 15:00 (99 and 98
    at 15:05), and clears 0.05, 0.1 and 0 MW at 15:00:
    - A: payment 30 x 0.05 / 12 = 0.125; cost (40 x 0.0025 + 35 x 0.05) / 12 = 1.85 / 12
      = 0.1541666... -> 0.154166666667; surplus -0.029166666667;
    - B: payment -20 x 0.1 / 12 = -0.1666... -> -0.166666666667; cost (1 x 0.1 + 0.5) / 12
      = 0.05; surplus -0.216666666667;
    - C: no offer, no row; 15:05 is advisory: no row."""
    a, b = _participant(db, 2), _participant(db, 6)
    _participant(db, 9)  # C
    a_bid = _bid(db, a, T0, 40.0, 35.0, 0.0, 0.1)
    b_bid = _bid(db, b, None, 0.0, 1.0, 0.5, 0.2)
    run = new_run(db, FEEDER, "scheduler", GATE, LEAD, "centralized", 2, T0)
    rec = resolve(db, FEEDER, active(db, FEEDER), T0, 2, GATE)
    lmp = np.full((2, len(BUSES)), 40.0)
    lmp[0, 2], lmp[0, 6], lmp[0, 9] = 30.0, -20.0, 50.0
    lmp[1, 2], lmp[1, 6] = 99.0, 98.0
    pvg = np.array([[0.05, 0.1, 0.0], [0.07, 0.2, 0.0]])
    net = FEEDER.with_participants([2, 6, 9])
    persist_results(db, FEEDER, run, rec, net, _result(2, lmp, pvg))
    got = _settlements(db)
    assert set(got) == {(a.id, T0), (b.id, T0)}
    sa, sb = got[(a.id, T0)], got[(b.id, T0)]
    assert _amounts(sa) == (D("0.125"), D("0.154166666667"), D("-0.029166666667"))
    assert (sa.bid_id, sa.lmp_usd_per_mwh, sa.virtual_generation_mw, sa.run_id) == (
        a_bid, 30.0, 0.05, run.id)
    assert _amounts(sb) == (D("-0.166666666667"), D("0.05"), D("-0.216666666667"))
    assert (sb.bid_id, sb.lmp_usd_per_mwh, sb.virtual_generation_mw) == (b_bid, -20.0, 0.1)
    # The day statement: one interval each, rounded to the cent only there.
    st = statement(db, FEEDER.id, TZ, date(2026, 7, 15), None)
    assert [(p["participant_id"], p["payment_usd"], p["cost_usd"], p["surplus_usd"])
            for p in st["participants"]] == [(a.id, D("0.13"), D("0.15"), D("-0.03")),
                                             (b.id, D("-0.17"), D("0.05"), D("-0.22"))]
    # -0.041666666667 and 0.204166666667 and -0.245833333334 over both:
    assert (st["payment_usd"], st["cost_usd"], st["surplus_usd"]) == (
        D("-0.04"), D("0.20"), D("-0.25"))


def _plan(db: Session, t0: datetime, n: int, cleared: dict[int, tuple[float, float]]) -> Run:
    """A succeeded run of t0 whose plan covers n intervals from t0; ``cleared``: participant
    -> (its VG in each, its LMP at 15:00, one $/MWh more each interval later)."""
    run = new_run(db, FEEDER, "scheduler", t0 - timedelta(minutes=1), LEAD, "centralized", 5,
                  t0)
    run.status, run.price_source = "succeeded", "centralized"
    for k in range(n):
        t = t0 + k * STEP
        for bus in BUSES:
            db.add(BusResult(run_id=run.id, interval_start=t, bus=bus, binding=k == 0,
                             vm_pu=1.0, va_deg=0.0, lmp_usd_per_mwh=40.0,
                             lmp_q_usd_per_mvarh=0.0, energy_state_pu_h=0.0))
        db.add(GeneratorResult(run_id=run.id, interval_start=t, generator="SUB", bus=0,
                               binding=k == 0, pg_mw=4.0, qg_mvar=1.0))
        db.add(IntervalResult(run_id=run.id, interval_start=t, binding=k == 0, losses_mw=0.1,
                              demand_mw=8.0, virtual_generation_mw=0.5))
        for pid, (vg, lmp) in cleared.items():
            db.add(ClearedVirtualGeneration(
                run_id=run.id, interval_start=t, participant_id=pid, binding=k == 0, bus=2,
                p_mw=vg, q_mvar=vg / 10, offered_mw=vg, lmp_usd_per_mwh=lmp + (t - T0) / STEP))
    db.flush()
    return run


def test_the_previous_plan_fallback_settles_at_most_what_is_offered_now(db):
    """The run of 14:55 planned 0.3 MW for A at 45 $/MWh and 0.2 MW for B at 44 for 15:00;
    now A offers 0.1 MW (standing bid (40, 35, 0)) and B nothing. The fallback settles A's
    0.1 MW: payment 45 x 0.1 / 12 = 0.375, cost (40 x 0.01 + 35 x 0.1) / 12 = 0.325,
    surplus 0.05; B gets no row; 15:05 is not settled."""
    a, b = _participant(db, 2), _participant(db, 2)
    a_bid = _bid(db, a, None, 40.0, 35.0, 0.0, 0.1)
    prev = _plan(db, T0 - STEP, 3, {a.id: (0.3, 45.0), b.id: (0.2, 44.0)})
    run = new_run(db, FEEDER, "scheduler", GATE, LEAD, "centralized", 2, T0)
    rec = resolve(db, FEEDER, active(db, FEEDER), T0, 2, GATE)
    assert shift_previous_plan(db, FEEDER, run, rec).id == prev.id
    got = _settlements(db)
    assert list(got) == [(a.id, T0)]
    s = got[(a.id, T0)]
    assert _amounts(s) == (D("0.375"), D("0.325"), D("0.05"))
    assert (s.bid_id, s.lmp_usd_per_mwh, s.virtual_generation_mw, s.run_id) == (
        a_bid, 45.0, 0.1, run.id)
    vg = {(v.participant_id, v.interval_start): v.p_mw for v in db.scalars(
        select(ClearedVirtualGeneration).where(ClearedVirtualGeneration.run_id == run.id))}
    assert vg == {(a.id, T0): 0.1, (b.id, T0): 0.0, (a.id, T0 + STEP): 0.1,
                  (b.id, T0 + STEP): 0.0}


# ------------------------------------------------------------------------ the day statement


def _row(db: Session, run: Run, p: Participant, t: datetime, lmp: float, vg: float,
         payment: str, cost: str) -> None:
    db.add(Settlement(feeder_id=FEEDER.id, run_id=run.id, participant_id=p.id,
                      interval_start=t, bid_id=None, lmp_usd_per_mwh=lmp,
                      virtual_generation_mw=vg, payment_usd=D(payment), cost_usd=D(cost),
                      surplus_usd=D(payment) - D(cost)))


def test_the_day_statement_sums_each_participants_intervals_then_rounds(db):
    """The local day 2026-07-15 (EDT) is 04:00Z on the 15th to 04:00Z on the 16th.
    A (bus 2): 04:00Z 24 $/MWh x 0.05 MW = 0.1 $ (cost 0.05), 15:00Z 25 x 0.01 = 0.25 / 12
    = 0.020833333333 (cost 0.01), 03:55Z on the 16th 1 x 0.05 = 0.004166666667 (cost 0):
    payment 0.125 -> 0.13, cost 0.06, surplus 0.065 -> 0.07, VG (0.05 + 0.01 + 0.05) / 12
    = 0.009166666667 MWh; its 03:55Z row of the 15th (the 14th locally) and its 04:00Z row
    of the 16th are other days.
    B (bus 6): 15:00Z -36 x 0.1 = -0.3 (cost 0.1 / 12 = 0.008333333333), 15:05Z 0 x 0.2 = 0
    (cost 6 / 12 = 0.5): payment -0.30, cost 0.508333333333 -> 0.51, surplus
    -0.808333333333 -> -0.81.
    C (bus 9): 15:00Z 30 x 0.05 = 0.125 (cost 0): 0.13, 0.00, 0.13.
    The day: payment 0.125 - 0.3 + 0.125 = -0.05 (not -0.04, the sum of the rounded
    totals), cost 0.568333333333 -> 0.57, surplus -0.618333333333 -> -0.62."""
    a, b, c = _participant(db, 2), _participant(db, 6), _participant(db, 9)
    run = new_run(db, FEEDER, "scheduler", GATE, LEAD, "centralized", 5, T0)
    day_start, next_day = datetime(2026, 7, 15, 4, tzinfo=UTC), datetime(2026, 7, 16, 4,
                                                                         tzinfo=UTC)
    _row(db, run, a, day_start - STEP, 180.0, 0.6, "9", "0")
    _row(db, run, a, day_start, 24.0, 0.05, "0.1", "0.05")
    _row(db, run, a, T0, 25.0, 0.01, "0.020833333333", "0.01")
    _row(db, run, a, next_day - STEP, 1.0, 0.05, "0.004166666667", "0")
    _row(db, run, a, next_day, 84.0, 1.0, "7", "0")
    _row(db, run, b, T0, -36.0, 0.1, "-0.3", "0.008333333333")
    _row(db, run, b, T0 + STEP, 0.0, 0.2, "0", "0.5")
    _row(db, run, c, T0, 30.0, 0.05, "0.125", "0")
    db.flush()
    db.expire_all()  # read back what the database holds
    st = statement(db, FEEDER.id, TZ, date(2026, 7, 15), None)
    assert (st["day"], st["start"], st["end"], st["hours"]) == (
        date(2026, 7, 15), day_start, next_day, 24.0)
    parts = {p["participant_id"]: p for p in st["participants"]}
    assert list(parts) == [a.id, b.id, c.id]
    totals = {pid: (p["name"], p["payment_usd"], p["cost_usd"], p["surplus_usd"],
                    p["virtual_generation_mwh"]) for pid, p in parts.items()}
    assert totals == {
        a.id: ("bus 2", D("0.13"), D("0.06"), D("0.07"), D("0.009166666667")),
        b.id: ("bus 6", D("-0.30"), D("0.51"), D("-0.81"), D("0.025")),
        c.id: ("bus 9", D("0.13"), D("0.00"), D("0.13"), D("0.004166666667"))}
    assert [r.interval_start for r in parts[a.id]["intervals"]] == [
        day_start, T0, next_day - STEP]
    assert parts[a.id]["intervals"][1].payment_usd == D("0.020833333333")
    assert (st["payment_usd"], st["cost_usd"], st["surplus_usd"]) == (
        D("-0.05"), D("0.57"), D("-0.62"))
    # One participant's statement; the local day before holds A's 03:55Z row only.
    only_b = statement(db, FEEDER.id, TZ, date(2026, 7, 15), b.id)
    assert [p["participant_id"] for p in only_b["participants"]] == [b.id]
    assert (only_b["payment_usd"], only_b["cost_usd"], only_b["surplus_usd"]) == (
        D("-0.30"), D("0.51"), D("-0.81"))
    before = statement(db, FEEDER.id, TZ, date(2026, 7, 14), None)
    assert [(p["participant_id"], p["payment_usd"]) for p in before["participants"]] == [
        (a.id, D("9.00"))]
    assert statement(db, "another-feeder", TZ, date(2026, 7, 15), None)["participants"] == []


# ------------------------------------------------------------------------ a real solve


def _exact(x: Fraction) -> Decimal:
    """x to 1e-12, half to even, from its exact value."""
    return Decimal(round(x * 10**12)).scaleb(-12)


def _frac(x: float) -> Fraction:
    return Fraction(repr(float(x)))


def test_a_solved_run_pays_lmp_times_vg_for_five_minutes(tmp_path, database_url):
    """lebanon13, the centralized method, 2 intervals: A (bus 2) bids (40, 35, 0) for 15:00,
    B (bus 6) stands at (0, 1, 0), C (bus 9) has none. Their marginal costs (at most
    35 + 2 x 40 x 0.1 = 43 and 1 $/MWh) are below the LMPs, so all they offer clears; each
    row is the stored LMP at the bus times the stored VG times 1/12 h, exactly, to 1e-12."""
    upgrade(database_url)
    engine = make_engine(database_url)
    factory = session_factory(engine)
    clearing = ClearingEngine(FEEDER, "centralized", 2)
    try:
        with factory() as db, db.begin():
            a, b = _participant(db, 2), _participant(db, 6)
            _participant(db, 9)  # C
            bids = {a.id: (40.0, 35.0, 0.0), b.id: (0.0, 1.0, 0.0)}
            _bid(db, a, T0, 40.0, 35.0, 0.0, 0.1)
            _bid(db, b, None, 0.0, 1.0, 0.0, 0.2)
            run_id = new_run(db, FEEDER, "scheduler", GATE, LEAD, "centralized", 2, T0).id
            buses = {a.id: 2, b.id: 6}
        run = execute_run(factory, clearing, run_id, SetClock(GATE))
        assert (run.status, run.price_source) == ("succeeded", "centralized")
        with factory() as db:
            rows = list(db.scalars(select(Settlement).order_by(Settlement.participant_id)))
            assert [(s.participant_id, s.interval_start, s.run_id) for s in rows] == [
                (a.id, T0, run_id), (b.id, T0, run_id)]
            for s in rows:
                lmp = db.get(BusResult, (run_id, T0, buses[s.participant_id])).lmp_usd_per_mwh
                vg = db.get(ClearedVirtualGeneration, (run_id, T0, s.participant_id)).p_mw
                assert lmp > 43.0  # the premise: every bid's marginal cost is below it
                assert (s.lmp_usd_per_mwh, s.virtual_generation_mw) == (lmp, vg)
                assert vg == pytest.approx(0.1 if s.participant_id == a.id else 0.2, abs=1e-6)
                A, B, C = (_frac(x) for x in bids[s.participant_id])
                p, h = _frac(vg), Fraction(5, 60)
                assert s.payment_usd == _exact(_frac(lmp) * p * h)
                assert s.cost_usd == _exact((A * p * p + B * p + C) * h)
                assert s.surplus_usd == s.payment_usd - s.cost_usd
            st = statement(db, FEEDER.id, TZ, date(2026, 7, 15), None)
            assert [p["payment_usd"] for p in st["participants"]] == [
                s.payment_usd.quantize(D("0.01"), rounding="ROUND_HALF_UP") for s in rows]
    finally:
        clearing.close()
        engine.dispose()
