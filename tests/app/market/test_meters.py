"""Meter readings (``app.market.meters``) on a real session, SQLite and PostgreSQL: posted by a
participant for itself or by the operator for anyone, all or nothing; 15- and 60-minute
readings spread over their 5-minute intervals pro rata; revisions keep the reading they
replace and take the next version; bounds naming the field; gaps are the settled intervals
without a current reading. And through HTTP: the routes, a participant's scope, an OpenADR
USAGE report landing in the same table."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from decimal import Decimal

import pytest
from conftest import default_bounds
from market_api import market_client

from app.auth import Principal
from app.clock import iso
from app.feeder import load_feeder
from app.market import meters as svc
from app.market.errors import Conflict, Forbidden, Invalid
from app.market.participants import register
from app.models import MeterReading, Run, Settlement
from app.settings import DEFAULT_TIMEZONE

FEEDER = load_feeder("lebanon13", DEFAULT_TIMEZONE)
OPERATOR = Principal(0, "operator", "operator", None)
BOUNDS = default_bounds()
NOW = datetime(2026, 7, 15, 16, 2, tzinfo=UTC)  # 12:02 EDT
T = datetime(2026, 7, 15, 15, 0, tzinfo=UTC)  # 11:00 EDT: over
R = svc.ReadingIn


def _participant(db, bus: int = 6, kind: str = "flexible_load", **ratings) -> Principal:
    p, client, _ = register(db, FEEDER, OPERATOR, f"{kind} {bus}", bus, kind,
                            NOW - timedelta(days=2), BOUNDS, ratings)
    return Principal(client.id, client.client_id, "participant", p.id)


def _post(db, who: Principal, *items: svc.ReadingIn, now: datetime = NOW) -> list:
    return svc.post(db, FEEDER, who, list(items), now, BOUNDS,
                    [f"/readings/{k}" for k in range(len(items))])


def test_a_5_minute_reading_is_stored_as_posted(db):
    p = _participant(db)
    (m,) = _post(db, p, R(T, 41.5, 2.0))
    assert (m.participant_id, m.interval_start, m.import_kwh, m.export_kwh, m.version,
            m.source, m.interval_minutes, m.posted_by, m.superseded_at) == (
        p.participant_id, T, 41.5, 2.0, 1, "api", 5, p.client_id, None)


def test_a_15_and_a_60_minute_reading_are_spread_pro_rata(db):
    """150 kWh over 15 minutes: 50 in each 5-minute interval; 480 kWh imported and 12
    exported over the hour from 10:00 EDT: 40 and 1 in each of its 12 intervals."""
    p = _participant(db)
    rows = _post(db, p, R(T, 150.0, 0.0, 15), R(T - timedelta(hours=1), 480.0, 12.0, 60))
    quarter, hour = rows[:3], rows[3:]
    assert [m.interval_start for m in quarter] == [T + timedelta(minutes=5 * k)
                                                   for k in range(3)]
    assert [m.import_kwh for m in quarter] == [50.0] * 3
    assert len(hour) == 12 and {(m.import_kwh, m.export_kwh) for m in hour} == {(40.0, 1.0)}
    assert {m.interval_minutes for m in hour} == {60}
    assert hour[0].interval_start == T - timedelta(hours=1)


def test_a_revision_keeps_the_reading_it_replaces(db):
    """A second reading of 11:00 is version 2; the first stays, superseded at the time of
    the second; a 15-minute reading over 11:00-11:15 later makes 11:00 version 3 and
    11:05, 11:10 version 1."""
    p = _participant(db)
    (v1,) = _post(db, p, R(T, 41.5, 0.0))
    (v2,) = _post(db, p, R(T, 38.0, 0.0), now=NOW + timedelta(minutes=1))
    assert (v1.superseded_at, v2.version, v2.superseded_at) == (
        NOW + timedelta(minutes=1), 2, None)
    rows = _post(db, p, R(T, 120.0, 0.0, 15), now=NOW + timedelta(minutes=2))
    assert [m.version for m in rows] == [3, 1, 1]
    assert v2.superseded_at == NOW + timedelta(minutes=2)
    current = svc.listing(db, FEEDER, OPERATOR, p.participant_id, None, None, False, 0, 100)
    assert [(m.interval_start, m.import_kwh) for m in current] == [
        (T, 40.0), (T + timedelta(minutes=5), 40.0), (T + timedelta(minutes=10), 40.0)]
    every = svc.listing(db, FEEDER, OPERATOR, p.participant_id, None, None, True, 0, 100)
    assert [m.version for m in every if m.interval_start == T] == [1, 2, 3]


def test_a_batch_is_all_or_nothing(db):
    p = _participant(db)
    with pytest.raises(Invalid) as err:
        _post(db, p, R(T, 10.0, 0.0), R(T, -1.0, 0.0, 5))
    assert err.value.errors[0]["pointer"] == "/readings/1/import_kwh"
    assert db.query(MeterReading).count() == 0
    with pytest.raises(Invalid, match="twice"):  # 11:05 in both
        _post(db, p, R(T, 30.0, 0.0, 15), R(T + timedelta(minutes=5), 10.0, 0.0))


@pytest.mark.parametrize(("item", "error", "pointer", "words"), [
    (R(T, 1.0, 0.0, 10), Invalid, "/readings/0/interval_minutes", "one of 5, 15, 60"),
    (R(T + timedelta(minutes=5), 1.0, 0.0, 15), Invalid, "/readings/0/interval_start",
     "its grid"),
    (R(T + timedelta(minutes=30), 1.0, 0.0, 60), Invalid, "/readings/0/interval_start",
     "its grid"),
    (R(T + timedelta(minutes=60), 1.0, 0.0), Conflict, "/readings/0/interval_start",
     "has not ended"),
    (R(T + timedelta(minutes=60), 1.0, 0.0, 15), Conflict, "/readings/0/interval_start",
     "has not ended"),
    (R(T - timedelta(days=8), 1.0, 0.0), Invalid, "/readings/0/interval_start",
     "DEMPC_CORRECTION_WINDOW_DAYS"),
    # bus 6's largest load is 2.396503 MW: over 5 minutes at most 3 x 199.7 kWh
    (R(T, 600.0, 0.0), Invalid, "/readings/0/import_kwh", "DEMPC_PARTICIPANT_FORECAST_FACTOR"),
    (R(T, 1.0, -0.5), Invalid, "/readings/0/export_kwh", "outside"),
    (R(T, float("nan"), 0.0), Invalid, "/readings/0/import_kwh", "outside"),
])
def test_a_reading_outside_its_bounds_is_refused_naming_the_field(db, item, error, pointer,
                                                                 words):
    p = _participant(db)
    with pytest.raises(error) as err:
        _post(db, p, item)
    assert err.value.errors[0]["pointer"] == pointer, err.value.errors
    assert words in err.value.detail, err.value.detail


def test_the_bound_is_the_meters_largest_power(db):
    """Over 5 minutes: bus 6's load 2.396503 MW x 3 x 1000 / 12 = 599.126 kWh the most a
    participant's meter there may read; a generator's p_max_mw 0.3 MW: 75 kWh; a battery's
    larger rating 0.25 MW: 62.5 kWh (the operator's factor 10: 208.3 kWh)."""
    load = _participant(db)
    _post(db, load, R(T, 599.0, 0.0))
    gen = _participant(db, 4, "generator", p_max_mw=0.3)
    _post(db, gen, R(T, 0.0, 75.0))
    with pytest.raises(Invalid, match="0.3 MW"):
        _post(db, gen, R(T, 0.0, 75.1))
    bat = _participant(db, 9, "storage", energy_mwh=0.5, charge_mw=0.25, discharge_mw=0.2,
                       charge_efficiency=0.9, discharge_efficiency=0.9)
    with pytest.raises(Invalid):
        _post(db, bat, R(T, 62.6, 0.0))
    svc.post(db, FEEDER, OPERATOR, [R(T, 208.0, 0.0, 5, bat.participant_id)], NOW, BOUNDS,
             [""])


def test_whose_meter(db):
    a, b = _participant(db, 6), _participant(db, 9)
    with pytest.raises(Forbidden):
        _post(db, a, R(T, 1.0, 0.0, 5, b.participant_id))
    with pytest.raises(Invalid, match="required from the operator"):
        svc.post(db, FEEDER, OPERATOR, [R(T, 1.0, 0.0)], NOW, BOUNDS, [""])
    with pytest.raises(Invalid, match="no participant 999"):
        svc.post(db, FEEDER, OPERATOR, [R(T, 1.0, 0.0, 5, 999)], NOW, BOUNDS, [""])
    (m,) = svc.post(db, FEEDER, OPERATOR, [R(T, 1.0, 0.0, 5, b.participant_id)], NOW, BOUNDS,
                    [""])
    assert m.posted_by == "operator" and m.participant_id == b.participant_id
    assert svc.listing(db, FEEDER, a, b.participant_id, None, None, False, 0, 10) == []


def _settled(db, participant_id: int, *ts: datetime) -> None:
    """Settlement rows of binding intervals ts (of one run: the rows' other numbers do not
    matter here)."""
    run = db.query(Run).first()
    if run is None:
        run = Run(feeder_id=FEEDER.id, interval_start=ts[0], horizon=5, status="succeeded",
                  method="centralized", late=False, created_at=ts[0], solver_version="x",
                  settings={})
        db.add(run)
        db.flush()
    for t in ts:
        db.add(Settlement(feeder_id=FEEDER.id, run_id=run.id, participant_id=participant_id,
                          interval_start=t, bid_id=None, lmp_usd_per_mwh=60.0,
                          virtual_generation_mw=0.1, p_out_mw=0.1, p_in_mw=0.0,
                          payment_usd=Decimal("0.5"), cost_usd=Decimal("0.1"),
                          surplus_usd=Decimal("0.4")))
    db.flush()


def test_gaps_are_settled_intervals_without_a_current_reading(db):
    a, b = _participant(db, 6), _participant(db, 9)
    t1, t2, t3 = T, T + timedelta(minutes=5), T + timedelta(minutes=10)
    _settled(db, a.participant_id, t1, t2, t3)
    _settled(db, b.participant_id, t1)
    _post(db, a, R(t2, 10.0, 0.0))
    day = (T - timedelta(hours=1), T + timedelta(hours=1))
    assert svc.gaps(db, FEEDER, OPERATOR, None, *day) == {a.participant_id: [t1, t3],
                                                           b.participant_id: [t1]}
    assert svc.gaps(db, FEEDER, b, None, *day) == {b.participant_id: [t1]}
    _post(db, a, R(t1, 30.0, 0.0, 15))  # a revision of t2 still reads it
    assert svc.gaps(db, FEEDER, a, None, *day) == {}


# ------------------------------------------------------------------------ through HTTP


def test_meter_readings_through_http(tmp_path):
    with market_client(tmp_path, now=NOW) as m:
        p = m.register(bus=6)
        h, op = m.login(p), m.operator()
        r = m.client.post("/v1/meter-readings", headers=h, json={
            "interval_start": iso(T), "interval_minutes": 15, "import_kwh": 90.0})
        assert r.status_code == 201, r.text
        rows = r.json()["readings"]
        assert [(x["interval_start"], x["import_kwh"], x["export_kwh"], x["version"])
                for x in rows] == [(iso(T + timedelta(minutes=5 * k)), 30.0, 0.0, 1)
                                   for k in range(3)]
        assert r.headers["location"] == f"/v1/meter-readings/{rows[0]['id']}"
        r = m.client.post("/v1/meter-readings", headers=op, json={"readings": [
            {"participant_id": p["id"], "interval_start": iso(T), "import_kwh": 25.0}]})
        assert r.status_code == 201, r.text
        assert r.json()["readings"][0]["version"] == 2
        every = m.client.get("/v1/meter-readings", headers=h, params={
            "all_versions": "true"}).json()["items"]
        assert [(x["version"], x["current"]) for x in every if x["interval_start"] == iso(T)] \
            == [(1, False), (2, True)]
        assert m.client.get(f"/v1/meter-readings/{rows[0]['id']}", headers=h).json()[
            "superseded_at"] is not None
        for body, code, pointer in (
                ({"interval_start": iso(T), "import_kwh": -1.0}, 422, "/import_kwh"),
                ({"interval_start": iso(T), "import_kwh": 1.0, "interval_minutes": 10}, 422,
                 "/interval_minutes"),
                ({"interval_start": iso(T + timedelta(hours=1)), "import_kwh": 1.0}, 409,
                 "/interval_start"),
                ({"interval_start": iso(T), "import_kwh": 1.0, "participant_id": 99}, 403,
                 "/participant_id")):
            r = m.client.post("/v1/meter-readings", headers=h, json=body)
            assert r.status_code == code, r.text
            assert r.json()["errors"][0]["pointer"] == pointer, r.json()
        gaps = m.client.get("/v1/meter-readings/gaps", headers=op).json()
        assert gaps["participants"] == []
