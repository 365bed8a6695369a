"""The market clock across processes: ``dempc serve --replay`` subprocesses on one database.

1. Two processes on the same database for about a minute of wall time (12 intervals at
   speed 60): every interval from 11:00 EDT on gets exactly one run, started by one of them.
2. One process killed with SIGKILL while a run is in flight, with participants bidding from
   several threads, then started again on the same database: every acknowledged bid is still
   there, the interrupted run is abandoned, the intervals whose gate passed while it was down
   are missed, nothing runs twice, and the restarted process goes on clearing.

Both run on SQLite and on PostgreSQL (``database_url``; PostgreSQL when
``DEMPC_TEST_POSTGRES_URL`` is set).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from datetime import UTC, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import httpx
import pytest
from market_api import LOAD_BUSES, OPERATOR_ID, OPERATOR_SECRET, REPO, STEP, T0, bid
from sqlalchemy import create_engine, select
from sqlalchemy.pool import NullPool

from app.auth import ensure_operator
from app.clock import iso
from app.db import make_engine, session_factory, transaction, upgrade
from app.models import Run

DAY, START, SPEED = "2026-07-15", "11:00", 60.0
EDT = ZoneInfo("America/New_York")
GATE_RE = re.compile(r"run (\d+) for (\S+) started at its gate")
CLEARING_RE = re.compile(r"run (\d+): clearing (\S+) with")
# A clean stop on SIGTERM: uvicorn shuts down, then ends by the signal it got (-15).
STOPPED = (0, -signal.SIGTERM)


def _env(database_url: str) -> dict[str, str]:
    return os.environ | {"DATABASE_URL": database_url,
                         "DEMPC_OPERATOR_CLIENT_ID": OPERATOR_ID,
                         "DEMPC_OPERATOR_CLIENT_SECRET": OPERATOR_SECRET,
                         "DEMPC_RATE_LIMIT_PER_MINUTE": "100000",
                         "DEMPC_METHOD": "centralized"}


class Serve:
    """``dempc serve --replay DAY --start HH:MM --speed 60 --port 0`` in a subprocess; its
    stderr (one JSON object per line) is read by a thread, which also calls ``on_line``."""

    def __init__(self, env: dict[str, str], start: str = START, on_line: Any = None) -> None:
        self.on_line = on_line
        self.lines: list[str] = []
        self.url: str | None = None
        self._up = threading.Event()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--replay", DAY, "--start", start,
             "--speed", f"{SPEED:g}", "--port", "0"],
            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)
            m = re.search(r"Uvicorn running on (http://[0-9.]+:[0-9]+)", line)
            if m:
                self.url = m.group(1)
                self._up.set()
            if self.on_line is not None:
                self.on_line(self, line)
        self._up.set()  # the process has ended: stop waiting for it

    def wait_up(self, timeout_s: float = 120) -> str:
        self._up.wait(timeout_s)
        assert self.url is not None, "".join(self.lines)[-3000:]
        return self.url

    def entries(self) -> list[dict[str, Any]]:
        return [json.loads(x) for x in list(self.lines) if x.startswith("{")]

    def gate_runs(self) -> dict[int, str]:
        """run id -> interval of the runs this process started at their gate (its log)."""
        out = {}
        for e in self.entries():
            m = GATE_RE.fullmatch(e["message"])
            if m:
                out[int(m.group(1))] = m.group(2)
        return out

    def errors(self) -> list[str]:
        """Error log lines, and anything on stderr that is not a JSON log line."""
        bad = [x for x in self.lines if not x.startswith("{")]
        return bad + [x for x in self.lines if x.startswith("{")
                      and json.loads(x)["level"] in ("error", "critical")]

    def stop(self) -> bool:
        """SIGTERM (uvicorn shuts down: the scheduler stops, a run in flight finishes), then
        wait; whether it stopped cleanly (uvicorn's last line, and the return code)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(timeout=30)
        self._reader.join(timeout=10)
        return rc in STOPPED and any("Finished server process" in x for x in self.lines[-5:])

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)
        self._reader.join(timeout=10)


def _runs(database_url: str) -> list[dict[str, Any]]:
    """Every row of the runs table, by interval."""
    engine = create_engine(database_url, poolclass=NullPool)
    try:
        with engine.connect() as conn:
            rows = conn.execute(select(Run.id, Run.interval_start, Run.status,
                                       Run.requested_by, Run.failure_reason, Run.created_at,
                                       Run.finished_at).order_by(Run.interval_start, Run.id))
            return [dict(r._mapping) for r in rows]
    finally:
        engine.dispose()


def _utc(t: datetime) -> datetime:
    """A time read back from the database (SQLite may return it naive, in UTC)."""
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


def _clock_now(c: httpx.Client) -> tuple[datetime, float]:
    """The process's clock, and the wall time (monotonic) in the middle of the request."""
    t0 = time.monotonic()
    now = datetime.fromisoformat(c.get("/v1/clock").json()["now"])
    return now, (t0 + time.monotonic()) / 2


def _check_consecutive(runs: list[dict[str, Any]], first: datetime, note: str = "") -> None:
    """One row per interval, from ``first`` on, with no gap."""
    starts = [_utc(r["interval_start"]) for r in runs]
    dup = [iso(t) for t, n in Counter(starts).items() if n > 1]
    assert not dup, f"intervals with more than one run: {dup}"
    assert starts[0] == first, f"the first run is for {iso(starts[0])}, not {iso(first)} {note}"
    gaps = [iso(a) for a, b in zip(starts, starts[1:], strict=False) if b - a != STEP]
    assert not gaps, f"intervals missing after {gaps}"


# ---------------------------------------------------------------------------- exactly once


# Slow: two replay-clock services for 12 intervals of wall time, 64 s on each database
# (the README's test command must stay under 20 minutes on 2 cores); `pytest -m slow`.
@pytest.mark.slow
def test_two_processes_start_every_interval_exactly_once(database_url, record_property):
    env = _env(database_url)
    # A market database that exists (migrated, with its operator), as when replicas start
    # after `dempc db upgrade` and a first start. Two processes that start together on an
    # empty one race to create the tables (Alembic's upgrade is not serialized) and then the
    # operator (ensure_operator: select, then insert), and one of them dies at start-up with
    # a duplicate column / unique violation; here the race under test is the run rows'.
    upgrade(database_url)
    engine = make_engine(database_url)
    with transaction(session_factory(engine)) as db:
        ensure_operator(db, OPERATOR_ID, OPERATOR_SECRET, datetime.now(UTC))
    engine.dispose()
    # Both replay clocks start when their process starts (at 10:55), so start both now.
    a, b = Serve(env), Serve(env)
    procs = (a, b)
    try:
        urls = [p.wait_up() for p in procs]
        clients = [httpx.Client(base_url=u, timeout=30) for u in urls]
        try:
            (na, wa), (nb, wb) = (_clock_now(c) for c in clients)
            # > 0: a's clock leads b's by this many wall seconds.
            lead_s = (na - nb).total_seconds() / SPEED - (wa - wb)
            # How far the clocks had gone when the API came up (the first gate is 10:59).
            up = [iso(_clock_now(c)[0]) for c in clients]
            # 12 intervals, 11:00 .. 11:55: the last gate is 11:54; stop 30 s (0.5 s of
            # wall time) after it on the later clock, so that both have passed it.
            last = T0 + 11 * STEP
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                if min(_clock_now(c)[0] for c in clients) >= last - timedelta(seconds=30):
                    break
                time.sleep(0.2)
        finally:
            for c in clients:
                c.close()
    finally:
        for p in procs:  # both at once (SIGTERM), then wait for each
            if p.proc.poll() is None:
                p.proc.send_signal(signal.SIGTERM)
        clean = [p.stop() for p in procs]
    assert all(clean), [p.lines[-5:] for p in procs]
    for p in procs:
        assert not p.errors(), "".join(p.errors())[-3000:]

    runs = _runs(database_url)
    _check_consecutive(runs, T0, f"clocks when the APIs came up: {up}")
    assert _utc(runs[-1]["interval_start"]) >= last, [iso(_utc(r["interval_start"]))
                                                      for r in runs]
    assert {r["requested_by"] for r in runs} == {"scheduler"}
    # Every run succeeded. Only 11:00 may be missed: a process whose scheduler makes its first
    # pass after 11:00 by its clock (a start-up slower than the 4 s of wall time its clock
    # gives it before the first gate) records 11:00 as missed instead of clearing it.
    status = {iso(_utc(r["interval_start"])): r["status"] for r in runs}
    assert all(s == "succeeded" for s in list(status.values())[1:]), status
    assert status[iso(T0)] in ("succeeded", "missed"), status

    # Which process started which run: each queued run is in exactly one process's log.
    took = [p.gate_runs() for p in procs]
    assert not set(took[0]) & set(took[1]), took
    started = {r["id"]: iso(_utc(r["interval_start"])) for r in runs if r["status"] != "missed"}
    assert took[0] | took[1] == started, (took, started)
    counts = [len(t) for t in took]
    print(f"\nexactly once ({database_url.split(':')[0]}): {len(runs)} runs, process a "
          f"started {counts[0]}, b {counts[1]}; a's clock leads b's by {lead_s * 1000:.0f} ms")
    record_property("runs", len(runs))
    record_property("runs_by_process", counts)
    record_property("clock_lead_ms", round(lead_s * 1000, 1))
    # Both take runs only if their clocks are within a few milliseconds: each replay clock
    # starts at 10:55 when its process starts, so the one that started first reaches every
    # gate first (by the same lead each time), creates the run row, and the other then finds
    # the interval taken (it starts from the latest run row). So one may take all; if so, it
    # is the one whose clock leads (beyond the scheduler's ~1 ms timing).
    if 0 in counts:
        winner = 0 if counts[0] else 1
        if abs(lead_s) > 0.05:
            assert (lead_s > 0) == (winner == 0), (counts, lead_s)


# ---------------------------------------------------------------------------- kill -9

RESTART_GAP = 2  # intervals whose gate passes while the process is down


class Bidders:
    """A thread per participant, posting single bids and small batches for the next open
    intervals until stopped; keeps every bid that was acknowledged (2xx)."""

    def __init__(self, url: str, participants: list[tuple[dict[str, Any], dict[str, str]]]
                 ) -> None:
        self.url, self.participants = url, participants
        self.stop = threading.Event()
        self.acked: dict[int, dict[str, Any]] = {}
        self.statuses: Counter[int] = Counter()
        self.unexpected: list[tuple[int, str]] = []
        self.no_answer = 0
        self._lock = threading.Lock()
        self.threads = [threading.Thread(target=self._run, args=(k, p, h), daemon=True)
                        for k, (p, h) in enumerate(participants)]

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def join(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=30)

    def _run(self, k: int, p: dict[str, Any], headers: dict[str, str]) -> None:
        n = 0
        with httpx.Client(base_url=self.url, timeout=10) as c:
            while not self.stop.is_set():
                n += 1
                a, b_, flex = 30.0 + n % 17, 25.0 + k + n % 5, 0.05 + 0.01 * (n % 20)
                try:
                    t = datetime.fromisoformat(c.get("/v1/clock").json()["next_open_interval"])
                    if n % 3 == 0:  # a batch: the next three intervals
                        body: dict[str, Any] = {"bids": [bid(t + i * STEP, a, b_ + i, 0.0, flex)
                                                         for i in range(3)]}
                    elif n % 7 == 0:  # a batch with a standing bid
                        body = {"bids": [bid(None, a, b_, 0.5, flex), bid(t, a, b_, 0.0, flex)]}
                    else:
                        body = bid(t, a, b_, 0.0, flex)
                    r = c.post("/v1/bids", json=body, headers=headers)
                except httpx.HTTPError:  # the process was killed: no answer, nothing acked
                    with self._lock:
                        self.no_answer += 1
                    self.stop.wait(0.05)
                    continue
                with self._lock:
                    self.statuses[r.status_code] += 1
                    if 200 <= r.status_code < 300:
                        for x in r.json()["bids"]:
                            self.acked[x["id"]] = x
                    elif r.status_code != 409:  # 409: the gate closed meanwhile
                        self.unexpected.append((r.status_code, r.text[:300]))
                self.stop.wait(0.01)


def _login(c: httpx.Client, client_id: str, secret: str) -> dict[str, str]:
    r = c.post("/v1/auth/token", data={"grant_type": "client_credentials",
                                       "client_id": client_id, "client_secret": secret})
    assert r.status_code == 200, r.text
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


def _all_bids(c: httpx.Client, op: dict[str, str], participant_id: int
              ) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    cursor = None
    while True:
        params: dict[str, Any] = {"participant_id": participant_id, "limit": 25}
        if cursor:
            params["cursor"] = cursor
        r = c.get("/v1/bids", params=params, headers=op)
        assert r.status_code == 200, r.text
        page = r.json()
        out |= {x["id"]: x for x in page["items"]}
        cursor = page["next_cursor"]
        if not cursor:
            return out


BID_FIELDS = ("participant_id", "interval_start", "standing", "a_usd_per_mw2h",
              "b_usd_per_mwh", "c_usd_per_h", "p_flex_mw", "created_at")


def test_kill9_keeps_acknowledged_bids_and_abandons_the_interrupted_run(
        database_url, record_property):
    env = _env(database_url)
    # The kill: at the first scheduler run that starts once the bidders have had 100 bids
    # acknowledged (usually 11:05's), as soon as it is solving (its "clearing" line: the run
    # row says running).
    armed = threading.Event()
    target: dict[str, Any] = {}
    solving = threading.Event()

    def on_line(serve: Serve, line: str) -> None:
        if not line.startswith("{"):
            return
        msg = json.loads(line)["message"]
        m = GATE_RE.fullmatch(msg)
        if m and armed.is_set() and "run_id" not in target:
            target["run_id"], target["interval"] = int(m.group(1)), m.group(2)
            target["gate_seen"] = time.monotonic()
        m = CLEARING_RE.match(msg)
        if m and int(m.group(1)) == target.get("run_id") and not solving.is_set():
            serve.proc.send_signal(signal.SIGKILL)  # from here: no thread switch in between
            solving.set()

    first = Serve(env, on_line=on_line)
    bidders = None
    try:
        url = first.wait_up()
        with httpx.Client(base_url=url, timeout=30) as c:
            op = _login(c, OPERATOR_ID, OPERATOR_SECRET)
            participants = []
            for bus in LOAD_BUSES:
                r = c.post("/v1/participants", json={"name": f"load at bus {bus}", "bus": bus},
                           headers=op)
                assert r.status_code == 201, r.text
                p = r.json()
                participants.append((p, _login(c, p["client_id"], p["client_secret"])))
        bidders = Bidders(url, participants)
        bidders.start()
        deadline = time.monotonic() + 60
        while len(bidders.acked) < 100 and time.monotonic() < deadline:
            time.sleep(0.05)
        armed.set()
        # The run's "clearing" line comes once its row says running (its inputs are resolved):
        # on_line kills the process there. That can take seconds while the bids pour in (the
        # run's thread shares the interpreter with the requests'); if it has not come 4 s
        # after the gate line (1 s before the next gate), the kill finds the run queued.
        deadline = time.monotonic() + 30
        while "run_id" not in target and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "run_id" in target, "".join(first.lines)[-3000:]
        solving.wait(max(0.0, target["gate_seen"] + 4.0 - time.monotonic()))
        first.kill9()
    finally:
        if bidders is not None:
            bidders.join()
        if first.proc.poll() is None:
            first.kill9()
    assert first.proc.returncode == -signal.SIGKILL
    assert not bidders.unexpected, bidders.unexpected[:5]
    assert not first.errors(), "".join(first.errors())[-3000:]

    # The runs in flight at the kill: the target, and an earlier one if it was still solving
    # (runs start at their gate however long the previous one takes).
    before = _runs(database_url)
    interrupted = {r["id"]: r for r in before if r["status"] in ("queued", "running")}
    assert target["run_id"] in interrupted, (target, before)
    assert set(interrupted) <= set(first.gate_runs()), (interrupted, first.gate_runs())
    k = max(_utc(r["interval_start"]) for r in interrupted.values())
    k0 = min(_utc(r["interval_start"]) for r in interrupted.values())
    was = {i: r["status"] for i, r in interrupted.items()}

    # Start again on the same database. Its replay clock starts again 5 minutes before
    # --start: RESTART_GAP intervals after the interrupted one, so that their gates have passed
    # while the process was down (with --start 11:00 the clock would go back to 10:55,
    # every interval up to k would be in its future but taken, and it would clear k + 5 at its
    # gate; the checks below hold for that too, with no missed interval).
    restart = (k + (RESTART_GAP + 1) * STEP).astimezone(EDT).strftime("%H:%M")
    second = Serve(env, start=restart)
    try:
        url = second.wait_up()
        with httpx.Client(base_url=url, timeout=30) as c:
            op = _login(c, OPERATOR_ID, OPERATOR_SECRET)
            # It goes on clearing: the first interval whose gate comes after the restart is
            # cleared (one run; the first test shows the clock going on for a dozen).
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                new = [r for r in c.get("/v1/runs", params={"start": iso(k + STEP)},
                                        headers=op).json()["items"]
                       if r["status"] == "succeeded"]
                if new:
                    break
                time.sleep(0.2)
            found: dict[int, dict[str, Any]] = {}
            for p, _ in participants:
                found |= _all_bids(c, op, p["id"])
    finally:
        clean = second.stop()
    assert clean, "".join(second.lines)[-3000:]
    assert not second.errors(), "".join(second.errors())[-3000:]

    # Every acknowledged bid is there, as it was acknowledged.
    lost = sorted(set(bidders.acked) - set(found))
    assert not lost, f"{len(lost)} acknowledged bids lost: {lost[:20]}"
    changed = {i: (bidders.acked[i], found[i]) for i in bidders.acked
               if any(bidders.acked[i][f] != found[i][f] for f in BID_FIELDS)}
    assert not changed, list(changed.items())[:3]

    runs = _runs(database_url)
    _check_consecutive(runs, T0)
    assert all(r["status"] not in ("queued", "running") for r in runs), runs
    by_t = {_utc(r["interval_start"]): r for r in runs}
    # Before the kill: cleared (11:00 may be missed, see the first test).
    for t, r in by_t.items():
        if t < k0:
            assert r["status"] == "succeeded" or (t == T0 and r["status"] == "missed"), r
    # The interrupted runs: the same rows, now abandoned, with their reason.
    for t, r in by_t.items():
        if k0 <= t <= k:
            assert r["id"] in interrupted and r["status"] == "abandoned", r
            assert r["failure_reason"] and r["finished_at"] is not None, r
            assert any(f"run {r['id']} ({iso(t)}) abandoned" in e["message"]
                       for e in second.entries()), second.lines[-20:]
    # After it: the intervals whose gate passed while the process was down are missed, then
    # the restarted process clears every interval (it started each of them at its gate).
    after = [by_t[t] for t in sorted(by_t) if t > k]
    statuses = [x["status"] for x in after]
    n_missed = statuses.count("missed")
    assert statuses == ["missed"] * n_missed + ["succeeded"] * (len(after) - n_missed), after
    assert n_missed >= RESTART_GAP, after  # more if the restart took > 4 s of wall time
    for x in after:  # by the restarted clock: missed once started, else started before it
        started = _utc(x["created_at"]) >= _utc(x["interval_start"])
        assert started == (x["status"] == "missed"), x
        assert bool(x["failure_reason"]) == started, x
    assert len(after) - n_missed >= 1, after
    restarted = second.gate_runs()
    assert restarted == {x["id"]: iso(_utc(x["interval_start"])) for x in after[n_missed:]}
    # Nothing ran twice: no run id or interval of the first process's in the second's log.
    assert not set(restarted) & set(first.gate_runs())
    assert not set(restarted.values()) & set(first.gate_runs().values())

    n_abandoned = sum(x["status"] == "abandoned" for x in runs)
    how = "at its clearing line" if solving.is_set() else "4 s after its gate line"
    print(f"\nkill -9 ({database_url.split(':')[0]}): killed run {target['run_id']} "
          f"({target['interval']}) {how}; runs in flight {was}; bids "
          f"acknowledged {len(bidders.acked)}, found after restart "
          f"{len(set(bidders.acked) & set(found))} (stored {len(found)}); runs "
          f"{len(runs)}, abandoned {n_abandoned}, missed {n_missed}; "
          f"responses {dict(bidders.statuses)}, no answer {bidders.no_answer}")
    record_property("bids_acknowledged", len(bidders.acked))
    record_property("bids_found_after_restart", len(set(bidders.acked) & set(found)))
    record_property("bids_stored", len(found))
    record_property("runs_abandoned", n_abandoned)
    record_property("runs_missed", n_missed)
    record_property("runs_in_flight_at_kill", was)
