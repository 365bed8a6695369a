"""A setting the service cannot start with stops every command that reads it: one line on
stderr, ``dempc: VARIABLE...``, naming the environment variable, and exit code 2, never a
traceback; ``serve`` stops before it binds a port or touches the database.

Each case runs the real CLI in subprocesses, on an environment holding no other DEMPC_* or
DATABASE_URL than the case's, for the commands that read that setting (``dempc demo`` sets
DATABASE_URL, DEMPC_FEEDER and the operator's credentials itself, so it reads none of those;
``db`` and ``rerun`` open no market, so no operator or Ray cluster).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from conftest import REPO

SERVE = ("serve", "--port", "0")
SCHEDULER = ("scheduler",)
DEMO = ("demo", "--intervals", "1", "--speed", "0")
UPGRADE = ("db", "upgrade")
BACKUP = ("db", "backup", "{tmp}/copy.db")
RERUN = ("rerun", "1")
EVERY = (SERVE, ("serve", "--replay", "2026-07-15", "--port", "0"), SCHEDULER, DEMO,
         UPGRADE, BACKUP, RERUN)


def _run(tmp: Path, env: dict[str, str], args: tuple[str, ...]) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items()
             if not (k.startswith("DEMPC_") or k == "DATABASE_URL")}
    clean["DATABASE_URL"] = f"sqlite:///{tmp / 'market.db'}"
    return subprocess.run([sys.executable, "-m", "app.cli", *(a.format(tmp=tmp) for a in args)],
                          cwd=REPO, env=clean | env, capture_output=True, text=True, timeout=60)


def assert_refused(tmp: Path, env: dict[str, str], variable: str,
                   commands: tuple[tuple[str, ...], ...]) -> None:
    """Every command in ``commands`` exits 2 with one stderr line naming ``variable``."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        outs = list(pool.map(lambda args: _run(tmp, env, args), commands))
    for args, out in zip(commands, outs, strict=True):
        what = f"dempc {' '.join(args)} with {env}: exit {out.returncode}, stderr:\n{out.stderr}"
        assert out.returncode == 2, what
        assert "Traceback" not in out.stderr, what
        assert len(out.stderr.splitlines()) == 1, what
        assert out.stderr.startswith(f"dempc: {variable}"), what
    assert not (tmp / "market.db").exists()  # refused before the database was touched


def test_a_time_zone_that_does_not_exist(tmp_path):
    assert_refused(tmp_path, {"DEMPC_TIMEZONE": "Mars/Olympus"}, "DEMPC_TIMEZONE", EVERY)


@pytest.mark.parametrize("url", ["foo://x", "mysql+nosuchdriver://db.example/market"])
def test_a_database_url_of_no_known_kind(tmp_path, url):
    commands = (SERVE, SCHEDULER, UPGRADE, BACKUP, RERUN) if url == "foo://x" else (SERVE,)
    assert_refused(tmp_path, {"DATABASE_URL": url}, "DATABASE_URL", commands)


def test_a_feeder_file_that_does_not_exist(tmp_path):
    assert_refused(tmp_path, {"DEMPC_FEEDER": str(tmp_path / "nonexistent.m")}, "DEMPC_FEEDER",
                   (SERVE, SCHEDULER, RERUN))


def test_a_feeder_file_that_is_not_a_case(tmp_path):
    bad = tmp_path / "notacase.m"
    bad.write_text("this is not a MATPOWER case\n", encoding="utf-8")
    assert_refused(tmp_path, {"DEMPC_FEEDER": str(bad)}, "DEMPC_FEEDER",
                   (SERVE, SCHEDULER, RERUN))


def test_an_operator_secret_too_short(tmp_path):
    env = {"DEMPC_OPERATOR_CLIENT_ID": "operator", "DEMPC_OPERATOR_CLIENT_SECRET": "short"}
    assert_refused(tmp_path, env, "DEMPC_OPERATOR_CLIENT_SECRET", (SERVE, SCHEDULER))


def test_a_value_that_is_not_a_number(tmp_path):
    assert_refused(tmp_path, {"DEMPC_HORIZON": "abc"}, "DEMPC_HORIZON", (SERVE, DEMO, RERUN))


def test_an_offer_floor_above_the_cap(tmp_path):
    env = {"DEMPC_OFFER_FLOOR_USD_PER_MWH": "3000", "DEMPC_OFFER_CAP_USD_PER_MWH": "2000"}
    assert_refused(tmp_path, env, "DEMPC_OFFER_FLOOR_USD_PER_MWH",
                   (SERVE, SCHEDULER, DEMO, UPGRADE, RERUN))


def test_a_ray_address_nobody_answers_at(tmp_path):
    with socket.socket() as s:  # a port just free on this machine: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert_refused(tmp_path, {"DEMPC_RAY_ADDRESS": f"127.0.0.1:{port}"}, "DEMPC_RAY_ADDRESS",
                   (SERVE, SCHEDULER, DEMO))


def test_db_upgrade_to_a_revision_that_does_not_exist_is_one_line_not_a_traceback(tmp_path):
    out = _run(tmp_path, {}, ("db", "upgrade", "BADREV"))
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.splitlines()) == 1, out.stderr
    assert out.stderr.startswith("dempc: db upgrade BADREV: Can't locate revision"), out.stderr
