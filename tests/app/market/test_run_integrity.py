"""No run is left hanging, a fallback that runs out says so, and a run of fallbacks is an
alert: as market functions on a real database session (SQLite and PostgreSQL) and through
HTTP. Each test failed before: an exception while storing a run's outcome left it
``running`` for good, and the previous-plan fallback copied a plan's last interval forward
without end (the same LMP settled as fresh for nine intervals)."""

from __future__ import annotations

import decimal
from datetime import timedelta

import pytest
from market_api import STEP, T0, bid, market_client
from sqlalchemy import func, select

from app.clock import iso
from app.market import clearing
from app.market import inputs as run_inputs
from app.market.clearing import abandon_interrupted, new_run
from app.market.state import health
from app.models import BusResult, IntervalResult, Run, Settlement


def _infeasible(m, t):
    """20 MW at bus 6 (within the operator's range): more than the substation imports."""
    r = m.client.post("/v1/forecasts", headers=m.operator(), json={
        "interval_start": iso(t), "bus": 6, "load_p_mw": 20.0, "load_q_mvar": 10.0})
    assert r.status_code == 201, r.text


def _rows(m, model, run_id):
    with m.app.state.market.factory() as db:
        return db.scalar(select(func.count()).select_from(model).where(
            model.run_id == run_id))


@pytest.fixture
def market(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, method="centralized",
                       rate_limit_per_minute=0) as m:
        yield m


def test_an_exception_in_the_fallbacks_settlement_ends_the_run_failed(market, monkeypatch):
    """decimal.InvalidOperation in the settlement of a previous-plan fallback: the run ends
    failed (price source none) with the reason, nothing of it half-stored, and a restart of
    the service leaves it so (it was left ``running`` for good)."""
    m = market
    p = m.register(bus=2)
    h = m.login(p)
    assert m.client.post("/v1/bids", json=bid(None), headers=h).status_code == 201
    good = m.clear()
    assert good["status"] == "succeeded"
    _infeasible(m, T0 + STEP)
    m.clock.advance(STEP)

    def broken(*args, **kw):
        raise decimal.InvalidOperation([decimal.InvalidOperation])

    monkeypatch.setattr(clearing, "interval_amounts", broken)
    bad = m.clear()
    assert bad["status"] == "failed" and bad["price_source"] == "none", bad
    assert "InvalidOperation" in bad["failure_reason"]
    assert bad["attempts"][-1]["step"] == "error"
    assert _rows(m, BusResult, bad["id"]) == 0 and _rows(m, Settlement, bad["id"]) == 0
    prices = m.client.get("/v1/prices", headers=m.operator(), params={
        "start": iso(T0 + STEP), "end": iso(T0 + 2 * STEP), "binding": "true"}).json()
    assert prices["items"] == []  # no binding price for the interval
    monkeypatch.undo()
    m.clock.advance(STEP)
    assert m.clear()["price_source"] == "centralized"  # the market goes on


@pytest.mark.parametrize("where", ["resolve", "persist_results"])
def test_an_exception_resolving_or_storing_a_run_ends_it_failed(market, monkeypatch, where):
    """Resolving the inputs raised (the run stayed ``queued``), storing the results raised
    (it stayed ``running``): each ends failed with its reason, as a function call too."""
    m = market

    def broken(*args, **kw):
        raise RuntimeError(f"{where} broke")

    target = run_inputs if where == "resolve" else clearing
    monkeypatch.setattr(target, where, broken)
    run = m.clear()
    assert run["status"] == "failed" and run["price_source"] == "none"
    assert run["failure_reason"] == f"the run raised RuntimeError: {where} broke"
    assert run["finished_at"] is not None
    mk = m.app.state.market
    with mk.factory() as db:
        assert db.get(Run, run["id"]).status == "failed"
    # The function itself: a run already final is returned as it is.
    again = clearing.fail_run(mk.factory, run["id"], mk.clock.now(), "later")
    assert again.failure_reason == f"the run raised RuntimeError: {where} broke"


def test_the_previous_plan_is_shifted_only_as_far_as_it_reaches(market):
    """T = 5: after one solved run, each infeasible interval takes the plan one interval
    further, covering one interval less; the fifth has no plan left: failed, price source
    none, no binding price, not settled (the plan's last interval was copied forward as
    fresh prices, and settled, without end)."""
    m = market
    p = m.register(bus=2)
    assert m.client.post("/v1/bids", json=bid(None), headers=m.login(p)).status_code == 201
    good = m.clear()
    assert good["status"] == "succeeded"
    for k in range(1, 6):
        _infeasible(m, T0 + k * STEP)
    runs = []
    for _ in range(5):
        m.clock.advance(STEP)
        runs.append(m.clear())
    assert [r["price_source"] for r in runs] == ["previous_plan"] * 4 + ["none"]
    assert [r["status"] for r in runs] == ["succeeded"] * 4 + ["failed"]
    # Each fallback's plan: the intervals of the solved plan it still reaches.
    assert [_rows(m, IntervalResult, r["id"]) for r in runs] == [4, 3, 2, 1, 0]
    op = m.operator()
    solved = m.client.get("/v1/prices", headers=op, params={
        "run_id": good["id"], "bus": 2}).json()["items"]
    binding = m.client.get("/v1/prices", headers=op, params={
        "start": iso(T0), "end": iso(T0 + 6 * STEP), "bus": 2, "binding": "true"}
        ).json()["items"]
    assert [x["interval_start"] for x in binding] == [iso(T0 + k * STEP) for k in range(5)]
    assert [x["lmp_usd_per_mwh"] for x in binding] == [x["lmp_usd_per_mwh"] for x in solved]
    with m.app.state.market.factory() as db:
        settled = list(db.scalars(select(Settlement.interval_start).order_by(
            Settlement.interval_start)))
    assert settled == [T0 + k * STEP for k in range(5)]  # not the sixth interval
    assert "no earlier run's plan covers this interval" in runs[-1]["failure_reason"]


def test_a_run_of_fallbacks_degrades_the_market_and_a_good_run_ends_it(market):
    m = market
    mk = m.app.state.market
    m.clear()
    for k in range(1, 4):
        _infeasible(m, T0 + k * STEP)
    for k in range(3):
        m.clock.advance(STEP)
        m.clear()
        with mk.factory() as db:
            h = health(db, mk.feeder.id, 3)
        assert h.degraded is (k == 2) and h.fallbacks_in_a_row == k + 1
    assert h.since == T0 + STEP
    assert "3 runs in a row without the centralized method's own prices" in h.reason
    assert "prices from previous_plan" in h.reason
    m.clock.advance(STEP)
    assert m.clear()["price_source"] == "centralized"
    with mk.factory() as db:
        h = health(db, mk.feeder.id, 3)
    assert not h.degraded and h.reason is None and h.fallbacks_in_a_row == 0


def test_advisory_prices_of_a_suspended_interval_are_stale(market):
    """An earlier run's advisory prices for an interval the market was suspended for are
    served ``stale: true`` (they were shown fresh)."""
    m = market
    mk = m.app.state.market
    good = m.clear()
    m.clock.advance(STEP)
    with mk.factory() as db, db.begin():
        new_run(db, mk.feeder, "scheduler", mk.clock.now(), 60.0, "centralized", 5,
                T0 + STEP, "suspended", "the operator suspended the market")
    rows = m.client.get("/v1/prices", headers=m.operator(), params={
        "start": iso(T0), "end": iso(T0 + 3 * STEP), "bus": 2}).json()["items"]
    assert [(x["interval_start"], x["run_id"], x["stale"]) for x in rows] == [
        (iso(T0), good["id"], False), (iso(T0 + STEP), good["id"], True),
        (iso(T0 + 2 * STEP), good["id"], True)]


def test_a_run_still_open_past_its_interval_is_ended_by_the_clock(market):
    """A queued or running run whose interval has ended, whoever owns it: abandoned with
    the reason, price source none; a younger open run is left to its process."""
    mk = market.app.state.market
    now = mk.clock.now()
    with mk.factory() as db, db.begin():
        old = new_run(db, mk.feeder, "scheduler", now, 60.0, "centralized", 5, T0)
        young = new_run(db, mk.feeder, "scheduler", now, 60.0, "centralized", 5, T0 + STEP)
        old.status = "running"
        ids = (old.id, young.id)
    later = T0 + timedelta(minutes=5, seconds=1)
    with mk.factory() as db, db.begin():
        ended = abandon_interrupted(db, mk.feeder.id, later - STEP, "past its deadline")
    assert ended == [ids[0]]
    with mk.factory() as db:
        o, y = db.get(Run, ids[0]), db.get(Run, ids[1])
        assert (o.status, o.price_source, o.failure_reason) == (
            "abandoned", "none", "past its deadline")
        assert y.status == "queued"
