"""The operator cancels a stuck run and runs its interval again: as market functions on a
real database session (SQLite and PostgreSQL) and through HTTP. The run that supersedes the
cancelled one is the interval's one run that publishes; two runs of one interval that are
not cancelled still cannot both exist (the exactly-once rule)."""

from __future__ import annotations

import threading
from datetime import timedelta

import pytest
from market_api import STEP, T0, market_client
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from app.auth import Principal
from app.clock import iso
from app.market.clearing import cancel_run, new_run, request_run
from app.market.errors import Conflict, GateClosed
from app.models import AuditEntry, Run

OPERATOR = Principal(0, "operator", "operator", None)


@pytest.fixture
def market(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, method="centralized",
                       rate_limit_per_minute=0) as m:
        yield m


def test_cancel_and_run_again_as_functions(market):
    mk = market.app.state.market
    f, now = mk.feeder, mk.clock.now()  # 14:58:30, T0's gate is at 14:59
    with mk.factory() as db, db.begin():
        stuck = request_run(db, f, OPERATOR, now, 60.0, "centralized", 5, T0)
        stuck.status = "running"
        stuck_id = stuck.id
    later = T0 - timedelta(seconds=20)  # past T0's gate: a new request is refused ...
    with mk.factory() as db, db.begin(), pytest.raises(Conflict) as exc:
        request_run(db, f, OPERATOR, later, 60.0, "centralized", 5, T0)
    assert exc.value.extra["run_id"] == stuck_id
    with mk.factory() as db, db.begin():
        c = cancel_run(db, OPERATOR, stuck_id, "the solve hung", later)
        assert (c.status, c.price_source) == ("cancelled", "none")
        assert c.failure_reason == "cancelled by operator: the solve hung"
    with mk.factory() as db, db.begin():  # ... until the stuck one is cancelled
        again = request_run(db, f, OPERATOR, later, 60.0, "centralized", 5, T0)
        again_id = again.id
    with mk.factory() as db:
        assert db.get(Run, stuck_id).superseded_by == again_id
        actions = [a.action for a in db.scalars(select(AuditEntry).order_by(AuditEntry.id))]
        assert actions == ["run.request", "run.cancel", "run.request"]
    with mk.factory() as db, db.begin(), pytest.raises(Conflict):  # one run per interval
        request_run(db, f, OPERATOR, later, 60.0, "centralized", 5, T0)
    with mk.factory() as db, db.begin(), pytest.raises(Conflict):  # only an open run
        db.get(Run, again_id).status = "succeeded"
        db.flush()
        cancel_run(db, OPERATOR, again_id, "too late", later)


def test_an_interval_that_is_over_is_not_run_again(market):
    mk = market.app.state.market
    now = mk.clock.now()
    with mk.factory() as db, db.begin():
        r = request_run(db, mk.feeder, OPERATOR, now, 60.0, "centralized", 5, T0)
        cancel_run(db, OPERATOR, r.id, "stuck", now)
    with mk.factory() as db, db.begin(), pytest.raises(GateClosed):
        request_run(db, mk.feeder, OPERATOR, T0 + STEP, 60.0, "centralized", 5, T0)


def test_two_runs_of_an_interval_that_are_not_cancelled_cannot_both_exist(market):
    """The unique index over runs that are not cancelled keeps the exactly-once rule."""
    mk = market.app.state.market
    now = mk.clock.now()
    with mk.factory() as db, db.begin():
        first = new_run(db, mk.feeder, "scheduler", now, 60.0, "centralized", 5, T0)
        first.status = "cancelled"
    with mk.factory() as db, db.begin():
        new_run(db, mk.feeder, "scheduler", now, 60.0, "centralized", 5, T0)
    with pytest.raises(IntegrityError), mk.factory() as db, db.begin():
        new_run(db, mk.feeder, "scheduler", now, 60.0, "centralized", 5, T0)


def test_a_stuck_run_cancelled_through_http_and_its_interval_cleared_again(market,
                                                                           monkeypatch):
    m = market
    mk = m.app.state.market
    op = m.operator()
    release, entered = threading.Event(), threading.Event()
    real = mk.engine.solve

    def hangs_once(*args, **kw):
        if not entered.is_set():
            entered.set()
            release.wait(60)
        return real(*args, **kw)

    monkeypatch.setattr(mk.engine, "solve", hangs_once)
    r = m.client.post("/v1/runs", headers=op)
    assert r.status_code == 202, r.text
    stuck = r.json()["id"]
    assert entered.wait(30)
    m.clock.set(T0 - timedelta(seconds=30))  # its gate has passed; it still solves
    assert m.client.get(f"/v1/runs/{stuck}", headers=op).json()["status"] == "running"
    again = m.client.post("/v1/runs", json={"interval_start": iso(T0)}, headers=op)
    assert again.status_code == 409 and again.json()["run"]["id"] == stuck
    c = m.client.post(f"/v1/runs/{stuck}/cancel", json={"reason": "the solve hung"},
                      headers=op)
    assert c.status_code == 200, c.text
    assert (c.json()["status"], c.json()["price_source"]) == ("cancelled", "none")
    assert m.client.post(f"/v1/runs/{stuck}/cancel", json={"reason": "again"},
                         headers=op).status_code == 409
    r = m.client.post("/v1/runs", json={"interval_start": iso(T0)}, headers=op)
    assert r.status_code == 202, r.text
    new = m.wait(r.json()["id"])
    assert new["status"] == "succeeded" and new["interval_start"] == iso(T0)
    release.set()  # the hung solve ends: its result is dropped, the run stays cancelled
    for _ in range(200):
        if entered.is_set() and not mk.engine.lock.locked():
            break
        threading.Event().wait(0.05)
    old = m.client.get(f"/v1/runs/{stuck}", headers=op).json()
    assert old["status"] == "cancelled" and old["superseded_by"] == new["id"]
    prices = m.client.get("/v1/prices", headers=op, params={
        "start": iso(T0), "end": iso(T0 + STEP), "binding": "true"}).json()["items"]
    assert prices and {p["run_id"] for p in prices} == {new["id"]}
    listed = m.client.get("/v1/runs", headers=op, params={"status": "cancelled"}).json()
    assert [x["id"] for x in listed["items"]] == [stuck]
    audit = [a["action"] for a in m.client.get("/v1/audit", headers=op).json()["items"]]
    assert audit.count("run.cancel") == 1
    assert m.client.post(f"/v1/runs/{stuck}/cancel", json={"reason": "x"},
                         headers=m.login(m.register(bus=2))).status_code == 403


def test_the_migration_keeps_stored_runs_and_the_rule(tmp_path, database_url):
    """A database at revision 0003 with a run in it: upgraded, the run is still there, a
    second run of its interval is still refused, and one after its cancellation is not."""
    from sqlalchemy import create_engine, text

    from app.db import upgrade

    upgrade(database_url, "0003")
    engine = create_engine(database_url)
    with engine.begin() as c:
        c.execute(text(
            "INSERT INTO runs (feeder_id, interval_start, horizon, status, method, late, "
            "created_at, solver_version, settings) VALUES ('lebanon13', :t, 5, 'succeeded', "
            "'aladin', false, :t, 'x', '{}')"), {"t": T0})
    upgrade(database_url)
    insert = text("INSERT INTO runs (feeder_id, interval_start, horizon, status, method, "
                  "late, created_at, solver_version, settings) VALUES ('lebanon13', :t, 5, "
                  ":s, 'aladin', false, :t, 'x', '{}')")
    with engine.begin() as c:
        assert c.execute(text("SELECT status, superseded_by FROM runs")).all() == [
            ("succeeded", None)]
    with pytest.raises(IntegrityError), engine.begin() as c:
        c.execute(insert, {"t": T0, "s": "queued"})
    with engine.begin() as c:
        c.execute(text("UPDATE runs SET status = 'cancelled'"))
        c.execute(insert, {"t": T0, "s": "queued"})
        assert c.execute(text("SELECT count(*) FROM runs")).scalar() == 2
    engine.dispose()
