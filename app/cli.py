"""The ``dempc`` command: solve the EMPC ACOPF of a case from the command line, and run the
market service (serve, scheduler, demo, db, rerun; a bad setting of it: one line, exit 2)."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, TypeVar
from zoneinfo import ZoneInfo

import click
import numpy as np
import typer

from app.settings import DEFAULT_TIMEZONE
from solver.cases import case_profiles_path, load_case
from solver.inputs import Profiles, constant_profiles, read_profiles, window
from solver.network import CaseError, Network
from solver.results import EmpcResult, json_safe

if TYPE_CHECKING:
    from pydantic_core import ErrorDetails
    from sqlalchemy.engine import Engine

    from app.settings import Settings

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help=(
        "dempc-market: a transactive energy market for a Community Choice Aggregator. "
        "Solves the economic MPC multi-period AC optimal power flow of a feeder "
        "(centralized IPOPT, or distributed over control areas with ALADIN) and reports "
        "dispatch, locational marginal prices and cleared demand response."
    ),
)
log = logging.getLogger("dempc")
T = TypeVar("T")
LOCAL_TZ = ZoneInfo(DEFAULT_TIMEZONE)  # the shipped profiles' day


@app.callback()
def _root() -> None:
    """dempc-market command line."""


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Native libraries (IPOPT, BLAS error handlers) write to file descriptor 1; keep stdout
    for the command's own output (the --json object) by pointing fd 1 at stderr meanwhile."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _fail(message: str, code: int) -> NoReturn:
    typer.echo(f"dempc: {message}", err=True)
    raise typer.Exit(code)


def _start_index(start: str | None, prof: Profiles) -> int:
    """Interval index of HH:MM (default: now, the shipped feeder's time) in the profile day."""
    if start is None:
        now = datetime.now(LOCAL_TZ)
        minutes = now.hour * 60 + now.minute
    else:
        try:
            hh, mm = start.split(":")
            minutes = int(hh) * 60 + int(mm)
            if not (0 <= int(hh) < 24 and 0 <= int(mm) < 60):
                raise ValueError
        except ValueError:
            _fail(f"--start: expected HH:MM, got {start!r}", 2)
    return int(minutes // prof.step_minutes) % prof.n


def load_case_and_profiles(
    case: str, profiles: Path | None, horizon: int, step_minutes: float | None
) -> tuple[Network, Profiles]:
    net = load_case(case)
    for note in net.notes:  # what the case holds that the model leaves out
        log.warning("warning: %s", note)
    path = profiles or case_profiles_path(case)
    if path is not None:
        prof = read_profiles(path, net)
        if step_minutes is not None and abs(step_minutes - prof.step_minutes) > 1e-9:
            raise CaseError(
                f"{path}: profiles are in {prof.step_minutes:g}-minute steps, "
                f"--step-minutes {step_minutes:g} asked"
            )
    else:
        prof = constant_profiles(net, max(horizon, 1), step_minutes or 5.0)
    return net, prof


def _table(net: Network, res: EmpcResult, prof: Profiles, start: int) -> str:
    lines = [
        f"{net.name}: {res.method} EMPC ACOPF, {res.T} x {prof.step_minutes:g} min, "
        f"status {res.status}, J = {res.objective:,.2f} $/h summed, "
        f"{res.iterations} iterations, {res.solve_seconds:.3f} s",
        "",
        f"{'interval':<16}{'demand MW':>10}{'gen MW':>10}{'VG MW':>8}{'loss %':>8}"
        f"{'min |V|':>9}{'LMP min':>9}{'LMP max':>9}",
    ]
    for k in range(res.T):
        ts = prof.timestamps[(start + k) % prof.n] or f"k={k}"
        label = ts[11:16] if len(ts) >= 16 else ts
        lines.append(
            f"{label:<16}{res.demand_mw[k]:>10.3f}{res.pg_mw[k].sum():>10.3f}"
            f"{res.pvg_mw[k].sum():>8.3f}{res.loss_pct()[k]:>8.2f}{res.vm_pu[k].min():>9.4f}"
            f"{res.lmp_usd_per_mwh[k].min():>9.2f}{res.lmp_usd_per_mwh[k].max():>9.2f}"
        )
    lines += ["", "first interval, per bus:", f"{'bus':>5}{'area':>6}{'|V| pu':>9}"
              f"{'angle deg':>11}{'LMP $/MWh':>11}{'LMP_Q $/Mvarh':>15}"]
    for i in range(net.n_bus):
        lines.append(
            f"{net.buses.ids[i]:>5}{net.buses.area[i]:>6}{res.vm_pu[0, i]:>9.4f}"
            f"{res.va_deg[0, i]:>11.3f}{res.lmp_usd_per_mwh[0, i]:>11.2f}"
            f"{res.lmp_q_usd_per_mvarh[0, i]:>15.2f}"
        )
    if net.demand.n:
        lines += ["", "cleared demand response (virtual generation), first interval:"]
        for d in range(net.demand.n):
            lines.append(
                f"  {net.demand.ids[d]:<6} bus {net.buses.ids[net.demand.bus[d]]:>3}: "
                f"{res.pvg_mw[0, d] * 1000:8.1f} kW"
            )
    return "\n".join(lines)


DISTRIBUTED = ("aladin", "admm")


def _load_checked(
    case: str, profiles: Path | None, horizon: int, step_minutes: float | None,
    methods: tuple[str, ...], executor: str, areas: int | None,
) -> tuple[Network, Profiles]:
    """The case and profiles, split by ``--areas K`` if given (a K-way graph split instead
    of BUS_AREA), with the area map checked for distributed methods; exit 2 on bad input."""
    from solver.aladin import check_area_map
    from solver.network import graph_areas

    if executor not in ("serial", "process", "ray"):
        _fail(f"--executor: unknown executor {executor!r} (serial, process, ray)", 2)
    try:
        net, prof = load_case_and_profiles(case, profiles, horizon, step_minutes)
        net = net.with_areas(graph_areas(net, areas)) if areas else net
        if any(m in DISTRIBUTED for m in methods):
            check_area_map(net)
    except CaseError as exc:
        _fail(str(exc), 2)
    return net, prof


# Options that `solve` and `simulate` share.
HorizonOpt = Annotated[int, typer.Option("--horizon", "-T", min=1, help="intervals T")]
ProfilesOpt = Annotated[Path | None, typer.Option(help="profile CSV (default: the case's)")]
ExecutorOpt = Annotated[str | None, typer.Option(
    help="area agents: serial, process or ray (default: ray with --ray-address or "
    "DEMPC_RAY_ADDRESS set, else serial)")]


def _executor(executor: str | None, ray_address: str | None) -> str:
    """--executor as given, else ray when a cluster is named, else serial."""
    if executor is not None:
        return executor
    return "ray" if (ray_address or os.environ.get("DEMPC_RAY_ADDRESS", "").strip()) \
        else "serial"
RayAddressOpt = Annotated[
    str | None, typer.Option(help="existing Ray cluster (default: DEMPC_RAY_ADDRESS or local)")
]
AreasOpt = Annotated[
    int | None, typer.Option(help="split into K areas by the bus graph (not BUS_AREA)", min=2)
]
MaxIterOpt = Annotated[
    int | None, typer.Option(help="outer iteration limit (aladin 50, admm 1000)", min=1)
]


@app.command()
def solve(
    case: Annotated[str, typer.Argument(help="a .m (MATPOWER) or .json case, or 'lebanon13'")],
    method: Annotated[str, typer.Option(help="centralized, aladin or admm")] = "centralized",
    horizon: HorizonOpt = 5,
    step_minutes: Annotated[
        float | None, typer.Option(help="interval length (default: the profiles' step, or 5)")
    ] = None,
    profiles: ProfilesOpt = None,
    start: Annotated[
        str | None, typer.Option(help="HH:MM of the first interval (default: now, New York)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    executor: ExecutorOpt = None,
    ray_address: RayAddressOpt = None,
    areas: AreasOpt = None,
    max_iter: MaxIterOpt = None,
    history: Annotated[Path | None, typer.Option(help="iteration history (.csv/.json)")] = None,
    plot: Annotated[Path | None, typer.Option(help="convergence plot (.png)")] = None,
) -> None:
    """Solve the EMPC ACOPF of CASE over the next T intervals and print the result."""
    from solver.mpc import METHODS, make_solver

    if method not in METHODS:
        _fail(f"--method: unknown method {method!r} ({', '.join(METHODS)})", 2)
    executor = _executor(executor, ray_address)
    net, prof = _load_checked(case, profiles, horizon, step_minutes, (method,), executor, areas)
    k0 = _start_index(start, prof) if prof.timestamps[0] else 0
    inp = window(net, prof, k0, horizon)
    with _stdout_to_stderr():
        solver = make_solver(method, net, horizon, inp.dt_h, executor, ray_address, max_iter)
        try:
            res = solver.solve(inp)
        finally:
            solver.close()
        if method in DISTRIBUTED and (history or plot):
            from solver.centralized import CentralizedSolver
            from solver.reports import plot_convergence, write_history

            if history:
                write_history(res, history)
            if plot:
                ref = CentralizedSolver(net, horizon, inp.dt_h).solve(inp)
                plot_convergence(res, plot, ref.objective if ref.ok else None)
    if as_json:
        typer.echo(json.dumps(res.to_dict(net), allow_nan=False))
    else:
        typer.echo(_table(net, res, prof, k0))
    if not res.ok:
        _fail(f"the solve failed: {res.status} ({res.message})", 1)


@app.command()
def simulate(
    case: Annotated[str, typer.Argument(help="a .m or .json case, or 'lebanon13'")] = "lebanon13",
    date: Annotated[
        str | None, typer.Option(help="day of the profiles, YYYY-MM-DD (default: the case's)")
    ] = None,
    method: Annotated[str, typer.Option(help="aladin, centralized, admm or both")] = "both",
    steps: Annotated[int, typer.Option(help="MPC steps (288 = a day of 5 minutes)", min=1)] = 288,
    start: Annotated[str, typer.Option(help="HH:MM of the first step")] = "00:00",
    horizon: HorizonOpt = 5,
    profiles: ProfilesOpt = None,
    forecast_error: Annotated[
        float, typer.Option(help="relative std of realized load and solar", min=0.0)
    ] = 0.0,
    seed: Annotated[int, typer.Option(help="seed of the forecast error")] = 0,
    executor: ExecutorOpt = None,
    ray_address: RayAddressOpt = None,
    areas: AreasOpt = None,
    max_iter: MaxIterOpt = None,
    out: Annotated[Path, typer.Option(help="output directory")] = Path("simulation"),
    as_json: Annotated[bool, typer.Option("--json", help="print summary.json on stdout")] = False,
) -> None:
    """Run the EMPC closed loop over the day (solve, apply interval 0 to the plant's power
    flow, measure, shift) and write series.csv, summary.json, figures and index.html."""
    from solver.mpc import METHODS, MpcSettings, MpcStep
    from solver.reports import write_simulation
    from solver.simulation import simulate as run_simulation
    from solver.simulation import summarize

    methods = ("centralized", "aladin") if method == "both" else (method,)
    if any(m not in METHODS for m in methods):
        _fail(f"--method: unknown method {method!r} ({', '.join(METHODS)}, both)", 2)
    executor = _executor(executor, ray_address)
    net, prof = _load_checked(case, profiles, horizon, None, methods, executor, areas)
    day = (prof.timestamps[0] or "")[:10]
    if date is not None and day and date != day:
        where = profiles or case_profiles_path(case)
        _fail(f"--date {date}: {where} holds {day} (pass --profiles for another day)", 2)
    k0 = _start_index(start, prof) if prof.timestamps[0] else 0
    settings = MpcSettings(horizon=horizon, steps=steps, start=k0,
                           forecast_error=forecast_error, seed=seed)
    total = steps * len(methods)
    tty = sys.stderr.isatty()  # the bar hides itself off a terminal: print a line per 2 h
    with click.progressbar(length=total, label="simulating", file=sys.stderr,
                           show_eta=True, item_show_func=lambda s: s) as bar:

        def progress(m: str, rec: MpcStep) -> None:
            r = rec.result
            when = rec.timestamp[11:16] or str(rec.k)
            note = "" if r.ok else f" {r.status}"
            line = f"{m} {when} {rec.seconds:.2f} s/step, {r.iterations} it{note}"
            bar.update(1, line)
            if not tty and (rec.step % 24 == 0 or rec.step == steps - 1 or note):
                typer.echo(f"  step {rec.step + 1}/{steps}: {line}", err=True)

        with _stdout_to_stderr():
            sim = run_simulation(net, prof, methods, settings, executor, ray_address, progress,
                                 max_iter)
    summary = summarize(sim)
    paths = write_simulation(sim, summary, out)
    if as_json:
        typer.echo(json.dumps(json_safe(summary), allow_nan=False))
    else:
        typer.echo(_sim_table(summary))
        typer.echo(f"wrote {len(paths)} files to {out}/ (open {out / 'index.html'})")
    if summary["failed_steps"]:
        log.warning("%d steps failed (shown in series.csv and the summary)",
                    summary["failed_steps"])


def _sim_table(summary: dict) -> str:
    per = summary["per_method"]
    keys = ["steps", "failed_steps", "iterations_mean", "iterations_max",
            "max_consensus_violation", "loss_pct_min", "loss_pct_max", "loss_pct_at_peak",
            "virtual_generation_mwh", "total_cost_usd", "max_voltage_violation_pu",
            "max_q_violation_mvar", "max_flow_violation_mva", "seconds", "seconds_per_step"]
    day = f" {summary['date']}" if summary['date'] else ""
    lines = [f"{summary['case']}{day}: {summary['steps']} MPC steps",
             f"{'':<26}" + "".join(f"{m:>16}" for m in per)]
    for k in keys:
        cells = "".join(
            f"{per[m][k]:>16.6g}" if isinstance(per[m][k], float) else f"{per[m][k]:>16}"
            for m in per
        )
        lines.append(f"{k:<26}{cells}")
    dev = summary["max_relative_cost_deviation"]
    if dev is not None:
        lines.append(f"max relative cost deviation {dev:.3g} "
                     f"(mean {summary['mean_relative_cost_deviation']:.3g}), max LMP deviation "
                     f"{summary['max_lmp_deviation_usd_per_mwh']:.3g} $/MWh")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the service

db_app = typer.Typer(help="The service's database (DATABASE_URL).", no_args_is_help=True)
app.add_typer(db_app, name="db")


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


def _service_logging() -> None:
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
    _fail(" ".join(message.split()), 2)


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


def _settings(**fixed: Any) -> Settings:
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
    from sqlalchemy.exc import OperationalError

    from app.db import upgrade

    s = _settings()
    try:
        upgrade(s.database_url, revision)
    except OperationalError as exc:
        _database_error(s, exc)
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

    s = _settings()
    backend = make_url(s.database_url).get_backend_name()
    if backend == "postgresql":
        _fail("db backup copies SQLite databases; back up PostgreSQL with pg_dump:\n  "
              + pg_dump_command(s.database_url, path), 2)
    if backend != "sqlite":
        _fail(f"db backup copies SQLite databases, not {backend}: use the database's own "
              "backup tool", 2)
    try:
        out = backup_sqlite(s.database_url, path, overwrite=force)
    except FileExistsError:
        _fail(f"{path} exists (--force overwrites it)", 2)
    except ValueError as exc:
        _fail(str(exc), 2)
    except (sqlite3.Error, OSError) as exc:
        _fail(f"the backup failed: {exc}", 1)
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
        _fail(f"--replay: expected a day YYYY-MM-DD, got {replay!r}", 2)
    try:
        hh, mm = (int(x) for x in start.split(":"))
        first = day.replace(hour=hh, minute=mm, tzinfo=ZoneInfo(tz))
    except ValueError:
        _fail(f"--start: expected HH:MM, got {start!r}", 2)
    if first.minute % 5:
        _fail(f"--start: {start} is not on the 5-minute grid", 2)
    if speed < 0:
        _fail("--speed: 0 (as fast as the solves allow) or more", 2)
    begin = first - timedelta(minutes=5)
    return SetClock(begin) if speed == 0 else ReplayClock(begin, speed)


def _market_setup(replay: str | None, start: str, speed: float, scheduler: bool
                  ):  # noqa: ANN202
    """Settings and clock of a service process (a replay gets a fresh temporary database
    unless DATABASE_URL is set, so it never collides with another or with ./dempc.db)."""
    import tempfile

    s = _settings()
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


@app.command()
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

    _service_logging()
    s, clock = _market_setup(replay, start, speed, not no_scheduler)
    api = _started(s, lambda: create_app(s, clock))
    what = f"replay of {replay} from {start} at speed {speed:g}" if replay else "wall clock"
    log.info("dempc-market: feeder %s, database %s, %s, API docs at http://%s:%d/docs",
             s.feeder, _safe_url(s.database_url), what, host, port)
    uvicorn.run(api, host=host, port=port, log_config=None)


@app.command()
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

    _service_logging()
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


@app.command()
def demo(
    intervals: Annotated[int, typer.Option(help="Stop after this many cleared intervals")] = 24,
    start: Annotated[str, typer.Option(help="The first interval, HH:MM local time")] = "11:00",
    speed: Annotated[float, typer.Option(help="Simulated seconds per wall second (0: as "
                                         "fast as the solves allow)")] = 60.0,
    date: Annotated[str, typer.Option(help="The replayed day")] = "2026-07-15",
    hold: Annotated[bool, typer.Option("--hold", help="Then keep the market going (its "
                                       "dashboard open) until Ctrl-C")] = False,
) -> None:
    """The market running by itself on the shipped day: the service on a replay clock and
    simulated devices (7 participants, an operator feed, a field simulator) that speak HTTP
    only. Prints one line per cleared interval, the dashboard's address and a summary."""
    from app.demo import run_demo

    if intervals < 1:
        _fail("--intervals: at least 1", 2)
    _replay_clock(date, start, speed, DEFAULT_TIMEZONE, 60.0)  # checks the options
    # The service's other settings come from the environment: check them here (its own
    # failure to start would be its log), all but those run_demo sets itself.
    _check_market(_settings(database_url="sqlite://", feeder="lebanon13",
                            operator_client_id=None, operator_client_secret=None))
    try:
        summary = run_demo(intervals, start, speed, date, out=typer.echo, hold=hold)
    except RuntimeError as exc:
        _fail(str(exc), 1)
    if summary["succeeded"] < summary["intervals"]:
        raise typer.Exit(1)


@app.command()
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

    s = _settings()
    try:
        feeder = load_feeder(s.feeder, s.timezone)
    except CaseError as exc:
        _bad_setting(f"DEMPC_FEEDER: {exc}")
    factory = session_factory(_open_existing(s))
    try:
        with factory() as db, _stdout_to_stderr():
            rep = do_rerun(db, feeder, run_id, method)
    except (CaseError, MarketError, ValueError) as exc:
        _fail(str(exc), 2)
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
    if not rep["solved"]:
        _fail(f"run {run_id}: the re-solve did not succeed ({rep['method']}: status "
              f"{rep['status']}), so there is no difference to report", 1)
    if not reproduced:
        _fail(f"run {run_id}: max |LMP - stored| is {diff:.3e} $/MWh, more than --tolerance "
              f"{tolerance:g}", 1)


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stderr)
    np.set_printoptions(precision=4, suppress=True)
    app()


if __name__ == "__main__":
    main()
