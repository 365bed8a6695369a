"""The market's rules (docs/market.md) through HTTP only: gate closure, bid
replacement and standing bids, withdrawal, Idempotency-Key, batch atomicity, privacy between
participants, OAuth2 client credentials and scopes, the rate limit, registration and the
forecast precedence. Every answer is checked for its status and body (RFC 9457 problems)."""

from __future__ import annotations

import base64
from datetime import UTC, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import pytest
from market_api import LOAD_BUSES, OPERATOR_SECRET, START, STEP, T0, bid, market_client

from app import auth
from app.clock import SetClock, iso

PROBLEM = "application/problem+json"
TYPES = "https://dempc-market.example/problems/"
TZ = ZoneInfo("America/New_York")
GATE_T0 = datetime(2026, 7, 15, 14, 59, tzinfo=UTC)  # T0 - 60 s
DAY = "2026-07-15"
FAST = {"method": "centralized"}
FORBIDDEN = {"type": TYPES + "forbidden", "title": "Forbidden", "status": 403,
             "detail": "this needs the operator scope"}


# ------------------------------------------------------------------------ helpers


def problem(r: Any, status: int) -> dict[str, Any]:
    """The problem+json body of a response, after checking its status and media type."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM, r.headers
    body = r.json()
    assert body["status"] == status
    return body


def field_problem(status: int, title: str, detail: str, pointer: str,
                  field_detail: str | None = None) -> dict[str, Any]:
    return {"type": TYPES + title.lower().replace(" ", "-"), "title": title,
            "status": status, "detail": detail,
            "errors": [{"pointer": pointer, "detail": field_detail or detail}]}


def gate_closed(t: datetime, pointer: str = "/interval_start") -> dict[str, Any]:
    return field_problem(409, "Gate closed", f"the gate of interval {iso(t)} has closed",
                         pointer)


def not_found(what: str) -> dict[str, Any]:
    return {"type": TYPES + "not-found", "title": "Not found", "status": 404,
            "detail": what}


def not_yours(participant_id: int) -> dict[str, Any]:
    """403 for a participant naming another one in a ``participant_id`` query."""
    return {"type": TYPES + "forbidden", "title": "Forbidden", "status": 403,
            "detail": f"participant_id {participant_id} is not yours: a participant reads "
            "only its own data",
            "errors": [{"parameter": "participant_id", "detail": "another participant's"}]}


def local(t: datetime) -> str:
    return t.astimezone(TZ).isoformat()


def bid_out(bid_id: int, participant_id: int, t: datetime | None, *, created: datetime = START,
            status: str = "active", replaced_by: int | None = None,
            withdrawn_at: datetime | None = None, **costs: float) -> dict[str, Any]:
    """A BidOut as the API serializes it (``costs``: bid()'s keyword arguments)."""
    b = bid(t, **costs)
    return {"id": bid_id, "participant_id": participant_id,
            "interval_start": None if t is None else iso(t),
            "interval_start_local": None if t is None else local(t),
            "standing": t is None, "a_usd_per_mw2h": b["a_usd_per_mw2h"],
            "b_usd_per_mwh": b["b_usd_per_mwh"], "c_usd_per_h": b["c_usd_per_h"],
            "p_flex_mw": b["p_flex_mw"], "segments": None, "p_max_mw": None,
            "soc_target_mwh": None, "status": status,
            "created_at": iso(created),
            "replaced_by": replaced_by,
            "withdrawn_at": None if withdrawn_at is None else iso(withdrawn_at)}


def post_bid(m: Any, h: dict[str, str], body: dict[str, Any]) -> dict[str, Any]:
    """POST /v1/bids that must be accepted; returns the (single) stored bid."""
    r = m.client.post("/v1/bids", json=body, headers=h)
    assert r.status_code == 201, r.text
    (out,) = r.json()["bids"]
    return out


def bids_of(m: Any, h: dict[str, str], **params: Any) -> list[dict[str, Any]]:
    r = m.client.get("/v1/bids", params=params, headers=h)
    assert r.status_code == 200, r.text
    assert r.json()["next_cursor"] is None
    return r.json()["items"]


def inputs_of(m: Any, run_id: int) -> dict[str, Any]:
    r = m.client.get(f"/v1/runs/{run_id}/inputs", headers=m.operator())
    assert r.status_code == 200, r.text
    assert r.json()["run_id"] == run_id
    return r.json()["inputs"]


def bid_record(inputs: dict[str, Any], participant_id: int, t: datetime) -> dict[str, Any]:
    (rec,) = [b for b in inputs["bids"]
              if b["participant_id"] == participant_id and b["interval_start"] == iso(t)]
    return rec


def forecast_record(inputs: dict[str, Any], bus: int, quantity: str, t: datetime
                    ) -> dict[str, Any]:
    (rec,) = [f for f in inputs["forecasts"] if f["bus"] == bus
              and f["quantity"] == quantity and f["interval_start"] == iso(t)]
    return rec


def token_response(m: Any, client_id: str, secret: str) -> Any:
    return m.client.post("/v1/auth/token", data={
        "grant_type": "client_credentials", "client_id": client_id, "client_secret": secret})


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": "Bearer " + token}


def assert_bearer_401(r: Any, error: str, detail: str) -> None:
    assert problem(r, 401) == {"type": TYPES + error.replace("_", "-"),
                               "title": "Unauthorized", "status": 401, "detail": detail,
                               "error": error}
    assert r.headers["www-authenticate"].startswith("Bearer "), r.headers


def invalid_client(r: Any, detail: str) -> None:
    assert problem(r, 401) == {"type": TYPES + "invalid-client", "title": "Unauthorized",
                               "status": 401, "detail": detail, "error": "invalid_client"}
    assert r.headers["www-authenticate"], r.headers


# ------------------------------------------------------------------------ 1. gate closure


def test_gate_closes_lead_seconds_before_the_interval(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(bus=2)
        h = m.login(p)
        r = m.client.post("/v1/bids", json=bid(T0), headers=h)
        assert r.status_code == 201, r.text
        first = r.json()["bids"][0]
        assert r.json() == {"bids": [bid_out(first["id"], p["id"], T0)]}

        m.clock.set(GATE_T0)  # exactly T0 - lead: T0's gate has closed
        r = m.client.post("/v1/bids", json=bid(T0, b=20.0), headers=h)
        assert problem(r, 409) == gate_closed(T0)
        # T0 + 5 min is still open (its gate closes at 15:04)
        later = post_bid(m, h, bid(T0 + STEP))
        assert later == bid_out(later["id"], p["id"], T0 + STEP, created=GATE_T0)

        for past in (T0 - STEP, T0 - 2 * STEP, T0 - timedelta(hours=3)):
            r = m.client.post("/v1/bids", json=bid(past), headers=h)
            assert problem(r, 409) == gate_closed(past)

        # the refused bid did not replace the accepted one
        assert [b["id"] for b in bids_of(m, h)] == [first["id"], later["id"]]
        assert bids_of(m, h)[0]["status"] == "active"


def test_a_run_closes_its_gate_at_once(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        h = m.login(m.register(bus=2))
        assert post_bid(m, h, bid(T0 + STEP))["status"] == "active"
        r = m.client.post("/v1/runs", headers=m.operator())  # at 14:58:30, before T0's gate
        assert r.status_code == 202, r.text
        assert r.json()["interval_start"] == iso(T0)
        assert r.json()["status"] == "queued"
        assert r.headers["location"] == f"/v1/runs/{r.json()['id']}"
        r2 = m.client.post("/v1/bids", json=bid(T0), headers=h)
        assert problem(r2, 409) == gate_closed(T0)
        # a second run for T0 is a conflict, not a second clearing
        r3 = m.client.post("/v1/runs", json={"interval_start": iso(T0)}, headers=m.operator())
        assert r3.status_code == 409, r3.text
        assert r3.json()["run"]["id"] == r.json()["id"]
        run = m.wait(r.json()["id"])
        assert run["status"] == "succeeded", run
        assert problem(m.client.post("/v1/bids", json=bid(T0), headers=h), 409) == gate_closed(T0)
        # the next interval's gate is open until its own run or its lead time
        assert post_bid(m, h, bid(T0 + STEP, b=30.0))["status"] == "active"


def test_a_batch_with_one_closed_gate_stores_nothing(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        h = m.login(m.register(bus=2))
        m.clock.set(GATE_T0)
        batch = {"bids": [bid(T0 + STEP), bid(None), bid(T0), bid(T0 + 2 * STEP)]}
        r = m.client.post("/v1/bids", json=batch, headers=h)
        assert problem(r, 409) == gate_closed(T0, "/bids/2/interval_start")
        assert bids_of(m, h) == []
        assert bids_of(m, m.operator()) == []
        # the same batch without the closed interval is accepted whole
        r = m.client.post("/v1/bids", json={"bids": [bid(T0 + STEP), bid(None)]}, headers=h)
        assert r.status_code == 201, r.text
        assert [b["interval_start"] for b in r.json()["bids"]] == [iso(T0 + STEP), None]
        assert len(bids_of(m, h)) == 2


# ------------------------------------------------------------------------ 2 + 3. bids in a run


def test_replacement_standing_bids_and_withdrawal_decide_what_the_run_uses(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        pa, pb, pc, pd, pe = (m.register(bus=b) for b in (2, 3, 6, 9, 10))
        ha, hb, hc, hd, he = (m.login(p) for p in (pa, pb, pc, pd, pe))

        # A: two bids for T0, the second replaces the first
        a1 = post_bid(m, ha, bid(T0, b=30.0))
        a2 = post_bid(m, ha, bid(T0, b=31.0, p_flex_mw=0.05))
        assert a2 == bid_out(a2["id"], pa["id"], T0, b=31.0, p_flex_mw=0.05)
        r = m.client.get(f"/v1/bids/{a1['id']}", headers=ha)
        assert r.status_code == 200, r.text
        assert r.json() == bid_out(a1["id"], pa["id"], T0, b=30.0, status="replaced",
                                   replaced_by=a2["id"])
        assert [b["id"] for b in bids_of(m, ha, status="active")] == [a2["id"]]
        assert [b["id"] for b in bids_of(m, ha, status="replaced")] == [a1["id"]]

        # B: a standing bid only (a second standing bid replaces the first)
        b1 = post_bid(m, hb, bid(None, b=50.0))
        b2 = post_bid(m, hb, bid(None, b=45.0))
        assert b2 == bid_out(b2["id"], pb["id"], None, b=45.0)
        assert bids_of(m, hb)[0] == bid_out(b1["id"], pb["id"], None, b=50.0,
                                            status="replaced", replaced_by=b2["id"])

        # D: an interval bid and a standing bid; it withdraws the interval bid
        d_std = post_bid(m, hd, bid(None, b=60.0))
        d_int = post_bid(m, hd, bid(T0, b=20.0))
        r = m.client.delete(f"/v1/bids/{d_int['id']}", headers=hd)
        assert r.status_code == 200, r.text
        assert r.json() == bid_out(d_int["id"], pd["id"], T0, b=20.0, status="withdrawn",
                                   withdrawn_at=START)
        # E: an interval bid only, withdrawn
        e1 = post_bid(m, he, bid(T0))
        # another participant's bid cannot be withdrawn (nor seen)
        r = m.client.delete(f"/v1/bids/{e1['id']}", headers=ha)
        assert problem(r, 404) == not_found(f"no bid {e1['id']}")
        assert bids_of(m, he)[0]["status"] == "active"
        r = m.client.delete(f"/v1/bids/{e1['id']}", headers=he)
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "withdrawn"
        # C: no bid at all

        run = m.clear()
        assert run["status"] == "succeeded", run
        assert run["interval_start"] == iso(T0)
        inp = inputs_of(m, run["id"])
        assert [p["participant_id"] for p in inp["participants"]] == [
            p["id"] for p in (pa, pb, pc, pd, pe)]

        ra = bid_record(inp, pa["id"], T0)
        assert ra["bid_id"] == a2["id"]
        assert ra["source"] == "interval"
        assert (ra["b_usd_per_mwh"], ra["p_flex_mw"], ra["offered_mw"]) == (31.0, 0.05, 0.05)
        assert ra["bus"] == 2
        # A has no standing bid: no offer in the advisory intervals
        assert bid_record(inp, pa["id"], T0 + STEP) | {"offered_mw": 0.0} == {
            "interval_start": iso(T0 + STEP), "participant_id": pa["id"], "bus": 2,
            "bid_id": None, "source": "none", "a_usd_per_mw2h": 0.0, "b_usd_per_mwh": 0.0,
            "c_usd_per_h": 0.0, "p_flex_mw": 0.0, "offered_mw": 0.0, "segments": None}
        for t in (T0, T0 + STEP, T0 + 4 * STEP):
            rb = bid_record(inp, pb["id"], t)
            assert (rb["bid_id"], rb["source"], rb["b_usd_per_mwh"]) == (b2["id"], "standing",
                                                                        45.0)
            rc = bid_record(inp, pc["id"], t)
            assert (rc["bid_id"], rc["source"], rc["offered_mw"], rc["p_flex_mw"]) == (
                None, "none", 0.0, 0.0)
        rd = bid_record(inp, pd["id"], T0)
        assert (rd["bid_id"], rd["source"], rd["b_usd_per_mwh"]) == (d_std["id"], "standing",
                                                                    60.0)
        re_ = bid_record(inp, pe["id"], T0)
        assert (re_["bid_id"], re_["source"], re_["offered_mw"]) == (None, "none", 0.0)

        # the run closed T0's gate: A's bid can no longer be withdrawn
        r = m.client.delete(f"/v1/bids/{a2['id']}", headers=ha)
        assert problem(r, 409) == {"type": TYPES + "gate-closed", "title": "Gate closed",
                                   "status": 409,
                                   "detail": f"the gate of interval {iso(T0)} has closed"}
        assert bids_of(m, ha, status="active")[0]["id"] == a2["id"]


def test_withdrawal_after_the_gate_is_refused(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        h = m.login(m.register(bus=2))
        b0 = post_bid(m, h, bid(T0))
        b1 = post_bid(m, h, bid(T0 + STEP))
        m.clock.set(GATE_T0)
        r = m.client.delete(f"/v1/bids/{b0['id']}", headers=h)
        assert problem(r, 409) == {"type": TYPES + "gate-closed", "title": "Gate closed",
                                   "status": 409,
                                   "detail": f"the gate of interval {iso(T0)} has closed"}
        r = m.client.delete(f"/v1/bids/{b1['id']}", headers=h)  # still open
        assert r.status_code == 200, r.text
        assert r.json() == bid_out(b1["id"], b1["participant_id"], T0 + STEP,
                                   status="withdrawn", withdrawn_at=GATE_T0)
        assert [b["status"] for b in bids_of(m, h)] == ["active", "withdrawn"]
        r = m.client.delete("/v1/bids/999999", headers=h)
        assert problem(r, 404) == not_found("no bid 999999")


# ------------------------------------------------------------------------ 4. Idempotency-Key


def test_idempotent_retry_returns_the_first_answer_and_stores_once(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        pa, pb = m.register(bus=2), m.register(bus=3)
        ha, hb = m.login(pa), m.login(pb)
        key = {"Idempotency-Key": "retry-0001"}
        r1 = m.client.post("/v1/bids", json=bid(T0), headers=ha | key)
        assert r1.status_code == 201, r1.text
        assert "idempotent-replayed" not in r1.headers
        r2 = m.client.post("/v1/bids", json=bid(T0), headers=ha | key)
        assert r2.status_code == 201, r2.text
        assert r2.headers["idempotent-replayed"] == "true"
        assert r2.json() == r1.json()
        assert [b["id"] for b in bids_of(m, ha)] == [r1.json()["bids"][0]["id"]]
        assert bids_of(m, ha)[0]["status"] == "active"  # not replaced by a second copy

        # the same key with another body
        r3 = m.client.post("/v1/bids", json=bid(T0, b=99.0), headers=ha | key)
        assert problem(r3, 422) == {
            "type": TYPES + "invalid-request", "title": "Invalid request", "status": 422,
            "detail": "this Idempotency-Key was used with another request body",
            "errors": [{"header": "Idempotency-Key", "detail": "reused"}]}
        assert r3.json()["errors"][0]["header"] == "Idempotency-Key"
        assert len(bids_of(m, ha)) == 1

        # keys are per client: B may use the same key for its own bid
        r4 = m.client.post("/v1/bids", json=bid(T0), headers=hb | key)
        assert r4.status_code == 201, r4.text
        assert "idempotent-replayed" not in r4.headers
        (b4,) = r4.json()["bids"]
        assert b4 == bid_out(b4["id"], pb["id"], T0)
        assert b4["id"] != r1.json()["bids"][0]["id"]
        assert [b["id"] for b in bids_of(m, hb)] == [b4["id"]]

        # a retry after the gate closed still gets the first answer
        m.clock.set(GATE_T0)
        r5 = m.client.post("/v1/bids", json=bid(T0), headers=ha | key)
        assert r5.status_code == 201, r5.text
        assert r5.json() == r1.json()
        assert r5.headers["idempotent-replayed"] == "true"

        assert len(bids_of(m, ha)) == 1


def test_a_refused_request_is_refused_again_on_retry(tmp_path, database_url):
    """The retry of a refused request gets the refusal again (decided anew, or replayed as
    the first answer), never a 201 for a bid that was not stored."""
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        h = m.login(m.register(bus=2))
        m.clock.set(GATE_T0)
        closed = {"Idempotency-Key": "refused-0001"}
        for attempt in range(3):
            r = m.client.post("/v1/bids", json=bid(T0), headers=h | closed)
            assert problem(r, 409) == gate_closed(T0), (attempt, r.text)
        twice = {"Idempotency-Key": "refused-0002"}
        body = {"bids": [bid(T0 + STEP), bid(T0 + STEP, b=1.0)]}
        for attempt in range(3):
            r = m.client.post("/v1/bids", json=body, headers=h | twice)
            assert problem(r, 422) == field_problem(
                422, "Invalid request",
                f"{iso(T0 + STEP)} appears twice in this batch (bids 0 and 1)",
                "/bids/1/interval_start"), (attempt, r.text)
        assert bids_of(m, h) == []


# ------------------------------------------------------------------------ 5. batch atomicity


def test_a_batch_is_all_or_nothing(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        h = m.login(m.register(bus=2))
        bad = {"bids": [bid(T0), bid(T0 + STEP), bid(T0 + 2 * STEP, p_flex_mw=-1.0)]}
        r = m.client.post("/v1/bids", json=bad, headers=h)
        assert problem(r, 422) == field_problem(
            422, "Invalid request", "/bids/2/p_flex_mw: Input should be greater than or equal "
            "to 0", "/bids/2/p_flex_mw", "Input should be greater than or equal to 0")
        assert bids_of(m, h) == []

        twice = {"bids": [bid(T0 + STEP), bid(T0), bid(T0 + STEP, b=20.0)]}
        r = m.client.post("/v1/bids", json=twice, headers=h)
        assert problem(r, 422) == field_problem(
            422, "Invalid request",
            f"{iso(T0 + STEP)} appears twice in this batch (bids 0 and 2)",
            "/bids/2/interval_start")
        two_standing = {"bids": [bid(None), bid(None, b=20.0)]}
        r = m.client.post("/v1/bids", json=two_standing, headers=h)
        assert problem(r, 422) == field_problem(
            422, "Invalid request", "a standing bid appears twice in this batch (bids 0 and 1)",
            "/bids/1/interval_start")
        assert bids_of(m, h) == []

        good = {"bids": [bid(T0), bid(T0 + STEP), bid(None)]}
        r = m.client.post("/v1/bids", json=good, headers=h)
        assert r.status_code == 201, r.text
        assert len(r.json()["bids"]) == 3
        assert len(bids_of(m, h)) == 3


# ------------------------------------------------------------------------ 6. privacy


def test_a_participant_sees_only_its_own(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        pa, pb = m.register(bus=2, name="A"), m.register(bus=3, name="B")
        ha, hb = m.login(pa), m.login(pb)
        ba = post_bid(m, ha, bid(T0))
        bb = post_bid(m, hb, bid(T0, b=36.0))
        post_bid(m, hb, bid(None))
        seen: list[str] = []  # every body A receives

        def get_a(path: str, status: int = 200, **params: Any) -> Any:
            r = m.client.get(path, params=params, headers=ha)
            assert r.status_code == status, r.text
            seen.append(r.text)
            return r.json()

        assert [b["id"] for b in get_a("/v1/bids")["items"]] == [ba["id"]]
        assert [b["id"] for b in get_a("/v1/bids", participant_id=pa["id"])["items"]] == [
            ba["id"]]
        # naming another participant is 403 (not one's own data in its name)
        assert get_a("/v1/bids", 403, participant_id=pb["id"]) == not_yours(pb["id"])
        assert get_a(f"/v1/bids/{bb['id']}", 404) == not_found(f"no bid {bb['id']}")
        assert get_a(f"/v1/participants/{pb['id']}", 404) == not_found(
            f"no participant {pb['id']}")
        own = get_a(f"/v1/participants/{pa['id']}")
        assert own == {k: v for k, v in pa.items() if k != "client_secret"}
        assert get_a("/v1/participants") == {"items": [own], "next_cursor": None}

        run = m.clear()
        assert run["status"] == "succeeded", run

        dispatch = get_a("/v1/dispatch")["items"]
        assert [d["interval_start"] for d in dispatch] == [iso(T0 + k * STEP) for k in range(5)]
        for d in dispatch:
            assert d["buses"] == [] and d["generators"] == []
            assert d["losses_mw"] is None and d["demand_mw"] is None
            assert [v["participant_id"] for v in d["virtual_generation"]] == [pa["id"]]
            assert d["virtual_generation"][0]["bus"] == 2
        full = m.client.get("/v1/dispatch", headers=m.operator()).json()["items"][0]
        assert [v["participant_id"] for v in full["virtual_generation"]] == [pa["id"], pb["id"]]
        assert len(full["buses"]) == 13 and full["generators"]

        assert get_a("/v1/settlements", 403, day=DAY, participant_id=pb["id"]) == not_yours(
            pb["id"])
        assert get_a("/v1/dispatch", 403, participant_id=pb["id"]) == not_yours(pb["id"])
        for params in ({}, {"participant_id": pa["id"]}):
            st = get_a("/v1/settlements", day=DAY, **params)
            assert [p["participant_id"] for p in st["participants"]] == [pa["id"]], params
            assert [i["bid_id"] for i in st["participants"][0]["intervals"]] == [ba["id"]]
            assert st["payment_usd"] == st["participants"][0]["payment_usd"]
        csv = m.client.get("/v1/settlements", params={"day": DAY, "format": "csv",
                                                      "participant_id": pa["id"]}, headers=ha)
        assert csv.status_code == 200, csv.text
        seen.append(csv.text)
        rows = [line.split(",") for line in csv.text.splitlines()[1:]]
        assert {row[0] for row in rows} == {str(pa["id"]), ""}, csv.text
        assert {row[1] for row in rows} == {"A", "all participants"}, csv.text
        st_op = m.client.get("/v1/settlements", params={"day": DAY}, headers=m.operator())
        assert [p["participant_id"] for p in st_op.json()["participants"]] == [pa["id"],
                                                                               pb["id"]]

        assert get_a(f"/v1/runs/{run['id']}/inputs", 403) == FORBIDDEN
        get_a("/v1/runs")
        get_a(f"/v1/runs/{run['id']}")
        get_a(f"/v1/runs/{run['id']}/history")
        get_a("/v1/prices")
        get_a("/v1/forecasts")
        for text in seen:
            assert pb["client_id"] not in text
            for secret in (pa["client_secret"], pb["client_secret"], OPERATOR_SECRET):
                assert secret not in text


# ------------------------------------------------------------------------ 7. auth


def test_token_endpoint_errors_and_basic_auth(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(bus=2)
        r = token_response(m, p["client_id"], "not-the-secret")
        invalid_client(r, "unknown client_id or wrong client_secret")
        r = token_response(m, "nobody", p["client_secret"])
        invalid_client(r, "unknown client_id or wrong client_secret")

        r = m.client.post("/v1/auth/token", data={
            "grant_type": "password", "client_id": p["client_id"],
            "client_secret": p["client_secret"]})
        body = problem(r, 400)
        assert body["error"] == "unsupported_grant_type"
        assert body == {"type": TYPES + "unsupported-grant-type", "title": "Bad request",
                        "status": 400, "error": "unsupported_grant_type",
                        "detail": "unsupported grant_type 'password'; use client_credentials"}

        basic = base64.b64encode(f"{p['client_id']}:{p['client_secret']}".encode()).decode()
        r = m.client.post("/v1/auth/token", data={"grant_type": "client_credentials"},
                          headers={"Authorization": "Basic " + basic})
        assert r.status_code == 200, r.text
        assert r.headers["cache-control"] == "no-store"
        tok = r.json()
        assert set(tok) == {"access_token", "token_type", "expires_in", "scope"}
        assert (tok["token_type"], tok["expires_in"], tok["scope"]) == ("Bearer", 3600,
                                                                         "participant")
        r = m.client.get("/v1/participants", headers=bearer(tok["access_token"]))
        assert r.status_code == 200, r.text
        assert [x["id"] for x in r.json()["items"]] == [p["id"]]
        wrong = base64.b64encode(f"{p['client_id']}:nope".encode()).decode()
        r = m.client.post("/v1/auth/token", data={"grant_type": "client_credentials"},
                          headers={"Authorization": "Basic " + wrong})
        invalid_client(r, "unknown client_id or wrong client_secret")


def test_missing_garbage_and_expired_tokens_are_401(tmp_path, database_url, monkeypatch):
    wall = SetClock(datetime.now(UTC))  # tokens expire on the wall clock (app.auth.wall_now)
    monkeypatch.setattr(auth, "wall_clock", wall)
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(bus=2)
        r = token_response(m, p["client_id"], p["client_secret"])
        assert r.status_code == 200, r.text
        ttl = r.json()["expires_in"]
        h = bearer(r.json()["access_token"])

        r = m.client.get("/v1/bids")
        assert_bearer_401(r, "invalid_request", "send Authorization: Bearer <access_token>")
        r = m.client.get("/v1/bids", headers=bearer("garbage-token"))
        assert_bearer_401(r, "invalid_token", "the access token is not valid")
        r = m.client.post("/v1/bids", json=bid(T0), headers=bearer("garbage-token"))
        assert_bearer_401(r, "invalid_token", "the access token is not valid")

        wall.advance(timedelta(seconds=ttl - 1))
        assert m.client.get("/v1/bids", headers=h).status_code == 200
        wall.advance(timedelta(seconds=2))
        r = m.client.get("/v1/bids", headers=h)
        assert_bearer_401(r, "invalid_token", "the access token has expired")
        assert m.client.get("/v1/bids", headers=m.login(p)).status_code == 200


def test_operator_endpoints_refuse_a_participant_token(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(bus=2)
        h = m.login(p)
        measurement = {"interval_start": iso(T0 - 2 * STEP),
                       "buses": [{"bus": b, "energy_state_pu_h": 0.0} for b in range(13)],
                       "generators": [{"generator": "SUB", "p_mw": 1.0}]}
        calls = [
            ("/v1/participants", {"name": "intruder", "bus": 3}),
            ("/v1/runs", None),
            ("/v1/runs", {"interval_start": iso(T0)}),
            ("/v1/prices/wholesale", {"interval_start": iso(T0), "price_usd_per_mwh": 50.0}),
            ("/v1/measurements", measurement),
            (f"/v1/participants/{p['id']}/disable", None),
            (f"/v1/participants/{p['id']}/secret", None),
        ]
        for path, body in calls:
            r = m.client.post(path, json=body, headers=h)
            assert problem(r, 403) == FORBIDDEN, path
        op = m.operator()
        assert m.client.get("/v1/runs", headers=op).json()["items"] == []
        assert [x["id"] for x in m.client.get("/v1/participants", headers=op).json()["items"]
                ] == [p["id"]]
        assert m.client.get("/v1/participants", headers=h).status_code == 200  # still enabled
        # the operator may do each of them
        r = m.client.post("/v1/prices/wholesale", json=calls[3][1], headers=op)
        assert r.status_code == 201, r.text
        r = m.client.post("/v1/measurements", json=measurement, headers=op)
        assert r.status_code == 201, r.text


def test_disabling_a_participant(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        pa, pb = m.register(bus=2), m.register(bus=3)
        ha, hb = m.login(pa), m.login(pb)
        post_bid(m, ha, bid(T0))
        post_bid(m, hb, bid(T0))
        r = m.client.post(f"/v1/participants/{pa['id']}/disable",
                          json={"reason": "moved out"}, headers=m.operator())
        assert r.status_code == 200, r.text
        assert r.json() == {k: v for k, v in pa.items() if k != "client_secret"} | {
            "enabled": False, "disabled_at": iso(START)}

        r = m.client.get("/v1/participants", headers=ha)
        assert_bearer_401(r, "invalid_token", "the access token is not valid")
        r = m.client.post("/v1/bids", json=bid(T0 + STEP), headers=ha)
        assert_bearer_401(r, "invalid_token", "the access token is not valid")
        invalid_client(token_response(m, pa["client_id"], pa["client_secret"]),
                       "this client is disabled")
        assert m.client.get("/v1/bids", headers=hb).status_code == 200

        run = m.clear()
        assert run["status"] == "succeeded", run
        inp = inputs_of(m, run["id"])
        assert inp["participants"] == [{"participant_id": pb["id"], "bus": 3, "name": "bus 3",
                                        "kind": "flexible_load"}]
        assert {b["participant_id"] for b in inp["bids"]} == {pb["id"]}
        op = m.operator()
        listed = m.client.get("/v1/participants", params={"enabled": "false"}, headers=op)
        assert [x["id"] for x in listed.json()["items"]] == [pa["id"]]


def test_rotating_a_secret(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(bus=2)
        old_h = m.login(p)
        r = m.client.post(f"/v1/participants/{p['id']}/secret", headers=m.operator())
        assert r.status_code == 200, r.text
        new = r.json()
        assert new["client_secret"] != p["client_secret"]
        assert len(new["client_secret"]) >= 32
        assert {k: v for k, v in new.items() if k != "client_secret"} == {
            k: v for k, v in p.items() if k != "client_secret"}

        r = m.client.get("/v1/bids", headers=old_h)
        assert_bearer_401(r, "invalid_token", "the access token is not valid")
        invalid_client(token_response(m, p["client_id"], p["client_secret"]),
                       "unknown client_id or wrong client_secret")
        h = m.login(new)
        assert m.client.get("/v1/bids", headers=h).status_code == 200
        assert post_bid(m, h, bid(T0))["participant_id"] == p["id"]


# ------------------------------------------------------------------------ 8. rate limit


def test_rate_limit_per_client(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, rate_limit_per_minute=5, **FAST) as m:
        pa, pb = m.register(bus=2), m.register(bus=3)
        ha, hb = m.login(pa), m.login(pb)
        for _ in range(5):
            assert m.client.get("/v1/bids", headers=ha).status_code == 200
        r = m.client.get("/v1/bids", headers=ha)
        body = problem(r, 429)
        assert (body["type"], body["title"]) == (TYPES + "too-many-requests",
                                                  "Too many requests")
        assert body["detail"].startswith("more than 5 requests a minute; retry in ")
        assert 1 <= int(r.headers["retry-after"]) <= 60
        r = m.client.post("/v1/bids", json=bid(T0), headers=ha)
        assert problem(r, 429)["title"] == "Too many requests"
        assert "retry-after" in r.headers
        # B has its own budget, and A's refused requests stored nothing
        r = m.client.get("/v1/bids", headers=hb)
        assert r.status_code == 200, r.text
        r = m.client.get("/v1/bids", headers=m.operator())
        assert r.status_code == 200, r.text
        assert r.json()["items"] == []


# ------------------------------------------------------------------------ 9. registration


def test_registration_needs_a_bus_with_load(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        op = m.operator()
        with_load = ", ".join(map(str, LOAD_BUSES))
        for bus in (4, 0):
            r = m.client.post("/v1/participants", json={"name": "x", "bus": bus}, headers=op)
            assert problem(r, 422) == field_problem(
                422, "Invalid request", f"bus {bus} has no load to offer as flexible demand "
                f"(buses with load: {with_load})", "/bus")
        for bus in (13, 99, -1):
            r = m.client.post("/v1/participants", json={"name": "x", "bus": bus}, headers=op)
            assert problem(r, 422) == field_problem(
                422, "Invalid request", f"bus {bus} is not a bus of feeder lebanon13", "/bus")
        r = m.client.post("/v1/participants", json={"name": "x", "bus": "2"}, headers=op)
        assert problem(r, 422)["errors"][0]["pointer"] == "/bus"
        assert m.client.get("/v1/participants", headers=op).json()["items"] == []
        for bus in LOAD_BUSES:
            p = m.register(bus=bus)
            assert (p["bus"], p["enabled"], p["kind"]) == (bus, True, "flexible_load")


# ------------------------------------------------------------------------ 10. forecasts


def test_forecast_rules_and_precedence(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        pa, pb = m.register(bus=2), m.register(bus=3)
        ha, hb, op = m.login(pa), m.login(pb), m.operator()

        def forecast(h: dict[str, str], body: dict[str, Any], status: int = 201) -> Any:
            r = m.client.post("/v1/forecasts", json=body, headers=h)
            assert r.status_code == status, r.text
            return r.json()

        def load(t: datetime, bus: int, mw: float) -> dict[str, Any]:
            return {"interval_start": iso(t), "bus": bus, "load_p_mw": mw}

        mine = forecast(ha, load(T0, 2, 0.5))["forecasts"][0]
        assert mine["participant_id"] == pa["id"]
        assert (mine["bus"], mine["quantity"], mine["value"]) == (2, "load_p_mw", 0.5)
        body = forecast(ha, load(T0, 3, 0.5), 403)
        assert body == field_problem(403, "Forbidden",
                                     "a participant forecasts only its own bus (2)", "/bus")
        body = forecast(ha, {"forecasts": [load(T0, 2, 0.5), load(T0, 6, 0.5)]}, 403)
        assert body == field_problem(403, "Forbidden",
                                     "a participant forecasts only its own bus (2)",
                                     "/forecasts/1/bus")
        posted = forecast(op, load(T0, 2, 0.4))["forecasts"][0]
        assert posted["participant_id"] is None
        forecast(ha, load(T0, 2, 0.55))  # later than the operator's: the operator still wins
        later = forecast(ha, load(T0 + STEP, 2, 0.45))["forecasts"][0]
        b3 = forecast(hb, load(T0, 3, 0.3))["forecasts"][0]
        listed = m.client.get("/v1/forecasts", headers=ha).json()["items"]
        assert {f["participant_id"] for f in listed} == {pa["id"]}

        run = m.clear()
        inp = inputs_of(m, run["id"])
        rec = forecast_record(inp, 2, "load_p_mw", T0)
        assert (rec["source"], rec["value"], rec["forecast_id"]) == ("posted", 0.4,
                                                                     posted["id"])
        rec = forecast_record(inp, 2, "load_p_mw", T0 + STEP)
        assert (rec["source"], rec["value"], rec["forecast_id"]) == ("participant", 0.45,
                                                                     later["id"])
        rec = forecast_record(inp, 3, "load_p_mw", T0)
        assert (rec["source"], rec["value"], rec["forecast_id"]) == ("participant", 0.3,
                                                                     b3["id"])
        for bus, q in ((6, "load_p_mw"), (2, "load_q_mvar"), (3, "load_p_mw"), (4, "pv_p_mw")):
            t = T0 + STEP if (bus, q) == (3, "load_p_mw") else T0
            rec = forecast_record(inp, bus, q, t)
            assert (rec["source"], rec["forecast_id"]) == ("profile", None), rec
            assert rec["value"] >= 0.0
        assert forecast_record(inp, 6, "load_p_mw", T0)["value"] > 0.0


def test_participants_at_one_bus_share_its_load_in_proportion_to_their_offers(
        tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        op = m.operator()
        # The operator's forecast of bus 6's load over the run: 0.3 MW (the substation's
        # ramp limit, 0.5 MW an interval, keeps the load and the offers steady over it).
        assert m.client.post("/v1/forecasts", headers=op, json={"forecasts": [
            {"interval_start": iso(T0 + k * STEP), "bus": 6, "load_p_mw": 0.3,
             "load_q_mvar": 0.15} for k in range(5)]}).status_code == 201
        big, small, alone = m.register(6), m.register(6), m.register(2)
        for p, flex in ((big, 0.4), (small, 0.2), (alone, 0.05)):
            r = m.client.post("/v1/bids", json=bid(None, 0.0, 1.0, 0.0, flex),
                              headers=m.login(p))
            assert r.status_code == 201, r.text
        run = m.clear()
        assert run["status"] == "succeeded", run["failure_reason"]
        recs = {b["participant_id"]: b for b in m.client.get(
            f"/v1/runs/{run['id']}/inputs", headers=op).json()["inputs"]["bids"]
            if b["interval_start"] == iso(T0)}
        # min(p_flex_mw, share of the bus load): 0.3 x 2/3 and 0.3 x 1/3; bus 2's own offer.
        assert recs[big["id"]]["offered_mw"] == pytest.approx(0.2)
        assert recs[small["id"]]["offered_mw"] == pytest.approx(0.1)
        assert recs[alone["id"]]["offered_mw"] == pytest.approx(0.05)
        vg = {v["participant_id"]: v["p_mw"] for v in m.client.get(
            "/v1/dispatch", headers=op, params={"run_id": run["id"], "binding": "true"}
        ).json()["items"][0]["virtual_generation"]}
        # At 1 $/MWh everything offered clears, and never more.
        assert vg[big["id"]] == pytest.approx(0.2, abs=1e-6)
        assert vg[small["id"]] == pytest.approx(0.1, abs=1e-6)


def test_lists_are_paginated_with_a_cursor(tmp_path, database_url):
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        p = m.register(2)
        h = m.login(p)
        r = m.client.post("/v1/bids", headers=h, json={"bids": [
            bid(T0 + k * STEP) for k in range(5)]})
        assert r.status_code == 201
        ids, cursor, pages = [], None, 0
        while True:
            params = {"limit": 2} | ({"cursor": cursor} if cursor else {})
            page = m.client.get("/v1/bids", params=params, headers=h).json()
            ids += [b["id"] for b in page["items"]]
            pages += 1
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert ids == [b["id"] for b in r.json()["bids"]] and pages == 3
        # And filtered by time: [T0 + 5 min, T0 + 15 min).
        got = m.client.get("/v1/bids", headers=h, params={
            "start": iso(T0 + STEP), "end": iso(T0 + 3 * STEP)}).json()["items"]
        assert [b["interval_start"] for b in got] == [iso(T0 + STEP), iso(T0 + 2 * STEP)]
