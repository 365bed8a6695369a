"""Market API throughput, measured in one run against a real server (printed table; not a
test).

For each database (SQLite in a temporary file; PostgreSQL in a fresh schema of
``--postgres-url`` when it answers, else skipped with a note) a server is started in a
subprocess the way ``dempc serve`` starts one (uvicorn.run with the service's JSON logging,
access log included): the real app of ``create_app()`` plus one bare endpoint,
``GET /bench/bare`` (a constant JSON, no database, no auth), the ceiling of the server and
of the load generator. Every figure is shown beside the bare endpoint's, measured at the
same concurrency on the same server right before it, and as a ratio. Scheduler off, a set
clock standing at 2026-07-15 14:58:30 UTC (the shipped day: the first run clears 15:00;
bids go to later intervals, whose gates stay open), rate limits raised, the operator's
credentials by environment, runs solved centrally. Every token is fetched before any timing
starts.

The load comes from ``--client-processes`` processes (default 1), each with its share of
the concurrent clients, one keep-alive connection each. The default client speaks HTTP/1.1
on asyncio streams (~0.1 ms of CPU a request); ``--client httpx`` uses httpx.AsyncClient
instead, which costs 1.3-5 ms of CPU a request on a 2-core machine: there the load
generator, not the server, would be the limit (the bare endpoint at ~500 req/s).

(a) single bids (one per request; each a fresh interval of its participant: no
    replacement) at 8 and 50 concurrent clients;
(b) batches of 100 bids (one participant, 100 intervals) at 8 concurrent clients;
(c) GET /v1/prices?start=15:00Z&end=15:25Z (the first run's horizon: 5 intervals x 13
    buses, 65 prices) after that run has succeeded, at 50 clients; goal >= 0.3x the bare
    endpoint's requests/s;
(d) N participants (``--participants``, default 10,000) are registered (8 at a time, see
    REGISTER_CLIENTS) and each gets its token (50 at a time; both timed and shown, not part
    of the goal); then every one bids for the same interval, 50 clients at once; goal: all
    N accepted (2xx) in under 60 s.

    .venv/bin/python benchmarks/api.py [--database sqlite|postgresql|both]
        [--participants N] [--quick] [--json FILE] [--client-processes P]
        [--client raw|httpx] [--postgres-url URL]

The server can also be started by hand: ``BENCH_CLOCK=2026-07-15T14:58:30Z DATABASE_URL=...
.venv/bin/uvicorn benchmarks.api:bench_app --factory`` (from the repository root).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OPERATOR_ID, OPERATOR_SECRET = "operator", "operator-secret-for-the-benchmark"
START = datetime(2026, 7, 15, 14, 58, 30, tzinfo=UTC)  # 10:58:30 EDT on the shipped day
T0 = datetime(2026, 7, 15, 15, 0, tzinfo=UTC)  # the interval the first run clears
D_INTERVAL = T0 + timedelta(minutes=30)  # (d): every participant bids for this one
FIRST_BID = T0 + timedelta(hours=1)  # (a), (b): from here on, fresh per participant
STEP = timedelta(minutes=5)
LOAD_BUSES = (2, 3, 6, 9, 10, 11, 12)  # lebanon13's load buses
PRICES_URL = "/v1/prices?start=2026-07-15T15:00:00Z&end=2026-07-15T15:25:00Z"
BARE = "/bench/bare"
POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
GOAL_PRICES_RATIO, GOAL_D_SECONDS = 0.3, 60.0
# Registration runs 8 at a time: at 50 clients SQLite deadlocks for 30 s at a time (busy
# timeout, pool timeout) and answers 500s: a request that holds the write lock waits for a
# worker thread to validate its response (FastAPI does that in the thread pool, before the
# function-scoped session commits) while all 40 threads wait for that lock or for one of
# the pool's 15 connections.
REGISTER_CLIENTS = 8


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat().replace("+00:00", "Z")


# ----------------------------------------------------------------------------- the server


def bench_app() -> Any:
    """The service's app (``create_app()``, settings from the environment) on a set clock
    (``BENCH_CLOCK``, ISO 8601; default the benchmark's start), plus ``GET /bench/bare``."""
    from app.clock import SetClock
    from app.main import create_app

    clock = SetClock(datetime.fromisoformat(os.environ.get("BENCH_CLOCK", iso(START))
                                            .replace("Z", "+00:00")))
    app = create_app(None, clock)

    @app.get(BARE, include_in_schema=False)
    async def bare() -> dict[str, Any]:
        return {"ok": True, "service": "bench"}

    return app


# As `dempc serve` runs it: its logging (one JSON line per record, uvicorn's access log
# included) and uvicorn.run with log_config=None and uvicorn's defaults otherwise.
SERVE = """
import uvicorn
from app.cli.service import service_logging
from benchmarks.api import bench_app
service_logging()
uvicorn.run(bench_app(), host="127.0.0.1", port=0, log_config=None)
"""


class Server:
    def __init__(self, database_url: str, workdir: Path) -> None:
        self.log_path = workdir / f"server-{uuid.uuid4().hex[:6]}.log"
        env = {k: v for k, v in os.environ.items()
               if not k.startswith("DEMPC_") and k != "DATABASE_URL"}
        env |= {"DATABASE_URL": database_url, "DEMPC_OPERATOR_CLIENT_ID": OPERATOR_ID,
                "DEMPC_OPERATOR_CLIENT_SECRET": OPERATOR_SECRET,
                "DEMPC_RATE_LIMIT_PER_MINUTE": "100000000", "DEMPC_SCHEDULER": "false",
                "DEMPC_METHOD": "centralized", "BENCH_CLOCK": iso(START),
                "PYTHONPATH": os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])}
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-c", SERVE], cwd=ROOT, env=env,
                                     stdout=subprocess.DEVNULL, stderr=self._log)
        deadline = time.monotonic() + 180
        self.base = None
        while time.monotonic() < deadline and self.proc.poll() is None:
            m = re.search(r"Uvicorn running on (http://[0-9.]+:[0-9]+)",
                          self.log_path.read_text(errors="replace"))
            if m:
                self.base = m.group(1)
                break
            time.sleep(0.1)
        if self.base is None:
            self.stop()
            raise RuntimeError("the server did not start:\n"
                               + self.log_path.read_text(errors="replace")[-3000:])

    def cpu_seconds(self) -> float:
        """The server process's user + system CPU seconds (all its threads)."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def errors_logged(self) -> list[str]:
        lines = self.log_path.read_text(errors="replace").splitlines()
        return [x for x in lines if '"level": "error"' in x or "Traceback" in x]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=30)
        self._log.close()


def machine_busy() -> tuple[float, float]:
    """(busy, total) CPU seconds of all CPUs, from /proc/stat (steal and guest left out)."""
    v = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:8]]
    tick = os.sysconf("SC_CLK_TCK")
    return (sum(v) - v[3] - v[4]) / tick, sum(v) / tick


def postgres_cpu() -> dict[int, float]:
    """CPU seconds of each of this machine's PostgreSQL processes."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "comm").read_text().strip() == "postgres":
                    f = (d / "stat").read_text().rsplit(")", 1)[1].split()
                    out[int(d.name)] = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
            except OSError:
                continue
    return out


def cpu_between(before: dict[int, float], after: dict[int, float]) -> float:
    """CPU seconds spent between two ``postgres_cpu()`` readings (processes that ended
    meanwhile are lost)."""
    return sum(v - before.get(pid, 0.0) for pid, v in after.items())


# ----------------------------------------------------------------------------- load generator

# A request: (method, url, json body or None, form or None, headers or None).
Req = tuple[str, str, Any, Any, Any]


def _encode(host: str, req: Req) -> bytes:
    """One HTTP/1.1 request, keep-alive."""
    method, url, body, form, headers = req
    h = {"host": host}
    data = b""
    if body is not None:
        data = json.dumps(body, separators=(",", ":")).encode()
        h["content-type"] = "application/json"
    elif form is not None:
        data = urlencode(form).encode()
        h["content-type"] = "application/x-www-form-urlencoded"
    if data or method != "GET":
        h["content-length"] = str(len(data))
    h |= headers or {}
    return (f"{method} {url} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in h.items())
            + "\r\n").encode() + data


async def _response(reader: asyncio.StreamReader) -> tuple[int, bytes, bool]:
    """Status, body and whether the server closes the connection."""
    head = (await reader.readuntil(b"\r\n\r\n")).lower()
    status = int(head[9:12])
    i = head.find(b"\r\ncontent-length:")
    if i >= 0:
        body = await reader.readexactly(int(head[i + 17:head.index(b"\r\n", i + 2)]))
    elif b"\r\ntransfer-encoding: chunked" in head:
        parts = []
        while True:
            size = int((await reader.readuntil(b"\r\n")).split(b";")[0], 16)
            parts.append(await reader.readexactly(size + 2))
            if size == 0:
                break
        body = b"".join(x[:-2] for x in parts)
    else:
        body = b""
    return status, body, b"\r\nconnection: close" in head


def _worker(base: str, reqs: list[Req], conc: int, go: float, keep: bool, client: str
            ) -> dict[str, Any]:
    drive = _drive_raw if client == "raw" else _drive_httpx
    return asyncio.run(drive(base, reqs, conc, go, keep))


async def _drive_raw(base: str, reqs: list[Req], conc: int, go: float, keep: bool
                     ) -> dict[str, Any]:
    """``conc`` keep-alive connections, each sending its next request when the last one's
    answer is in (asyncio streams: ~0.1 ms of client CPU a request, where httpx takes >1 ms
    on this kind of machine)."""
    hostport = base.split("//", 1)[1]
    host, port = hostport.rsplit(":", 1)
    wire = [_encode(hostport, r) for r in reqs]  # before the clock starts
    n = len(reqs)
    lat, status = [0.0] * n, [0] * n
    bodies: list[Any] = [None] * n if keep else []
    errors: list[str] = []
    bare = _encode(hostport, ("GET", BARE, None, None, None))

    async def connect() -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        return await asyncio.open_connection(host, int(port), limit=1 << 20)

    conns = await asyncio.gather(*(connect() for _ in range(conc)))
    for _, w in conns:
        w.write(bare)
    await asyncio.gather(*(_response(r) for r, _ in conns))
    await asyncio.sleep(max(go - time.perf_counter(), 0))
    it = iter(range(n))

    async def one(rw: tuple[asyncio.StreamReader, asyncio.StreamWriter]) -> None:
        reader, writer = rw
        for k in it:
            t = time.perf_counter()
            try:
                writer.write(wire[k])
                code, body, close = await _response(reader)
                if close:
                    writer.close()
                    reader, writer = await connect()
            except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
                code, body = 0, b""
                if len(errors) < 3:
                    errors.append(f"{type(exc).__name__}: {exc}")
                writer.close()
                reader, writer = await connect()
            lat[k] = time.perf_counter() - t
            status[k] = code
            if keep:
                bodies[k] = json.loads(body) if body else None
            if code >= 300 and len(errors) < 3:
                errors.append(f"{code} {body[:300].decode(errors='replace')}")
        writer.close()

    cpu0, t0 = time.process_time(), time.perf_counter()
    await asyncio.gather(*(one(c) for c in conns))
    t1, cpu = time.perf_counter(), time.process_time() - cpu0
    return {"lat": lat, "status": status, "bodies": bodies, "errors": errors, "t0": t0,
            "t1": t1, "cpu": cpu}


async def _drive_httpx(base: str, reqs: list[Req], conc: int, go: float, keep: bool
                       ) -> dict[str, Any]:
    """The same with httpx: one AsyncClient (one connection) per concurrent client (one
    shared pool of ``conc`` connections costs more still: httpcore's pool is O(conc) a
    request)."""
    n = len(reqs)
    lat, status = [0.0] * n, [0] * n
    bodies: list[Any] = [None] * n if keep else []
    errors: list[str] = []
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    clients = [httpx.AsyncClient(base_url=base, limits=limits, timeout=300)
               for _ in range(conc)]
    await asyncio.gather(*(c.get(BARE) for c in clients))  # open the connections
    await asyncio.sleep(max(go - time.perf_counter(), 0))
    it = iter(enumerate(reqs))

    async def one(client: httpx.AsyncClient) -> None:
        for k, (method, url, body, form, headers) in it:
            t = time.perf_counter()
            try:
                r = await client.request(method, url, json=body, data=form, headers=headers)
                code = r.status_code
                if keep:
                    bodies[k] = r.json()
                if code >= 300 and len(errors) < 3:
                    errors.append(f"{code} {r.text[:300]}")
            except httpx.HTTPError as exc:
                code = 0
                if len(errors) < 3:
                    errors.append(f"{type(exc).__name__}: {exc}")
            lat[k] = time.perf_counter() - t
            status[k] = code

    cpu0, t0 = time.process_time(), time.perf_counter()
    await asyncio.gather(*(one(c) for c in clients))
    t1, cpu = time.perf_counter(), time.process_time() - cpu0
    for c in clients:
        await c.aclose()
    return {"lat": lat, "status": status, "bodies": bodies, "errors": errors, "t0": t0,
            "t1": t1, "cpu": cpu}


@dataclass
class Result:
    name: str
    requests: int
    concurrency: int
    ok: int  # 2xx answers
    seconds: float
    rps: float  # 2xx answers per second
    p50_ms: float
    p99_ms: float
    max_ms: float
    server_cpu_pct: float  # of one core, over the timed window
    client_cpu_pct: float  # the load generator's processes, of one core
    machine_busy_pct: float  # of all cores
    postgres_cpu_pct: float  # this machine's PostgreSQL processes, of one core
    other_cpu_pct: float  # everything else on the machine, of one core
    statuses: dict[str, int]
    errors: list[str] = field(default_factory=list)
    items: int = 1  # bids per request (batches)

    @property
    def per_s(self) -> float:
        """Items accepted per second (bids for a batch)."""
        return self.rps * self.items


class Load:
    """``--client-processes`` worker processes, each driving its share of the concurrent
    clients (``--client raw`` or ``httpx``)."""

    def __init__(self, processes: int, client: str) -> None:
        self.processes, self.client = processes, client
        self.pool = ProcessPoolExecutor(processes)
        list(self.pool.map(time.sleep, [0.0] * processes))  # start them now

    def run(self, server: Server, name: str, reqs: list[Req], conc: int,
            keep: bool = False, items: int = 1) -> tuple[Result, list[Any]]:
        p = max(1, min(self.processes, conc, len(reqs)))
        concs = [conc // p + (i < conc % p) for i in range(p)]
        go = time.perf_counter() + 0.15 + conc * 0.004 + len(reqs) * 3e-5 / p
        futs = [self.pool.submit(_worker, server.base, reqs[i::p], concs[i], go, keep,
                                 self.client)
                for i in range(p)]
        time.sleep(max(go - time.perf_counter(), 0))
        s0, m0, w0 = server.cpu_seconds(), machine_busy(), time.perf_counter()
        pg0 = postgres_cpu()
        outs = [f.result() for f in futs]
        s1, m1, w1 = server.cpu_seconds(), machine_busy(), time.perf_counter()
        pg = cpu_between(pg0, postgres_cpu())
        client_cpu = sum(o["cpu"] for o in outs)
        lat = np.array([x for o in outs for x in o["lat"]])
        status = [x for o in outs for x in o["status"]]
        wall = max(o["t1"] for o in outs) - min(o["t0"] for o in outs)
        ok = sum(200 <= s < 300 for s in status)
        res = Result(
            name=name, requests=len(reqs), concurrency=conc, ok=ok, seconds=wall,
            rps=ok / wall, p50_ms=float(np.percentile(lat, 50) * 1e3),
            p99_ms=float(np.percentile(lat, 99) * 1e3), max_ms=float(lat.max() * 1e3),
            server_cpu_pct=100 * (s1 - s0) / (w1 - w0),
            client_cpu_pct=100 * client_cpu / wall,
            machine_busy_pct=100 * (m1[0] - m0[0]) / max(m1[1] - m0[1], 1e-9),
            postgres_cpu_pct=100 * pg / (w1 - w0),
            other_cpu_pct=max(0.0, 100 * ((m1[0] - m0[0]) - (s1 - s0) - pg - client_cpu)
                              / (w1 - w0)),
            statuses={str(k): v for k, v in sorted(Counter(status).items())},
            errors=[e for o in outs for e in o["errors"]][:3], items=items)
        bodies: list[Any] = []
        if keep:  # back in the order of reqs
            bodies = [None] * len(reqs)
            for i, o in enumerate(outs):
                bodies[i::p] = o["bodies"]
        log(f"    {name}: {res.ok}/{res.requests} ok in {wall:.2f} s, {res.per_s:,.0f}/s, "
            f"p50 {res.p50_ms:.1f} ms, p99 {res.p99_ms:.1f} ms (server CPU "
            f"{res.server_cpu_pct:.0f}%, clients {res.client_cpu_pct:.0f}%, postgres "
            f"{res.postgres_cpu_pct:.0f}%, other {res.other_cpu_pct:.0f}%, machine "
            f"{res.machine_busy_pct:.0f}%){'  ' + str(res.statuses) if ok < len(reqs) else ''}")
        if res.errors:
            log(f"      first errors: {res.errors}")
        return res, bodies

    def close(self) -> None:
        self.pool.shutdown()


# ----------------------------------------------------------------------------- the market


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": "Bearer " + token}


def token_req(client_id: str, secret: str) -> Req:
    return ("POST", "/v1/auth/token", None, {"grant_type": "client_credentials",
                                             "client_id": client_id, "client_secret": secret},
            None)


def bid_body(t: datetime, k: int) -> dict[str, Any]:
    return {"interval_start": iso(t), "a_usd_per_mw2h": 40.0 + k % 7,
            "b_usd_per_mwh": 30.0 + k % 11, "c_usd_per_h": 0.0,
            "p_flex_mw": 0.01 * (1 + k % 5)}


class Market:
    """The benchmark's view of one server: participants, their tokens, their next fresh
    interval."""

    def __init__(self, server: Server, load: Load) -> None:
        self.server, self.load = server, load
        self.http = httpx.Client(base_url=server.base, timeout=300)
        r = self.http.post("/v1/auth/token", data=token_req(OPERATOR_ID, OPERATOR_SECRET)[3])
        r.raise_for_status()
        self.op = bearer(r.json()["access_token"])
        self.participants: list[dict[str, Any]] = []  # with "headers"
        self.next_interval: dict[int, int] = {}

    def clear(self) -> dict[str, Any]:
        """POST /v1/runs (the next open interval, 15:00) and wait for the run."""
        r = self.http.post("/v1/runs", headers=self.op)
        assert r.status_code == 202, r.text
        run_id = r.json()["id"]
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            got = self.http.get(f"/v1/runs/{run_id}", headers=self.op).json()
            if got["status"] in ("succeeded", "failed"):
                return got
            time.sleep(0.2)
        raise RuntimeError(f"run {run_id} did not finish")

    def register(self, n: int, conc: int = 50) -> tuple[Result, Result]:
        """n new participants (``REGISTER_CLIENTS`` at a time), then each one's token
        (``conc`` at a time); both timed."""
        k0 = len(self.participants)
        reqs: list[Req] = [("POST", "/v1/participants",
                            {"name": f"bench {k0 + k}", "bus": LOAD_BUSES[(k0 + k) % 7]},
                            None, self.op) for k in range(n)]
        reg, bodies = self.load.run(self.server, f"register {n} participants", reqs,
                                    REGISTER_CLIENTS, keep=True)
        if reg.ok != n:
            raise RuntimeError(f"registration failed: {reg.statuses} {reg.errors}")
        toks, tbodies = self.load.run(
            self.server, f"{n} tokens",
            [token_req(b["client_id"], b["client_secret"]) for b in bodies], conc, keep=True)
        if toks.ok != n:
            raise RuntimeError(f"tokens failed: {toks.statuses} {toks.errors}")
        for b, t in zip(bodies, tbodies, strict=True):
            b["headers"] = bearer(t["access_token"])
            self.next_interval[b["id"]] = 0
        self.participants += bodies
        return reg, toks

    def fresh(self, p: dict[str, Any], n: int = 1) -> list[datetime]:
        """n intervals this participant has not bid for yet."""
        j = self.next_interval[p["id"]]
        self.next_interval[p["id"]] = j + n
        return [FIRST_BID + (j + i) * STEP for i in range(n)]

    def single_bids(self, pool: list[dict[str, Any]], n: int) -> list[Req]:
        out: list[Req] = []
        for k in range(n):
            p = pool[k % len(pool)]
            out.append(("POST", "/v1/bids", bid_body(self.fresh(p)[0], k), None, p["headers"]))
        return out

    def batches(self, pool: list[dict[str, Any]], n: int, size: int) -> list[Req]:
        out: list[Req] = []
        for k in range(n):
            p = pool[k % len(pool)]
            body = {"bids": [bid_body(t, k + i) for i, t in enumerate(self.fresh(p, size))]}
            out.append(("POST", "/v1/bids", body, None, p["headers"]))
        return out


@dataclass
class Sizes:
    bare: int
    single: int
    batches: int
    prices: int
    pool: int
    participants: int
    warm: int  # warm-up requests of each kind
    bare_pair: int  # the bare endpoint right before each measurement


def bench_database(kind: str, url: str, sizes: Sizes, load: Load, workdir: Path
                   ) -> dict[str, Any]:
    log(f"[{kind}] starting the server ({url.split('?')[0]})")
    t_start = time.perf_counter()
    server = Server(url, workdir)
    out: dict[str, Any] = {"startup_s": time.perf_counter() - t_start}
    try:
        m = Market(server, load)
        log(f"[{kind}] {server.base}: clearing 15:00 (POST /v1/runs, centralized)")
        t = time.perf_counter()
        run = m.clear()
        out["run"] = {"id": run["id"], "status": run["status"],
                      "seconds": time.perf_counter() - t}
        if run["status"] != "succeeded":
            raise RuntimeError(f"the run failed: {run.get('failure_reason')}")
        log(f"[{kind}] {sizes.pool} participants for (a) and (b), and their tokens")
        m.register(sizes.pool)
        pool = m.participants[:sizes.pool]
        prices = m.http.get(PRICES_URL, headers=pool[0]["headers"])
        assert prices.status_code == 200, prices.text
        out["prices_items"] = len(prices.json()["items"])
        assert out["prices_items"] > 0, "no prices after the run"

        log(f"[{kind}] warm-up")
        w = sizes.warm
        m.load.run(server, "warm-up bare", [("GET", BARE, None, None, None)] * (w * 2), 50)
        m.load.run(server, "warm-up bids", m.single_bids(pool, w), 50)
        m.load.run(server, "warm-up batches", m.batches(pool, 8, 100), 8, items=100)
        m.load.run(server, "warm-up prices", [("GET", PRICES_URL, None, None,
                                               pool[0]["headers"])] * w, 50)

        res: dict[str, Result] = {}
        bare = [("GET", BARE, None, None, None)]

        def paired(key: str, title: str, reqs: list[Req], conc: int, items: int = 1) -> None:
            """The bare endpoint at the same concurrency right before (the ratio's
            denominator, so that other load on the machine hits both alike), then reqs."""
            res[f"bare_for_{key}"], _ = m.load.run(server, f"bare, {conc} clients", bare
                                                   * sizes.bare_pair, conc)
            res[key], _ = m.load.run(server, title, reqs, conc, items=items)

        log(f"[{kind}] timed")
        for c in (8, 50):
            res[f"bare_{c}"], _ = m.load.run(server, f"bare, {c} clients", bare * sizes.bare, c)
        for c in (8, 50):
            paired(f"single_{c}", f"(a) single bids, {c} clients",
                   m.single_bids(pool, sizes.single), c)
        paired("batch_8", "(b) batches of 100, 8 clients", m.batches(pool, sizes.batches, 100),
               8, items=100)
        paired("prices_50", "(c) GET /v1/prices, 50 clients",
               [("GET", PRICES_URL, None, None, pool[k % len(pool)]["headers"])
                for k in range(sizes.prices)], 50)

        n = sizes.participants
        log(f"[{kind}] (d) {n} participants: registering, then their tokens")
        res["bare_for_register"], _ = m.load.run(
            server, f"bare, {REGISTER_CLIENTS} clients", bare * sizes.bare_pair, REGISTER_CLIENTS)
        res["bare_for_tokens"], _ = m.load.run(server, "bare, 50 clients",
                                               bare * sizes.bare_pair, 50)
        res["register"], res["tokens"] = m.register(n)
        crowd = m.participants[sizes.pool:]
        paired("crowd", f"(d) {n} bids for {iso(D_INTERVAL)}, 50 clients",
               [("POST", "/v1/bids", bid_body(D_INTERVAL, k), None, p["headers"])
                for k, p in enumerate(crowd)], 50)
        out["results"] = {k: asdict(v) for k, v in res.items()}
        out["server_errors_logged"] = server.errors_logged()[:5]
        m.http.close()
    except Exception as exc:
        logged = server.errors_logged()
        keep = Path(tempfile.gettempdir()) / f"dempc-bench-{kind}-server.log"
        shutil.copy(server.log_path, keep)
        raise RuntimeError(f"{exc}; {len(logged)} errors in the server's log ({keep}), the "
                           f"first: {logged[0][:600] if logged else None}") from exc
    finally:
        server.stop()
    return out


# ----------------------------------------------------------------------------- databases


@contextmanager
def sqlite_url(workdir: Path) -> Any:
    yield f"sqlite:///{workdir / 'market.db'}"


@contextmanager
def postgres_url(base: str) -> Any:
    """A fresh schema of ``base``'s database (its own search_path), dropped afterwards with
    every connection still open to it."""
    from app.db import scratch_schema

    with scratch_schema(base, "dempc_bench") as url:
        yield url


def postgres_answers(base: str) -> str | None:
    """None if the server answers, else why not."""
    import psycopg
    from sqlalchemy.engine import make_url

    u = make_url(base)
    try:
        psycopg.connect(host=u.host, port=u.port or 5432, user=u.username,
                        password=u.password, dbname=u.database, connect_timeout=3).close()
    except Exception as exc:
        return f"{type(exc).__name__}: {str(exc).strip().splitlines()[0]}"
    return None


# ----------------------------------------------------------------------------- the table


def _fmt(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:,.1f}"


def table(out: dict[str, dict[str, Any]], n: int) -> tuple[str, dict[str, Any]]:
    kinds = [k for k in ("sqlite", "postgresql") if k in out]
    label = {"sqlite": "SQLite", "postgresql": "PostgreSQL"}
    rows: list[tuple[str, dict[str, tuple[str, str, str]]]] = []
    goals: dict[str, Any] = {}

    def r(kind: str, key: str) -> dict[str, Any] | None:
        o = out[kind]
        return o.get("results", {}).get(key) if "results" in o else None

    def row(title: str, key: str, bare: bool, unit: str, lat: bool = False) -> None:
        cells = {}
        for kind in kinds:
            x = r(kind, key)
            if x is None:
                cells[kind] = ("-", "", "")
                continue
            rate = x["rps"] * x["items"]
            v = f"{_fmt(rate)} {unit}"
            if x["items"] > 1:
                v += f" ({_fmt(x['rps'])} req/s)"
            if lat:
                v += f", p50/p99 {x['p50_ms']:.0f}/{x['p99_ms']:.0f} ms"
            if x["ok"] < x["requests"]:
                v += f" [{x['requests'] - x['ok']} failed]"
            b = r(kind, f"bare_for_{key}") if bare else None
            cells[kind] = (v, f"{_fmt(b['rps'])}" if b else "",
                           f"{x['rps'] / b['rps']:.3f}x" if b else "")
        rows.append((title, cells))

    for c in (8, 50):
        row(f"bare GET {BARE}, {c} clients", f"bare_{c}", False, "req/s", lat=True)
    for c in (8, 50):
        row(f"(a) single bids, {c} clients", f"single_{c}", True, "bids/s", lat=True)
    row("(b) batches of 100, 8 clients", "batch_8", True, "bids/s", lat=True)
    row("(c) GET /v1/prices (65 rows), 50 clients", "prices_50", True, "req/s", lat=True)
    row("(c) bare endpoint beside it, 50 clients", "bare_for_prices_50", False, "req/s",
        lat=True)
    row(f"(d) register {n:,} participants, {REGISTER_CLIENTS} cl.", "register", True, "/s")
    row(f"(d) {n:,} tokens, 50 clients", "tokens", True, "/s")
    row(f"(d) {n:,} bids, one interval, 50 cl.", "crowd", True, "bids/s", lat=True)
    extra: list[tuple[str, dict[str, tuple[str, str, str]]]] = []
    for kind in kinds:
        x = r(kind, "crowd")
        if x is not None:
            ok = x["ok"] == x["requests"] and x["seconds"] < GOAL_D_SECONDS
            goals.setdefault("d_seconds", {})[kind] = {"seconds": x["seconds"],
                                                      "all_2xx": x["ok"] == x["requests"],
                                                      "met": ok}
        p, b = r(kind, "prices_50"), r(kind, "bare_for_prices_50")
        if p is not None and b is not None:
            goals.setdefault("c_prices_ratio", {})[kind] = {
                "ratio": p["rps"] / b["rps"], "met": p["rps"] / b["rps"] >= GOAL_PRICES_RATIO}
    extra.append((f"(d) wall time for all {n:,} bids", {
        k: (f"{r(k, 'crowd')['seconds']:.1f} s" if r(k, "crowd") else "-", "", "")
        for k in kinds}))
    keys = ("bare_50", "single_50", "prices_50", "crowd")
    for title, field_ in (("CPU %: server", "server_cpu_pct"),
                          ("CPU %: load generator", "client_cpu_pct"),
                          ("CPU %: PostgreSQL", "postgres_cpu_pct"),
                          ("CPU %: rest (other processes, kernel)", "other_cpu_pct")):
        extra.append((f"{title} (bare/a/c/d at 50)", {
            k: ("/".join(f"{r(k, key)[field_]:.0f}" for key in keys) if r(k, "crowd") else "-",
                "", "") for k in kinds}))
    rows += extra

    w0 = max(len(t) for t, _ in rows) + 2
    wv = {k: max([len(label[k])] + [len(c[k][0]) for _, c in rows if k in c]) + 2
          for k in kinds}
    head = f"{'measurement':<{w0}}" + "".join(
        f"{label[k]:<{wv[k]}}{'bare req/s':>11}{'ratio':>9}  " for k in kinds)
    lines = [head, "-" * len(head)]
    for title, cells in rows:
        lines.append(f"{title:<{w0}}" + "".join(
            f"{cells.get(k, ('-', '', ''))[0]:<{wv[k]}}{cells.get(k, ('', '', ''))[1]:>11}"
            f"{cells.get(k, ('', '', ''))[2]:>9}  " for k in kinds))
    for kind in ("sqlite", "postgresql"):
        if kind in out and "skipped" in out[kind]:
            lines.append(f"{label[kind]}: skipped ({out[kind]['skipped']})")
        elif kind in out and "failed" in out[kind]:
            lines.append(f"{label[kind]}: failed ({out[kind]['failed']})")
    lines.append("")
    lines.append("ratio: the row's requests/s over the bare endpoint's requests/s at the same "
                 "concurrency on the same server, measured right before the row (the 'bare "
                 "req/s' column)")
    for kind in kinds:
        g = goals.get("c_prices_ratio", {}).get(kind)
        if g:
            lines.append(f"goal (c) {label[kind]}: prices {g['ratio']:.2f}x bare >= "
                         f"{GOAL_PRICES_RATIO}x: {'met' if g['met'] else 'NOT met'}")
        g = goals.get("d_seconds", {}).get(kind)
        if g and n != 10_000:
            g["met"] = None
            lines.append(f"goal (d) {label[kind]}: n/a, {n:,} participants (the goal is for "
                         f"10,000); all 2xx: {'yes' if g['all_2xx'] else 'NO'}")
        elif g:
            lines.append(f"goal (d) {label[kind]}: {n:,} bids accepted in {g['seconds']:.1f} s "
                         f"(all 2xx: {'yes' if g['all_2xx'] else 'NO'}) < {GOAL_D_SECONDS:.0f} "
                         f"s: {'met' if g['met'] else 'NOT met'}")
        busy = [(k, x["other_cpu_pct"]) for k, x in out[kind].get("results", {}).items()
                 if x["other_cpu_pct"] > 25]
        if busy:
            lines.append(f"note {label[kind]}: up to {max(v for _, v in busy):.0f}% of a core "
                         f"went elsewhere during {len(busy)} of the measurements (the 'CPU %: "
                         "rest' row: other programs, the kernel, or PostgreSQL backends that "
                         "exited meanwhile, e.g. the pool's overflow connections)")
        b = r(kind, "bare_50")
        if b:
            goals.setdefault("bare_above_1000", {})[kind] = b["rps"] > 1000
            lines.append(f"check {label[kind]}: bare endpoint {b['rps']:,.0f} req/s at 50 "
                         f"clients ({'>' if b['rps'] > 1000 else 'NOT >'} 1000; server CPU "
                         f"{b['server_cpu_pct']:.0f}% of a core, load generator "
                         f"{b['client_cpu_pct']:.0f}%, machine {b['machine_busy_pct']:.0f}% of "
                         f"{os.cpu_count()} cores)")
    return "\n".join(lines), goals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--database", choices=("sqlite", "postgresql", "both"), default="both")
    ap.add_argument("--participants", type=int, default=None,
                    help="participants bidding for one interval in (d) (default 10,000)")
    ap.add_argument("--quick", action="store_true", help="small numbers (< 1 min)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--client-processes", type=int, default=1,
                    help="load-generator processes (default 1)")
    ap.add_argument("--client", choices=("raw", "httpx"), default="raw",
                    help="the load generator's HTTP client: keep-alive HTTP/1.1 on asyncio "
                    "streams (default), or httpx.AsyncClient (>1 ms of CPU a request here: "
                    "then the load generator, not the server, is the limit)")
    ap.add_argument("--postgres-url", default=os.environ.get("DEMPC_TEST_POSTGRES_URL",
                                                             POSTGRES_URL))
    args = ap.parse_args()
    t_all = time.perf_counter()
    if args.quick:
        sizes = Sizes(bare=1000, single=200, batches=8, prices=200, pool=16,
                      participants=args.participants or 200, warm=50,
                      bare_pair=600)
    else:
        sizes = Sizes(bare=10_000, single=4000, batches=120, prices=3000, pool=200,
                      participants=args.participants or 10_000, warm=200,
                      bare_pair=4000)
    kinds = ["sqlite", "postgresql"] if args.database == "both" else [args.database]
    out: dict[str, dict[str, Any]] = {}
    load = Load(args.client_processes, args.client)
    try:
        for kind in kinds:
            workdir = Path(tempfile.mkdtemp(prefix=f"dempc-bench-{kind}-"))
            try:
                if kind == "postgresql":
                    why = postgres_answers(args.postgres_url)
                    if why is not None:
                        log(f"[postgresql] skipped: {args.postgres_url} does not answer ({why})")
                        out[kind] = {"skipped": f"{args.postgres_url} does not answer: {why}"}
                        continue
                    ctx = postgres_url(args.postgres_url)
                else:
                    ctx = sqlite_url(workdir)
                with ctx as url:
                    try:
                        out[kind] = bench_database(kind, url, sizes, load, workdir)
                    except Exception as exc:
                        log(f"[{kind}] failed: {type(exc).__name__}: {exc}")
                        out[kind] = {"failed": f"{type(exc).__name__}: {exc}"}
            finally:
                shutil.rmtree(workdir, ignore_errors=True)
    finally:
        load.close()
    wall = time.perf_counter() - t_all
    text, goals = table(out, sizes.participants)
    print(f"Market API throughput: lebanon13, {os.cpu_count()} cores, "
          f"{args.client_processes} load-generator process(es) ({args.client} client), "
          f"{'--quick' if args.quick else 'full'} ({asdict(sizes)})\n")
    print(text)
    print(f"\nwall time {wall:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({
            "command": sys.argv, "cores": os.cpu_count(), "sizes": asdict(sizes),
            "client_processes": args.client_processes, "client": args.client,
            "wall_seconds": wall,
            "databases": out, "goals": goals}, indent=1))


if __name__ == "__main__":
    main()
