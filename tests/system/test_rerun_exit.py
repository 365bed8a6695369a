"""`dempc rerun RUN_ID`'s exit code says whether the stored prices were reproduced.

One centralized run of lebanon13 is cleared and stored (SQLite); each test re-solves a copy
of that database, some with the run's stored record changed first: its inputs made
infeasible (the re-solve fails: exit 1, and no difference claimed), one stored LMP moved by
+10 $/MWh (exit 1 naming the difference, unless --tolerance covers it), the run marked failed
(no stored prices: exit 2).
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO
from market_api import market_client
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from app.models import BusResult, Run


@pytest.fixture(scope="module")
def stored_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A database holding one succeeded centralized run, and the run's id."""
    folder = tmp_path_factory.mktemp("rerun")
    with market_client(folder, method="centralized") as m:
        run = m.clear()
    assert run["status"] == "succeeded" and run["price_source"] == "centralized", run
    return folder / "market.db", run["id"]


@pytest.fixture
def database(stored_run: tuple[Path, int], tmp_path: Path) -> tuple[str, int]:
    """A copy of the stored run's database (SQLite's backup API: WAL pages included)."""
    source, run_id = stored_run
    copy = tmp_path / "copy.db"
    with sqlite3.connect(source) as src, sqlite3.connect(copy) as dst:
        src.backup(dst)
    return f"sqlite:///{copy}", run_id


def _rerun(url: str, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items()
           if not (k.startswith("DEMPC_") or k == "DATABASE_URL")} | {"DATABASE_URL": url}
    return subprocess.run([sys.executable, "-m", "app.cli", "rerun", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)


def _edit_run(url: str, run_id: int, edit) -> None:  # noqa: ANN001 - edit(session, run)
    engine = create_engine(url)
    with Session(engine) as db, db.begin():
        edit(db, db.get(Run, run_id))
    engine.dispose()


def test_a_reproduced_run_exits_0_with_a_small_difference(database):
    url, run_id = database
    out = _rerun(url, str(run_id), "--json", "--tolerance", "1e-3")
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["solved"] and rep["reproduced"] and rep["method"] == "centralized"
    assert rep["tolerance_usd_per_mwh"] == 1e-3
    assert 0 <= rep["max_lmp_difference_usd_per_mwh"] <= 1e-6, rep


def test_a_failed_re_solve_exits_1_without_a_difference(database):
    url, run_id = database

    def infeasible(db: Session, run: Run) -> None:
        # 50 MW at bus 6 in every interval: more than the substation can import (10 MW).
        rec = json.loads(json.dumps(run.inputs))
        for f in rec["forecasts"]:
            if f["bus"] == 6 and f["quantity"] == "load_p_mw":
                f["value"] = 50.0
        run.inputs = rec

    _edit_run(url, run_id, infeasible)
    out = _rerun(url, str(run_id), "--json")
    assert out.returncode == 1, (out.stdout, out.stderr)
    rep = json.loads(out.stdout)
    assert rep["status"] != "optimal" and rep["solved"] is False and not rep["reproduced"]
    assert rep["max_lmp_difference_usd_per_mwh"] is None, rep
    assert rep["status"] in out.stderr and "did not succeed" in out.stderr, out.stderr
    text = _rerun(url, str(run_id))
    assert text.returncode == 1 and "max |LMP" not in text.stdout, text.stdout


def test_a_tampered_stored_price_exits_1_naming_the_difference(database):
    url, run_id = database

    def tamper(db: Session, run: Run) -> None:
        row = db.scalars(select(BusResult).where(BusResult.run_id == run.id)
                         .order_by(BusResult.interval_start, BusResult.bus).limit(1)).one()
        row.lmp_usd_per_mwh += 10.0

    _edit_run(url, run_id, tamper)
    out = _rerun(url, str(run_id))
    assert out.returncode == 1, (out.stdout, out.stderr)
    assert "1.000e+01 $/MWh" in out.stderr and "--tolerance" in out.stderr, out.stderr
    assert "max |LMP - stored|: 1.000e+01 $/MWh" in out.stdout, out.stdout
    wide = _rerun(url, str(run_id), "--json", "--tolerance", "11")
    assert wide.returncode == 0, wide.stderr
    assert abs(json.loads(wide.stdout)["max_lmp_difference_usd_per_mwh"] - 10.0) < 1e-6


def test_a_run_without_stored_prices_exits_2(database):
    url, run_id = database

    def failed(db: Session, run: Run) -> None:
        run.status = "failed"

    _edit_run(url, run_id, failed)
    out = _rerun(url, str(run_id))
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert out.stderr == f"dempc: run {run_id} (failed) has no stored prices to compare with\n"
