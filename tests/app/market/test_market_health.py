"""A run of fallbacks is an alert wherever the operator looks: ``GET /v1/market`` says
``degraded`` with the reason, ``/metrics`` has ``dempc_market_degraded`` and
``dempc_fallbacks_in_a_row`` (from the database, at scrape time), the operator's event stream
announces each change of health as a ``market`` event, and the dashboard has a banner for it.

The fallbacks: a 20 MW forecast at bus 6 (more than the substation imports) makes the
centralized method's interval infeasible, so each such run falls back to the previous plan
(as in ``tests/app/market/test_run_integrity.py``)."""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path
from typing import Any

import httpx
from market_api import (
    OPERATOR_ID,
    OPERATOR_SECRET,
    STEP,
    T0,
    MarketClient,
    live_market,
    market_client,
)
from prometheus_client.parser import text_string_to_metric_families

from app.clock import iso

FAST = {"method": "centralized", "rate_limit_per_minute": 0}
REASON = "3 runs in a row without the centralized method's own prices"


def _infeasible(m: MarketClient, t: Any) -> None:
    """20 MW at bus 6 (within the operator's range): more than the substation imports."""
    r = m.client.post("/v1/forecasts", headers=m.operator(), json={
        "interval_start": iso(t), "bus": 6, "load_p_mw": 20.0, "load_q_mvar": 10.0})
    assert r.status_code == 201, r.text


def _market(m: MarketClient) -> dict[str, Any]:
    r = m.client.get("/v1/market", headers=m.operator())
    assert r.status_code == 200, r.text
    return r.json()


def _gauges(text: str) -> tuple[float, float]:
    """dempc_market_degraded and dempc_fallbacks_in_a_row of a scrape."""
    got = {s.name: s.value for fam in text_string_to_metric_families(text)
           for s in fam.samples}
    return got["dempc_market_degraded"], got["dempc_fallbacks_in_a_row"]


def _health(market: dict[str, Any]) -> tuple[Any, ...]:
    return (market["health"], market["fallbacks_in_a_row"], market["degraded_since"],
            market["health_reason"])


def test_the_market_and_its_metrics_say_degraded_after_a_run_of_fallbacks(
        tmp_path: Path, database_url: str) -> None:
    with market_client(tmp_path, database_url=database_url, **FAST) as m:
        assert _health(_market(m)) == ("ok", 0, None, None)
        assert _market(m)["degraded_since_local"] is None
        assert _gauges(m.client.get("/metrics").text) == (0, 0)
        assert m.clear()["price_source"] == "centralized"
        for k in range(1, 4):
            _infeasible(m, T0 + k * STEP)
        for k in range(1, 4):
            m.clock.advance(STEP)
            assert m.clear()["price_source"] == "previous_plan"
            s = _market(m)
            assert (s["health"], s["fallbacks_in_a_row"]) == (
                "degraded" if k == 3 else "ok", k)
            assert _gauges(m.client.get("/metrics").text) == (1 if k == 3 else 0, k)
            if k < 3:  # counted, not yet degraded: no reason, no since
                assert (s["health_reason"], s["degraded_since"]) == (None, None)
        assert s["degraded_since"] == iso(T0 + STEP)
        assert s["degraded_since_local"] == "2026-07-15T11:05:00-04:00"
        assert REASON in s["health_reason"] and "prices from previous_plan" in s["health_reason"]
        assert s["suspended"] is False and s["reason"] is None  # the switch is another thing
        # A participant reads the same (GET /v1/market is any client's).
        p = m.login(m.register(bus=2))
        assert m.client.get("/v1/market", headers=p).json()["health"] == "degraded"
        # The next run priced by the market's own method ends it.
        m.clock.advance(STEP)
        assert m.clear()["price_source"] == "centralized"
        assert _health(_market(m)) == ("ok", 0, None, None)
        assert _gauges(m.client.get("/metrics").text) == (0, 0)


def test_the_threshold_is_the_setting(tmp_path: Path) -> None:
    with market_client(tmp_path, degraded_after_fallbacks=1, **FAST) as m:
        m.clear()
        _infeasible(m, T0 + STEP)
        m.clock.advance(STEP)
        assert m.clear()["price_source"] == "previous_plan"
        s = _market(m)
        assert (s["health"], s["fallbacks_in_a_row"]) == ("degraded", 1)
        assert "1 runs in a row" in s["health_reason"]
        assert _gauges(m.client.get("/metrics").text) == (1, 1)


def test_the_documents_describe_the_health(tmp_path: Path) -> None:
    with market_client(tmp_path, **FAST) as m:
        spec = m.app.openapi()
        out = spec["components"]["schemas"]["MarketOut"]
        for name in ("health", "health_reason", "fallbacks_in_a_row", "degraded_since",
                     "degraded_since_local"):
            assert out["properties"][name].get("description"), name
            assert name in out["required"], name
        assert out["properties"]["health"]["enum"] == ["ok", "degraded"]
        assert out["examples"][0]["health"] == "degraded"
        stream = spec["paths"]["/v1/stream"]["get"]
        assert "`market`" in stream["description"]
        example = stream["responses"]["200"]["content"]["text/event-stream"]["example"]
        assert "event: market" in example and "\"health\"" in example
        metrics = spec["paths"]["/metrics"]["get"]
        assert "dempc_market_degraded" in metrics["description"]


class Listener:
    """One SSE connection read in a thread: its events as (id, event, data), the id being
    the one the event itself carries (None for none)."""

    def __init__(self, base: str, headers: dict[str, str]) -> None:
        self.events: list[tuple[str | None, str, Any]] = []
        self.status: int | None = None
        threading.Thread(target=self._read, args=(base, headers), daemon=True).start()
        deadline = time.monotonic() + 10
        while self.status is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert self.status == 200

    def _read(self, base: str, headers: dict[str, str]) -> None:
        eid, event, data = None, "message", []
        with httpx.stream("GET", base + "/v1/stream", headers=headers, timeout=60) as r:
            self.status = r.status_code
            for line in r.iter_lines():
                if line == "":
                    if data:
                        self.events.append((eid, event, json.loads("\n".join(data))))
                    eid, event, data = None, "message", []
                elif line.startswith("id:"):
                    eid = line[3:].strip()
                elif line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].strip())

    def wait_for_run(self, run_id: int, timeout_s: float = 60.0) -> list[tuple[Any, ...]]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(k == "run" and d["run_id"] == run_id for _, k, d in self.events):
                return list(self.events)
            time.sleep(0.05)
        raise AssertionError(f"no run event for {run_id}: {self.events}")


def test_the_operators_stream_announces_degraded_and_healthy_again(tmp_path: Path) -> None:
    with live_market(tmp_path, **FAST) as (base, m):
        part = m.login(m.register(bus=3))
        operator, participant = Listener(base, m.operator()), Listener(base, part)
        runs = [m.clear()]
        operator.wait_for_run(runs[0]["id"])
        for k in range(1, 4):
            _infeasible(m, T0 + k * STEP)
        for _ in range(3):  # each run's events seen before the next run is cleared
            m.clock.advance(STEP)
            runs.append(m.clear())
            operator.wait_for_run(runs[-1]["id"])
        # Opened on a degraded market: the stream begins by saying so.
        late = Listener(base, m.operator())
        deadline = time.monotonic() + 10
        while not late.events and time.monotonic() < deadline:
            time.sleep(0.05)
        [(eid, kind, first)] = late.events
        assert (eid, kind, first["health"], first["fallbacks_in_a_row"]) == (
            None, "market", "degraded", 3)
        m.clock.advance(STEP)
        runs.append(m.clear())
        assert runs[-1]["price_source"] == "centralized"
        seen = operator.wait_for_run(runs[-1]["id"])
        late.wait_for_run(runs[-1]["id"])

        ids = [r["id"] for r in runs]
        assert [(k, d.get("run_id"), d["health"]) for _, k, d in seen] == [
            ("run", ids[0], "ok"), ("run", ids[1], "ok"), ("run", ids[2], "ok"),
            ("market", None, "degraded"), ("run", ids[3], "degraded"),
            ("market", None, "ok"), ("run", ids[4], "ok")]
        (mid, _, down), (_, _, up) = seen[3], seen[5]
        assert mid is None  # a market event has no id of its own; the run after it has
        assert down["fallbacks_in_a_row"] == 3 and down["since"] == iso(T0 + STEP)
        assert down["since_local"] == "2026-07-15T11:05:00-04:00"
        assert REASON in down["reason"] and "prices from previous_plan" in down["reason"]
        assert up == {"health": "ok", "reason": None, "fallbacks_in_a_row": 0, "since": None,
                      "since_local": None}
        assert seen[4][2]["health_reason"] == down["reason"]
        assert seen[1][2]["health_reason"] is None and seen[1][2]["fallback"] is True
        assert [(k, d["health"]) for _, k, d in late.events] == [
            ("market", "degraded"), ("market", "ok"), ("run", "ok")]
        # The participant's stream is as it was: prices and dispatch, no health.
        deadline = time.monotonic() + 30
        while len(participant.events) < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [k for _, k, _ in participant.events] == ["prices", "dispatch"] * 5
        assert not any("health" in d for _, _, d in participant.events)


def test_the_dashboard_has_a_banner_for_a_degraded_market(tmp_path: Path) -> None:
    """The page has the (hidden) banner; its script fills it from GET /v1/market and the
    stream's ``market`` and ``run`` events (tests/system/test_browser.py sees it shown)."""
    with market_client(tmp_path, **FAST) as m:
        m.client.cookies.clear()
        form = m.client.get("/login")
        csrf = form.cookies["dempc_login_csrf"]
        r = m.client.post("/login", data={
            "client_id": OPERATOR_ID, "client_secret": OPERATOR_SECRET, "csrf_token": csrf},
            headers={"Cookie": f"dempc_login_csrf={csrf}"}, follow_redirects=False)
        assert (r.status_code, r.headers["location"]) == (303, "/dashboard"), r.text
        session = {"Cookie": f"dempc_session={r.cookies['dempc_session']}"}
        m.client.cookies.clear()
        page = m.client.get("/dashboard", headers=session, follow_redirects=False)
        assert page.status_code == 200, page.text
        banner = re.search(r'<div id="market-degraded"[^>]*>', page.text)
        assert banner and " hidden" in banner.group(0) and 'role="alert"' in banner.group(0)
        assert 'id="market-degraded-reason"' in page.text
        js = m.client.get("/static/dashboard.js").text
        assert '"/v1/market"' in js and "market:" in js and "health_reason" in js
