"""The market clock in one process, pass by pass (``Scheduler.tick`` on a set clock), on
SQLite and PostgreSQL (``database_url``): each
interval's run starts at its gate exactly once, missed and suspended intervals are recorded,
and a run that cannot get the solver in time falls back without delaying the next."""

from __future__ import annotations

from datetime import timedelta

from market_api import STEP, T0, market_client

from app.clock import ReplayClock, iso
from app.runtime import open_market
from app.scheduler import Scheduler

GATE = timedelta(seconds=60)


def _runs(m) -> list[dict]:
    items = m.client.get("/v1/runs", headers=m.operator(), params={"limit": 100}).json()
    return sorted(items["items"], key=lambda r: r["interval_start"])


def _wait(sched: Scheduler) -> None:
    for f in list(sched.futures.values()):
        f.result(timeout=300)


def test_each_gate_starts_its_run_once_however_many_schedulers(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, method="centralized") as m:
        one = Scheduler(m.app.state.market)
        other_market = open_market(m.settings, m.clock)  # a second process on the database
        two = Scheduler(other_market)
        try:
            assert one.tick() == [] and two.tick() == []  # 14:58:30: no gate has come
            m.clock.set(T0 - GATE)  # T0's gate
            started = one.tick() + two.tick() + one.tick()
            assert len(started) == 1
            _wait(one)
            m.clock.set(T0 + STEP - GATE)
            assert len(two.tick() + one.tick()) == 1
            _wait(two)
        finally:
            other_market.close()
        runs = _runs(m)
        assert [(r["interval_start"], r["status"]) for r in runs] == [
            (iso(T0), "succeeded"), (iso(T0 + STEP), "succeeded")]
        assert runs[0]["started_at"] == iso(T0 - GATE) and not runs[0]["late"]


def test_intervals_without_a_run_are_missed_and_never_solved(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, method="centralized") as m:
        sched = Scheduler(m.app.state.market)
        m.clock.set(T0 - GATE)
        sched.tick()
        _wait(sched)
        # The process was down from 15:00 to 15:19: 15:05 .. 15:15 started without a run.
        m.clock.set(T0 + 4 * STEP - GATE)
        started = sched.tick()
        _wait(sched)
        runs = _runs(m)
        assert [(r["interval_start"], r["status"]) for r in runs] == [
            (iso(T0), "succeeded"), (iso(T0 + STEP), "missed"), (iso(T0 + 2 * STEP), "missed"),
            (iso(T0 + 3 * STEP), "missed"), (iso(T0 + 4 * STEP), "succeeded")]
        assert started == [runs[-1]["id"]]
        missed = runs[1]
        assert missed["failure_reason"] == "no run before the interval started"
        assert missed["started_at"] is None and missed["iterations"] is None


def test_a_suspended_market_records_its_intervals_and_publishes_no_binding_prices(
        tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, method="centralized") as m:
        op = m.operator()
        sched = Scheduler(m.app.state.market)
        r = m.client.post("/v1/market/suspend", json={"reason": "maintenance"}, headers=op)
        assert r.status_code == 200 and r.json()["suspended"] is True
        again = m.client.post("/v1/market/suspend", json={"reason": "x"}, headers=op)
        assert again.status_code == 409
        assert m.client.post("/v1/runs", headers=op).status_code == 409
        m.clock.set(T0 - GATE)
        assert sched.tick() == []
        m.clock.set(T0 + STEP - GATE)
        assert m.client.post("/v1/market/resume", json={"reason": "done"},
                             headers=op).status_code == 200
        sched.tick()
        _wait(sched)
        runs = _runs(m)
        assert [(r["interval_start"], r["status"]) for r in runs] == [
            (iso(T0), "suspended"), (iso(T0 + STEP), "succeeded")]
        assert runs[0]["failure_reason"] == "the operator suspended the market"
        binding = m.client.get("/v1/prices", headers=op, params={
            "start": iso(T0), "end": iso(T0 + STEP), "binding": "true"}).json()["items"]
        assert binding == []
        audit = [a["action"] for a in m.client.get("/v1/audit", headers=op).json()["items"]]
        assert "market.suspend" in audit and "market.resume" in audit


def test_a_run_that_cannot_get_the_solver_in_time_falls_back_on_time(tmp_path, database_url):
    """The solver is still busy (an earlier run running long): the next run starts at its
    gate, gives up before its interval starts, and publishes the previous plan shifted."""
    with market_client(tmp_path, database_url=database_url, method="centralized") as m:
        market = m.app.state.market
        sched = Scheduler(market)
        m.clock.set(T0 - GATE)
        sched.tick()
        _wait(sched)
        # From T0 + 5 min's gate on, a replay clock at 12x: its interval starts in 5 s.
        market.clock = ReplayClock(T0 + STEP - GATE, 12.0)
        sched.market.clock = market.clock
        market.engine.lock.acquire()  # the long solve
        try:
            sched.tick()
            _wait(sched)
        finally:
            market.engine.lock.release()
        run = _runs(m)[-1]
        assert run["interval_start"] == iso(T0 + STEP)
        assert run["status"] == "succeeded" and run["price_source"] == "previous_plan"
        assert run["attempts"][0]["step"] == "centralized"
        assert run["attempts"][0]["status"] == "busy"
        assert run["late"] is False  # it gave up 15 s (1.25 s of wall time) before T0 + 5 min
