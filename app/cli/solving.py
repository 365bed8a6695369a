"""The solver's commands of ``dempc``: ``solve`` (the EMPC ACOPF of a case over the next
T intervals, printed as a table or JSON) and ``simulate`` (the EMPC closed loop over a day,
written as files and figures). They need no database and no service settings."""

from __future__ import annotations

import json
import logging
import sys
from datetime import datetime
from pathlib import Path
from typing import Annotated
from zoneinfo import ZoneInfo

import click
import typer

from app.cli.common import fail, stdout_to_stderr
from app.settings import DEFAULT_TIMEZONE
from solver.cases import case_profiles_path, load_case_with_day
from solver.executors import where_agents_run
from solver.inputs import Profiles, constant_profiles, window
from solver.network import CaseError, Network
from solver.results import EmpcResult, json_safe

log = logging.getLogger("dempc")
LOCAL_TZ = ZoneInfo(DEFAULT_TIMEZONE)  # the shipped profiles' day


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
            fail(f"--start: expected HH:MM, got {start!r}", 2)
    return int(minutes // prof.step_minutes) % prof.n


def load_case_and_profiles(
    case: str, profiles: Path | None, horizon: int, step_minutes: float | None
) -> tuple[Network, Profiles]:
    net, prof = load_case_with_day(case, profiles)
    for note in net.notes:  # what the case holds that the model leaves out
        log.warning("warning: %s", note)
    if prof is None:
        prof = constant_profiles(net, max(horizon, 1), step_minutes or 5.0)
    elif step_minutes is not None and abs(step_minutes - prof.step_minutes) > 1e-9:
        raise CaseError(
            f"{profiles or case_profiles_path(case)}: profiles are in "
            f"{prof.step_minutes:g}-minute steps, --step-minutes {step_minutes:g} asked"
        )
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
    methods: tuple[str, ...], areas: int | None,
) -> tuple[Network, Profiles]:
    """The case and profiles, split by ``--areas K`` if given (a K-way graph split instead
    of BUS_AREA), with the area map checked for distributed methods; exit 2 on bad input."""
    from solver.aladin import check_area_map
    from solver.network import graph_areas

    try:
        net, prof = load_case_and_profiles(case, profiles, horizon, step_minutes)
        net = net.with_areas(graph_areas(net, areas)) if areas else net
        if any(m in DISTRIBUTED for m in methods):
            check_area_map(net)
    except CaseError as exc:
        fail(str(exc), 2)
    return net, prof


# Options that `solve` and `simulate` share.
HorizonOpt = Annotated[int, typer.Option("--horizon", "-T", min=1, help="intervals T")]
ProfilesOpt = Annotated[Path | None, typer.Option(help="profile CSV (default: the case's)")]
ExecutorOpt = Annotated[str | None, typer.Option(
    help="area agents: serial, process or ray (default: ray with --ray-address or "
    "DEMPC_RAY_ADDRESS set, else serial)")]


def _where(executor: str | None, ray_address: str | None) -> tuple[str, str | None]:
    """Where the area agents run (``solver.executors.where_agents_run``); exit 2 if not."""
    try:
        return where_agents_run(executor, ray_address)
    except ValueError as exc:
        fail(f"--executor: {exc}", 2)


RayAddressOpt = Annotated[
    str | None, typer.Option(envvar="DEMPC_RAY_ADDRESS", show_envvar=False,
                             help="existing Ray cluster (default: DEMPC_RAY_ADDRESS or local)")
]
AreasOpt = Annotated[
    int | None, typer.Option(help="split into K areas by the bus graph (not BUS_AREA)", min=2)
]
MaxIterOpt = Annotated[
    int | None, typer.Option(help="outer iteration limit (aladin 50, admm 1000)", min=1)
]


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
        fail(f"--method: unknown method {method!r} ({', '.join(METHODS)})", 2)
    executor, ray_address = _where(executor, ray_address)
    net, prof = _load_checked(case, profiles, horizon, step_minutes, (method,), areas)
    k0 = _start_index(start, prof) if prof.timestamps[0] else 0
    inp = window(net, prof, k0, horizon)
    with stdout_to_stderr():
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
        fail(f"the solve failed: {res.status} ({res.message})", 1)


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
        fail(f"--method: unknown method {method!r} ({', '.join(METHODS)}, both)", 2)
    executor, ray_address = _where(executor, ray_address)
    net, prof = _load_checked(case, profiles, horizon, None, methods, areas)
    day = (prof.timestamps[0] or "")[:10]
    if date is not None and day and date != day:
        where = profiles or case_profiles_path(case)
        fail(f"--date {date}: {where} holds {day} (pass --profiles for another day)", 2)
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

        with stdout_to_stderr():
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
