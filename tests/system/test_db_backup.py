"""``dempc db backup PATH``: a consistent copy of a SQLite market taken while it runs and
takes writes; for PostgreSQL the pg_dump command to use instead (exit 2)."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import threading
from typing import Any

from conftest import REPO
from market_api import STEP, T0, bid, market_client


def backup(url: str, *args: str) -> subprocess.CompletedProcess:
    """``dempc db backup`` in its own process (as an operator runs it beside the service)."""
    return subprocess.run([sys.executable, "-m", "app.cli", "db", "backup", *args], cwd=REPO,
                          env=os.environ | {"DATABASE_URL": url}, capture_output=True,
                          text=True, timeout=120)


def backup_here(url: str, *args: str) -> Any:
    """The same in this process (quicker, for the refusals)."""
    from typer.testing import CliRunner

    from app.cli import app

    return CliRunner().invoke(app, ["db", "backup", *args], env={"DATABASE_URL": url})


def test_backup_of_a_running_sqlite_market(tmp_path):
    copy = tmp_path / "backups" / "market-copy.db"
    copy.parent.mkdir()
    with market_client(tmp_path, method="centralized") as m:
        url = m.settings.database_url
        op = m.operator()
        parts = [m.register(bus) for bus in (2, 3, 6)]
        heads = [m.login(p) for p in parts]
        for h in heads:
            r = m.client.post("/v1/bids", json={"bids": [bid(T0 + k * STEP) for k in range(4)]},
                              headers=h)
            assert r.status_code == 201, r.text
        run = m.clear()
        assert run["status"] == "succeeded", run["failure_reason"]
        before = {b["id"] for b in m.client.get("/v1/bids", params={"limit": 1000},
                                                headers=op).json()["items"]}
        # The service keeps taking bids while the copy is made.
        stop, during = threading.Event(), []

        def write() -> None:
            k = 0
            while not stop.is_set():
                r = m.client.post("/v1/bids", json=bid(T0 + (10 + k % 20) * STEP),
                                  headers=heads[k % 3])
                assert r.status_code == 201, r.text
                during.append(r.json()["bids"][0]["id"])
                k += 1

        writer = threading.Thread(target=write, daemon=True)
        writer.start()
        try:
            out = backup(url, str(copy))
        finally:
            stop.set()
            writer.join(timeout=60)
        assert out.returncode == 0, out.stderr
        assert f"to {copy}" in out.stdout
        assert during, "no bid was written during the backup"

        again = backup_here(url, str(copy))  # an existing PATH is not overwritten ...
        assert again.exit_code == 2 and "exists (--force overwrites it)" in again.stderr
        assert copy.stat().st_size > 0

    db = sqlite3.connect(copy)
    try:
        assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        assert db.execute("PRAGMA journal_mode").fetchone() == ("delete",)  # one file
        ids = {i for (i,) in db.execute("SELECT id FROM bids")}
        assert before <= ids  # everything committed before the copy began ...
        assert ids - before <= set(during)  # ... and at most what came in meanwhile
        assert db.execute("SELECT count(*) FROM participants").fetchone() == (3,)
        assert db.execute("SELECT status FROM runs WHERE id = ?", (run["id"],)).fetchone() \
            == ("succeeded",)
        assert db.execute("SELECT count(*) FROM bus_results WHERE run_id = ?",
                          (run["id"],)).fetchone()[0] > 0
        (revision,) = db.execute("SELECT version_num FROM alembic_version").fetchone()
    finally:
        db.close()
    src = sqlite3.connect(tmp_path / "market.db")
    try:
        assert src.execute("SELECT version_num FROM alembic_version").fetchone() == (revision,)
    finally:
        src.close()
    assert not [p for p in copy.parent.iterdir() if p != copy]  # no partial file left

    # ... unless --force; and the copy serves as a market again.
    forced = backup_here(url, str(copy), "--force")
    assert forced.exit_code == 0, forced.output
    with market_client(tmp_path, database_url=f"sqlite:///{copy}", method="centralized") as m:
        got = m.client.get("/v1/bids", params={"limit": 1000}, headers=m.operator()).json()
        assert before <= {b["id"] for b in got["items"]}


def test_backup_of_postgresql_says_to_use_pg_dump(tmp_path):
    target = tmp_path / "market.dump"
    out = backup_here("postgresql+psycopg://market:s3cret@db.example:5432/dempc", str(target))
    assert out.exit_code == 2, out.output
    assert (f"pg_dump --format=custom --file {target} "
            "'postgresql://market@db.example:5432/dempc'") in out.stderr
    assert "s3cret" not in out.stderr and "Traceback" not in out.stderr
    assert not target.exists()


def test_backup_of_a_missing_sqlite_file_is_refused(tmp_path):
    out = backup_here(f"sqlite:///{tmp_path / 'nothing.db'}", str(tmp_path / "copy.db"))
    assert out.exit_code == 2 and "no database file" in out.stderr, out.output
    assert not (tmp_path / "nothing.db").exists() and not (tmp_path / "copy.db").exists()
