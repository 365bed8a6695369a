"""``GET /v1/stream`` (server-sent events over a real HTTP connection, with reconnection by
``Last-Event-ID``) and ``GET /metrics`` (parsed with the Prometheus client's own parser),
on a live market whose runs are cleared by the operator and by the scheduler."""

from __future__ import annotations

import json
import threading
import time
from datetime import timedelta
from typing import Any

import httpx
import pytest
from market_api import STEP, T0, bid, live_market
from prometheus_client.parser import text_string_to_metric_families

from app.clock import iso
from app.scheduler import Scheduler


class Listener:
    """One SSE connection read in a thread: its events as (id, event, data) tuples, the
    id being the last one set (as a browser's EventSource keeps it)."""

    def __init__(self, base: str, headers: dict[str, str], last_id: str | None = None) -> None:
        self.events: list[tuple[str | None, str, Any]] = []
        self.status: int | None = None
        self._stop = threading.Event()
        h = headers | ({"Last-Event-ID": last_id} if last_id else {})
        self._thread = threading.Thread(target=self._read, args=(base, h), daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 10
        while self.status is None and time.monotonic() < deadline:
            time.sleep(0.02)

    def _read(self, base: str, headers: dict[str, str]) -> None:
        last: str | None = None
        event, data = "message", []
        with httpx.stream("GET", base + "/v1/stream", headers=headers, timeout=60) as r:
            self.status = r.status_code
            self.content_type = r.headers.get("content-type", "")
            for line in r.iter_lines():
                if self._stop.is_set():
                    return
                if line == "":
                    if data:
                        self.events.append((last, event, json.loads("\n".join(data))))
                    event, data = "message", []
                elif line.startswith("id:"):
                    last = line[3:].strip()
                elif line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].strip())

    def wait(self, n: int, timeout_s: float = 60.0) -> list[tuple[str | None, str, Any]]:
        deadline = time.monotonic() + timeout_s
        while len(self.events) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(self.events) >= n, self.events
        return list(self.events)

    def close(self) -> None:
        self._stop.set()


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_the_stream_announces_runs_and_resumes_after_a_dropped_connection(tmp_path):
    with live_market(tmp_path, method="centralized") as (base, m):
        a = m.register(bus=3)
        ha, op = m.login(a), m.operator()
        assert m.client.post("/v1/bids", json=bid(None), headers=ha).status_code == 201
        bad = httpx.get(base + "/v1/stream", headers={"Authorization": "Bearer nope"})
        assert bad.status_code == 401
        assert bad.headers["content-type"].startswith("application/problem+json")
        long_id = httpx.get(base + "/v1/stream", headers=ha | {"Last-Event-ID": "1" * 21})
        assert long_id.status_code == 422
        assert long_id.json()["errors"][0]["header"].lower() == "last-event-id"

        operator, participant = Listener(base, op), Listener(base, ha)
        assert operator.status == participant.status == 200
        assert operator.content_type.startswith("text/event-stream")
        first = m.clear()
        [(rid, kind, data)] = operator.wait(1)
        assert kind == "run" and data["run_id"] == first["id"]
        assert (data["status"], data["price_source"], data["interval_start"]) == (
            "succeeded", "centralized", iso(T0))
        (pid, pkind, prices), (did, dkind, dispatch) = participant.wait(2)
        assert (pkind, dkind) == ("prices", "dispatch") and did == rid and pid is None
        published = m.client.get("/v1/prices", headers=ha, params={
            "run_id": first["id"], "bus": 3}).json()["items"]
        assert [(p["interval_start"], p["binding"], p["lmp_usd_per_mwh"])
                for p in published] == [(p["interval_start"], p["binding"],
                                         p["lmp_usd_per_mwh"]) for p in prices["prices"]]
        vg = m.client.get("/v1/dispatch", headers=ha, params={"run_id": first["id"]}
                          ).json()["items"]
        assert [v["virtual_generation"][0]["p_mw"] for v in vg] == [
            x["virtual_generation_mw"] for x in dispatch["intervals"]]
        assert [x["binding"] for x in dispatch["intervals"]] == [True] + [False] * 4

        # The participant's connection drops; two intervals clear meanwhile (one by the
        # operator, then the scheduler records the one it missed and clears the next).
        participant.close()
        m.clock.set(T0 + STEP - timedelta(seconds=90))
        second = m.clear()
        m.clock.set(T0 + 3 * STEP - timedelta(seconds=60))
        sched = Scheduler(m.app.state.market)
        sched.started = m.clock.now() - STEP
        started = sched.tick()
        for f in sched.futures.values():
            f.result(timeout=300)
        runs = m.client.get("/v1/runs", headers=op, params={"limit": 10}).json()["items"]
        by_t = {r["interval_start"]: r for r in runs}
        assert by_t[iso(T0 + 2 * STEP)]["status"] == "missed"
        assert by_t[iso(T0 + 3 * STEP)]["id"] in started

        # It resumes from the last id it saw: the two new runs' results, nothing again.
        again = Listener(base, ha, last_id=did)
        got = again.wait(4)
        assert [(k, d["run_id"]) for _, k, d in got] == [
            ("prices", second["id"]), ("dispatch", second["id"]),
            ("prices", by_t[iso(T0 + 3 * STEP)]["id"]),
            ("dispatch", by_t[iso(T0 + 3 * STEP)]["id"])]
        time.sleep(1.0)
        assert len(again.events) == 4
        # The operator, connected throughout, saw every run, the missed one included.
        seen = operator.wait(4)
        assert [(d["run_id"], d["status"]) for _, _, d in seen] == [
            (first["id"], "succeeded"), (second["id"], "succeeded"),
            (by_t[iso(T0 + 2 * STEP)]["id"], "missed"),
            (by_t[iso(T0 + 3 * STEP)]["id"], "succeeded")]
        assert [int(i) for i, _, _ in seen] == sorted(int(i) for i, _, _ in seen)
        operator.close()
        again.close()


@pytest.mark.parametrize("method", ["aladin"])
def test_metrics_count_runs_bids_and_requests(tmp_path, method):
    with live_market(tmp_path, method=method) as (base, m):
        a, b = m.register(bus=3), m.register(bus=6)
        ha, hb = m.login(a), m.login(b)
        assert m.client.post("/v1/bids", json={"bids": [bid(T0), bid(T0 + STEP)]},
                             headers=ha).status_code == 201
        assert m.client.post("/v1/bids", json=bid(T0), headers=hb).status_code == 201
        assert m.client.post("/v1/bids", json=bid(T0) | {"p_flex_mw": -1},
                             headers=hb).status_code == 422
        run = m.clear()
        assert run["status"] == "succeeded"
        late = m.client.post("/v1/bids", json=bid(T0), headers=hb)  # its gate has closed
        assert late.status_code == 409
        m.client.get("/v1/prices", headers=ha)

        r = httpx.get(base + "/metrics")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
        s = _samples(r.text)
        assert s[("dempc_runs_total", (("price_source", "aladin"),
                                       ("status", "succeeded")))] == 1
        assert s[("dempc_aladin_iterations_count", ())] == 1
        assert s[("dempc_aladin_iterations_sum", ())] == run["iterations"]
        assert s[("dempc_consensus_violation", ())] == pytest.approx(
            run["consensus_violation"], rel=1e-12)
        assert s[("dempc_run_duration_seconds_count", ())] == 1
        assert 0 < s[("dempc_run_duration_seconds_sum", ())] < 300
        assert s[("dempc_bids_accepted_total", ())] == 3
        reasons = {dict(k[1])["reason"]: v for k, v in s.items()
                   if k[0] == "dempc_bids_refused_total"}
        assert reasons == {"invalid-request": 1, "gate-closed": 1}, reasons
        assert s[("dempc_last_cleared_interval_timestamp_seconds", ())] == T0.timestamp()
        routes = {dict(k[1])["route"] for k in s if k[0] ==
                  "dempc_http_request_duration_seconds_count"}
        assert {"/v1/bids", "/v1/prices", "/v1/runs", "/v1/runs/{run_id}"} <= routes

        # Missed intervals, recorded by the scheduler.
        m.clock.set(T0 + 3 * STEP - timedelta(seconds=60))
        sched = Scheduler(m.app.state.market)
        sched.tick()
        for f in sched.futures.values():
            f.result(timeout=300)
        time.sleep(0.2)  # the run's done-callback counts it
        s = _samples(httpx.get(base + "/metrics").text)
        assert s[("dempc_missed_intervals_total", (("status", "missed"),))] == 2
        assert s[("dempc_runs_total", (("price_source", "aladin"),
                                       ("status", "succeeded")))] == 2


def test_a_batterys_stream_sends_its_own_dispatch_with_its_state_of_charge(tmp_path):
    """A battery's dispatch event carries its kind and, per interval, its charge,
    discharge and state of charge, as GET /v1/dispatch gives them."""
    with live_market(tmp_path, method="centralized") as (base, m):
        load = m.register(bus=3)
        r = m.client.post("/v1/participants", headers=m.operator(), json={
            "name": "battery", "bus": 9, "kind": "storage", "energy_mwh": 0.5,
            "charge_mw": 0.25, "discharge_mw": 0.25, "charge_efficiency": 0.95,
            "discharge_efficiency": 0.95})
        assert r.status_code == 201, r.text
        bat = r.json()
        hb = m.login(bat)
        assert m.client.post("/v1/bids", json=bid(None), headers=m.login(load)).status_code == 201
        assert m.client.post("/v1/bids", json={"standing": True, "b_usd_per_mwh": 1.0},
                             headers=hb).status_code == 201
        listener = Listener(base, hb)
        assert listener.status == 200
        run = m.clear()
        (_, pkind, prices), (_, dkind, dispatch) = listener.wait(2)
        listener.close()
        assert (pkind, dkind) == ("prices", "dispatch") and prices["bus"] == 9
        assert dispatch["kind"] == "storage" and dispatch["participant_id"] == bat["id"]
        rows = [x["participants"][0] for x in m.client.get(
            "/v1/dispatch", headers=hb, params={"run_id": run["id"]}).json()["items"]]
        assert [(x["charge_mw"], x["discharge_mw"], x["soc_mwh"]) for x in rows] == [
            (x["charge_mw"], x["discharge_mw"], x["soc_mwh"]) for x in dispatch["intervals"]]
        assert "virtual_generation_mw" not in dispatch["intervals"][0]
