"""Bad input to the HTTP API: every invalid body, query parameter, header or path gets a 4xx
``application/problem+json`` (RFC 9457) whose ``status`` is the HTTP status and whose
``errors`` name the field (``pointer`` into the body, ``parameter`` for the query and path,
``header`` for headers) and say why; nothing of a rejected request is stored; no input gives
a 500. Last, schemathesis fuzzes every operation of the OpenAPI document, as a participant
and as the operator: no 5xx, and every answer as the document declares it.

Most cases share one market (``shared``: one database, the default clock at 14:58:30 UTC,
no rate limit) and compare what is stored before and after each request; the cases that
move the clock, disable a participant's client or lower the body limit get their own.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from conftest import fresh_database
from hypothesis import HealthCheck, given, settings
from market_api import STEP, T0, MarketClient, bid, market_client
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.generation.modes import GenerationMode
from sqlalchemy import func, select

from app.clock import iso
from app.models import (
    AuditEntry,
    Bid,
    Client,
    Forecast,
    IdempotencyRecord,
    Measurement,
    Participant,
    Run,
    Settlement,
    WholesalePrice,
)

PROBLEM = "application/problem+json"
JSON = {"content-type": "application/json"}
FIELDS = ("a_usd_per_mw2h", "b_usd_per_mwh", "c_usd_per_h", "p_flex_mw")
HUGE = 2**70  # beyond a 64-bit integer column
PAST = T0 - 2 * STEP  # 14:50 UTC: over at 14:55, before the clock's 14:58:30
N_BUSES = 13  # lebanon13: buses 0..12, one generator (SUB); PV at buses 4 and 6


# ------------------------------------------------------------------------ the shared market


@dataclass
class Shared:
    m: MarketClient
    op: dict[str, str]  # the operator's Authorization header
    h: dict[str, str]  # a participant's (bus 2)

    def auth(self, who: str | None) -> dict[str, str]:
        return {"operator": self.op, "participant": self.h, None: {}}[who]


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory, module_database_url: str
           ) -> Iterator[Shared]:
    with market_client(tmp_path_factory.mktemp("bad_input"), database_url=module_database_url,
                       rate_limit_per_minute=0) as m:
        yield Shared(m, m.operator(), m.login(m.register(bus=2)))


TABLES = (Participant, Client, Bid, Forecast, WholesalePrice, Measurement, Run, Settlement,
          IdempotencyRecord, AuditEntry)
LISTS = ("/v1/bids", "/v1/forecasts", "/v1/prices/wholesale", "/v1/measurements",
         "/v1/participants", "/v1/runs")


def stored(s: Shared, path: str | None = None) -> dict[str, Any]:
    """What the market holds: the rows of every table a request could write, and what the
    operator GETs from ``path`` (the resource a POST there would add to)."""
    out: dict[str, Any] = {}
    with s.m.app.state.market.factory() as db:
        for model in TABLES:
            out[model.__name__] = db.scalar(select(func.count()).select_from(model))
    if path in LISTS:
        r = s.m.client.get(path, params={"limit": 1000}, headers=s.op)
        assert r.status_code == 200, r.text
        out[path] = r.json()["items"]
    return out


def send(s: Shared, who: str | None, method: str, path: str, *,
         headers: dict[str, str] | None = None, **kw: Any) -> httpx.Response:
    return s.m.client.request(method, path, headers=s.auth(who) | (headers or {}), **kw)


def check_problem(r: httpx.Response, status: int | tuple[int, ...],
                  where: dict[str, str | tuple[str, ...]] | None = None) -> dict[str, Any]:
    """``r`` is a problem+json of ``status`` whose first error is at ``where``, e.g.
    ``{"pointer": "/bids/2/p_flex_mw"}``, ``{"parameter": "limit"}``, ``{"header": "..."}``
    (a tuple: any of these), with a reason."""
    statuses = status if isinstance(status, tuple) else (status,)
    assert r.status_code in statuses, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM), (r.headers, r.text)
    body = r.json()
    assert body["status"] == r.status_code, body
    assert isinstance(body.get("type"), str) and isinstance(body.get("title"), str), body
    assert isinstance(body.get("detail"), str) and body["detail"], body
    if where is None:
        return body
    errors = body.get("errors")
    assert isinstance(errors, list) and errors, f"no errors[] naming {where}: {body}"
    first = errors[0]
    for key, want in where.items():
        wants = want if isinstance(want, tuple) else (want,)
        got = first.get(key)
        if key == "header":  # header names are case-insensitive
            got, wants = (got or "").lower(), tuple(w.lower() for w in wants)
        assert got in wants, f"errors[0].{key} is {got!r}, not {want!r}: {body}"
    assert isinstance(first.get("detail"), str) and first["detail"], body
    return body


def rejected(s: Shared, who: str | None, method: str, path: str, kw: dict[str, Any],
             status: int | tuple[int, ...], where: dict[str, Any] | None) -> dict[str, Any]:
    """Send; the answer is the problem; nothing was stored."""
    before = stored(s, path)
    body = check_problem(send(s, who, method, path, **kw), status, where)
    assert stored(s, path) == before, "a rejected request changed what is stored"
    return body


def raw(body: dict[str, Any], field: str, literal: str) -> dict[str, Any]:
    """Request kwargs: ``body`` as JSON text with ``field`` set to a raw JSON ``literal``
    (NaN, Infinity: httpx's ``json=`` refuses them)."""
    text = json.dumps(body | {field: "__LITERAL__"}).replace('"__LITERAL__"', literal)
    return {"content": text.encode(), "headers": JSON}


def without(body: dict[str, Any], field: str) -> dict[str, Any]:
    return {k: v for k, v in body.items() if k != field}


def when(t: Any) -> Any:
    """A datetime as ISO 8601 UTC; anything else (a bad value) as it is."""
    return iso(t) if isinstance(t, datetime) else t


def ptr(p: str) -> dict[str, str]:
    return {"pointer": p}


def param(p: str | tuple[str, ...]) -> dict[str, Any]:
    return {"parameter": p}


# ------------------------------------------------------------------------ POST /v1/bids

GOOD = bid(T0)
STANDING = bid(None)
BID_CASES = (
    [pytest.param(raw(GOOD, f, lit), f, id=f"{f}={lit}")
     for f in FIELDS for lit in ("NaN", "Infinity", "-Infinity", "1e400")]
    + [pytest.param(raw(GOOD, "a_usd_per_mw2h", "-1e400"), "a_usd_per_mw2h", id="a=-1e400")]
    + [pytest.param({"json": GOOD | {f: v}}, f, id=f"{f}={v!r}")
       for f in FIELDS for v in ("NaN", "Infinity", "-Infinity", "0.5", "", True, False,
                                 None, [1.0], {"value": 1.0})]
    + [pytest.param({"json": GOOD | {"p_flex_mw": v}}, "p_flex_mw", id=f"p_flex_mw={v}")
       for v in (-0.1, -1e-9, -1e308)]
    + [pytest.param({"json": GOOD | {"a_usd_per_mw2h": v}}, "a_usd_per_mw2h",
                    id=f"a_usd_per_mw2h={v}") for v in (-1.0, -1e-9)]
    + [pytest.param({"json": without(GOOD, f)}, f, id=f"missing-{f}") for f in FIELDS]
    + [pytest.param({"json": GOOD | {"colour": "red"}}, "colour", id="unknown-field"),
       pytest.param({"json": GOOD | {"A_usd_per_mw2h": 1.0}}, "A_usd_per_mw2h",
                    id="unknown-field-case"),
       # a standing bid whose standing is not a JSON boolean
       pytest.param({"json": STANDING | {"standing": "yes"}}, "standing", id="standing='yes'"),
       pytest.param({"json": STANDING | {"standing": "true"}}, "standing",
                    id="standing='true'"),
       pytest.param({"json": STANDING | {"standing": 1}}, "standing", id="standing=1")]
    + [pytest.param({"json": GOOD | {"interval_start": v}}, "interval_start",
                    id=f"interval_start={v!r}")
       for v in ("2026-07-15T15:02:00Z", "2026-07-15T15:00:30Z", "2026-07-15T15:00:00.5Z",
                 "2026-07-15T15:00:00.000001Z", "2026-07-15T11:02:00-04:00",
                 "2026-07-15T15:00:00", "2026-07-15", "15:00", 1784127600, 1784127600.0,
                 "1784127600", "tomorrow", "", "2026-07-15T15:00:00+25:00",
                 "2026-02-30T15:00:00Z", "9999-12-31T23:55:00-12:00",
                 "0001-01-01T00:00:00+01:00", ["2026-07-15T15:00:00Z"], True)]
    + [pytest.param({"json": GOOD | {"standing": True}}, "interval_start",
                    id="interval_start-and-standing"),
       pytest.param({"json": without(GOOD, "interval_start")}, "interval_start",
                    id="neither-interval_start-nor-standing"),
       pytest.param({"json": without(GOOD, "interval_start") | {"standing": False}},
                    "interval_start", id="standing=false-without-interval_start"),
       pytest.param({"json": GOOD | {"interval_start": None}}, "interval_start",
                    id="interval_start=null")]
)


@pytest.mark.parametrize(("kw", "field"), BID_CASES)
def test_bad_bid_field(shared: Shared, kw: dict[str, Any], field: str) -> None:
    rejected(shared, "participant", "POST", "/v1/bids", kw, 422, ptr("/" + field))


def _batch_with(k: int, bad: dict[str, Any] | None, n: int = 4) -> dict[str, Any]:
    bids: list[Any] = [bid(T0 + j * STEP) for j in range(n)]
    bids[k] = bad
    return {"bids": bids}


BATCH_CASES = [
    pytest.param({"json": {"bids": []}}, 422, "/bids", id="empty-list"),
    pytest.param({"json": {"bids": None}}, 422, "/bids", id="bids=null"),
    pytest.param({"json": {"bids": "x"}}, 422, "/bids", id="bids=string"),
    pytest.param({"json": {"bids": bid(T0)}}, 422, "/bids", id="bids=object"),
    pytest.param({"json": {"bids": [bid(T0)], "extra": 1}}, 422, "/extra", id="extra-key"),
    pytest.param({"json": {"bids": [bid(T0), 7]}}, 422, "/bids/1", id="item=number"),
    pytest.param({"json": {"bids": [bid(T0), [bid(T0 + STEP)]]}}, 422, "/bids/1",
                 id="item=list"),
    pytest.param({"json": {"bids": [bid(T0), bid(T0)]}}, 422, "/bids/1/interval_start",
                 id="same-interval-twice"),
    pytest.param({"json": {"bids": [bid(None), bid(T0), bid(None)]}}, 422,
                 "/bids/2/interval_start", id="two-standing-bids"),
    pytest.param({"json": _batch_with(3, bid(PAST))}, 409, "/bids/3/interval_start",
                 id="k=3-past-interval"),
]
for _k, _bad, _field in [
    (0, bid(T0) | {"a_usd_per_mw2h": "NaN"}, "a_usd_per_mw2h"),
    (1, bid(T0 + STEP) | {"p_flex_mw": -1.0}, "p_flex_mw"),
    (2, without(bid(T0 + 2 * STEP), "c_usd_per_h"), "c_usd_per_h"),
    (3, bid(T0 + 3 * STEP) | {"b_usd_per_mwh": True}, "b_usd_per_mwh"),
    (2, bid(T0 + 2 * STEP) | {"interval_start": "2026-07-15T15:11:00Z"}, "interval_start"),
    (1, bid(T0 + STEP) | {"standing": True}, "interval_start"),
    (3, without(bid(T0 + 3 * STEP), "interval_start"), "interval_start"),
    (2, bid(T0 + 2 * STEP) | {"note": "x"}, "note"),
]:
    BATCH_CASES.append(pytest.param({"json": _batch_with(_k, _bad)}, 422,
                                    f"/bids/{_k}/{_field}", id=f"k={_k}-{_field}"))
for _k in (0, 2):
    _text = json.dumps(_batch_with(_k, bid(T0 + _k * STEP) | {"c_usd_per_h": "__NAN__"}))
    BATCH_CASES.append(pytest.param(
        {"content": _text.replace('"__NAN__"', "NaN").encode(), "headers": JSON}, 422,
        f"/bids/{_k}/c_usd_per_h", id=f"k={_k}-c_usd_per_h=NaN-literal"))


@pytest.mark.parametrize(("kw", "status", "pointer"), BATCH_CASES)
def test_bad_bid_batch(shared: Shared, kw: dict[str, Any], status: int, pointer: str) -> None:
    """A batch is all or nothing: one bad bid at index k, pointer /bids/k/<field>, and none
    of the good ones stored."""
    rejected(shared, "participant", "POST", "/v1/bids", kw, status, ptr(pointer))


def test_bid_for_a_past_interval_is_409(shared: Shared) -> None:
    body = rejected(shared, "participant", "POST", "/v1/bids", {"json": bid(PAST)}, 409,
                    ptr("/interval_start"))
    assert body["title"] == "Gate closed"


def test_bid_for_a_closed_interval_is_409(tmp_path: Path, database_url: str) -> None:
    """T0's gate closes at 14:59:00: at 14:59:30 a bid for T0 is 409 (alone or in a batch,
    whose open-interval bid is not stored either); T0 + 5 min still takes bids."""
    with market_client(tmp_path, database_url=database_url) as m:
        h = m.login(m.register(bus=3))
        m.clock.set(T0 - STEP / 10)
        for body, pointer in ((bid(T0), "/interval_start"),
                              ({"bids": [bid(T0 + STEP), bid(T0)]}, "/bids/1/interval_start")):
            r = m.client.post("/v1/bids", json=body, headers=h)
            assert check_problem(r, 409, ptr(pointer))["title"] == "Gate closed"
            assert m.client.get("/v1/bids", headers=h).json()["items"] == []
        assert m.client.post("/v1/bids", json=bid(T0 + STEP), headers=h).status_code == 201


def test_disabled_participant_token_is_401(shared: Shared) -> None:
    s = shared
    p = s.m.register(bus=3, name="to be disabled")
    h = s.m.login(p)
    r = s.m.client.post(f"/v1/participants/{p['id']}/disable", json={"reason": "test"},
                        headers=s.op)
    assert r.status_code == 200, r.text
    before = stored(s, "/v1/bids")
    for method, path, kw in (("POST", "/v1/bids", {"json": bid(T0 + STEP)}),
                             ("POST", "/v1/bids", {"json": {"bids": [bid(None)]}}),
                             ("POST", "/v1/forecasts", {"json": {
                                 "interval_start": iso(T0), "bus": 3, "load_p_mw": 0.1}}),
                             ("GET", "/v1/bids", {})):
        r = s.m.client.request(method, path, headers=h, **kw)
        check_problem(r, 401)
        assert r.headers["www-authenticate"].startswith("Bearer"), r.headers
    r = s.m.client.post("/v1/auth/token", data={"grant_type": "client_credentials",
                                                "client_id": p["client_id"],
                                                "client_secret": p["client_secret"]})
    check_problem(r, 401)
    assert stored(s, "/v1/bids") == before
    assert [b for b in before["/v1/bids"] if b["participant_id"] == p["id"]] == []


# ------------------------------------------------------------------------ malformed bodies

MALFORMED = [
    pytest.param(b'{"interval_start": "2026-07-15T15:00:00Z", "a_usd_per_mw2h": 4',
                 id="truncated"),
    pytest.param(b'{"a_usd_per_mw2h": 40', id="truncated-short"),
    pytest.param(json.dumps(GOOD).encode()[:-1] + b",}", id="trailing-comma"),
    pytest.param(b'{"bids": [' + json.dumps(GOOD).encode() + b",]}", id="trailing-comma-list"),
    pytest.param(b"not json at all", id="not-json"),
    pytest.param(b"{'a_usd_per_mw2h': 40}", id="single-quotes"),
    pytest.param(b'{"a_usd_per_mw2h": 40} {"b": 1}', id="two-documents"),
    pytest.param(b"{", id="open-brace"),
]


@pytest.mark.parametrize("content", MALFORMED)
def test_malformed_json_is_422(shared: Shared, content: bytes) -> None:
    """Not JSON: 422 whose error is about the whole body (pointer "/"), not a character
    offset dressed as a pointer ("/62")."""
    body = rejected(shared, "participant", "POST", "/v1/bids",
                    {"content": content, "headers": JSON}, 422, ptr("/"))
    assert "json" in body["errors"][0]["detail"].lower(), body


@pytest.mark.parametrize("content", [
    pytest.param(b'{"a_usd_per_mw2h": "\xff"}', id="not-utf8"),
    pytest.param(b'{"a_usd_per_mw2h": 4' + b"0" * 5000 + b"}", id="5000-digit-number"),
])
def test_unparsable_body_is_422(shared: Shared, content: bytes) -> None:
    """JSON that Python's parser refuses (bytes that are not UTF-8; an integer past Python's
    4300-digit limit): 422 naming the body or the field, not FastAPI's bare 400 "There was
    an error parsing the body" without errors[]."""
    rejected(shared, "participant", "POST", "/v1/bids", {"content": content, "headers": JSON},
             422, ptr(("/", "/a_usd_per_mw2h")))


TOP_LEVEL = [
    pytest.param(b"", id="empty-body"),
    pytest.param(b"[]", id="empty-array"),
    pytest.param(b"[" + json.dumps(GOOD).encode() + b"]", id="array-of-a-bid"),
    pytest.param(b'"a bid"', id="string"),
    pytest.param(b"42", id="number"),
    pytest.param(b"null", id="null"),
    pytest.param(b"true", id="true"),
    pytest.param(b"{}", id="empty-object"),
]


@pytest.mark.parametrize("content", TOP_LEVEL)
def test_not_an_object_at_top_level_is_422(shared: Shared, content: bytes) -> None:
    # {} is an object without its fields: the first missing one named (the interval, as
    # every field of a bid's cost is optional where it has steps instead).
    where = ptr(("/", "/interval_start")) if content == b"{}" else ptr("/")
    rejected(shared, "participant", "POST", "/v1/bids", {"content": content, "headers": JSON},
             422, where)


DEEP = [
    pytest.param(b"[" * 10_000, id="10k-open-brackets"),
    pytest.param(b"[" * 10_000 + b"]" * 10_000, id="10k-nested-arrays"),
    pytest.param(b'{"a":' * 10_000 + b"1" + b"}" * 10_000, id="10k-nested-objects"),
    pytest.param(b'{"bids": ' + b"[" * 40 + b"]" * 40 + b"}", id="42-levels"),
]


@pytest.mark.parametrize("ctype", ["application/json", "application/json; charset=utf-8",
                                   "Application/JSON"])
@pytest.mark.parametrize("content", DEEP)
def test_deeply_nested_json_is_422(shared: Shared, content: bytes, ctype: str) -> None:
    """Deeper than max_json_depth (32): 422 before the parser recurses, whatever the case of
    the media type (FastAPI parses "Application/JSON" as JSON too)."""
    rejected(shared, "participant", "POST", "/v1/bids",
             {"content": content, "headers": {"content-type": ctype}}, 422, ptr("/"))
    assert shared.m.client.get("/healthz").status_code == 200


@pytest.mark.parametrize("kw", [
    pytest.param({"data": {k: str(v) for k, v in GOOD.items()}}, id="form-urlencoded"),
    pytest.param({"files": {"bid": ("bid.json", json.dumps(GOOD), "application/json")}},
                 id="multipart"),
    pytest.param({"content": json.dumps(GOOD).encode(), "headers": {"content-type": "text/plain"}},
                 id="text/plain"),
    pytest.param({"content": b"<bid/>", "headers": {"content-type": "application/xml"}},
                 id="xml"),
    pytest.param({"content": json.dumps(GOOD).encode()}, id="no-content-type"),
])
def test_wrong_content_type_is_415(shared: Shared, kw: dict[str, Any]) -> None:
    """A JSON operation's body of another media type (or none named): 415, naming the
    accepted type and the Content-Type header."""
    body = rejected(shared, "participant", "POST", "/v1/bids", kw, 415, None)
    assert "application/json" in body["detail"], body
    assert body["errors"] == [{"header": "Content-Type", "detail": body["errors"][0]["detail"]}]


# ------------------------------------------------------------------------ body size


def test_body_over_the_limit_is_413(tmp_path: Path, database_url: str) -> None:
    """max_body_bytes=2048: a 10 kB batch is 413 with Content-Length and sent chunked
    (a generator: no Content-Length), and none of its bids is stored."""
    with market_client(tmp_path, database_url=database_url, max_body_bytes=2048) as m:
        h = m.login(m.register(bus=2))
        text = json.dumps({"bids": [bid(T0 + k * STEP) for k in range(80)]}).encode()
        assert len(text) > 10_000

        def chunks(data: bytes) -> Iterator[bytes]:
            for i in range(0, len(data), 512):
                yield data[i:i + 512]

        r = m.client.post("/v1/bids", content=text, headers=h | JSON)
        check_problem(r, 413)
        r = m.client.post("/v1/bids", content=chunks(text), headers=h | JSON)
        assert "content-length" not in r.request.headers
        assert r.request.headers.get("transfer-encoding") == "chunked"
        check_problem(r, 413)
        r = m.client.post("/v1/forecasts", content=chunks(text), headers=m.operator() | JSON)
        check_problem(r, 413)
        assert m.client.get("/v1/bids", headers=h).json()["items"] == []
        # the same path takes a small body sent chunked
        r = m.client.post("/v1/bids", content=chunks(json.dumps(bid(T0)).encode()),
                          headers=h | JSON)
        assert r.status_code == 201, r.text
        assert len(m.client.get("/v1/bids", headers=h).json()["items"]) == 1


# ------------------------------------------------------------------------ POST /v1/forecasts


def fc(bus: int = 2, t: Any = T0, **values: Any) -> dict[str, Any]:
    return {"interval_start": when(t), "bus": bus} | (
        values or {"load_p_mw": 0.4})


FORECAST_CASES = [
    pytest.param({"json": fc(load_p_mw=-0.1)}, 422, "/load_p_mw", id="negative-load_p_mw"),
    pytest.param({"json": fc(bus=4, pv_p_mw=-1.0)}, 422, "/pv_p_mw", id="negative-pv"),
    pytest.param(raw(fc(), "load_p_mw", "NaN"), 422, "/load_p_mw", id="load_p_mw=NaN"),
    pytest.param(raw(fc(), "load_q_mvar", "-Infinity"), 422, "/load_q_mvar",
                 id="load_q_mvar=-Infinity"),
    pytest.param({"json": fc(load_p_mw="0.4")}, 422, "/load_p_mw", id="load_p_mw-string"),
    pytest.param({"json": fc(bus=2, pv_p_mw=0.1)}, 422, "/pv_p_mw", id="pv-at-bus-2"),
    pytest.param({"json": fc(bus=0, pv_p_mw=0.1)}, 422, "/pv_p_mw", id="pv-at-bus-0"),
    pytest.param({"json": fc(bus=4, load_p_mw=0.1)}, 422, "/load_p_mw", id="load-at-bus-4"),
    pytest.param({"json": fc(bus=4, load_q_mvar=0.1)}, 422, "/load_q_mvar",
                 id="load_q-at-bus-4"),
    pytest.param({"json": fc(bus=99)}, 422, "/bus", id="unknown-bus"),
    pytest.param({"json": fc(bus=-1)}, 422, "/bus", id="bus=-1"),
    pytest.param({"json": fc(bus=HUGE)}, 422, "/bus", id="bus=2^70"),
    pytest.param({"json": fc() | {"bus": "2"}}, 422, "/bus", id="bus-string"),
    pytest.param({"json": fc() | {"bus": 2.5}}, 422, "/bus", id="bus-float"),
    pytest.param({"json": without(fc(), "bus")}, 422, "/bus", id="missing-bus"),
    pytest.param({"json": without(fc(), "interval_start")}, 422, "/interval_start",
                 id="missing-interval_start"),
    pytest.param({"json": fc(t="2026-07-15T15:03:00Z")}, 422, "/interval_start",
                 id="off-grid"),
    pytest.param({"json": fc(t="2026-07-15T15:00:00")}, 422, "/interval_start",
                 id="no-offset"),
    pytest.param({"json": fc(t=PAST)}, 409, "/interval_start", id="past-interval"),
    pytest.param({"json": fc() | {"load_mw": 1}}, 422, "/load_mw", id="unknown-field"),
    pytest.param({"json": without(fc(), "load_p_mw")}, 422, "/", id="no-quantity"),
    pytest.param({"json": fc(load_p_mw=None, pv_p_mw=None)}, 422, "/",
                 id="all-quantities-null"),
    pytest.param({"json": {"forecasts": []}}, 422, "/forecasts", id="empty-batch"),
    pytest.param({"json": {"forecasts": [fc(), fc(bus=3, pv_p_mw=0.2)]}}, 422,
                 "/forecasts/1/pv_p_mw", id="batch-k=1-pv-at-bus-3"),
    pytest.param({"json": {"forecasts": [fc(), fc(bus=3), without(fc(bus=6), "load_p_mw")]}},
                 422, "/forecasts/2", id="batch-k=2-no-quantity"),
    pytest.param({"json": {"forecasts": [fc(), fc(bus=3, load_p_mw=-2)]}}, 422,
                 "/forecasts/1/load_p_mw", id="batch-k=1-negative"),
    pytest.param({"json": {"forecasts": [fc(), fc(bus=77)]}}, 422, "/forecasts/1/bus",
                 id="batch-k=1-unknown-bus"),
    pytest.param({"json": {"forecasts": [fc(), fc(bus=3, t=PAST)]}}, 409,
                 "/forecasts/1/interval_start", id="batch-k=1-past"),
]


@pytest.mark.parametrize(("kw", "status", "pointer"), FORECAST_CASES)
def test_bad_forecast(shared: Shared, kw: dict[str, Any], status: int, pointer: str) -> None:
    rejected(shared, "operator", "POST", "/v1/forecasts", kw, status, ptr(pointer))


def test_participant_forecast_for_another_bus_is_403(shared: Shared) -> None:
    rejected(shared, "participant", "POST", "/v1/forecasts", {"json": fc(bus=3)}, 403,
             ptr("/bus"))


# ------------------------------------------------------------------------ wholesale prices


def wp(t: Any = T0, price: Any = 52.3) -> dict[str, Any]:
    return {"interval_start": when(t),
            "price_usd_per_mwh": price}


PRICE_CASES = [
    pytest.param(raw(wp(), "price_usd_per_mwh", "NaN"), 422, "/price_usd_per_mwh", id="NaN"),
    pytest.param(raw(wp(), "price_usd_per_mwh", "Infinity"), 422, "/price_usd_per_mwh",
                 id="Infinity"),
    pytest.param({"json": wp(price="NaN")}, 422, "/price_usd_per_mwh", id="NaN-string"),
    pytest.param({"json": wp(price="52.3")}, 422, "/price_usd_per_mwh", id="number-string"),
    pytest.param({"json": wp(price=None)}, 422, "/price_usd_per_mwh", id="null"),
    pytest.param({"json": without(wp(), "price_usd_per_mwh")}, 422, "/price_usd_per_mwh",
                 id="missing-price"),
    pytest.param({"json": wp(t="2026-07-15T15:02:00Z")}, 422, "/interval_start",
                 id="off-grid"),
    pytest.param({"json": wp(t="2026-07-15T15:00:00.5Z")}, 422, "/interval_start",
                 id="off-grid-subsecond"),
    pytest.param({"json": wp(t=1784127600)}, 422, "/interval_start", id="unix-time"),
    pytest.param({"json": wp(t=PAST)}, 409, "/interval_start", id="past"),
    pytest.param({"json": {"prices": []}}, 422, "/prices", id="empty-batch"),
    pytest.param({"json": {"prices": [wp(), wp(T0 + STEP, "x")]}}, 422,
                 "/prices/1/price_usd_per_mwh", id="batch-k=1-string"),
    pytest.param({"json": {"prices": [wp(), wp(T0 + STEP), wp(PAST)]}}, 409,
                 "/prices/2/interval_start", id="batch-k=2-past"),
]


@pytest.mark.parametrize(("kw", "status", "pointer"), PRICE_CASES)
def test_bad_wholesale_price(shared: Shared, kw: dict[str, Any], status: int,
                             pointer: str) -> None:
    rejected(shared, "operator", "POST", "/v1/prices/wholesale", kw, status, ptr(pointer))


def test_wholesale_price_from_a_participant_is_403(shared: Shared) -> None:
    rejected(shared, "participant", "POST", "/v1/prices/wholesale", {"json": wp()}, 403, None)


# ------------------------------------------------------------------------ measurements


def meas(t: Any = PAST, buses: list[Any] | None = None,
         generators: list[Any] | None = None) -> dict[str, Any]:
    return {"interval_start": when(t),
            "buses": buses if buses is not None else [
                {"bus": b, "energy_state_pu_h": 0.0} for b in range(N_BUSES)],
            "generators": generators if generators is not None else [
                {"generator": "SUB", "p_mw": 4.2}]}


_BUSES = meas()["buses"]
MEASUREMENT_CASES = [
    pytest.param(meas(buses=_BUSES[:5] + _BUSES[6:]), 422, "/buses", id="missing-bus-5"),
    pytest.param(meas(buses=_BUSES + [{"bus": 99, "energy_state_pu_h": 0.0}]), 422,
                 f"/buses/{N_BUSES}/bus", id="unknown-bus"),
    pytest.param(meas(buses=_BUSES + [_BUSES[3]]), 422, f"/buses/{N_BUSES}/bus",
                 id="bus-twice"),
    pytest.param(meas(buses=[]), 422, "/buses", id="no-buses"),
    pytest.param(meas(buses=[{"bus": "0", "energy_state_pu_h": 0.0}] + _BUSES[1:]), 422,
                 "/buses/0/bus", id="bus-string"),
    pytest.param(meas(buses=_BUSES[:2] + [{"bus": 2}] + _BUSES[3:]), 422,
                 "/buses/2/energy_state_pu_h", id="missing-energy-state"),
    pytest.param(meas(generators=[{"generator": "SUB", "p_mw": 4.2},
                                  {"generator": "G9", "p_mw": 1.0}]), 422,
                 "/generators/1/generator", id="unknown-generator"),
    pytest.param(meas(generators=[{"generator": "G9", "p_mw": 1.0}]), 422,
                 "/generators/0/generator", id="only-unknown-generator"),
    pytest.param(meas(generators=[]), 422, "/generators", id="no-generators"),
    pytest.param(meas(generators=[{"generator": "SUB", "p_mw": 1.0}] * 2), 422,
                 "/generators/1/generator", id="generator-twice"),
    pytest.param(meas(generators=[{"generator": 1, "p_mw": 1.0}]), 422,
                 "/generators/0/generator", id="generator-number"),
    pytest.param(meas(t=T0 - STEP), 409, "/interval_start", id="interval-not-ended"),
    pytest.param(meas(t=T0), 409, "/interval_start", id="interval-not-started"),
    pytest.param(meas(t="2026-07-15T14:52:00Z"), 422, "/interval_start", id="off-grid"),
    pytest.param(without(meas(), "generators"), 422, "/generators", id="missing-generators"),
]


@pytest.mark.parametrize(("body", "status", "pointer"), MEASUREMENT_CASES)
def test_bad_measurement(shared: Shared, body: dict[str, Any], status: int,
                         pointer: str) -> None:
    rejected(shared, "operator", "POST", "/v1/measurements", {"json": body}, status,
             ptr(pointer))


def test_measurement_nan_energy_state_is_422(shared: Shared) -> None:
    text = json.dumps(meas()).replace('"energy_state_pu_h": 0.0', '"energy_state_pu_h": NaN', 1)
    rejected(shared, "operator", "POST", "/v1/measurements",
             {"content": text.encode(), "headers": JSON}, 422,
             ptr("/buses/0/energy_state_pu_h"))


# ------------------------------------------------------------------------ participants

PARTICIPANT_CASES = [
    pytest.param({"name": "", "bus": 2}, "/name", id="empty-name"),
    pytest.param({"name": "x" * 201, "bus": 2}, "/name", id="name-too-long"),
    pytest.param({"name": None, "bus": 2}, "/name", id="name-null"),
    pytest.param({"name": 7, "bus": 2}, "/name", id="name-number"),
    pytest.param({"bus": 2}, "/name", id="missing-name"),
    pytest.param({"name": "x", "bus": "2"}, "/bus", id="bus-string"),
    pytest.param({"name": "x", "bus": 2.0}, "/bus", id="bus-float"),
    pytest.param({"name": "x", "bus": True}, "/bus", id="bus-true"),
    pytest.param({"name": "x"}, "/bus", id="missing-bus"),
    pytest.param({"name": "x", "bus": 4}, "/bus", id="bus-without-load"),
    pytest.param({"name": "x", "bus": 99}, "/bus", id="unknown-bus"),
    pytest.param({"name": "x", "bus": HUGE}, "/bus", id="bus=2^70"),
    pytest.param({"name": "x", "bus": 2, "kind": "battery"}, "/kind", id="unknown-kind"),
    pytest.param({"name": "x", "bus": 2, "kind": None}, "/kind", id="kind-null"),
    pytest.param({"name": "x", "bus": 2, "secret": "s"}, "/secret", id="unknown-field"),
]


@pytest.mark.parametrize(("body", "pointer"), PARTICIPANT_CASES)
def test_bad_participant(shared: Shared, body: dict[str, Any], pointer: str) -> None:
    rejected(shared, "operator", "POST", "/v1/participants", {"json": body}, 422, ptr(pointer))


def test_participant_registration_by_a_participant_is_403(shared: Shared) -> None:
    rejected(shared, "participant", "POST", "/v1/participants",
             {"json": {"name": "x", "bus": 3}}, 403, None)


@pytest.mark.parametrize(("body", "pointer"), [
    pytest.param({"interval_start": "2026-07-15T15:02:00Z"}, "/interval_start", id="off-grid"),
    pytest.param({"interval_start": "9999-12-31T23:55:00Z"}, "/interval_start",
                 id="horizon-past-year-9999"),
    pytest.param({"horizon": 3}, "/horizon", id="unknown-field"),
])
def test_bad_run_request(tmp_path: Path, database_url: str, body: dict[str, Any],
                         pointer: str) -> None:
    """Its own market: a run stored for an impossible interval would break GET /v1/runs."""
    with market_client(tmp_path, database_url=database_url) as m:
        op = m.operator()
        check_problem(m.client.post("/v1/runs", json=body, headers=op), 422, ptr(pointer))
        r = m.client.get("/v1/runs", headers=op)
        assert r.status_code == 200, r.text
        assert r.json()["items"] == []


# ------------------------------------------------------------------------ query parameters


def _cursor(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


QUERY_CASES = [
    pytest.param("/v1/prices", {"start": "not-a-date"}, "start", id="prices-start-garbage"),
    pytest.param("/v1/prices", {"start": "2026-07-15T15:00:00"}, "start",
                 id="prices-start-no-offset"),
    pytest.param("/v1/prices", {"end": "yesterday"}, "end", id="prices-end-garbage"),
    pytest.param("/v1/prices", {"limit": 0}, "limit", id="prices-limit=0"),
    pytest.param("/v1/prices", {"limit": 100_000}, "limit", id="prices-limit=100000"),
    pytest.param("/v1/prices", {"limit": "ten"}, "limit", id="prices-limit=ten"),
    pytest.param("/v1/prices", {"cursor": "garbage"}, "cursor", id="prices-cursor-garbage"),
    pytest.param("/v1/prices", {"bus": "x"}, "bus", id="prices-bus-string"),
    pytest.param("/v1/prices", {"binding": "maybe"}, "binding", id="prices-binding-maybe"),
    pytest.param("/v1/prices", {"start": "2026-07-15T16:00:00Z", "end": "2026-07-15T15:00:00Z"},
                 "end", id="prices-end-before-start"),
    pytest.param("/v1/prices", {"start": "2026-07-15T15:00:00Z", "end": "2026-07-15T15:00:00Z"},
                 "end", id="prices-end-equals-start"),
    pytest.param("/v1/prices", {"start": "2026-07-01T00:00:00Z", "end": "2026-07-15T00:00:00Z"},
                 "end", id="prices-window-too-long"),
    pytest.param("/v1/prices", {"start": "9999-12-31T23:00:00Z"}, ("start", "end"),
                 id="prices-window-past-year-9999"),
    pytest.param("/v1/prices", {"start": "9999-12-31T23:59:59-12:00"}, "start",
                 id="prices-start-beyond-year-9999-in-utc"),
    pytest.param("/v1/dispatch", {"end": "0001-01-01T00:30:00Z"}, ("start", "end"),
                 id="dispatch-window-before-year-1"),
    pytest.param("/v1/dispatch", {"limit": -5}, "limit", id="dispatch-limit=-5"),
    pytest.param("/v1/bids", {"cursor": "garbage"}, "cursor", id="bids-cursor-garbage"),
    pytest.param("/v1/bids", {"cursor": _cursor("run:5")}, "cursor", id="bids-cursor-kind"),
    pytest.param("/v1/bids", {"cursor": _cursor("id:x")}, "cursor", id="bids-cursor-not-int"),
    pytest.param("/v1/bids", {"limit": 0}, "limit", id="bids-limit=0"),
    pytest.param("/v1/bids", {"limit": 100_000}, "limit", id="bids-limit=100000"),
    pytest.param("/v1/bids", {"status": "pending"}, "status", id="bids-status-unknown"),
    pytest.param("/v1/bids", {"start": "2026-07-15"}, "start", id="bids-start-date-only"),
    pytest.param("/v1/bids", {"start": "1784127600"}, "start", id="bids-start-unix-time"),
    pytest.param("/v1/bids", {"end": "0001-01-01T00:00:00+01:00"}, "end",
                 id="bids-end-before-year-1-in-utc"),
    pytest.param("/v1/forecasts", {"bus": "two"}, "bus", id="forecasts-bus-string"),
    pytest.param("/v1/forecasts", {"cursor": "%%%"}, "cursor", id="forecasts-cursor-garbage"),
    pytest.param("/v1/runs", {"status": "done"}, "status", id="runs-status-unknown"),
    pytest.param("/v1/runs", {"start": "9999-12-31T23:59:59-12:00"}, "start",
                 id="runs-start-beyond-year-9999-in-utc"),
    pytest.param("/v1/participants", {"enabled": "maybe"}, "enabled",
                 id="participants-enabled-maybe"),
    pytest.param("/v1/participants", {"limit": 0}, "limit", id="participants-limit=0"),
    pytest.param("/v1/settlements", {"day": "2026-13-45"}, "day", id="settlements-day-13-45"),
    pytest.param("/v1/settlements", {"day": "2026-02-30"}, "day", id="settlements-day-02-30"),
    pytest.param("/v1/settlements", {"day": "yesterday"}, "day", id="settlements-day-word"),
    pytest.param("/v1/settlements", {}, "day", id="settlements-without-day"),
    pytest.param("/v1/settlements", {"day": "9999-12-31"}, "day", id="settlements-day-9999"),
    pytest.param("/v1/settlements", {"day": "2026-07-15", "format": "xml"}, "format",
                 id="settlements-format-xml"),
]


@pytest.mark.parametrize(("path", "params", "parameter"), QUERY_CASES)
def test_bad_query_parameter(shared: Shared, path: str, params: dict[str, Any],
                             parameter: str | tuple[str, ...]) -> None:
    rejected(shared, "participant", "GET", path, {"params": params}, 422, param(parameter))


@pytest.mark.parametrize(("who", "method", "path", "params", "statuses", "parameter"), [
    pytest.param("operator", "GET", "/v1/forecasts", {"bus": HUGE}, (200, 422), "bus",
                 id="forecasts-bus"),
    pytest.param("participant", "GET", "/v1/prices", {"bus": HUGE}, (200, 422), "bus",
                 id="prices-bus"),
    pytest.param("participant", "GET", "/v1/prices", {"run_id": HUGE}, (200, 422), "run_id",
                 id="prices-run_id"),
    pytest.param("participant", "GET", "/v1/dispatch", {"run_id": HUGE}, (200, 422),
                 "run_id", id="dispatch-run_id"),
    pytest.param("operator", "GET", "/v1/bids", {"participant_id": HUGE}, (200, 422),
                 "participant_id", id="bids-participant_id"),
    pytest.param("participant", "GET", "/v1/bids", {"cursor": _cursor(f"id:{HUGE}")},
                 (200, 422), "cursor", id="bids-cursor"),
    pytest.param("operator", "GET", "/v1/participants", {"cursor": _cursor(f"id:{HUGE}")},
                 (200, 422), "cursor", id="participants-cursor"),
    pytest.param("participant", "GET", "/v1/runs", {"cursor": _cursor(f"id:{HUGE}")},
                 (200, 422), "cursor", id="runs-cursor"),
    pytest.param("operator", "GET", "/v1/settlements",
                 {"day": "2026-07-15", "participant_id": HUGE}, (200, 404, 422),
                 "participant_id", id="settlements-participant_id"),
    pytest.param("participant", "GET", f"/v1/bids/{HUGE}", {}, (404, 422), "bid_id",
                 id="bid-id"),
    pytest.param("participant", "DELETE", f"/v1/bids/{HUGE}", {}, (404, 422), "bid_id",
                 id="delete-bid-id"),
    pytest.param("participant", "GET", f"/v1/runs/{HUGE}", {}, (404, 422), "run_id",
                 id="run-id"),
    pytest.param("operator", "GET", f"/v1/participants/{HUGE}", {}, (404, 422),
                 "participant_id", id="participant-id"),
])
def test_integers_beyond_64_bits_are_not_a_500(shared: Shared, who: str, method: str,
                                               path: str, params: dict[str, Any],
                                               statuses: tuple[int, ...],
                                               parameter: str) -> None:
    """2^70 fits no database integer: an empty page, a 404 or a 422 naming it; not a 500."""
    before = stored(shared)
    r = send(shared, who, method, path, params=params)
    assert r.status_code in statuses, (r.status_code, r.text)
    if r.status_code == 200:
        body = r.json()
        assert body.get("items", body.get("participants")) == [], body
    else:
        check_problem(r, r.status_code, param(parameter) if r.status_code == 422 else None)
    assert stored(shared) == before


# ------------------------------------------------------------------------ paths, headers


@pytest.mark.parametrize(("who", "method", "path", "status", "parameter"), [
    pytest.param("participant", "GET", "/v1/bids/abc", 422, "bid_id", id="bids-abc"),
    pytest.param("participant", "GET", "/v1/bids/1.5", 422, "bid_id", id="bids-1.5"),
    pytest.param("participant", "DELETE", "/v1/bids/abc", 422, "bid_id", id="delete-bids-abc"),
    pytest.param("participant", "GET", "/v1/bids/999999", 404, None, id="bids-999999"),
    pytest.param("participant", "DELETE", "/v1/bids/999999", 404, None,
                 id="delete-bids-999999"),
    pytest.param("participant", "GET", "/v1/runs/abc", 422, "run_id", id="runs-abc"),
    pytest.param("participant", "GET", "/v1/runs/999999", 404, None, id="runs-999999"),
    pytest.param("operator", "GET", "/v1/participants/x", 422, "participant_id",
                 id="participants-x"),
    pytest.param("operator", "POST", "/v1/participants/999999/disable", 404, None,
                 id="disable-999999"),
    pytest.param("participant", "GET", "/v1/nope", 404, None, id="unknown-route"),
    pytest.param(None, "GET", "/nope", 404, None, id="unknown-route-no-auth"),
    pytest.param("participant", "POST", "/v1/bid", 404, None, id="post-unknown-route"),
    pytest.param("participant", "PUT", "/v1/bids", 405, None, id="put-bids"),
    pytest.param("participant", "PATCH", "/v1/bids/1", 405, None, id="patch-bid"),
])
def test_bad_path_or_method(shared: Shared, who: str | None, method: str, path: str,
                            status: int, parameter: str | None) -> None:
    rejected(shared, who, method, path, {}, status, param(parameter) if parameter else None)


IDEMPOTENT_POSTS = [
    pytest.param("participant", "/v1/bids", bid(T0 + STEP), id="bids"),
    pytest.param("operator", "/v1/forecasts", fc(), id="forecasts"),
    pytest.param("operator", "/v1/prices/wholesale", wp(), id="prices"),
    pytest.param("operator", "/v1/measurements", meas(), id="measurements"),
]


@pytest.mark.parametrize("key", [pytest.param("k" * 300, id="300-chars"),
                                 pytest.param("k" * 256, id="256-chars"),
                                 pytest.param("", id="empty")])
@pytest.mark.parametrize(("who", "path", "body"), IDEMPOTENT_POSTS)
def test_bad_idempotency_key(shared: Shared, who: str, path: str, body: dict[str, Any],
                             key: str) -> None:
    rejected(shared, who, "POST", path, {"json": body, "headers": {"Idempotency-Key": key}},
             422, {"header": "Idempotency-Key"})


@pytest.mark.parametrize("headers", [
    pytest.param({}, id="no-authorization"),
    pytest.param({"Authorization": "Bearer"}, id="bearer-without-token"),
    pytest.param({"Authorization": "Bearer not-a-token"}, id="unknown-token"),
    pytest.param({"Authorization": "Basic b3BlcmF0b3I6eA=="}, id="basic"),
    pytest.param({"Authorization": "Token abc"}, id="other-scheme"),
    pytest.param({"Authorization": "Bearer " + "x" * 5000}, id="5000-char-token"),
])
def test_bad_authorization_is_401(shared: Shared, headers: dict[str, str]) -> None:
    before = stored(shared, "/v1/bids")
    r = shared.m.client.post("/v1/bids", json=bid(T0), headers=headers)
    check_problem(r, 401)
    assert "www-authenticate" in r.headers
    assert stored(shared, "/v1/bids") == before


@pytest.mark.parametrize("kw", [
    pytest.param({"data": {"grant_type": "client_credentials", "client_id": "operator\x00",
                           "client_secret": "x" * 20}}, id="form"),
    pytest.param({"data": {"grant_type": "client_credentials"}, "headers": {
        "Authorization": "Basic " + base64.b64encode(b"op\x00erator:secret").decode()}},
        id="basic"),
])
def test_a_nul_in_the_client_id_is_401(shared: Shared, kw: dict[str, Any]) -> None:
    """No client_id holds a NUL: 401 like any unknown one (PostgreSQL refuses NUL in text,
    so the lookup must not reach it)."""
    r = shared.m.client.post("/v1/auth/token", **kw)
    assert check_problem(r, 401)["error"] == "invalid_client"


def test_operator_cannot_bid(shared: Shared) -> None:
    rejected(shared, "operator", "POST", "/v1/bids", {"json": bid(T0)}, 403, None)


@pytest.mark.parametrize(("body", "pointer"), [
    pytest.param(bid(PAST), "/interval_start", id="409-past-interval"),
    pytest.param(bid(T0) | {"standing": True}, "/interval_start", id="422-interval-and-standing"),
])
def test_rejected_request_stores_no_idempotency_record(shared: Shared, body: dict[str, Any],
                                                       pointer: str) -> None:
    """Failing with an Idempotency-Key stores neither the bid nor the key."""
    h = shared.m.login(shared.m.register(bus=10, name="idempotent-" + pointer))
    status = 409 if body["interval_start"] == iso(PAST) else 422
    rejected(shared, None, "POST", "/v1/bids",
             {"json": body, "headers": h | {"Idempotency-Key": "first-try"}}, status,
             ptr(pointer))


def test_retry_of_a_rejected_request_is_rejected_again(shared: Shared) -> None:
    """The same rejected request again with the same key: the same 409, not a replayed
    "201 Created" (with a null body) as though the first had been accepted."""
    h = shared.m.login(shared.m.register(bus=11, name="retry"))
    key = {"Idempotency-Key": "retry-the-409"}
    for _ in range(2):
        rejected(shared, None, "POST", "/v1/bids", {"json": bid(PAST), "headers": h | key},
                 409, ptr("/interval_start"))


def test_corrected_request_may_reuse_the_key_of_a_rejected_one(shared: Shared) -> None:
    """After a 409, the corrected request with the same key is accepted (not "this key was
    used with another body"); then another body with that key is 422 naming the header."""
    s = shared
    h = s.m.login(s.m.register(bus=12, name="corrected"))
    key = {"Idempotency-Key": "retry-after-409"}
    check_problem(s.m.client.post("/v1/bids", json=bid(PAST), headers=h | key), 409,
                  ptr("/interval_start"))
    r = s.m.client.post("/v1/bids", json=bid(T0 + 2 * STEP), headers=h | key)
    assert r.status_code == 201, r.text
    rejected(s, None, "POST", "/v1/bids", {"json": bid(T0 + 3 * STEP), "headers": h | key},
             422, {"header": "Idempotency-Key"})


# ------------------------------------------------------------------------ schemathesis


@dataclass
class Fuzz:
    m: MarketClient
    tokens: dict[str, dict[str, str]]  # "participant", "operator": Authorization headers
    ids: dict[str, Any]  # what the known-good requests name (KNOWN_GOOD)


@pytest.fixture(scope="module")
def fuzz(tmp_path_factory: pytest.TempPathFactory, database_kind: str) -> Iterator[Fuzz]:
    """Its own market (the fuzzer registers, disables and suspends) with something in every
    list: a participant's bids and forecast, a wholesale price, a measurement and a cleared
    run (so prices, dispatch and settlements are served and their schemas checked); and a
    second participant for the operator's known-good requests to disable and withdraw."""
    directory = tmp_path_factory.mktemp("fuzz")
    with fresh_database(database_kind, directory) as url, market_client(
            directory, database_url=url, rate_limit_per_minute=0, method="centralized") as m:
        op = m.operator()
        p, other = m.register(bus=2), m.register(bus=3)
        h = m.login(p)
        r = m.client.post("/v1/bids", json={"bids": [bid(T0), bid(T0 + 12 * STEP), bid(None)]},
                          headers=h)
        assert r.status_code == 201, r.text
        mine = [b["id"] for b in r.json()["bids"]]
        r = m.client.post("/v1/bids", json=bid(T0 + 12 * STEP), headers=m.login(other))
        assert r.status_code == 201, r.text
        assert m.client.post("/v1/forecasts", json=fc(), headers=h).status_code == 201
        assert m.client.post("/v1/prices/wholesale", json=wp(), headers=op).status_code == 201
        assert m.client.post("/v1/measurements", json=meas(), headers=op).status_code == 201
        run = m.clear()
        assert run["status"] == "succeeded", run["failure_reason"]
        yield Fuzz(m, {"participant": h, "operator": op}, {
            "participant": p, "other": other["id"], "bid": mine[0], "withdraw": mine[1],
            "other_bid": r.json()["bids"][0]["id"], "run": run["id"]})


def _known_good(f: Fuzz, who: str, method: str, path: str
                ) -> tuple[dict[str, Any], int] | None:
    """A request that fits the document and names what exists, and the status it gets from
    ``who``: so that the conformance checks see real 2xx bodies too, not only the 4xx of
    generated ids and bodies. None for an operation without one."""
    ids, op = f.ids, who == "operator"
    runs = {"path_parameters": {"run_id": ids["run"]}}
    table: dict[tuple[str, str], tuple[dict[str, Any], int, int]] = {
        ("GET", "/healthz"): ({}, 200, 200),
        ("GET", "/readyz"): ({}, 200, 200),
        ("POST", "/v1/auth/token"): ({"body": {
            "grant_type": "client_credentials", "client_id": ids["participant"]["client_id"],
            "client_secret": ids["participant"]["client_secret"]},
            "media_type": "application/x-www-form-urlencoded"}, 200, 200),
        ("POST", "/v1/participants"): ({"body": {"name": "known", "bus": 6}}, 403, 201),
        ("GET", "/v1/participants"): ({}, 200, 200),
        ("GET", "/v1/participants/{participant_id}"): (
            {"path_parameters": {"participant_id": ids["participant"]["id"]}}, 200, 200),
        ("POST", "/v1/participants/{participant_id}/disable"): (
            {"path_parameters": {"participant_id": ids["other"]}, "body": {"reason": "fuzz"}},
            403, 200),
        ("POST", "/v1/participants/{participant_id}/secret"): (
            {"path_parameters": {"participant_id": ids["other"]}}, 403, 200),
        ("POST", "/v1/bids"): ({"body": bid(T0 + 11 * STEP)}, 201, 403),
        ("GET", "/v1/bids"): ({"query": {"status": "active"}}, 200, 200),
        ("GET", "/v1/bids/{bid_id}"): ({"path_parameters": {"bid_id": ids["bid"]}}, 200, 200),
        ("DELETE", "/v1/bids/{bid_id}"): ({"path_parameters": {
            "bid_id": ids["other_bid"] if op else ids["withdraw"]}}, 200, 200),
        ("POST", "/v1/forecasts"): ({"body": fc(t=T0 + STEP)}, 201, 201),
        ("GET", "/v1/forecasts"): ({}, 200, 200),
        ("POST", "/v1/prices/wholesale"): ({"body": wp(T0 + STEP)}, 403, 201),
        ("GET", "/v1/prices/wholesale"): ({}, 200, 200),
        ("POST", "/v1/measurements"): ({"body": meas(t=PAST - STEP)}, 403, 201),
        ("GET", "/v1/measurements"): ({}, 403, 200),
        ("POST", "/v1/runs"): ({"body": {"interval_start": iso(T0 + 6 * STEP)}}, 403, 202),
        ("GET", "/v1/runs"): ({}, 200, 200),
        ("GET", "/v1/runs/{run_id}"): (runs, 200, 200),
        ("GET", "/v1/runs/{run_id}/inputs"): (runs, 403, 200),
        ("GET", "/v1/runs/{run_id}/history"): (runs, 200, 200),
        ("GET", "/v1/prices"): ({"query": {"run_id": ids["run"]}}, 200, 200),
        ("GET", "/v1/dispatch"): ({"query": {"run_id": ids["run"]}}, 200, 200),
        ("GET", "/v1/settlements"): ({"query": {"day": "2026-07-15"}}, 200, 200),
        ("GET", "/v1/audit"): ({}, 403, 200),
    }
    if (method, path) not in table:
        return None
    kwargs, as_participant, as_operator = table[(method, path)]
    return kwargs, as_operator if op else as_participant


@pytest.fixture(scope="module")
def api_schema(fuzz: Fuzz) -> Any:
    app = fuzz.m.app

    async def requests_only(scope: dict[str, Any], receive: Any, send: Any) -> None:
        """The app without its lifespan: schemathesis' pytest plugin ends the lifespans it
        started after each test, and the app's end closes the market (its solver thread)
        that ``market_client`` opened for the whole module."""
        if scope["type"] == "lifespan":
            raise RuntimeError("the lifespan belongs to market_client")
        await app(scope, receive, send)

    return schemathesis.openapi.from_asgi("/openapi.json", requests_only)


def _operations() -> list[tuple[str, str]]:
    """Every operation of the OpenAPI document (the routers on a bare app: no database),
    the ones that take the fuzzer's participant or the market away last. Not the event
    stream: its answer never ends while the market runs (tests/app/api/test_stream_metrics.py
    drives it over a real connection, bad tokens and headers included)."""
    from fastapi import FastAPI

    from app.api import routes

    bare = FastAPI()
    routes.include(bare)
    ops = [(method.upper(), path) for path, item in bare.openapi()["paths"].items()
           for method, op in item.items() if "text/event-stream" not in
           op["responses"].get("200", {}).get("content", {})]
    last = ("/disable", "/secret", "/suspend")
    return sorted(ops, key=lambda op: op[1].endswith(last))


FUZZED = [(who, method, path) for method, path in _operations()
          for who in ("participant", "operator")]
CONFORMANCE = [not_a_server_error, status_code_conformance, content_type_conformance,
               response_schema_conformance]


@pytest.mark.parametrize(("who", "method", "path"), FUZZED,
                         ids=[f"{m} {p} as {w}" for w, m, p in FUZZED])
def test_schemathesis_every_operation_conforms(api_schema: Any, fuzz: Fuzz, who: str,
                                               method: str, path: str) -> None:
    """Requests schemathesis generates from the OpenAPI document, fitting it and not, to
    every operation with a participant's token and with the operator's: never a 5xx, and
    every answer's status, media type and body as the document declares them for that
    operation. First a known-good request (a real 2xx body to check), then 15 generated
    ones per operation and token, derandomized. (Hypothesis drives the operation's strategy
    here: schemathesis' own pytest loaders need pytest < 9.)"""
    operation = api_schema[path][method]
    headers = fuzz.tokens[who]
    good = _known_good(fuzz, who, method, path)
    if good is not None:
        kwargs, status = good
        r = operation.Case(**kwargs).call_and_validate(headers=headers, checks=CONFORMANCE)
        assert r.status_code == status, (r.status_code, r.text[:500])
    strategy = (operation.as_strategy(GenerationMode.POSITIVE)
                | operation.as_strategy(GenerationMode.NEGATIVE))

    @given(case=strategy)
    @settings(max_examples=15, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    def conforms(case: Any) -> None:
        case.call_and_validate(headers=headers, checks=CONFORMANCE)

    conforms()
