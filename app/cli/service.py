"""The service's commands of ``dempc``: ``serve`` (the API and the market clock),
``scheduler`` (the clock alone), ``demo``, ``rerun`` and ``db upgrade`` / ``db backup``; the
service's structured logs; the settings from the environment, where a setting the service
cannot start with is one line naming its variable and exit code 2."""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, TypeVar
from zoneinfo import ZoneInfo

import typer

from app.cli.common import fail, stdout_to_stderr
from app.settings import DEFAULT_TIMEZONE
from solver.network import CaseError
from solver.results import json_safe

if TYPE_CHECKING:
    from pydantic_core import ErrorDetails
    from sqlalchemy.engine import Engine

    from app.settings import Settings

log = logging.getLogger("dempc")
T = TypeVar("T")

db_app = typer.Typer(help="The service's database (DATABASE_URL).", no_args_is_help=True)


class _JsonLogs(logging.Formatter):
    """One JSON object per line: time, level, logger, message (structured logs)."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {"time": datetime.fromtimestamp(record.created).astimezone().isoformat(),
                 "level": record.levelname.lower(), "logger": record.name,
                 "message": record.getMessage()}
        for key in ("run_id", "interval_start", "status", "price_source", "attempts"):
            if hasattr(record, key):
                entry[key] = getattr(record, key)
        if record.exc_info:
            entry["error"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def service_logging() -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonLogs())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)
    logging.getLogger("alembic.runtime.plugins").setLevel(logging.WARNING)
    logging.getLogger("dempc.aladin").setLevel(logging.WARNING)  # per iteration: in history
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True


def _bad_setting(message: str) -> NoReturn:
    """A setting the process cannot start with: one line on stderr (``dempc: VARIABLE:
    what is wrong``), exit code 2."""
    fail(" ".join(message.split()), 2)


def _database_env() -> str:
    """The variable the database URL came from: DATABASE_URL (or DEMPC_DATABASE_URL, when
    only that one is set)."""
    only_dempc = "DATABASE_URL" not in os.environ and "DEMPC_DATABASE_URL" in os.environ
    return "DEMPC_DATABASE_URL" if only_dempc else "DATABASE_URL"


def _setting_env(field: str) -> str:
    """The environment variable of a Settings field or alias (a pydantic error's ``loc``)."""
    if field in ("database_url", "DATABASE_URL", "DEMPC_DATABASE_URL"):
        return _database_env()
    return field if field.isupper() else f"DEMPC_{field.upper()}"


def _setting_problem(error: ErrorDetails) -> str:
    """``VARIABLE: message`` of one pydantic error of Settings."""
    msg = error["msg"].removeprefix("Value error, ")
    if not error["loc"]:  # a model validator's: its message names the variables
        return msg
    name = _setting_env(str(error["loc"][0]))
    if error["type"] != "value_error" and name != "DEMPC_OPERATOR_CLIENT_SECRET":
        msg += f" (got {error.get('input')!r})"  # pydantic's own words do not say
    return msg if msg.startswith(name) else f"{name}: {msg}"


def settings_from_env(**fixed: Any) -> Settings:
    """The settings from the environment (``fixed``: values the command sets itself); any
    that is wrong is one line naming its variable and exit code 2, not a traceback."""
    from pydantic import ValidationError

    from app.settings import Settings  # pydantic-settings kept out of solve / simulate

    try:
        return Settings(**fixed)
    except ValidationError as exc:
        _bad_setting("; ".join(_setting_problem(e) for e in exc.errors()))


def _check_market(s: Settings) -> None:
    """Check first what ``open_market`` refuses only after migrating the database (and
    logging that), so a bad setting is the only line on stderr."""
    from app.auth import MIN_SECRET_LENGTH
    from app.market.clearing import ClearingEngine

    secret = s.operator_client_secret
    if s.operator_client_id and secret and len(secret) < MIN_SECRET_LENGTH:
        _bad_setting(f"DEMPC_OPERATOR_CLIENT_SECRET: needs at least {MIN_SECRET_LENGTH} "
                     f"characters (it has {len(secret)})")
    if s.ray_address and s.method != "centralized":  # where ClearingEngine would connect
        try:
            ClearingEngine._check_reachable(s.ray_address)
        except ValueError as exc:
            _bad_setting(str(exc))


def _database_error(s: Settings, exc: Exception) -> NoReturn:
    """The database of the URL could not be opened (SQLAlchemy's OperationalError)."""
    reason = str(getattr(exc, "orig", None) or exc).splitlines()[0]
    _bad_setting(f"{_database_env()}: cannot open {_safe_url(s.database_url)}: {reason}")


def _open_existing(s: Settings) -> Engine:
    """The engine of the settings' migrated database; exit 2 naming DATABASE_URL if not."""
    from sqlalchemy.exc import OperationalError

    from app.db import open_existing

    try:
        return open_existing(s.database_url)
    except ValueError as exc:  # its message names DATABASE_URL
        _bad_setting(str(exc))
    except OperationalError as exc:
        _database_error(s, exc)


@db_app.command("upgrade")
def db_upgrade(revision: Annotated[str, typer.Argument(help="Alembic revision")] = "head"
               ) -> None:
    """Apply the database migrations (an empty database gets every table)."""
    from alembic.util import CommandError
    from sqlalchemy.exc import OperationalError

    from app.db import upgrade

    s = settings_from_env()
    try:
        upgrade(s.database_url, revision)
    except OperationalError as exc:
        _database_error(s, exc)
    except CommandError as exc:
        fail(f"db upgrade {revision}: {exc} (the revisions: migrations/versions, "
             "or head)", 2)
    typer.echo(f"dempc: database at revision {revision}: {_safe_url(s.database_url)}")


def _safe_url(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


@db_app.command("backup")
def db_backup(
    path: Annotated[Path, typer.Argument(help="Where to write the copy")],
    force: Annotated[bool, typer.Option("--force", help="Overwrite PATH if it exists")] = False,
) -> None:
    """A consistent copy of the SQLite database, taken while the service runs (SQLite's
    online backup API). For PostgreSQL it prints the pg_dump command to use instead."""
    import sqlite3

    from sqlalchemy.engine import make_url

    from app.db import backup_sqlite, pg_dump_command

    s = settings_from_env()
    backend = make_url(s.database_url).get_backend_name()
    if backend == "postgresql":
        fail("db backup copies SQLite databases; back up PostgreSQL with pg_dump:\n  "
              + pg_dump_command(s.database_url, path), 2)
    if backend != "sqlite":
        fail(f"db backup copies SQLite databases, not {backend}: use the database's own "
              "backup tool", 2)
    try:
        out = backup_sqlite(s.database_url, path, overwrite=force)
    except FileExistsError:
        fail(f"{path} exists (--force overwrites it)", 2)
    except ValueError as exc:
        fail(str(exc), 2)
    except (sqlite3.Error, OSError) as exc:
        fail(f"the backup failed: {exc}", 1)
    typer.echo(f"dempc: backed up {_safe_url(s.database_url)} to {out} "
               f"({out.stat().st_size:,} bytes)")


def _replay_clock(replay: str, start: str, speed: float, tz: str, lead_s: float):  # noqa: ANN202
    """The simulated clock of a replay of day ``replay`` from local ``start``: it begins
    five minutes before the first interval, so devices can bid for it."""
    from datetime import timedelta

    from app.clock import ReplayClock, SetClock

    try:
        day = datetime.strptime(replay, "%Y-%m-%d")
    except ValueError:
        fail(f"--replay: expected a day YYYY-MM-DD, got {replay!r}", 2)
    try:
        hh, mm = (int(x) for x in start.split(":"))
        first = day.replace(hour=hh, minute=mm, tzinfo=ZoneInfo(tz))
    except ValueError:
        fail(f"--start: expected HH:MM, got {start!r}", 2)
    if first.minute % 5:
        fail(f"--start: {start} is not on the 5-minute grid", 2)
    if speed < 0:
        fail("--speed: 0 (as fast as the solves allow) or more", 2)
    begin = first - timedelta(minutes=5)
    return SetClock(begin) if speed == 0 else ReplayClock(begin, speed)


def _market_setup(replay: str | None, start: str, speed: float, scheduler: bool
                  ):  # noqa: ANN202
    """Settings and clock of a service process (a replay gets a fresh temporary database
    unless DATABASE_URL is set, so it never collides with another or with ./dempc.db)."""
    import tempfile

    s = settings_from_env()
    clock = None
    update: dict = {"scheduler": scheduler}
    if replay is not None:
        clock = _replay_clock(replay, start, speed, s.timezone, s.gate_lead_seconds)
        if not ({"DATABASE_URL", "DEMPC_DATABASE_URL"} & set(os.environ)):
            folder = tempfile.mkdtemp(prefix="dempc-replay-")
            update["database_url"] = f"sqlite:///{Path(folder) / 'replay.db'}"
    return s.model_copy(update=update), clock


def _started(s: Settings, start: Callable[[], T]) -> T:
    """Start the market (``create_app`` / ``open_market`` of ``s``); a bad feeder file,
    database or setting is one line naming its variable and exit code 2, not a traceback."""
    from sqlalchemy.exc import OperationalError

    _check_market(s)
    try:
        return start()
    except CaseError as exc:
        _bad_setting(f"DEMPC_FEEDER: {exc}")
    except OperationalError as exc:
        _database_error(s, exc)
    except ValueError as exc:  # open_market's messages name the variable
        _bad_setting(str(exc))


ReplayOpt = Annotated[str | None, typer.Option(
    "--replay", help="Run the market on a simulated clock over this day (YYYY-MM-DD)")]
StartOpt = Annotated[str, typer.Option("--start", help="With --replay: the first interval, "
                                       "HH:MM local time")]
SpeedOpt = Annotated[float, typer.Option("--speed", help="With --replay: simulated seconds "
                                         "per wall second (0: as fast as the solves allow)")]


def serve(
    host: Annotated[str, typer.Option(help="Interface to listen on")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port (0: any free one)")] = 8000,
    replay: ReplayOpt = None,
    start: StartOpt = "00:00",
    speed: SpeedOpt = 60.0,
    no_scheduler: Annotated[bool, typer.Option(
        "--no-scheduler", help="Serve the API only (run `dempc scheduler` elsewhere)")] = False,
) -> None:
    """Run the market service: the REST API under /v1 (docs at /docs) and the 5-minute
    market clock. Settings come from the environment: DATABASE_URL, DEMPC_FEEDER,
    DEMPC_OPERATOR_CLIENT_ID, ... (README)."""
    import uvicorn

    from app.main import create_app

    service_logging()
    s, clock = _market_setup(replay, start, speed, not no_scheduler)
    api = _started(s, lambda: create_app(s, clock))
    what = f"replay of {replay} from {start} at speed {speed:g}" if replay else "wall clock"
    log.info("dempc-market: feeder %s, database %s, %s, API docs at http://%s:%d/docs",
             s.feeder, _safe_url(s.database_url), what, host, port)
    uvicorn.run(api, host=host, port=port, log_config=None)


def scheduler(
    replay: ReplayOpt = None,
    start: StartOpt = "00:00",
    speed: SpeedOpt = 60.0,
) -> None:
    """Run only the market clock (no API): for deployments that serve the API with
    `dempc serve --no-scheduler` and clear the market in another process."""
    import signal
    import threading

    from app.runtime import open_market
    from app.scheduler import Scheduler

    service_logging()
    s, clock = _market_setup(replay, start, speed, True)
    market = _started(s, lambda: open_market(s, clock))
    wait = tuple(w.strip() for w in s.replay_wait_for.split(",") if w.strip())
    sched = Scheduler(market, wait_for=wait)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    log.info("dempc-market scheduler: feeder %s, database %s", s.feeder,
             _safe_url(s.database_url))
    sched.start()
    try:
        while not done.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    sched.stop()
    market.close()


def demo(
    intervals: Annotated[int, typer.Option(help="Stop after this many cleared intervals")] = 24,
    start: Annotated[str, typer.Option(help="The first interval, HH:MM local time")] = "11:00",
    speed: Annotated[float, typer.Option(help="Simulated seconds per wall second (0: as "
                                         "fast as the solves allow)")] = 60.0,
    date: Annotated[str, typer.Option(help="The replayed day")] = "2026-07-15",
    hold: Annotated[bool, typer.Option("--hold", help="Then keep the market going (its "
                                       "dashboard open) until Ctrl-C")] = False,
    paper: Annotated[bool, typer.Option("--paper", help="The paper's seven flexible loads "
                                        "alone (no battery, no generator): the market "
                                        "then clears what dempc simulate does")] = False,
) -> None:
    """The market running by itself on the shipped day: the service on a replay clock and
    simulated devices (7 flexible loads, a battery and a generator, an operator feed, a
    field simulator) that speak HTTP only. Prints one line per cleared interval, the
    dashboard's address and a summary."""
    from app.demo import run_demo

    if intervals < 1:
        fail("--intervals: at least 1", 2)
    _replay_clock(date, start, speed, DEFAULT_TIMEZONE, 60.0)  # checks the options
    # The service's other settings come from the environment: check them here (its own
    # failure to start would be its log), all but those run_demo sets itself.
    _check_market(settings_from_env(database_url="sqlite://", feeder="lebanon13",
                            operator_client_id=None, operator_client_secret=None))
    try:
        summary = run_demo(intervals, start, speed, date, out=typer.echo, hold=hold,
                           paper=paper)
    except RuntimeError as exc:
        fail(str(exc), 1)
    if summary["succeeded"] < summary["intervals"]:
        raise typer.Exit(1)


def rerun(
    run_id: Annotated[int, typer.Argument(help="The run to solve again")],
    method: Annotated[str | None, typer.Option(
        help="Solve with this method (default: the one its stored prices came from)")] = None,
    tolerance: Annotated[float, typer.Option(
        min=0.0, help="The largest |LMP - stored| ($/MWh) that still counts as the same "
        "prices")] = 1e-3,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object on stdout")] = False,
) -> None:
    """Solve a stored run's recorded inputs again and report the difference from its stored
    prices. Exit codes: 0 the prices are reproduced (every LMP within --tolerance), 1 the
    re-solve failed or an LMP differs by more, 2 bad input (no such run, or one without
    prices of its own: failed, missed, priced from the previous plan; a bad setting)."""
    from app.db import session_factory
    from app.feeder import load_feeder
    from app.market.errors import MarketError
    from app.market.rerun import rerun as do_rerun

    s = settings_from_env()
    try:
        feeder = load_feeder(s.feeder, s.timezone)
    except CaseError as exc:
        _bad_setting(f"DEMPC_FEEDER: {exc}")
    factory = session_factory(_open_existing(s))
    try:
        with factory() as db, stdout_to_stderr():
            rep = do_rerun(db, feeder, run_id, method)
    except (CaseError, MarketError, ValueError) as exc:
        fail(str(exc), 2)
    diff = rep["max_lmp_difference_usd_per_mwh"]
    reproduced = bool(rep["solved"] and diff is not None and diff <= tolerance)
    rep |= {"tolerance_usd_per_mwh": tolerance, "reproduced": reproduced}
    if as_json:
        typer.echo(json.dumps(json_safe(rep), allow_nan=False))
    else:
        typer.echo(f"run {rep['run_id']} ({rep['interval_start']}, stored {rep['stored_status']}"
                   f", prices from {rep['stored_price_source']}): {rep['method']} "
                   f"{rep['status']} in {rep['iterations']} iterations")
        if rep["solved"]:
            typer.echo(f"  max |LMP - stored|: {diff:.3e} $/MWh (tolerance {tolerance:g})")
            typer.echo("  max |VG - stored|:  "
                       f"{rep['max_virtual_generation_difference_mw']:.3e} MW")
            typer.echo("  max |generators' and batteries' dispatch - stored|: "
                       f"{rep['max_device_difference_mw']:.3e} MW")
    if not rep["solved"]:
        fail(f"run {run_id}: the re-solve did not succeed ({rep['method']}: status "
              f"{rep['status']}), so there is no difference to report", 1)
    if not reproduced:
        fail(f"run {run_id}: max |LMP - stored| is {diff:.3e} $/MWh, more than --tolerance "
              f"{tolerance:g}", 1)
