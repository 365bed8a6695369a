"""Clearing the market: a run for the next open interval, its solve, and its results.

``request_run`` closes interval t's gate by creating the run (one per feeder and interval:
a unique row, so a second request is a conflict); ``execute_run`` resolves the inputs,
solves t .. t+T-1 with the compiled solver of the current participants (warm-started from
the previous run's solution when it cleared t - 1), and stores the results, the cleared
virtual generation and the binding interval's settlements in one transaction, or the
failure and its reason.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

import casadi as ca
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.auth import Principal
from app.clock import DT_H, INTERVAL, Clock, intervals, iso
from app.enums import OPEN, PriceSource, RunStatus
from app.feeder import Feeder
from app.market import inputs as run_inputs
from app.market.announcements import announce
from app.market.audit import audit
from app.market.bounds import Bounds, check_ahead
from app.market.errors import Conflict, GateClosed, NotFound
from app.market.gate import cancelled_runs, gate_open, next_open, run_for
from app.market.inputs import FLEX, GEN, STORE, SolverKey, kind_of, of_kind
from app.market.participants import active
from app.market.results import MAX_HORIZON
from app.market.settlement import interval_amounts, storage_amounts
from app.market.state import suspended
from app.models import (
    BusResult,
    ClearedVirtualGeneration,
    DeviceResult,
    GeneratorResult,
    IntervalResult,
    Run,
    Settlement,
)
from app.version import package_version
from solver.executors import where_agents_run
from solver.inputs import EmpcInputs
from solver.mpc import make_solver
from solver.network import Network
from solver.results import EmpcResult, json_safe

log = logging.getLogger("dempc.clearing")


def solver_version() -> str:
    return f"dempc-market {package_version()}; casadi {ca.__version__}; numpy {np.__version__}"


@dataclass
class _Compiled:
    key: SolverKey  # the solver's shape
    solver: Any
    build_seconds: float


class EngineBusy(Exception):
    """The solver was still busy with an earlier run when this one's time ran out."""


class ClearingEngine:
    """The compiled solvers of the market's method and of the centralized fallback (each
    rebuilt only when the set of participants changes) and each one's previous solution,
    kept between runs for the warm start. One solve at a time.

    ``executor`` and ``ray_address`` say where the distributed solvers' (ALADIN's, ADMM's)
    area agents run: serial, process or ray (the cluster at ``ray_address``, else a Ray
    started in this process); the centralized solver ignores them."""

    def __init__(self, feeder: Feeder, method: str, horizon: int,
                 max_iter: int | None = None, check: bool = False,
                 executor: str = "serial", ray_address: str | None = None,
                 storage_value_usd_per_mwh: float | None = None) -> None:
        self.feeder, self.method, self.horizon, self.max_iter = feeder, method, horizon, max_iter
        self.storage_value_usd_per_mwh = storage_value_usd_per_mwh  # None: the mean price
        self.check = check  # also solve centrally, to report ALADIN's deviation
        self.executor, self.ray_address = where_agents_run(executor, ray_address)
        if self.ray_address and method != "centralized":
            self._check_reachable(self.ray_address)
        self._compiled: dict[str, _Compiled] = {}
        self._prev: dict[str, tuple[int, datetime, tuple[int, ...], EmpcResult]] = {}
        self.lock = threading.Lock()

    @staticmethod
    def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
        """ValueError unless something listens at a Ray address (``host:port`` of the head's
        GCS, or ``ray://host:port`` of its client server): ``ray.init`` to an address where
        nothing answers waits for minutes, inside the first run and holding the solver, so a
        mistyped DEMPC_RAY_ADDRESS is caught at start-up instead. ``auto`` and addresses
        without a port are left to Ray."""
        rest = address.removeprefix("ray://")
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit():
            return
        try:
            socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
        except OSError as exc:
            raise ValueError(f"DEMPC_RAY_ADDRESS={address}: no Ray cluster answers there "
                             f"({exc}); start its head (ray start --head) or fix the address"
                             ) from exc

    def _solver(self, method: str, key: SolverKey, net: Network) -> tuple[Any, float]:
        c = self._compiled.get(method)
        if c is not None and c.key == key:
            return c.solver, 0.0
        if c is not None:
            c.solver.close()
        t0 = time.perf_counter()
        where = ((self.executor, self.ray_address) if method != "centralized"
                 else ("serial", None))
        solver = make_solver(method, net, self.horizon, run_inputs.DT_H, *where,
                             max_iter=self.max_iter if method == self.method else None)
        self._compiled[method] = _Compiled(key, solver, time.perf_counter() - t0)
        self._prev.pop(method, None)
        log.info("compiled the %s solver for %d flexible loads (%d bid steps each) and %d "
                 "generators and batteries in %.2f s (area agents: %s)", method,
                 len(key.buses), key.steps, len(key.devices),
                 self._compiled[method].build_seconds,
                 " at ".join(w for w in where if w) if method != "centralized" else "none")
        return solver, self._compiled[method].build_seconds

    def solve(self, run_id: int, t: datetime, key: SolverKey, net: Network,
              inp: EmpcInputs, method: str | None = None, timeout_s: float = float("inf")
              ) -> tuple[EmpcResult, float, int | None]:
        """Solve by ``method`` (the market's by default); returns (result, build seconds,
        the run it was warm-started from). EngineBusy if another solve holds the solver
        for longer than ``timeout_s`` wall seconds."""
        method = method or self.method
        if not self.lock.acquire(timeout=-1 if timeout_s == float("inf") else max(timeout_s, 0)):
            raise EngineBusy(f"the solver was still busy with an earlier run after "
                             f"{max(timeout_s, 0):.1f} s")
        try:
            solver, build = self._solver(method, key, net)
            warm, warm_from = None, None
            prev = self._prev.get(method)
            if prev is not None and prev[2] == key and prev[1] == t - INTERVAL:
                warm, warm_from = solver.shifted(prev[3]), prev[0]
            res = solver.solve(inp, warm)
            if res.ok:
                self._prev[method] = (run_id, t, key, res)
            return res, build, warm_from
        finally:
            self.lock.release()

    def prepare(self, key: SolverKey, net: Network) -> float:
        """Compile the solvers for this set of participants ahead of the next run (the market
        method's and the centralized fallback's); returns the seconds it took. Skipped (0)
        while a run holds the solver: the caller never waits."""
        t0 = time.perf_counter()
        if not self.lock.acquire(blocking=False):
            return 0.0
        try:
            for method in dict.fromkeys((self.method, "centralized")):
                self._solver(method, key, net)
        finally:
            self.lock.release()
        return time.perf_counter() - t0

    def close(self) -> None:
        for c in self._compiled.values():
            c.solver.close()
        self._compiled.clear()


def request_run(db: Session, feeder: Feeder, who: Principal | str, now: datetime,
                lead_s: float, method: str, horizon: int,
                interval_start: datetime | None = None, bounds: Bounds | None = None) -> Run:
    """A queued run for ``interval_start`` (default: the next open interval, ``next_open``);
    creating it closes that gate. Conflict (with the existing run) if t has one. With
    ``bounds``, t is at most ``max_ahead`` after now: an explicit t further is Invalid, and
    no open interval up to there a Conflict."""
    ahead = bounds.max_ahead if bounds is not None else None
    t = interval_start
    if t is not None and bounds is not None:
        check_ahead(bounds, t, now, "/interval_start")
    if t is None:
        t = next_open(db, feeder.id, now, lead_s, ahead)
        if t is None:  # every interval up to now + ahead has a run (only with a bound)
            limit = ahead or timedelta(0)
            raise Conflict(f"every interval up to {iso(now + limit)} already has a run: runs "
                           f"clear at most {limit / timedelta(days=1):g} days ahead "
                           "(DEMPC_MAX_DAYS_AHEAD)")
    existing = run_for(db, feeder.id, t)
    if existing is not None:
        raise Conflict(f"interval {iso(t)} already has run {existing.id} ({existing.status})",
                       None, run_id=existing.id)
    cancelled = cancelled_runs(db, feeder.id, t)
    if cancelled:  # a restart: its gate closed when the cancelled run began
        if t + INTERVAL <= now:
            raise GateClosed(f"interval {iso(t)} is over: the past is never solved",
                             "/interval_start")
    elif not gate_open(db, feeder.id, t, now, lead_s):
        raise GateClosed(f"the gate of interval {iso(t)} has closed", "/interval_start")
    if suspended(db, feeder.id):
        raise Conflict("the market is suspended: no run clears until it is resumed")
    run = new_run(db, feeder, who, now, lead_s, method, horizon, t)
    for c in cancelled:
        c.superseded_by = run.id
    audit(db, who, "run.request", f"run/{run.id}", now, {"interval_start": iso(t)} | (
        {"supersedes_run_ids": [c.id for c in cancelled]} if cancelled else {}))
    return run


def cancel_run(db: Session, who: Principal, run_id: int, reason: str, now: datetime) -> Run:
    """The operator cancels a run that is stuck (queued or running): ``cancelled``, price
    source none, the reason stored, announced and audited. Its solve, if one is still
    under way, is dropped when it ends; its interval can be run again (``request_run``),
    and that run supersedes it. Conflict for a run that has already ended."""
    run = db.get(Run, run_id)
    if run is None:
        raise NotFound(f"no run {run_id}")
    if run.status not in OPEN:
        raise Conflict(f"run {run_id} is {run.status}: only a queued or running run can be "
                       "cancelled", None, run_id=run_id)
    _end_open(db, run, RunStatus.CANCELLED, f"cancelled by {who.client_id}: {reason}", now,
              {"step": "cancelled", "status": RunStatus.CANCELLED, "reason": reason})
    audit(db, who, "run.cancel", f"run/{run.id}", now,
          {"interval_start": iso(run.interval_start), "reason": reason})
    log.warning("run %d (%s) cancelled by %s: %s", run.id, iso(run.interval_start),
                who.client_id, reason, extra={"run_id": run.id,
                                              "interval_start": iso(run.interval_start)})
    return run


def _end_open(db: Session, run: Run, status: RunStatus, reason: str, now: datetime,
              attempt: dict[str, Any]) -> None:
    """End an open run without prices: ``status``, price source none, ``reason`` stored,
    ``attempt`` the last step of its chain, announced."""
    run.status, run.price_source, run.finished_at = status, PriceSource.NONE, now
    run.late = now > run.interval_start
    run.failure_reason = reason
    run.attempts = json_safe(list(run.attempts or []) + [attempt])
    announce(db, run, now)


def new_run(db: Session, feeder: Feeder, who: Principal | str, now: datetime, lead_s: float,
            method: str, horizon: int, t: datetime, status: RunStatus = RunStatus.QUEUED,
            reason: str | None = None) -> Run:
    """The run row of interval t: unique per feeder and interval, so of two processes
    creating it one fails here (IntegrityError) and the interval is cleared once."""
    run = Run(feeder_id=feeder.id, interval_start=t, horizon=horizon, status=status,
              method=method, late=False, created_at=now,
              requested_by=who if isinstance(who, str) else who.client_id,
              solver_version=solver_version(), failure_reason=reason,
              finished_at=None if status == RunStatus.QUEUED else now,
              settings={"method": method, "horizon": horizon, "gate_lead_seconds": lead_s})
    db.add(run)
    db.flush()
    if status != RunStatus.QUEUED:  # missed or suspended: final at once
        announce(db, run, now)
    return run


def abandon_interrupted(db: Session, feeder_id: str, now: datetime,
                        reason: str = "the service stopped before this run finished"
                        ) -> list[int]:
    """Runs left queued or running by a process that stopped: marked abandoned (their
    interval's gate stays closed; the past is never solved). Only runs whose interval has
    begun: a live process (another replica) gives up on a run at its interval's start, so
    a run still open after that has lost its process; younger ones may be another's."""
    left = list(db.scalars(select(Run).where(Run.feeder_id == feeder_id,
                                             Run.status.in_(OPEN),
                                             Run.interval_start <= now)))
    for r in left:
        r.status, r.finished_at = RunStatus.ABANDONED, now
        r.failure_reason, r.price_source = reason, PriceSource.NONE
        announce(db, r, now)
        log.warning("run %d (%s) abandoned: %s", r.id, iso(r.interval_start), reason,
                    extra={"run_id": r.id, "interval_start": iso(r.interval_start)})
    return [r.id for r in left]


def execute_run(factory: sessionmaker[Session], engine: ClearingEngine, run_id: int,
                clock: Clock) -> Run:
    """Resolve the inputs, solve, fall back if need be, and store the outcome; never raises
    but for a run that does not exist.

    The fallback chain (docs/market.md), each step recorded in ``attempts`` with its reason: the
    market's method (ALADIN) -> the centralized solve of the same inputs -> the previous
    run's plan shifted one interval (only as far as that plan reaches). A solve still
    waiting for the solver when interval t starts gives up (the next step is taken), so a
    late run never delays the next. Any exception on the way (resolving the inputs, the
    solve, the fallback, the settlement, storing the results) ends the run ``failed`` with
    price source ``none`` and the exception as its reason, stored and logged: no run is left
    queued or running by a live process."""
    try:
        return _execute_run(factory, engine, run_id, clock)
    except NotFound:
        raise
    except Exception as exc:
        log.exception("run %d raised: ending it failed", run_id, extra={"run_id": run_id})
        return fail_run(factory, run_id, clock.now(),
                        f"the run raised {type(exc).__name__}: {exc}".strip())


def fail_run(factory: sessionmaker[Session], run_id: int, now: datetime, reason: str) -> Run:
    """End an open (queued or running) run ``failed``, price source ``none``, with
    ``reason``: in a transaction of its own (whatever the failed one wrote is rolled back),
    announced. A run already final is returned as it is."""
    with factory() as db, db.begin():
        run = db.get(Run, run_id)
        if run is None:
            raise NotFound(f"no run {run_id}")
        if run.status in OPEN:
            _end_open(db, run, RunStatus.FAILED, reason[:2000], now,
                      {"step": "error", "status": "error", "reason": reason[:2000]})
            log.error("run %d (%s) failed: %s", run_id, iso(run.interval_start), reason,
                      extra={"run_id": run_id, "interval_start": iso(run.interval_start),
                             "status": RunStatus.FAILED, "price_source": PriceSource.NONE})
    return run


@dataclass(frozen=True)
class _Started:
    """A run taken from queued to running, with the inputs it resolved."""

    run_id: int
    t: datetime  # the interval it clears
    rec: dict[str, Any]  # its recorded inputs
    lead_s: float  # the gate lead it was created with
    n_participants: int

    @property
    def ctx(self) -> dict[str, Any]:  # the structured log's fields
        return {"run_id": self.run_id, "interval_start": iso(self.t)}

    @property
    def key(self) -> SolverKey:  # which compiled solver
        return run_inputs.solver_key(self.rec["participants"], run_inputs.bid_steps(self.rec),
                                     run_inputs.bid_steps(self.rec, GEN))


@dataclass
class _Solved:
    """What the solver chain did: each step's attempt, and the result to record (the first
    that succeeded, else the market method's own, also when it failed)."""

    attempts: list[dict[str, Any]]
    result: EmpcResult | None = None
    warm_from: int | None = None
    build_seconds: float = 0.0
    problem: tuple[Network, EmpcInputs] | None = None  # the inputs as the solver took them


def _execute_run(factory: sessionmaker[Session], engine: ClearingEngine, run_id: int,
                 clock: Clock) -> Run:
    started = _start(factory, engine, run_id, clock)
    if isinstance(started, Run):
        return started
    log.info("run %d: clearing %s with %d participants", run_id, iso(started.t),
             started.n_participants, extra=started.ctx)
    solved = _solve_chain(engine, started, clock)
    run = _record(factory, engine, started, solved, clock)
    result = solved.result
    if engine.check and result is not None and result.ok and result.method != "centralized" \
            and run.status == RunStatus.SUCCEEDED and solved.problem is not None:
        net, inp = solved.problem
        _centralized_check(factory, engine, run_id, started.t, started.key, net, inp, result)
    return run


def _start(factory: sessionmaker[Session], engine: ClearingEngine, run_id: int, clock: Clock
           ) -> _Started | Run:
    """Mark a queued run running and resolve its inputs; the run itself if it is no longer
    queued (cancelled, or ended by the clock before it began)."""
    with factory() as db, db.begin():
        run = db.get(Run, run_id)
        if run is None:
            raise NotFound(f"no run {run_id}")
        if run.status != RunStatus.QUEUED:
            log.warning("run %d is %s: not started", run_id, run.status,
                        extra={"run_id": run_id})
            return run
        now = clock.now()
        run.status, run.started_at = RunStatus.RUNNING, now
        participants = active(db, engine.feeder)
        run.inputs = run_inputs.resolve(db, engine.feeder, participants, run.interval_start,
                                        run.horizon, now, engine.storage_value_usd_per_mwh)
        return _Started(run_id=run_id, t=run.interval_start, rec=run.inputs,
                        lead_s=run.settings.get("gate_lead_seconds", 60.0),
                        n_participants=len(participants))


def _solve_chain(engine: ClearingEngine, s: _Started, clock: Clock) -> _Solved:
    """The market's method, then the centralized solve of the same inputs; each gives up a
    quarter of the gate lead before the interval starts, so a fallback still publishes on
    time. Inputs the solver cannot take go straight to the last fallback."""
    solved = _Solved(attempts=[])
    try:
        net, inp = run_inputs.to_empc(engine.feeder, s.rec)
    except Exception as exc:
        log.exception("run %d: its inputs cannot be solved", s.run_id, extra=s.ctx)
        solved.attempts.append({"step": "inputs", "status": "error", "reason": str(exc)})
        return solved
    solved.problem = (net, inp)
    steps = [engine.method] + (["centralized"] if engine.method != "centralized" else [])
    margin = timedelta(seconds=s.lead_s / 4)
    for method in steps:
        t0 = time.perf_counter()
        try:
            res, b, w = engine.solve(s.run_id, s.t, s.key, net, inp, method,
                                     clock.wall_seconds(s.t - margin - clock.now()))
        except EngineBusy as exc:
            solved.attempts.append({"step": method, "status": "busy", "reason": str(exc),
                                    "seconds": time.perf_counter() - t0})
            continue
        except Exception as exc:  # a numerical breakdown is a failed step, not a crash
            log.exception("run %d: the %s solve raised", s.run_id, method, extra=s.ctx)
            solved.attempts.append({"step": method, "status": "error", "seconds":
                                    time.perf_counter() - t0,
                                    "reason": f"the solve raised {type(exc).__name__}: {exc}"})
            continue
        solved.build_seconds += b
        solved.attempts.append({
            "step": method, "status": res.status, "iterations": res.iterations,
            "seconds": time.perf_counter() - t0,
            "reason": None if res.ok else f"{method} solve ended {res.status}: "
            f"{res.message}".strip()})
        if solved.result is None or method == engine.method or res.ok:
            solved.result, solved.warm_from = res, w
        if res.ok:
            break
    return solved


def _record(factory: sessionmaker[Session], engine: ClearingEngine, s: _Started,
            solved: _Solved, clock: Clock) -> Run:
    """Store the outcome: the result's prices and dispatch if it succeeded, else the previous
    run's plan shifted one interval, else failed with no prices; announced and logged. A run
    marked otherwise while it solved (abandoned: its process taken for dead) is left as it
    is, its result dropped."""
    feeder, result, attempts = engine.feeder, solved.result, solved.attempts
    with factory() as db, db.begin():
        run = db.get(Run, s.run_id)
        assert run is not None
        if run.status != RunStatus.RUNNING:
            log.warning("run %d (%s) was marked %s while it solved: its result is dropped",
                        s.run_id, iso(s.t), run.status, extra=s.ctx)
            return run
        run.build_seconds = solved.build_seconds
        run.settings = run.settings | {"warm_start_from_run_id": solved.warm_from,
                                       "centralized_check": engine.check}
        if result is not None:
            run.iterations = int(result.iterations)
            run.consensus_violation = _finite(result.consensus_violation)
            run.objective_usd_per_h = _finite(result.objective)
            run.solve_seconds = float(result.solve_seconds)
            run.history = json_safe(list(result.history))
        if result is not None and result.ok and solved.problem is not None:
            persist_results(db, feeder, run, s.rec, solved.problem[0], result)
            run.status, run.price_source = RunStatus.SUCCEEDED, result.method
        else:
            prev = shift_previous_plan(db, feeder, run, s.rec)
            if prev is not None:
                attempts.append({"step": "previous_plan", "status": "optimal",
                                 "reason": None, "from_run_id": prev.id})
                run.status, run.price_source = RunStatus.SUCCEEDED, PriceSource.PREVIOUS_PLAN
            else:
                attempts.append({"step": "previous_plan", "status": "unavailable",
                                 "reason": "no earlier run's plan covers this interval"})
                run.status, run.price_source = RunStatus.FAILED, PriceSource.NONE
                run.failure_reason = "; ".join(a["reason"] for a in attempts if a["reason"])
        run.attempts = json_safe(attempts)
        finished = clock.now()
        run.finished_at, run.late = finished, finished > s.t
        announce(db, run, finished)
        level = logging.INFO if run.price_source == engine.method else logging.WARNING
        log.log(level, "run %d (%s): %s, prices from %s%s", s.run_id, iso(s.t), run.status,
                run.price_source, " (late)" if run.late else "", extra=s.ctx | {
                    "status": run.status, "price_source": run.price_source,
                    "attempts": run.attempts})
    return run


def _centralized_check(factory: sessionmaker[Session], engine: ClearingEngine, run_id: int,
                       t: datetime, key: SolverKey, net: Network, inp: EmpcInputs,
                       result: EmpcResult) -> None:
    """The centralized solve of the run's inputs, after publication: how far the
    distributed solve is from it (the paper's cost deviation, and the LMPs)."""
    try:
        ref, _, _ = engine.solve(run_id, t, key, net, inp, "centralized")
    except Exception as exc:
        check: dict[str, Any] = {"status": "error", "reason": str(exc)}
    else:
        check = {"status": ref.status, "objective_usd_per_h": ref.objective,
                 "seconds": ref.solve_seconds}
        if ref.ok:
            check["relative_deviation"] = abs(result.objective - ref.objective) / max(
                abs(ref.objective), 1e-12)
            check["max_lmp_deviation_usd_per_mwh"] = float(np.max(np.abs(
                result.lmp_usd_per_mwh - ref.lmp_usd_per_mwh)))
    with factory() as db, db.begin():
        run = db.get(Run, run_id)
        if run is not None:
            run.centralized_check = json_safe(check)


def shift_previous_plan(db: Session, feeder: Feeder, run: Run, rec: dict[str, Any]
                        ) -> Run | None:
    """The last fallback: the plan of the latest good run that covers t (its advisory t
    becomes binding, and is settled), for the intervals of run's horizon that plan reaches
    and no further: nothing is copied past a plan's end, so a chain of fallbacks ends (with
    no binding price) once the last solved plan runs out. None if no plan covers t."""
    t0 = run.interval_start
    prev = db.scalar(select(Run).join(BusResult, BusResult.run_id == Run.id).where(
        Run.feeder_id == feeder.id, Run.status == RunStatus.SUCCEEDED, Run.interval_start < t0,
        Run.interval_start > t0 - MAX_HORIZON * INTERVAL, BusResult.interval_start == t0,
    ).order_by(Run.interval_start.desc()).limit(1))
    if prev is None:
        return None
    bids = {(b["interval_start"], b["participant_id"]): b for b in rec["bids"]}
    roster = {p["participant_id"]: p for p in rec["participants"]}
    for k, t in enumerate(intervals(t0, run.horizon)):
        tot = db.get(IntervalResult, (prev.id, t))
        if tot is None:
            break  # the plan ends here: the rest of the horizon has no numbers
        binding = k == 0
        for r in db.scalars(select(BusResult).where(BusResult.run_id == prev.id,
                                                    BusResult.interval_start == t)):
            db.add(BusResult(run_id=run.id, interval_start=t, bus=r.bus, binding=binding,
                             vm_pu=r.vm_pu, va_deg=r.va_deg, lmp_usd_per_mwh=r.lmp_usd_per_mwh,
                             lmp_q_usd_per_mvarh=r.lmp_q_usd_per_mvarh,
                             energy_state_pu_h=r.energy_state_pu_h))
        for g in db.scalars(select(GeneratorResult).where(GeneratorResult.run_id == prev.id,
                                                          GeneratorResult.interval_start == t)):
            db.add(GeneratorResult(run_id=run.id, interval_start=t, generator=g.generator,
                                   bus=g.bus, binding=binding, pg_mw=g.pg_mw,
                                   qg_mvar=g.qg_mvar))
        db.add(IntervalResult(run_id=run.id, interval_start=t, binding=binding,
                              losses_mw=tot.losses_mw, demand_mw=tot.demand_mw,
                              virtual_generation_mw=tot.virtual_generation_mw))
        for v in db.scalars(select(ClearedVirtualGeneration).where(
                ClearedVirtualGeneration.run_id == prev.id,
                ClearedVirtualGeneration.interval_start == t)):
            bid = bids.get((iso(t), v.participant_id))
            if bid is None:  # no longer a participant: nothing of it is dispatched
                continue
            vg = min(v.p_mw, bid["offered_mw"])  # never more than it offers now
            db.add(ClearedVirtualGeneration(
                run_id=run.id, interval_start=t, participant_id=v.participant_id,
                binding=binding, bus=v.bus, p_mw=vg, q_mvar=v.q_mvar * (vg / v.p_mw)
                if v.p_mw else 0.0, offered_mw=bid["offered_mw"],
                lmp_usd_per_mwh=v.lmp_usd_per_mwh))
            if binding and bid["source"] != "none":
                _settle(db, feeder, run, t, v.participant_id, bid, v.lmp_usd_per_mwh, vg)
        for d in db.scalars(select(DeviceResult).where(DeviceResult.run_id == prev.id,
                                                       DeviceResult.interval_start == t)):
            bid = bids.get((iso(t), d.participant_id))
            if bid is None:  # no longer a participant
                continue
            row = _shifted_device(d, bid, roster[d.participant_id], run.id, binding)
            db.add(row)
            if binding and bid["source"] != "none":
                _settle_device(db, feeder, run, row, bid)
    return prev


def _shifted_device(d: DeviceResult, bid: dict[str, Any], part: dict[str, Any], run_id: int,
                    binding: bool) -> DeviceResult:
    """An earlier plan's dispatch of a generator or a battery, as the fallback's: a
    generator never above what it offers now (off without an offer), a battery idle without
    a bid (its state of charge what the plan had before the interval: this row's less what
    the plan moved in it)."""
    row = DeviceResult(run_id=run_id, interval_start=d.interval_start,
                       participant_id=d.participant_id, kind=d.kind, binding=binding,
                       bus=d.bus, p_mw=d.p_mw, q_mvar=d.q_mvar, offered_mw=d.offered_mw,
                       charge_mw=d.charge_mw, discharge_mw=d.discharge_mw, soc_mwh=d.soc_mwh,
                       lmp_usd_per_mwh=d.lmp_usd_per_mwh)
    if d.kind == GEN:
        p = min(d.p_mw, float(bid["offered_mw"]))
        row.q_mvar = d.q_mvar if p > 0 or bid["source"] != "none" else 0.0
        row.p_mw, row.offered_mw = p, float(bid["offered_mw"])
    elif bid["source"] == "none" and d.soc_mwh is not None:
        r = part["ratings"]
        moved = DT_H * (r["charge_efficiency"] * (d.charge_mw or 0.0)
                        - (d.discharge_mw or 0.0) / r["discharge_efficiency"])
        row.soc_mwh = d.soc_mwh - moved
        row.p_mw = row.q_mvar = row.charge_mw = row.discharge_mw = 0.0
    return row


def _settle(db: Session, feeder: Feeder, run: Run, t: datetime, participant_id: int,
            bid: dict[str, Any], lmp: float, vg: float) -> None:
    """A flexible load's or a generator's binding interval (``vg``: what it sold, its
    virtual generation or its output)."""
    amt = interval_amounts(lmp, vg, bid["a_usd_per_mw2h"], bid["b_usd_per_mwh"],
                           bid["c_usd_per_h"], bid.get("segments"))
    flexible = kind_of(bid) == FLEX
    db.add(Settlement(feeder_id=feeder.id, run_id=run.id, participant_id=participant_id,
                      interval_start=t, bid_id=bid["bid_id"], lmp_usd_per_mwh=lmp,
                      virtual_generation_mw=vg if flexible else 0.0, p_out_mw=vg, p_in_mw=0.0,
                      payment_usd=amt.payment_usd, cost_usd=amt.cost_usd,
                      surplus_usd=amt.surplus_usd))


def _settle_device(db: Session, feeder: Feeder, run: Run, d: DeviceResult,
                   bid: dict[str, Any]) -> None:
    """A generator's or a battery's binding interval, from its dispatch."""
    if d.kind == GEN:
        _settle(db, feeder, run, d.interval_start, d.participant_id, bid, d.lmp_usd_per_mwh,
                d.p_mw)
        return
    ch, dis = d.charge_mw or 0.0, d.discharge_mw or 0.0
    amt = storage_amounts(d.lmp_usd_per_mwh, ch, dis, bid["b_usd_per_mwh"])
    db.add(Settlement(feeder_id=feeder.id, run_id=run.id, participant_id=d.participant_id,
                      interval_start=d.interval_start, bid_id=bid["bid_id"],
                      lmp_usd_per_mwh=d.lmp_usd_per_mwh, virtual_generation_mw=0.0,
                      p_out_mw=dis, p_in_mw=ch, payment_usd=amt.payment_usd,
                      cost_usd=amt.cost_usd, surplus_usd=amt.surplus_usd))


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def persist_results(db: Session, feeder: Feeder, run: Run, rec: dict[str, Any], net: Network,
                    res: EmpcResult) -> None:
    """Dispatch, LMPs, cleared virtual generation and the generators' and batteries'
    dispatch per interval (the case's own generators only in GeneratorResult); settlements
    for t."""
    ts = intervals(run.interval_start, run.horizon)
    bus_ids = [int(b) for b in net.buses.ids]
    g = net.gens
    parts = rec["participants"]
    bids = {(b["interval_start"], b["participant_id"]): b for b in rec["bids"]}
    flex = of_kind(parts, FLEX)
    for k, t in enumerate(ts):
        binding = k == 0
        for j, b in enumerate(bus_ids):
            db.add(BusResult(run_id=run.id, interval_start=t, bus=b, binding=binding,
                             vm_pu=float(res.vm_pu[k, j]), va_deg=float(res.va_deg[k, j]),
                             lmp_usd_per_mwh=float(res.lmp_usd_per_mwh[k, j]),
                             lmp_q_usd_per_mvarh=float(res.lmp_q_usd_per_mvarh[k, j]),
                             energy_state_pu_h=float(res.x_pu_h[k + 1, j])))
        for j, gid in enumerate(g.ids[:g.n - g.bidding.size]):
            db.add(GeneratorResult(run_id=run.id, interval_start=t, generator=gid,
                                   bus=bus_ids[int(g.bus[j])], binding=binding,
                                   pg_mw=float(res.pg_mw[k, j]), qg_mvar=float(res.qg_mvar[k, j])))
        db.add(IntervalResult(run_id=run.id, interval_start=t, binding=binding,
                              losses_mw=float(res.losses_mw[k]), demand_mw=float(res.demand_mw[k]),
                              virtual_generation_mw=float(res.pvg_mw[k].sum())))
        for j, p in enumerate(flex):
            bid = bids[(iso(t), p["participant_id"])]
            lmp = float(res.lmp_usd_per_mwh[k, bus_ids.index(p["bus"])])
            vg = float(res.pvg_mw[k, j])
            db.add(ClearedVirtualGeneration(
                run_id=run.id, interval_start=t, participant_id=p["participant_id"],
                binding=binding, bus=p["bus"], p_mw=vg, q_mvar=float(res.qvg_mvar[k, j]),
                offered_mw=float(bid["offered_mw"]), lmp_usd_per_mwh=lmp))
            if binding and bid["source"] != "none":
                _settle(db, feeder, run, t, p["participant_id"], bid, lmp, vg)
        for d in device_rows(parts, res, net, k, t, run.id, bids):
            db.add(d)
            bid = bids[(iso(t), d.participant_id)]
            if binding and bid["source"] != "none":
                _settle_device(db, feeder, run, d, bid)


def device_rows(parts: list[dict[str, Any]], res: EmpcResult, net: Network, k: int,
                t: datetime, run_id: int, bids: dict[tuple[str, int], dict[str, Any]]
                ) -> list[DeviceResult]:
    """The generators' and batteries' dispatch in interval k of a result: a generator's P
    and Q (its column after the case's generators), a battery's charge, discharge, Q and
    its state of charge at the interval's end."""
    bus_ids = [int(b) for b in net.buses.ids]
    gen = net.gens.bidding  # the participants' generators' columns
    rows = []
    for j, p in enumerate(of_kind(parts, GEN)):
        bid = bids[(iso(t), p["participant_id"])]
        rows.append(DeviceResult(
            run_id=run_id, interval_start=t, participant_id=p["participant_id"], kind=GEN,
            binding=k == 0, bus=p["bus"], p_mw=float(res.pg_mw[k, gen[j]]),
            q_mvar=float(res.qg_mvar[k, gen[j]]), offered_mw=float(bid["offered_mw"]),
            lmp_usd_per_mwh=float(res.lmp_usd_per_mwh[k, bus_ids.index(p["bus"])])))
    for j, p in enumerate(of_kind(parts, STORE)):
        ch, dis = float(res.storage_charge_mw[k, j]), float(res.storage_discharge_mw[k, j])
        rows.append(DeviceResult(
            run_id=run_id, interval_start=t, participant_id=p["participant_id"], kind=STORE,
            binding=k == 0, bus=p["bus"], p_mw=dis - ch,
            q_mvar=float(res.storage_q_mvar[k, j]),
            charge_mw=ch, discharge_mw=dis, soc_mwh=float(res.storage_soc_mwh[k + 1, j]),
            lmp_usd_per_mwh=float(res.lmp_usd_per_mwh[k, bus_ids.index(p["bus"])])))
    return rows
