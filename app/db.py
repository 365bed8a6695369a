"""The database: engine (SQLite pragmas: WAL, foreign keys, busy timeout), sessions, and
the Alembic upgrade that start-up and ``dempc db upgrade`` run."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.orm import Session, sessionmaker

import migrations

MIGRATIONS = Path(migrations.__file__).parent


def make_engine(url: str, pool_size: int = 5) -> Engine:
    """``pool_size``: connections kept open (the service: one per request it handles at
    once, and some for its runs, webhooks and streams); up to 10 more open when needed."""
    pool = {"pool_size": pool_size, "max_overflow": 10}
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30},
                               **pool)

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            if ":memory:" not in url:
                cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        return engine
    # No pre-ping (a round trip on every checkout: every request's): a connection found
    # broken in use (the server restarted) fails that one transaction and SQLAlchemy
    # drops every older connection of the pool, so the next requests reconnect.
    return create_engine(url, pool_recycle=3600, **pool)


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session whose work commits together or not at all."""
    with factory() as db, db.begin():
        yield db


def alembic_config(url: str) -> Any:
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str, revision: str = "head", attempts: int = 5) -> None:
    """Apply the migrations up to ``revision`` (an empty database gets every table).

    Several processes may start together: on PostgreSQL they take turns (an advisory lock in
    ``migrations/env.py``); on SQLite the one that loses the race fails, waits and tries
    again, and finds the database migrated."""
    import time

    from alembic import command
    from alembic.util import CommandError

    for k in range(attempts):
        try:
            command.upgrade(alembic_config(url), revision)
            return
        except CommandError:  # a revision that does not exist: no race, no retry
            raise
        except Exception:
            if k == attempts - 1:
                raise
            time.sleep(0.5 * (k + 1))


def open_existing(url: str) -> Engine:
    """The engine of a database that exists and is migrated; ValueError saying what to do."""
    from sqlalchemy.engine import make_url

    u = make_url(url)
    if u.get_backend_name() == "sqlite" and u.database not in (None, "", ":memory:"):
        if not Path(u.database).is_file():
            raise ValueError(f"DATABASE_URL: no database file {u.database}")
    engine = make_engine(url)
    if current_revision(engine) is None:
        raise ValueError(f"DATABASE_URL: {u.render_as_string(hide_password=True)} has no "
                         "market tables (run `dempc db upgrade`)")
    return engine


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        try:
            return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
        except Exception:
            return None


def backup_sqlite(url: str, path: str | Path, overwrite: bool = False) -> Path:
    """A consistent copy of the SQLite database of ``url`` at ``path``, taken online: SQLite's
    backup API copies every page under one read transaction (in WAL mode the service goes on
    writing meanwhile; what it commits after the copy began is not in it). The copy is
    written beside ``path``, checked (``PRAGMA quick_check``), made a single file (rollback
    journal, not WAL) and then renamed to ``path``: never a half-written file there.
    ValueError for a URL that is not a SQLite file, FileExistsError for an existing
    ``path`` unless ``overwrite``."""
    import os
    import sqlite3

    from sqlalchemy.engine import make_url

    u = make_url(url)
    if u.get_backend_name() != "sqlite":
        raise ValueError(f"{u.get_backend_name()}: backup_sqlite copies SQLite databases")
    if u.database in (None, "", ":memory:") or u.query.get("mode") == "memory":
        raise ValueError("DATABASE_URL: an in-memory SQLite database has no file to copy")
    source = Path(u.database)
    if not source.is_file():
        raise ValueError(f"DATABASE_URL: no database file {source}")
    target = Path(path)
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists")
    if target.exists() and target.resolve() == source.resolve():
        raise ValueError(f"{target} is the database itself")
    partial = target.with_name(f".{target.name}.partial-{os.getpid()}")
    partial.unlink(missing_ok=True)
    try:
        # Read-write, as the service opens it: a read-only connection would leave the -wal
        # and -shm files behind when it is the last one to close.
        src = sqlite3.connect(source, timeout=30)
        try:
            dst = sqlite3.connect(partial)
            try:
                src.backup(dst)  # every page in one step: one snapshot
                dst.execute("PRAGMA journal_mode=DELETE")
                check = dst.execute("PRAGMA quick_check").fetchone()[0]
                if check != "ok":
                    raise sqlite3.DatabaseError(f"the copy fails its check: {check}")
            finally:
                dst.close()
        finally:
            src.close()
        os.replace(partial, target)
    finally:
        partial.unlink(missing_ok=True)
    return target


def pg_dump_command(url: str, path: str | Path) -> str:
    """The ``pg_dump`` command that backs up the PostgreSQL database of ``url`` to ``path``
    (a libpq URL: no SQLAlchemy driver, no password; libpq reads that from PGPASSWORD or
    ~/.pgpass)."""
    import shlex

    from sqlalchemy.engine import URL, make_url

    u = make_url(url)
    u = URL.create("postgresql", username=u.username, host=u.host, port=u.port,
                   database=u.database, query=u.query)
    libpq = u.render_as_string(hide_password=False).replace("'", "'\\''")
    return f"pg_dump --format=custom --file {shlex.quote(str(path))} '{libpq}'"


@contextmanager
def scratch_schema(base_url: str, prefix: str) -> Iterator[str]:
    """The URL of a new, empty schema in ``base_url``'s PostgreSQL database (its own
    ``search_path``; ``application_name`` tags its connections), dropped afterwards with
    every connection still open to it: for tests and benchmarks."""
    import os
    import uuid

    from sqlalchemy.engine import make_url
    from sqlalchemy.pool import NullPool

    name = f"{prefix}_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    admin = create_engine(make_url(base_url), isolation_level="AUTOCOMMIT", poolclass=NullPool)
    with admin.connect() as conn:
        conn.execute(text(f'CREATE SCHEMA "{name}"'))
    url = make_url(base_url).update_query_dict({"options": f"-csearch_path={name}",
                                                "application_name": name})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                              "WHERE application_name = :n AND pid <> pg_backend_pid()"),
                         {"n": name})
            conn.execute(text(f'DROP SCHEMA "{name}" CASCADE'))
        admin.dispose()
