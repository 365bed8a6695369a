"""The pages' sign-in (session cookie, CSRF on the forms and on cookie-signed API calls, sign
out), and the two endpoints the dashboard draws from: GET /v1/feeder and GET /v1/overview.

Cookies are sent explicitly (a ``Cookie`` header; the TestClient's own jar is emptied), so
every request says which session it is made in. TestClient's base URL is http://testserver;
a full https:// URL makes the request look as if it came over TLS.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from market_api import (
    OPERATOR_ID,
    OPERATOR_SECRET,
    STEP,
    T0,
    MarketClient,
    bid,
    market_client,
)

from app import auth
from app.clock import SetClock, iso
from app.feeder import load_feeder
from app.sessions import csrf_token

SESSION, LOGIN_CSRF = "dempc_session", "dempc_login_csrf"
HTTPS = "https://testserver"
PROBLEM = "application/problem+json"
META = re.compile(r'<meta name="csrf-token" content="([^"]*)">')
FAST = {"method": "centralized"}


def set_cookies(r: httpx.Response) -> dict[str, dict[str, Any]]:
    """The response's Set-Cookie headers: name -> {"value": ..., attribute (lower): value}."""
    out: dict[str, dict[str, Any]] = {}
    for line in r.headers.get_list("set-cookie"):
        pair, *attrs = (p.strip() for p in line.split(";"))
        name, _, value = pair.partition("=")
        cookie: dict[str, Any] = {"value": value}
        for a in attrs:
            k, eq, v = a.partition("=")
            cookie[k.lower()] = v if eq else True
        out[name] = cookie
    return out


def cookie(**values: str) -> dict[str, str]:
    return {"Cookie": "; ".join(f"{k}={v}" for k, v in values.items())}


def session(token: str) -> dict[str, str]:
    return cookie(**{SESSION: token})


def login_form(m: MarketClient, base: str = "") -> str:
    """GET /login: the login CSRF token (its cookie's value, also in the form)."""
    m.client.cookies.clear()
    r = m.client.get(base + "/login", follow_redirects=False)
    assert r.status_code == 200, r.text
    c = set_cookies(r)[LOGIN_CSRF]
    assert c["value"] and c["path"] == "/login" and c.get("httponly") is True
    assert f'name="csrf_token" value="{c["value"]}"' in r.text
    m.client.cookies.clear()
    return c["value"]


def post_login(m: MarketClient, client_id: str, secret: str, base: str = "",
               csrf_cookie: str | None = "", csrf_field: str | None = "",
               **form: str) -> httpx.Response:
    """POST /login; the CSRF cookie and field are a fresh form's unless given (None: left
    out)."""
    fresh = login_form(m, base)
    data = {"client_id": client_id, "client_secret": secret} | form
    field = fresh if csrf_field == "" else csrf_field
    if field is not None:
        data["csrf_token"] = field
    jar = fresh if csrf_cookie == "" else csrf_cookie
    headers = cookie(**{LOGIN_CSRF: jar}) if jar is not None else {}
    r = m.client.post(base + "/login", data=data, headers=headers, follow_redirects=False)
    m.client.cookies.clear()
    return r


def sign_in(m: MarketClient, client_id: str, secret: str, **kw: str) -> tuple[str, str]:
    """Signed in: (session token, where the 303 went)."""
    r = post_login(m, client_id, secret, **kw)
    assert r.status_code == 303, r.text
    return set_cookies(r)[SESSION]["value"], r.headers["location"]


def no_session(r: httpx.Response) -> None:
    assert SESSION not in set_cookies(r)


def test_signing_in_sets_a_strict_session_cookie_and_lands_on_the_right_page(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    wall = SetClock(datetime.now(UTC))  # sessions expire on the wall clock (app.auth.wall_now)
    monkeypatch.setattr(auth, "wall_clock", wall)
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=2)
        r = post_login(m, OPERATOR_ID, OPERATOR_SECRET)
        assert r.status_code == 303 and r.headers["location"] == "/dashboard"
        c = set_cookies(r)[SESSION]
        token = c["value"]
        assert token and c.get("httponly") is True and c.get("path") == "/"
        assert str(c.get("samesite")).lower() == "strict"
        assert "secure" not in c  # over http a Secure cookie would never come back
        assert c.get("max-age") == str(m.settings.session_ttl_seconds)
        assert set_cookies(r)[LOGIN_CSRF]["max-age"] == "0"  # the login form is used up
        # Over TLS the cookie is Secure (and so is the login form's).
        r = post_login(m, OPERATOR_ID, OPERATOR_SECRET, base=HTTPS)
        assert r.status_code == 303 and r.headers["location"] == "/dashboard"
        assert set_cookies(r)[SESSION].get("secure") is True
        # The dashboard, in the session: its CSRF token in the meta tag.
        r = m.client.get("/dashboard", headers=session(token), follow_redirects=False)
        assert r.status_code == 200, r.text
        assert META.findall(r.text) == [csrf_token(token)]
        assert "script-src 'self'" in r.headers["content-security-policy"]
        assert "'unsafe-inline'" not in r.headers["content-security-policy"]
        # Signed in, /login and / go to the dashboard; the portal is not the operator's.
        for path in ("/login", "/", "/portal"):
            r = m.client.get(path, headers=session(token), follow_redirects=False)
            assert (r.status_code, r.headers.get("location")) == (303, "/dashboard"), path
        # Not signed in: back to the sign-in form, remembering where.
        for path in ("/dashboard", "/portal"):
            r = m.client.get(path, follow_redirects=False)
            assert (r.status_code, r.headers["location"]) == (303, f"/login?next={path}")
            r = m.client.get(path, headers=session("not-a-token"), follow_redirects=False)
            assert (r.status_code, r.headers["location"]) == (303, f"/login?next={path}")
        # A participant lands on its portal, and the dashboard sends it there.
        ptoken, to = sign_in(m, p["client_id"], p["client_secret"])
        assert to == "/portal" and ptoken != token
        r = m.client.get("/portal", headers=session(ptoken), follow_redirects=False)
        assert r.status_code == 200, r.text
        assert META.findall(r.text) == [csrf_token(ptoken)]
        assert "content-security-policy" in r.headers
        r = m.client.get("/dashboard", headers=session(ptoken), follow_redirects=False)
        assert (r.status_code, r.headers["location"]) == (303, "/portal")
        # The session lasts session_ttl_seconds of wall time, no longer.
        wall.advance(timedelta(seconds=m.settings.session_ttl_seconds - 1))
        assert m.client.get("/v1/bids", headers=session(ptoken)).status_code == 200
        wall.advance(timedelta(seconds=1))
        assert m.client.get("/v1/bids", headers=session(ptoken)).status_code == 401
        r = m.client.get("/dashboard", headers=session(token), follow_redirects=False)
        assert (r.status_code, r.headers["location"]) == (303, "/login?next=/dashboard")


def test_wrong_credentials_or_csrf_give_no_session(tmp_path: Path):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=3)
        for cid, secret in ((OPERATOR_ID, OPERATOR_SECRET + "x"), (p["client_id"], "nope"),
                            ("nobody", OPERATOR_SECRET)):
            r = post_login(m, cid, secret)
            assert r.status_code == 401, (cid, r.text)
            assert "Wrong client ID or client secret" in r.text
            no_session(r)
            assert LOGIN_CSRF in set_cookies(r)  # a new form to try again with
        # The sign-in form must be this site's: the field and the cookie agree.
        for kw in ({"csrf_field": None}, {"csrf_cookie": None}, {"csrf_field": "forged"},
                   {"csrf_cookie": "forged"}, {"csrf_field": None, "csrf_cookie": None}):
            r = post_login(m, OPERATOR_ID, OPERATOR_SECRET, **kw)
            assert r.status_code == 403, (kw, r.text)
            no_session(r)
            assert "did not come from this site" in r.text


@pytest.mark.parametrize("target", ["//evil.example/", "https://evil.example/",
                                    "/\\evil.example", "\\\\evil.example/",
                                    "javascript:alert(1)", "/dashboard/../../evil",
                                    "//evil.example/dashboard"])
def test_next_never_leaves_the_site(tmp_path: Path, target: str):
    with market_client(tmp_path, **FAST) as m:
        r = post_login(m, OPERATOR_ID, OPERATOR_SECRET, next=target)
        assert r.status_code == 303 and r.headers["location"] == "/dashboard", target
        assert set_cookies(r)[SESSION]["value"]
        # The sign-in page does not carry it into its form either.
        m.client.cookies.clear()
        r = m.client.get("/login", params={"next": target})
        assert r.status_code == 200 and 'name="next" value=""' in r.text


def test_next_keeps_a_page_of_the_site(tmp_path: Path):
    with market_client(tmp_path, **FAST) as m:
        _, to = sign_in(m, OPERATOR_ID, OPERATOR_SECRET, next="/dashboard?day=2026-07-15")
        assert to == "/dashboard?day=2026-07-15"


def test_the_api_takes_the_session_cookie_with_its_csrf_header(tmp_path: Path):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=6)
        token, _ = sign_in(m, p["client_id"], p["client_secret"])
        r = m.client.get("/v1/bids", headers=session(token))
        assert r.status_code == 200 and r.json()["items"] == []
        for sent in ({}, {"X-CSRF-Token": "wrong"}, {"X-CSRF-Token": ""},
                     {"X-CSRF-Token": csrf_token(token + "x")}):
            r = m.client.post("/v1/bids", json=bid(T0), headers=session(token) | sent)
            assert r.status_code == 403, (sent, r.text)
            assert r.headers["content-type"].startswith(PROBLEM)
            assert r.json()["errors"][0]["header"] == "X-CSRF-Token"
        assert m.client.get("/v1/bids", headers=session(token)).json()["items"] == []
        r = m.client.post("/v1/bids", json=bid(T0), headers=session(token) | {
            "X-CSRF-Token": csrf_token(token)})
        assert r.status_code == 201, r.text
        # A bearer token needs no CSRF header (a browser never adds it by itself).
        r = m.client.post("/v1/bids", json=bid(T0 + STEP), headers=m.login(p))
        assert r.status_code == 201, r.text
        items = m.client.get("/v1/bids", headers=session(token)).json()["items"]
        assert sorted(b["interval_start"] for b in items) == [iso(T0), iso(T0 + STEP)]


def test_signing_out_ends_that_session_only(tmp_path: Path):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=9)
        bearer = m.login(p)
        token, _ = sign_in(m, p["client_id"], p["client_secret"])
        other, _ = sign_in(m, p["client_id"], p["client_secret"])  # another browser
        for form in ({}, {"csrf_token": "wrong"}, {"csrf_token": csrf_token(other)}):
            r = m.client.post("/logout", data=form, headers=session(token),
                              follow_redirects=False)
            assert r.status_code == 403, (form, r.text)
            assert SESSION not in set_cookies(r)
            assert m.client.get("/v1/bids", headers=session(token)).status_code == 200
            assert m.client.get("/portal", headers=session(token),
                                follow_redirects=False).status_code == 200
        r = m.client.post("/logout", data={"csrf_token": csrf_token(token)},
                          headers=session(token), follow_redirects=False)
        assert (r.status_code, r.headers["location"]) == (303, "/login?signed_out=1")
        gone = set_cookies(r)[SESSION]
        assert gone["value"] in ("", '""') and gone.get("max-age") == "0"
        assert gone.get("path") == "/"
        r = m.client.get("/v1/bids", headers=session(token))
        assert r.status_code == 401, r.text
        r = m.client.get("/portal", headers=session(token), follow_redirects=False)
        assert (r.status_code, r.headers["location"]) == (303, "/login?next=/portal")
        assert m.client.get("/v1/bids", headers=bearer).status_code == 200
        assert m.client.get("/v1/bids", headers=session(other)).status_code == 200
        m.client.cookies.clear()
        r = m.client.get("/login", params={"signed_out": "1"})
        assert r.status_code == 200 and "You have signed out." in r.text
        # A new secret ends every session and token of the old one.
        r = m.client.post(f"/v1/participants/{p['id']}/secret", headers=m.operator())
        assert r.status_code == 200, r.text
        assert m.client.get("/v1/bids", headers=session(other)).status_code == 401
        assert m.client.get("/v1/bids", headers=bearer).status_code == 401


def test_the_feeder_diagram(tmp_path: Path):
    net = load_feeder("lebanon13", "America/New_York").net
    ids = [int(b) for b in net.buses.ids]
    area = dict(zip(ids, (int(a) for a in net.buses.area), strict=True))
    ties = [(ids[f], ids[t]) for f, t in zip(net.branches.f, net.branches.t, strict=True)
            if area[ids[f]] != area[ids[t]]]
    assert len(ties) == 1 and {area[ties[0][0]], area[ties[0][1]]} == {1, 2}
    with market_client(tmp_path, **FAST) as m:
        a, b = m.register(bus=2, name="A"), m.register(bus=11, name="B")
        op = m.client.get("/v1/feeder", headers=m.operator())
        assert op.status_code == 200, op.text
        f = op.json()
        assert f["feeder_id"] == "lebanon13" and f["areas"] == [1, 2]
        buses = {x["bus"]: x for x in f["buses"]}
        assert len(f["buses"]) == 13 and sorted(buses) == sorted(ids)
        assert len({(x["x"], x["y"]) for x in f["buses"]}) == 13
        assert {x["bus"] for x in f["buses"] if x["substation"]} == {0}
        assert buses[0]["y"] == 0 and buses[0]["parent"] is None
        edges = {frozenset(e) for e in zip(net.branches.f, net.branches.t, strict=True)}
        for x in f["buses"]:
            assert x["area"] == area[x["bus"]]
            if x["bus"] != 0:
                assert x["parent"] is not None, x
                assert buses[x["parent"]]["y"] == x["y"] - 1, x
                pair = frozenset((net.bus_index(x["bus"]), net.bus_index(x["parent"])))
                assert pair in edges, x  # it hangs from a real branch
        assert [(r["from_bus"], r["to_bus"]) for r in f["branches"] if r["tie_line"]] == ties
        assert len(f["branches"]) == len(net.branches.f)
        seen = {(q["participant_id"], q["bus"]) for q in f["participants"]}
        assert seen == {(a["id"], 2), (b["id"], 11)}
        for p in (a, b):
            mine = m.client.get("/v1/feeder", headers=m.login(p)).json()["participants"]
            assert [(q["participant_id"], q["name"]) for q in mine] == [(p["id"], p["name"])]
        r = m.client.post(f"/v1/participants/{b['id']}/disable", headers=m.operator())
        assert r.status_code == 200, r.text
        left = m.client.get("/v1/feeder", headers=m.operator()).json()["participants"]
        assert [q["participant_id"] for q in left] == [a["id"]]
        assert m.client.get("/v1/feeder").status_code == 401


@pytest.fixture(scope="module")
def cleared(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """Three participants bid for every interval of each run's horizon before its gate;
    three consecutive runs clear 11:00, 11:05 and 11:10 EDT (the last one advisory for
    11:15..11:30). Yields the market, the participants, the runs and the overview."""
    with market_client(tmp_path_factory.mktemp("overview"), **FAST) as m:
        parts = [m.register(bus=b) for b in (2, 6, 10)]
        runs = []
        for k in range(3):
            t = T0 + k * STEP
            for j, p in enumerate(parts):
                # The intervals of the run's horizon (5) not bid yet, and a new bid for the
                # one it clears (so a run's binding dispatch differs from its predecessor's
                # advice for the same interval).
                ts = [t + i * STEP for i in range(0 if k == 0 else 4, 5)]
                body = {"bids": [bid(s, 20.0 + 5 * j, 5.0 + j, 0.0, 0.3) for s in ts]}
                if k:
                    body["bids"].append(bid(t, 8.0 + 4 * j + k, 2.0, 0.0, 0.35))
                r = m.client.post("/v1/bids", json=body, headers=m.login(p))
                assert r.status_code == 201, r.text
            run = m.clear()
            assert run["status"] == "succeeded", run.get("failure_reason")
            assert run["interval_start"] == iso(t)
            runs.append(run)
            m.clock.advance(STEP)
        r = m.client.get("/v1/overview", params={"day": "2026-07-15"}, headers=m.operator())
        assert r.status_code == 200, r.text
        yield {"m": m, "parts": parts, "runs": runs, "overview": r.json()}


def published(m: MarketClient, runs: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per interval, the latest run's dispatch from /v1/dispatch?run_id=: its run, cleared
    and offered virtual generation, losses and ``stored_mw``, what it put into the buses'
    energy states (the (x[k+1] - x[k]) / dT term of the P state equation; x[0] is the run's
    recorded initial state)."""
    op, out = m.operator(), {}
    base_mva = m.client.get("/v1/feeder", headers=op).json()["base_mva"]
    dt_h = STEP / timedelta(hours=1)
    for run in runs:  # in order: a later run's interval replaces an earlier run's
        inputs = m.client.get(f"/v1/runs/{run['id']}/inputs", headers=op).json()["inputs"]
        x = {int(b): v for b, v in inputs["state"]["energy_state_pu_h"].items()}
        items = m.client.get("/v1/dispatch", headers=op,
                             params={"run_id": run["id"]}).json()["items"]
        assert len(items) == 5
        for d in items:
            x1 = {b["bus"]: b["energy_state_pu_h"] for b in d["buses"]}
            vg = d["virtual_generation"]
            out[d["interval_start"]] = {
                "run_id": d["run_id"], "losses_mw": d["losses_mw"],
                "vg_mw": sum(v["p_mw"] for v in vg),
                "offered_mw": sum(v["offered_mw"] for v in vg),
                "stored_mw": sum(x1[b] - x[b] for b in x1) * base_mva / dt_h}
            x = x1
    return out


def test_the_day_overview(cleared: dict[str, Any]):
    m, parts, runs, o = cleared["m"], cleared["parts"], cleared["runs"], cleared["overview"]
    op = m.operator()
    r = m.client.get("/v1/overview", params={"day": "2026-07-15"}, headers=m.login(parts[0]))
    assert r.status_code == 403 and r.headers["content-type"].startswith(PROBLEM)
    n = len(o["intervals"])
    assert n == 288 and o["start"] == "2026-07-15T04:00:00Z"
    assert o["end"] == "2026-07-16T04:00:00Z"
    k0 = o["intervals"].index(iso(T0))
    for i, run in enumerate(runs):
        assert (o["run_id"][k0 + i], o["binding"][k0 + i]) == (run["id"], True)
    advisory = [iso(T0 + k * STEP) for k in range(3, 7)]
    assert runs[-1]["advisory_intervals"] == advisory
    for t in advisory:
        k = o["intervals"].index(t)
        assert (o["run_id"][k], o["binding"][k]) == (runs[-1]["id"], False), t
    prices = m.client.get("/v1/prices", headers=op, params={
        "run_id": runs[0]["id"], "start": iso(T0), "end": iso(T0 + STEP)}).json()["items"]
    assert len(prices) == 13 and all(p["binding"] for p in prices)
    for p in prices:
        assert o["lmp_usd_per_mwh"][str(p["bus"])][k0] == \
            pytest.approx(p["lmp_usd_per_mwh"], abs=1e-9)
    assert o["virtual_generation_mw"][k0] > 1e-3  # the bids cleared something
    with_data = [k for k in range(n) if o["run_id"][k] is not None]
    assert len(with_data) == 7
    # Each interval shows its latest run's dispatch, and balances: the substation and the
    # other generators supply the net load, the branch losses and what the buses' energy
    # states take in.
    want = published(m, runs)
    assert sorted(o["intervals"][k] for k in with_data) == sorted(want)
    advice = m.client.get("/v1/dispatch", headers=op, params={
        "run_id": runs[0]["id"], "start": iso(T0 + STEP)}).json()["items"][0]
    assert abs(sum(v["p_mw"] for v in advice["virtual_generation"])
               - want[iso(T0 + STEP)]["vg_mw"]) > 1e-3  # the rebid changed it
    for k in with_data:
        t, d = o["intervals"][k], want[o["intervals"][k]]
        assert o["run_id"][k] == d["run_id"], t
        for key in ("losses_mw", "offered_mw"):
            assert o[key][k] == pytest.approx(d[key], abs=1e-9), (t, key)
        assert o["virtual_generation_mw"][k] == pytest.approx(d["vg_mw"], abs=1e-9), t
        supply = o["import_mw"][k] + o["other_generation_mw"][k]
        use = o["net_load_mw"][k] + o["losses_mw"][k] + d["stored_mw"]
        assert supply == pytest.approx(use, abs=1e-6), (t, supply, use)
        assert o["storage_mw"][k] == pytest.approx(d["stored_mw"], abs=1e-9), t
        assert o["net_load_mw"][k] == pytest.approx(
            o["demand_mw"][k] - o["pv_mw"][k] - o["virtual_generation_mw"][k], abs=1e-12)
        assert o["virtual_generation_mw"][k] <= o["offered_mw"][k] + 1e-9
        assert o["wholesale_usd_per_mwh"][k] is not None
    series = [v for key, v in o.items() if isinstance(v, list) and key not in (
        "intervals", "buses")]
    series += [*o["lmp_usd_per_mwh"].values(), *o["vm_pu"].values()]
    for k in set(range(n)) - set(with_data):
        assert all(s[k] is None for s in series), o["intervals"][k]
    r = m.client.get("/v1/overview", params={"day": "2026-13-01"}, headers=op)
    assert r.status_code == 422 and r.headers["content-type"].startswith(PROBLEM)
    assert r.json()["errors"][0]["parameter"] == "day"


def test_the_overview_balances_as_its_module_documents(cleared: dict[str, Any]):
    o = cleared["overview"]
    for k, run in enumerate(o["run_id"]):
        if run is not None:
            assert o["import_mw"][k] + o["other_generation_mw"][k] == pytest.approx(
                o["net_load_mw"][k] + o["losses_mw"][k] + o["storage_mw"][k], abs=1e-6), \
                o["intervals"][k]
