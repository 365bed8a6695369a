"""Load: a real ``dempc serve`` (uvicorn, its thread pool, the solver thread, the database
of the ``database_url`` fixture) takes 50 participants' bids at once while runs solve.

50 participants at lebanon13's seven load buses (7 or 8 at each); runs are requested (the
default method, ALADIN, its solver compiled for the 50 at the first run) and right away 50
clients, one thread and connection each, post 20 bids each, one per request: 14 intervals
an hour ahead and 6 replacements of earlier ones, in a shuffled order. No answer may be a
5xx or mention a locked database; every bid answered 201 must be stored, and the active
bids must be exactly each participant's last for each interval. The latency of
POST /v1/bids is printed (``-s``) and recorded (``record_property``): p50 and p99.
"""

from __future__ import annotations

import json
import os
import random
import ssl
import statistics
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
from market_api import (
    LOAD_BUSES,
    OPERATOR_ID,
    OPERATOR_SECRET,
    STEP,
    bid,
    start_serve,
    stop_serve,
)

from app.clock import iso

N_PARTICIPANTS, N_INTERVALS, N_REPLACEMENTS = 50, 14, 6
N_RUNS = 3  # the first compiles the solver for the 50 participants; each ALADIN solve ~2 s


@dataclass
class Client:
    participant: dict[str, Any]
    headers: dict[str, str]
    plan: list[int]  # interval index of each request, in order
    results: list[tuple[int, float, str]] = field(default_factory=list)  # status, s, body


def _token(c: httpx.Client, client_id: str, secret: str) -> dict[str, str]:
    r = c.post("/v1/auth/token", data={"grant_type": "client_credentials",
                                       "client_id": client_id, "client_secret": secret})
    assert r.status_code == 200, r.text
    return {"Authorization": "Bearer " + r.json()["access_token"]}


def _percentile(values: list[float], q: float) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[q - 1]


def _all_bids(c: httpx.Client, op: dict[str, str]) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = []
    cursor = None
    while True:
        params: dict[str, Any] = {"limit": 1000} | ({"cursor": cursor} if cursor else {})
        r = c.get("/v1/bids", params=params, headers=op)
        assert r.status_code == 200, r.text
        items += r.json()["items"]
        cursor = r.json()["next_cursor"]
        if cursor is None:
            return items


def test_50_clients_bid_at_once_while_runs_solve(database_url, record_property):
    env = os.environ | {"DATABASE_URL": database_url,
                        "DEMPC_OPERATOR_CLIENT_ID": OPERATOR_ID,
                        "DEMPC_OPERATOR_CLIENT_SECRET": OPERATOR_SECRET,
                        "DEMPC_RATE_LIMIT_PER_MINUTE": "100000"}
    env.pop("DEMPC_METHOD", None)  # the default: ALADIN
    proc, base, log_lines = start_serve(env, "--no-scheduler")  # the runs: the test's
    try:
        with httpx.Client(base_url=base, timeout=60) as c:
            op = _token(c, OPERATOR_ID, OPERATOR_SECRET)
            rng = random.Random(20260715)
            clients = []
            for k in range(N_PARTICIPANTS):
                bus = LOAD_BUSES[k % len(LOAD_BUSES)]
                r = c.post("/v1/participants", json={"name": f"load {k}", "bus": bus},
                           headers=op)
                assert r.status_code == 201, r.text
                p = r.json()
                plan = list(range(N_INTERVALS)) + rng.sample(range(N_INTERVALS),
                                                             N_REPLACEMENTS)
                rng.shuffle(plan)
                clients.append(Client(p, _token(c, p["client_id"], p["client_secret"]), plan))
            # An hour ahead: no run closes these gates during the test.
            now = datetime.now(UTC)
            first = now.replace(minute=now.minute - now.minute % 5, second=0,
                                microsecond=0) + timedelta(hours=1)

            barrier = threading.Barrier(N_PARTICIPANTS + 1)
            tls = ssl.create_default_context()  # one for all: each costs ~0.1 s of CPU

            def work(cl: Client, seed: int) -> None:
                with httpx.Client(base_url=base, timeout=120, verify=tls) as own:
                    barrier.wait()
                    for n, j in enumerate(cl.plan):
                        body = bid(first + j * STEP, a=40.0 + seed, b=30.0 + n,
                                   p_flex_mw=0.01 * (1 + n % 5))
                        t0 = time.perf_counter()
                        r = own.post("/v1/bids", json=body, headers=cl.headers)
                        cl.results.append((r.status_code, time.perf_counter() - t0, r.text))

            threads = [threading.Thread(target=work, args=(cl, k), daemon=True)
                       for k, cl in enumerate(clients)]
            for t in threads:
                t.start()
            # The runs: queued on the solver thread, the first one solving as the bids come.
            runs = []
            for k in range(N_RUNS):
                body = None if not runs else {"interval_start": iso(
                    datetime.fromisoformat(runs[0]["interval_start"]) + k * STEP)}
                r = c.post("/v1/runs", json=body, headers=op)
                assert r.status_code == 202, r.text
                runs.append(r.json())
            burst_start = datetime.now(UTC)
            barrier.wait()
            for t in threads:
                t.join(timeout=600)
            burst_end = datetime.now(UTC)
            assert not any(t.is_alive() for t in threads)

            done = []
            for run in runs:
                deadline = time.monotonic() + 300
                while time.monotonic() < deadline:
                    got = c.get(f"/v1/runs/{run['id']}", headers=op).json()
                    if got["status"] in ("succeeded", "failed"):
                        break
                    time.sleep(0.1)
                done.append(got)
            stored = _all_bids(c, op)
    finally:
        stop_serve(proc)

    results = [res for cl in clients for res in cl.results]
    assert len(results) == N_PARTICIPANTS * (N_INTERVALS + N_REPLACEMENTS)
    statuses = sorted({s for s, _, _ in results})
    assert all(s < 500 for s, _, _ in results), [r for r in results if r[0] >= 500][:3]
    assert not [b for _, _, b in results if "locked" in b.lower()]
    assert not [x for x in log_lines if "database is locked" in x], log_lines[-5:]
    assert statuses == [201], [r for r in results if r[0] != 201][:3]
    # The runs solved while the bids came in (the first started before the last bid).
    assert [r["status"] for r in done] == ["succeeded"] * N_RUNS, [
        (r["status"], r["failure_reason"]) for r in done]
    started = min(datetime.fromisoformat(r["started_at"]) for r in done)
    finished = max(datetime.fromisoformat(r["finished_at"]) for r in done)
    assert started < burst_end and finished > burst_start, (started, finished, burst_start,
                                                            burst_end)

    # Every accepted bid is stored; the active ones are each participant's last per interval.
    by_id = {b["id"]: b for b in stored}
    accepted = [json.loads(body)["bids"][0] for cl in clients for _, _, body in cl.results]
    assert all(a["id"] in by_id for a in accepted)
    assert len(by_id) == len(accepted)
    active = {b["id"] for b in stored if b["status"] == "active"}
    assert len(active) == N_PARTICIPANTS * N_INTERVALS
    last = {}
    for cl in clients:
        for j, (_, _, body) in zip(cl.plan, cl.results, strict=True):
            last[(cl.participant["id"], j)] = json.loads(body)["bids"][0]["id"]
    assert set(last.values()) == active

    latencies = [s for _, s, _ in results]
    p50, p99 = _percentile(latencies, 50), _percentile(latencies, 99)
    kind = database_url.split(":")[0].split("+")[0]
    print(f"\nPOST /v1/bids on {kind}, {N_PARTICIPANTS} clients x "
          f"{N_INTERVALS + N_REPLACEMENTS} bids while {N_RUNS} runs solved: "
          f"p50 {p50 * 1000:.0f} ms, p99 {p99 * 1000:.0f} ms, max {max(latencies) * 1000:.0f} ms "
          f"({(burst_end - burst_start).total_seconds():.1f} s)")
    record_property("post_bids_p50_ms", round(p50 * 1000, 1))
    record_property("post_bids_p99_ms", round(p99 * 1000, 1))
