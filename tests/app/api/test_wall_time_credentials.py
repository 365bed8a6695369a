"""The market's clock moves the market, not the credentials: access tokens and the pages'
sessions last their ttl of wall time (``app.auth.wall_now``), however far or fast the
market's clock (a set clock moved by hours, a replay at speed 600) goes. The wall clock is
replaced by a set one (``app.auth.wall_clock``) where a test needs it to pass a ttl."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from market_api import OPERATOR_ID, OPERATOR_SECRET, START, MarketClient, market_client

from app import auth
from app.clock import ReplayClock, SetClock
from app.sessions import LOGIN_CSRF_COOKIE, SESSION_COOKIE, sign_in

TTL = 60  # the shortest token lifetime the settings allow
FAST = {"method": "centralized", "token_ttl_seconds": TTL, "session_ttl_seconds": TTL}


@pytest.fixture
def wall(monkeypatch: pytest.MonkeyPatch) -> SetClock:
    """The wall clock the credentials are measured on, standing still until advanced."""
    clock = SetClock(datetime.now(UTC))
    monkeypatch.setattr(auth, "wall_clock", clock)
    return clock


def bearer(m: MarketClient, client_id: str, secret: str) -> dict[str, str]:
    return {"Authorization": "Bearer " + m.token(client_id, secret)}


def session_of(m: MarketClient, client_id: str, secret: str) -> dict[str, str]:
    """Signed in to the pages (POST /login): the session cookie's header."""
    m.client.cookies.clear()
    r = m.client.get("/login", follow_redirects=False)
    csrf = r.cookies[LOGIN_CSRF_COOKIE]
    m.client.cookies.clear()
    r = m.client.post("/login", data={"client_id": client_id, "client_secret": secret,
                                      "csrf_token": csrf},
                      headers={"Cookie": f"{LOGIN_CSRF_COOKIE}={csrf}"}, follow_redirects=False)
    assert r.status_code == 303, r.text
    token = r.cookies[SESSION_COOKIE]
    m.client.cookies.clear()
    return {"Cookie": f"{SESSION_COOKIE}={token}"}


def expired(r) -> bool:
    return r.status_code == 401 and r.json()["detail"] == "the access token has expired"


def test_a_token_outlives_an_hour_of_market_time_and_expires_after_its_wall_ttl(
        tmp_path: Path, wall: SetClock):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=2)
        h = bearer(m, p["client_id"], p["client_secret"])
        op = bearer(m, OPERATOR_ID, OPERATOR_SECRET)
        m.clock.advance(timedelta(hours=1))  # the market: an hour later; the wall: no time
        assert m.client.get("/v1/bids", headers=h).status_code == 200
        assert m.client.get("/v1/participants", headers=op).status_code == 200
        m.app.state.market.principals.clear()  # from the database too, not only the cache
        assert m.client.get("/v1/bids", headers=h).status_code == 200
        wall.advance(timedelta(seconds=TTL - 1))
        assert m.client.get("/v1/bids", headers=h).status_code == 200
        wall.advance(timedelta(seconds=1))
        assert expired(m.client.get("/v1/bids", headers=h))
        assert expired(m.client.get("/v1/participants", headers=op))
        # A new token lasts its ttl from the wall clock's now, the market's notwithstanding.
        h = bearer(m, p["client_id"], p["client_secret"])
        m.clock.advance(timedelta(days=2))
        assert m.client.get("/v1/bids", headers=h).status_code == 200


def test_a_session_outlives_an_hour_of_market_time_and_expires_after_its_wall_ttl(
        tmp_path: Path, wall: SetClock):
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=3)
        s = session_of(m, p["client_id"], p["client_secret"])
        assert m.client.get("/portal", headers=s, follow_redirects=False).status_code == 200
        m.clock.advance(timedelta(hours=1))
        m.app.state.market.principals.clear()
        assert m.client.get("/portal", headers=s, follow_redirects=False).status_code == 200
        assert m.client.get("/v1/bids", headers=s).status_code == 200
        wall.advance(timedelta(seconds=TTL))
        assert expired(m.client.get("/v1/bids", headers=s))
        r = m.client.get("/portal", headers=s, follow_redirects=False)
        assert (r.status_code, r.headers["location"]) == (303, "/login?next=/portal")


def test_credentials_last_on_a_replay_at_speed_600(tmp_path: Path):
    """The real wall clock: at speed 600 a minute of market time passes in 0.1 s, so the
    60 s token and session outlive 10 minutes of the market's clock by far."""
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=6)
        replay = ReplayClock(START, 600.0)
        m.app.state.market.clock = replay
        h = bearer(m, p["client_id"], p["client_secret"])
        s = session_of(m, OPERATOR_ID, OPERATOR_SECRET)
        time.sleep(1.0)
        assert replay.now() - START >= timedelta(minutes=10)
        m.app.state.market.principals.clear()
        assert m.client.get("/v1/bids", headers=h).status_code == 200
        assert m.client.get("/v1/participants", headers=s).status_code == 200


def test_the_functions_count_lifetimes_on_the_wall_clock(tmp_path: Path, wall: SetClock):
    """``issue_token``, ``sign_in`` and ``authenticate`` on a real session: the market's time
    is not theirs to read."""
    with market_client(tmp_path, **FAST) as m:
        p = m.register(bus=9)
        factory = m.app.state.market.factory
        with factory() as db, db.begin():
            token, ttl, scope = auth.issue_token(db, p["client_id"], p["client_secret"], TTL)
            page, _ = sign_in(db, OPERATOR_ID, OPERATOR_SECRET, TTL)
        assert (ttl, scope) == (TTL, "participant")
        with factory() as db:
            who = auth.authenticate(db, token)
            assert who.participant_id == p["id"]
            assert who.expires_at == wall.now() + timedelta(seconds=TTL)
            assert auth.authenticate(db, page).is_operator
            wall.advance(timedelta(seconds=TTL))
            for t in (token, page):
                with pytest.raises(auth.AuthError, match="expired"):
                    auth.authenticate(db, t)
        cache = auth.PrincipalCache()
        cache.put(token, who)
        assert cache.get(token) is None  # past the token's expiry on the wall clock
