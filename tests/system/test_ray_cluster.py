"""ALADIN's area agents on a Ray cluster (DEMPC_RAY_ADDRESS / --ray-address).

A real head is started here (``ray start --head --block`` in a subprocess of its own session,
on loopback, free ports, its own temporary directory and its own authentication token) and
stopped by ending that process and its process group only: never ``ray stop``, which would
stop every Ray of this machine's user. A day slice of ``dempc simulate`` and a market run of
the service go through it and give the serial executor's numbers; the proof that the agents
really ran there (and not on a Ray started quietly in the driver) is that ``ray::AreaAgent``
processes appear under the head's process (started by its raylet) while they solve.

The settings' checks (an address alone means executor ray, ray without Ray installed is
refused at start-up, an address where nothing answers too) need no cluster.
"""

from __future__ import annotations

import csv
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from market_api import LOAD_BUSES, START, STEP, T0, bid, market_client
from pydantic import ValidationError

from app.clock import SetClock, iso
from app.settings import Settings

REPO = Path(__file__).resolve().parents[2]
AREAS = 2  # lebanon13's control areas: one AreaAgent actor each


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _has_ray_client() -> bool:
    try:
        from ray._private.utils import get_ray_client_dependency_error
    except ImportError:
        from importlib.util import find_spec

        return find_spec("grpc") is not None
    return get_ray_client_dependency_error() is None


@dataclass
class Head:
    address: str  # host:port of the head's GCS
    token: str  # the cluster's RAY_AUTH_TOKEN
    proc: subprocess.Popen  # `ray start --head --block`, leader of its own process group
    log: Path

    def env(self) -> dict[str, str]:
        """The environment of a driver of this cluster (a `dempc` subprocess)."""
        env = {k: v for k, v in os.environ.items()
               if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH", "DEMPC_RAY_ADDRESS",
                            "DEMPC_EXECUTOR")}
        return env | {"RAY_AUTH_TOKEN": self.token, "RAY_USAGE_STATS_ENABLED": "0"}

    def agents(self) -> list[int]:
        """Pids of the AreaAgent actors running under the head (Ray titles an actor's
        worker process ``ray::AreaAgent`` or ``ray::AreaAgent.<method>``; the head's raylet
        starts it, in a process group of its own)."""
        parents: dict[int, int] = {}
        agents = []
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                stat = (d / "stat").read_text()
                parents[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
                if (d / "cmdline").read_bytes().startswith(b"ray::AreaAgent"):
                    agents.append(int(d.name))
            except (OSError, IndexError, ValueError):  # ended meanwhile
                continue

        def under_head(pid: int) -> bool:
            for _ in range(10):
                pid = parents.get(pid, 0)
                if pid == self.proc.pid:
                    return True
                if pid <= 1:
                    return False
            return False

        return [pid for pid in agents if under_head(pid)]


class AgentWatch:
    """The most AreaAgent actors seen at once in the head's process group while the block
    runs (polled every 50 ms: an actor lives as long as its solver)."""

    def __init__(self, head: Head) -> None:
        self.head, self.most = head, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)

    def _poll(self) -> None:
        while not self._stop.is_set():
            self.most = max(self.most, len(self.head.agents()))
            self._stop.wait(0.05)

    def __enter__(self) -> AgentWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


@pytest.fixture(scope="module")
def head() -> Iterator[Head]:
    pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")
    ray_cli = Path(sys.executable).parent / "ray"
    if not ray_cli.exists():
        pytest.skip(f"no `ray` command next to {sys.executable}")
    if not Path("/proc/self/cmdline").exists():
        pytest.skip("the agents are found through /proc (Linux)")
    # Short and private: Ray's socket paths live under it (at most 107 characters), and a
    # `ray.init()` elsewhere on this machine never finds this cluster (/tmp/ray is Ray's).
    temp = Path(tempfile.mkdtemp(prefix="dempc-ray-"))
    port = _free_port()
    token = secrets.token_hex(32)
    log = temp / "head.log"
    env = {k: v for k, v in os.environ.items()
           if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH")}
    env |= {"RAY_AUTH_TOKEN": token, "RAY_USAGE_STATS_ENABLED": "0"}
    cmd = [str(ray_cli), "start", "--head", "--block", "--node-ip-address=127.0.0.1",
           f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
           "--disable-usage-stats", f"--temp-dir={temp}", "--object-store-memory=100000000",
           # the ports that default to fixed numbers, so another Ray here cannot collide
           f"--dashboard-port={_free_port()}", f"--dashboard-agent-listen-port={_free_port()}"]
    if _has_ray_client():  # its server (10001) starts only with ray[client]
        cmd.append(f"--ray-client-server-port={_free_port()}")
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=temp, env=env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    h = Head(f"127.0.0.1:{port}", token, proc, log)
    try:
        deadline = time.monotonic() + 90
        while "Ray runtime started" not in log.read_text() and proc.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "Ray runtime started" in log.read_text() and proc.poll() is None, \
            f"`ray start --head` did not start:\n{log.read_text()[-3000:]}"
        yield h
    finally:
        proc.terminate()  # `ray start --block` ends the processes it started
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever of its group is left
        except ProcessLookupError:
            pass
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture
def driver_env(head: Head, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """This process as a fresh driver of the head: no Ray connection left by an earlier test
    (a `ray.init()` of its own would silently take the agents), the head's token."""
    import ray

    def reset() -> None:
        if ray.is_initialized():
            ray.shutdown()
        try:  # Ray caches the token it loaded first (an earlier local Ray's)
            from ray._raylet import AuthenticationTokenLoader

            AuthenticationTokenLoader.instance().reset_cache()
        except (ImportError, AttributeError):
            pass

    reset()
    for name in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH", "DEMPC_RAY_ADDRESS", "DEMPC_EXECUTOR"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("RAY_AUTH_TOKEN", head.token)
    yield
    monkeypatch.undo()
    reset()


# ------------------------------------------------------------------ dempc simulate


def _simulate(out: Path, env: dict[str, str], *args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "app.cli", "simulate", "lebanon13", "--start", "11:00",
           "--steps", "3", "--method", "aladin", "--out", str(out), "--json", *args]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _series(proc: subprocess.Popen, out: Path) -> list[dict[str, str]]:
    """The rows of series.csv that the ``dempc simulate`` process writes to ``out``."""
    try:
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    with (out / "series.csv").open() as f:
        return list(csv.DictReader(f))


def test_simulate_runs_the_area_agents_on_the_cluster(head, tmp_path):
    # The serial reference alongside the first run through the head (it is not on Ray).
    serial = _simulate(tmp_path / "serial", head.env(), "--executor", "serial")
    with AgentWatch(head) as by_flag:
        ray_flag = _series(_simulate(tmp_path / "flag", head.env(), "--executor", "ray",
                                     "--ray-address", head.address), tmp_path / "flag")
    serial = _series(serial, tmp_path / "serial")
    with AgentWatch(head) as by_env:  # DEMPC_RAY_ADDRESS alone: no --executor, no address
        ray_env = _series(_simulate(tmp_path / "env", head.env() | {
            "DEMPC_RAY_ADDRESS": head.address}), tmp_path / "env")
    assert by_flag.most == AREAS and by_env.most == AREAS
    prices = [k for k in serial[0] if k.startswith("lmp_")]
    assert len(prices) == 13  # each bus's price of the applied interval
    assert [r["status"] for r in serial] == ["optimal"] * 3
    for runs in (ray_flag, ray_env):
        assert [r["status"] for r in runs] == ["optimal"] * 3
        for a, b in zip(serial, runs, strict=True):
            assert a["timestamp"] == b["timestamp"] and a["iterations"] == b["iterations"]
            for k in ["objective_usd_per_h", "cost_usd_per_h", *prices]:
                assert abs(float(a[k]) - float(b[k])) <= 1e-8, (a["timestamp"], k)
    deadline = time.monotonic() + 20  # the agents end with their driver
    while head.agents() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert head.agents() == []


# ------------------------------------------------------------------ the market service


def _cleared(m) -> tuple[dict, dict[tuple[str, int], float]]:
    """Register a participant at L1, bid for T0, clear T0: the run and its prices."""
    p = m.register(bus=LOAD_BUSES[0])
    r = m.client.post("/v1/bids", json=bid(T0, b=80.0, p_flex_mw=0.3), headers=m.login(p))
    assert r.status_code == 201, r.text
    run = m.clear()
    assert run["status"] == "succeeded", run["failure_reason"]
    assert run["price_source"] == "aladin"
    assert [(a["step"], a["status"]) for a in run["attempts"]] == [("aladin", "optimal")]
    items = m.client.get("/v1/prices", headers=m.operator(), params={
        "start": iso(T0), "end": iso(T0 + 5 * STEP), "run_id": run["id"]}
    ).json()["items"]
    return run, {(x["interval_start"], x["bus"]): x["lmp_usd_per_mwh"] for x in items}


def test_the_service_clears_through_the_cluster(head, driver_env, tmp_path):
    import ray

    (tmp_path / "serial").mkdir()
    (tmp_path / "ray").mkdir()
    with market_client(tmp_path / "serial", executor="serial") as m:
        run_s, prices_s = _cleared(m)
    with market_client(tmp_path / "ray", ray_address=head.address) as m:
        assert m.settings.executor == "ray"  # implied by the address
        assert not ray.is_initialized()
        run_r, prices_r = _cleared(m)
        on_head = head.agents()  # the compiled solver keeps its actors between runs
        assert len(on_head) == AREAS, on_head
        # connected to the head (Ray names it by the machine's address, not 127.0.0.1)
        port = head.address.rsplit(":", 1)[1]
        assert ray.get_runtime_context().gcs_address.rsplit(":", 1)[1] == port
    assert len(prices_s) == 13 * 5 and prices_s.keys() == prices_r.keys()
    assert max(abs(prices_s[k] - prices_r[k]) for k in prices_s) <= 1e-8
    assert abs(run_s["objective_usd_per_h"] - run_r["objective_usd_per_h"]) <= 1e-8
    assert run_s["iterations"] == run_r["iterations"]
    deadline = time.monotonic() + 20  # closing the service ends its agents
    while head.agents() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert head.agents() == []


def test_an_address_where_no_cluster_answers_is_refused_at_start_up(tmp_path, monkeypatch):
    from app.main import create_app

    monkeypatch.setattr("app.settings.find_spec", lambda name: object())  # Ray "installed"
    monkeypatch.delenv("DEMPC_EXECUTOR", raising=False)
    s = Settings(database_url=f"sqlite:///{tmp_path / 'm.db'}",
                 ray_address=f"127.0.0.1:{_free_port()}")
    t0 = time.monotonic()
    with pytest.raises(ValueError, match="no Ray cluster answers there"):
        create_app(s, SetClock(START))
    assert time.monotonic() - t0 < 30


# ------------------------------------------------------------------ the settings


def test_a_ray_address_alone_means_executor_ray(monkeypatch):
    monkeypatch.setattr("app.settings.find_spec", lambda name: object())  # Ray "installed"
    monkeypatch.delenv("DEMPC_EXECUTOR", raising=False)
    monkeypatch.setenv("DEMPC_RAY_ADDRESS", "head.example:6379")
    s = Settings()
    assert (s.executor, s.ray_address) == ("ray", "head.example:6379")
    monkeypatch.setenv("DEMPC_RAY_ADDRESS", "")  # empty: no address
    assert (Settings().executor, Settings().ray_address) == ("serial", None)
    monkeypatch.delenv("DEMPC_RAY_ADDRESS")
    assert Settings().executor == "serial"
    monkeypatch.setenv("DEMPC_EXECUTOR", "process")
    assert Settings().executor == "process"
    monkeypatch.setenv("DEMPC_RAY_ADDRESS", "head.example:6379")
    with pytest.raises(ValidationError, match="only with executor ray"):
        Settings()
    monkeypatch.delenv("DEMPC_EXECUTOR")
    monkeypatch.setenv("DEMPC_RAY_ADDRESS", "ray://head.example:10001")
    monkeypatch.setattr("app.settings.find_spec", lambda name: None if name == "grpc"
                        else object())  # Ray without its client
    with pytest.raises(ValidationError, match=r"ray\[client\]"):
        Settings()


def test_executor_ray_without_ray_is_refused_at_start_up(monkeypatch, capsys):
    import typer

    from app.cli.service import settings_from_env as _settings

    monkeypatch.setattr("app.settings.find_spec", lambda name: None)  # Ray not installed
    monkeypatch.delenv("DEMPC_RAY_ADDRESS", raising=False)
    for env in ({"DEMPC_EXECUTOR": "ray"}, {"DEMPC_RAY_ADDRESS": "head.example:6379"}):
        monkeypatch.delenv("DEMPC_EXECUTOR", raising=False)
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        with pytest.raises(ValueError, match=r"DEMPC_EXECUTOR=ray .*\.\[ray\]"):
            Settings()
        with pytest.raises(typer.Exit) as exc:  # what `dempc serve` / `dempc scheduler` say
            _settings()
        assert exc.value.exit_code == 2
        err = capsys.readouterr().err
        assert "DEMPC_EXECUTOR" in err and "pip install" in err and "Traceback" not in err
        for k in env:
            monkeypatch.delenv(k)
