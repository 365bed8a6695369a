"""Promises of the HTTP API, through HTTP only (``market_api.market_client``):

1. A bodiless ``POST /v1/runs`` clears the next interval whose gate is open, runs already
   made included (a run closes its gate); ``Idempotency-Key`` makes a retry return the first
   run; the next open interval is at most DEMPC_MAX_DAYS_AHEAD days ahead.
2. ``GET /v1/clock`` and ``GET /v1/market`` name that interval (UTC and local).
3. A JSON body with another content type is 415 (the form endpoints: a JSON body is 415).
4. A participant naming another participant in a ``participant_id`` query is 403.
5. Every 201 carries ``Location`` (a batch: its first item), documented, replays included.
"""

from __future__ import annotations

import json
from datetime import timedelta
from typing import Any
from zoneinfo import ZoneInfo

import pytest
from market_api import STEP, T0, bid, market_client

from app.clock import iso

PROBLEM = "application/problem+json"
TZ = ZoneInfo("America/New_York")
FAST = {"method": "centralized"}
DAY = "2026-07-15"
PAST = T0 - 2 * STEP  # an interval that ended before the clock's 14:58:30
MEASUREMENT = {"interval_start": iso(PAST),
               "buses": [{"bus": b, "energy_state_pu_h": 0.0} for b in range(13)],
               "generators": [{"generator": "SUB", "p_mw": 4.2}]}


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"] == PROBLEM, r.headers
    body = r.json()
    assert body["status"] == status, body
    return body


def local(t: Any) -> str:
    return t.astimezone(TZ).isoformat()


def post_run(m: Any, body: dict[str, Any] | None = None, **headers: str) -> Any:
    return m.client.post("/v1/runs", json=body, headers=m.operator() | headers)


# ------------------------------------------------------------------------ 1. runs


def test_a_bodiless_run_clears_the_next_interval_without_a_run(tmp_path):
    """After manual runs, a bodiless POST /v1/runs skips the intervals that have one."""
    with market_client(tmp_path, **FAST) as m:
        first = post_run(m, {"interval_start": iso(T0)})
        assert first.status_code == 202, first.text
        r = post_run(m)
        assert r.status_code == 202, r.text
        assert r.json()["interval_start"] == iso(T0 + STEP)
        assert r.headers["location"] == f"/v1/runs/{r.json()['id']}"
        assert post_run(m, {"interval_start": iso(T0 + 3 * STEP)}).status_code == 202
        starts = [post_run(m).json()["interval_start"] for _ in range(2)]
        assert starts == [iso(T0 + 2 * STEP), iso(T0 + 4 * STEP)]
        # An explicit interval that has a run is still 409, with that run.
        again = post_run(m, {"interval_start": iso(T0)})
        assert problem(again, 409)["run"]["id"] == first.json()["id"]
        for run in m.client.get("/v1/runs", headers=m.operator()).json()["items"]:
            m.wait(run["id"])


def test_idempotency_key_on_runs_returns_the_first_run(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        key = {"Idempotency-Key": "clear-11:00"}
        r1 = post_run(m, **key)
        assert r1.status_code == 202, r1.text
        r2 = post_run(m, **key)
        assert r2.status_code == 202, r2.text
        assert r2.json() == r1.json()
        assert r2.headers["location"] == r1.headers["location"] == f"/v1/runs/{r1.json()['id']}"
        assert r2.headers.get("idempotent-replayed") == "true"
        # the same key with a body: another request, refused
        other = post_run(m, {"interval_start": iso(T0 + STEP)}, **key)
        assert problem(other, 422)["errors"] == [{"header": "Idempotency-Key",
                                                  "detail": "reused"}]
        runs = m.client.get("/v1/runs", headers=m.operator()).json()["items"]
        assert [x["id"] for x in runs] == [r1.json()["id"]]
        # without a key, the next interval as usual
        r3 = post_run(m)
        assert r3.status_code == 202 and r3.json()["interval_start"] == iso(T0 + STEP)
        for run in (r1, r3):
            m.wait(run.json()["id"])


def test_the_next_open_interval_is_at_most_max_days_ahead(tmp_path):
    """max_days_ahead = 0.01 (14.4 min): from 14:58:30, the intervals up to 15:12:54 (T0,
    T0+5, T0+10 min) may run; then a bodiless run is 409 and an explicit later one 422."""
    with market_client(tmp_path, max_days_ahead=0.01, **FAST) as m:
        for k in range(3):
            r = post_run(m, {"interval_start": iso(T0 + k * STEP)})
            assert r.status_code == 202, r.text
        body = problem(post_run(m), 409)
        assert "DEMPC_MAX_DAYS_AHEAD" in body["detail"], body
        too_far = problem(post_run(m, {"interval_start": iso(T0 + 3 * STEP)}), 422)
        assert [e["pointer"] for e in too_far["errors"]] == ["/interval_start"], too_far
        assert "DEMPC_MAX_DAYS_AHEAD" in too_far["detail"]
        clock = m.client.get("/v1/clock").json()
        assert clock["next_open_interval"] is None and clock["next_open_interval_local"] is None
        for run in m.client.get("/v1/runs", headers=m.operator()).json()["items"]:
            m.wait(run["id"])


# ------------------------------------------------------------------------ 2. clock, market


def test_clock_and_market_name_the_interval_a_bodiless_run_clears(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        op = m.operator()

        def named() -> list[tuple[str, str]]:
            c = m.client.get("/v1/clock").json()
            s = m.client.get("/v1/market", headers=op).json()
            return [(c["next_open_interval"], c["next_open_interval_local"]),
                    (s["next_open_interval"], s["next_open_interval_local"])]

        assert named() == [(iso(T0), local(T0))] * 2
        assert post_run(m, {"interval_start": iso(T0)}).status_code == 202
        assert named() == [(iso(T0 + STEP), local(T0 + STEP))] * 2
        r = post_run(m)
        assert r.json()["interval_start"] == iso(T0 + STEP)
        assert named() == [(iso(T0 + 2 * STEP), local(T0 + 2 * STEP))] * 2
        spec = m.app.openapi()["components"]["schemas"]
        for model in ("ClockOut", "MarketOut"):
            props = spec[model]["properties"]
            for name in ("next_open_interval", "next_open_interval_local"):
                assert props[name].get("description"), (model, name)
            example = spec[model]["examples"][0]
            assert example["next_open_interval_local"] == "2026-07-15T11:00:00-04:00"
        for run in m.client.get("/v1/runs", headers=op).json()["items"]:
            m.wait(run["id"])


# ------------------------------------------------------------------------ 3. content types


@pytest.mark.parametrize("ctype", ["text/plain", "application/x-www-form-urlencoded", None])
def test_a_json_body_of_another_content_type_is_415(tmp_path, ctype):
    with market_client(tmp_path, **FAST) as m:
        h = m.login(m.register(bus=2))
        headers = h | ({"content-type": ctype} if ctype else {})
        r = m.client.post("/v1/bids", content=json.dumps(bid(T0)).encode(), headers=headers)
        body = problem(r, 415)
        assert "application/json" in body["detail"], body
        assert body["errors"][0]["header"] == "Content-Type", body
        assert m.client.get("/v1/bids", headers=h).json()["items"] == []
        # the JSON types stay accepted
        for ok in ("application/json", "application/json; charset=utf-8"):
            r = m.client.post("/v1/bids", content=json.dumps(bid(T0)).encode(),
                              headers=h | {"content-type": ok})
            assert r.status_code == 201, r.text


def test_the_form_endpoints_refuse_json_and_bodiless_runs_stay_accepted(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        creds = {"grant_type": "client_credentials", "client_id": "operator",
                 "client_secret": "operator-secret-for-tests-0001"}
        for path in ("/v1/auth/token", "/openadr3/auth/token"):
            body = problem(m.client.post(path, json=creds), 415)
            assert "application/x-www-form-urlencoded" in body["detail"], body
            assert m.client.post(path, data=creds).status_code == 200
        r = m.client.post("/v1/runs", headers=m.operator())  # no body, no content type
        assert r.status_code == 202, r.text
        m.wait(r.json()["id"])


def test_every_operation_with_a_body_documents_415(tmp_path):
    with market_client(tmp_path) as m:
        spec = m.app.openapi()
    bad = [f"{method.upper()} {path}" for path, item in spec["paths"].items()
           for method, op in item.items() if "requestBody" in op
           and "415" not in op["responses"]]
    assert not bad, bad


# ------------------------------------------------------------------------ 4. participant_id

SCOPED_QUERIES = {"/v1/bids": {}, "/v1/settlements": {"day": DAY}, "/v1/dispatch": {},
                  "/v1/meter-readings": {}, "/v1/meter-readings/gaps": {}}


def test_naming_another_participant_in_a_query_is_403(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        pa, pb = m.register(bus=2, name="A"), m.register(bus=3, name="B")
        ha, op = m.login(pa), m.operator()
        for path, params in SCOPED_QUERIES.items():
            r = m.client.get(path, params=params | {"participant_id": pb["id"]}, headers=ha)
            body = problem(r, 403)
            assert body["errors"] == [{"parameter": "participant_id",
                                       "detail": body["errors"][0]["detail"]}], body
            assert str(pb["id"]) in body["detail"], body
            for who, pid in ((ha, pa["id"]), (op, pb["id"])):
                r = m.client.get(path, params=params | {"participant_id": pid}, headers=who)
                assert r.status_code == 200, (path, r.text)
        csv = m.client.get("/v1/settlements", headers=ha, params={
            "day": DAY, "format": "csv", "participant_id": pb["id"]})
        problem(csv, 403)


def test_every_participant_id_query_is_covered(tmp_path):
    with market_client(tmp_path) as m:
        spec = m.app.openapi()
    found = {path for path, item in spec["paths"].items() for op in item.values()
             if isinstance(op, dict) and any(p.get("in") == "query" and
                                             p.get("name") == "participant_id"
                                             for p in op.get("parameters", []))}
    assert found == set(SCOPED_QUERIES)


# ------------------------------------------------------------------------ 5. Location


def test_every_201_carries_location_of_what_it_created(tmp_path):
    with market_client(tmp_path, **FAST) as m:
        op = m.operator()
        r = m.client.post("/v1/participants", json={"name": "A", "bus": 2}, headers=op)
        assert r.status_code == 201
        pa = r.json()
        assert r.headers["location"] == f"/v1/participants/{pa['id']}"
        h = m.login(pa)

        def created(path: str, body: dict[str, Any], who: dict[str, str], key: str,
                    items: str | None) -> dict[str, Any]:
            """POST it (twice with one Idempotency-Key): Location is the first item's URL,
            the replay's too, and GET there answers that item."""
            answers = [m.client.post(path, json=body, headers=who | {"Idempotency-Key": key})
                       for _ in range(2)]
            for a in answers:
                assert a.status_code == 201, a.text
            first = answers[0].json()[items][0] if items else answers[0].json()
            assert answers[0].headers["location"] == answers[1].headers["location"]
            got = m.client.get(answers[0].headers["location"], headers=who)
            assert got.status_code == 200, (answers[0].headers["location"], got.text)
            assert got.json() == first
            return first

        b = created("/v1/bids", bid(T0), h, "b1", "bids")
        batch = created("/v1/bids", {"bids": [bid(T0 + STEP), bid(T0 + 2 * STEP)]}, h, "b2",
                        "bids")
        assert batch["interval_start"] == iso(T0 + STEP) and batch["id"] > b["id"]
        fc = created("/v1/forecasts", {"interval_start": iso(T0), "bus": 2, "load_p_mw": 0.4,
                                       "load_q_mvar": 0.2}, h, "f1", "forecasts")
        assert fc["quantity"] == "load_p_mw"
        created("/v1/prices/wholesale", {"prices": [
            {"interval_start": iso(T0), "price_usd_per_mwh": 52.3}]}, op, "p1", "prices")
        meas = created("/v1/measurements", MEASUREMENT, op, "m1", None)
        # the GET-one endpoints are scoped as their listings
        other = m.login(m.register(bus=3))
        assert m.client.get(f"/v1/forecasts/{fc['id']}", headers=other).status_code == 404
        assert m.client.get(f"/v1/forecasts/{fc['id']}", headers=op).status_code == 200
        assert m.client.get(f"/v1/measurements/{meas['id']}", headers=h).status_code == 403
        assert m.client.get("/v1/forecasts/999999", headers=op).status_code == 404


def test_openadr3_creations_carry_location(tmp_path):
    with market_client(tmp_path, webhook_private_networks=True, **FAST) as m:
        p = m.register(bus=3)
        h = m.login(p)
        sub = {"clientName": "ven", "programID": "lebanon13",
               "objectOperations": [{"objects": ["EVENT"], "operations": ["CREATE"],
                                     "callbackUrl": "http://127.0.0.1:9/notify"}]}
        r = m.client.post("/openadr3/subscriptions", json=sub, headers=h)
        assert r.status_code == 201, r.text
        assert r.headers["location"] == f"/openadr3/subscriptions/{r.json()['id']}"
        assert m.client.get(r.headers["location"], headers=h).json() == r.json()
        assert m.client.post("/v1/bids", json=bid(T0), headers=h).status_code == 201
        run = m.clear()
        assert run["status"] == "succeeded", run
        m.clock.set(T0 + STEP + timedelta(seconds=20))
        report = {
            "eventID": f"run-{run['id']}-bus-3", "clientName": "ven", "reportName": "usage",
            "payloadDescriptors": [{"objectType": "REPORT_PAYLOAD_DESCRIPTOR",
                                    "payloadType": "USAGE", "readingType": "DIRECT_READ",
                                    "units": "KWH"}],
            "resources": [{"resourceName": f"flexible-load-{p['id']}",
                           "intervalPeriod": {"start": iso(T0), "duration": "PT5M"},
                           "intervals": [{"id": 0, "payloads": [{"type": "USAGE",
                                                                 "values": [41.5]}]}]}]}
        r = m.client.post("/openadr3/reports", json=report, headers=h)
        assert r.status_code == 201, r.text
        assert r.headers["location"] == f"/openadr3/reports/{r.json()['id']}"
        assert m.client.get(r.headers["location"], headers=h).json() == r.json()


def test_location_is_documented_on_every_201_and_on_the_run_202(tmp_path):
    with market_client(tmp_path) as m:
        spec = m.app.openapi()
    bad = []
    for path, item in spec["paths"].items():
        for method, op in item.items():
            for code in ("201", "202"):
                r = op.get("responses", {}).get(code) if isinstance(op, dict) else None
                if r is not None and "Location" not in r.get("headers", {}):
                    bad.append(f"{method.upper()} {path} {code}")
    assert not bad, bad
    assert spec["paths"]["/v1/runs"]["post"]["responses"]["202"]["headers"]["Location"]
