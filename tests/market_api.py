"""Helpers for the service's tests: a market app on a set clock and a fresh SQLite file,
driven through HTTP (Starlette's TestClient: httpx against the ASGI app).

    with market_client(tmp_path) as m:            # clock at 2026-07-15 10:53:30 EDT
        op = m.operator()                          # Authorization headers of the operator
        p = m.register(bus=2)                      # participant dict (with client_secret)
        h = m.login(p)                             # its Authorization headers
        r = m.client.post("/v1/bids", json=bid(T0), headers=h)
        run = m.clear()                            # POST /v1/runs and wait until it is done

``start_serve(env)`` runs ``dempc serve`` in a subprocess instead (``stop_serve`` ends it).

``T0`` (15:00 UTC, 11:00 EDT) is the interval the first run clears at the default clock:
its gate closes at 14:59:00 (the lead is 60 s).
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from app.clock import SetClock, iso
from app.main import create_app
from app.settings import Settings

OPERATOR_ID, OPERATOR_SECRET = "operator", "operator-secret-for-tests-0001"
T0 = datetime(2026, 7, 15, 15, 0, tzinfo=UTC)  # 11:00 EDT, on the shipped day
START = T0 - timedelta(seconds=90)  # 14:58:30: the next open gate is T0's
LOAD_BUSES = (2, 3, 6, 9, 10, 11, 12)  # lebanon13's load buses L1..L7
STEP = timedelta(minutes=5)
REPO = Path(__file__).resolve().parent.parent


def bid(t: datetime | None, a: float = 40.0, b: float = 35.0, c: float = 0.0,
        p_flex_mw: float = 0.1) -> dict[str, Any]:
    """A bid body (standing when ``t`` is None)."""
    body: dict[str, Any] = {"a_usd_per_mw2h": a, "b_usd_per_mwh": b, "c_usd_per_h": c,
                            "p_flex_mw": p_flex_mw}
    return body | ({"standing": True} if t is None else {"interval_start": iso(t)})


@dataclass
class MarketClient:
    client: TestClient
    clock: SetClock
    settings: Settings
    app: Any

    def token(self, client_id: str, secret: str) -> str:
        r = self.client.post("/v1/auth/token", data={
            "grant_type": "client_credentials", "client_id": client_id,
            "client_secret": secret})
        assert r.status_code == 200, r.text
        return r.json()["access_token"]

    def operator(self) -> dict[str, str]:
        return {"Authorization": "Bearer " + self.token(OPERATOR_ID, OPERATOR_SECRET)}

    def register(self, bus: int, name: str | None = None) -> dict[str, Any]:
        r = self.client.post("/v1/participants", json={"name": name or f"bus {bus}",
                                                       "bus": bus}, headers=self.operator())
        assert r.status_code == 201, r.text
        return r.json()

    def login(self, participant: dict[str, Any]) -> dict[str, str]:
        return {"Authorization": "Bearer " + self.token(participant["client_id"],
                                                        participant["client_secret"])}

    def wait(self, run_id: int, timeout_s: float = 300.0) -> dict[str, Any]:
        """Poll GET /v1/runs/{id} until the run has succeeded or failed."""
        op = self.operator()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r = self.client.get(f"/v1/runs/{run_id}", headers=op)
            assert r.status_code == 200, r.text
            if r.json()["status"] in ("succeeded", "failed"):
                return r.json()
            time.sleep(0.05)
        raise AssertionError(f"run {run_id} did not finish in {timeout_s} s")

    def clear(self, body: dict[str, Any] | None = None) -> dict[str, Any]:
        """POST /v1/runs (202) and wait for the run."""
        r = self.client.post("/v1/runs", json=body, headers=self.operator())
        assert r.status_code == 202, r.text
        return self.wait(r.json()["id"])


@contextmanager
def market_client(tmp_path: Path, now: datetime = START, **settings: Any
                  ) -> Iterator[MarketClient]:
    """A service on a fresh SQLite database in ``tmp_path`` (or ``database_url``, e.g. the
    ``database_url`` fixture's: SQLite and PostgreSQL) and a set clock."""
    settings.setdefault("database_url", f"sqlite:///{tmp_path / 'market.db'}")
    settings.setdefault("operator_client_id", OPERATOR_ID)
    settings.setdefault("operator_client_secret", OPERATOR_SECRET)
    s = Settings(**settings)
    clock = SetClock(now)
    app = create_app(s, clock)
    try:
        with TestClient(app, raise_server_exceptions=False) as client:
            yield MarketClient(client, clock, s, app)
    finally:
        app.state.market.close()
        app.state.market.factory.kw["bind"].dispose()  # no connection left open


@contextmanager
def live_market(tmp_path: Path, now: datetime = START, **settings: Any
                ) -> Iterator[tuple[str, MarketClient]]:
    """``market_client`` served over real HTTP too (uvicorn in a thread on a free port of
    127.0.0.1), for clients that make their own connections; yields (base URL, client)."""
    import uvicorn

    with market_client(tmp_path, now, **settings) as m:
        config = uvicorn.Config(m.app, host="127.0.0.1", port=0, log_level="warning",
                                lifespan="off")
        server = uvicorn.Server(config)
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        deadline = time.monotonic() + 30
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.02)
        assert server.started, "uvicorn did not start"
        port = server.servers[0].sockets[0].getsockname()[1]
        try:
            yield f"http://127.0.0.1:{port}", m
        finally:
            server.should_exit = True
            thread.join(timeout=30)


def start_serve(env: dict[str, str], *args: str) -> tuple[subprocess.Popen, str, list[str]]:
    """``dempc serve --port 0 [args]`` (the OS picks a free port, so no other server can be
    hit); returns the process, its base URL (from uvicorn's start-up line) and its log
    lines. ``stop_serve(proc)`` ends it."""
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", "0", *args],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    found: list[str] = []

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            m = re.search(r"Uvicorn running on (http://[0-9.]+:[0-9]+)", line)
            if m:
                found.append(m.group(1))

    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + 120
    while not found and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    if not found:
        stop_serve(proc)
    assert found, "".join(lines)[-3000:]
    return proc, found[0], lines


def stop_serve(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=30)
