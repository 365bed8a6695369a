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
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from importlib.metadata import version
from typing import Any

import casadi as ca
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.auth import Principal
from app.clock import INTERVAL, Clock, intervals, iso
from app.feeder import Feeder
from app.market import inputs as run_inputs
from app.market.audit import audit
from app.market.errors import Conflict, GateClosed, NotFound
from app.market.gate import gate_open, next_open_interval, run_for
from app.market.participants import active
from app.market.settlement import interval_amounts
from app.models import (
    BusResult,
    ClearedVirtualGeneration,
    GeneratorResult,
    IntervalResult,
    Run,
    Settlement,
)
from solver.inputs import EmpcInputs
from solver.mpc import make_solver
from solver.network import Network
from solver.results import EmpcResult, json_safe

log = logging.getLogger("dempc.clearing")


def solver_version() -> str:
    try:
        own = version("dempc-market")
    except Exception:  # running from a source tree that is not installed
        own = "unknown"
    return f"dempc-market {own}; casadi {ca.__version__}; numpy {np.__version__}"


@dataclass
class _Compiled:
    key: tuple[int, ...]  # the participants' buses, in order: the solver's shape
    solver: Any
    build_seconds: float


class ClearingEngine:
    """The compiled solver (rebuilt only when the set of participants changes) and the
    previous run's solution, kept between runs. One solve at a time."""

    def __init__(self, feeder: Feeder, method: str, horizon: int,
                 max_iter: int | None = None) -> None:
        self.feeder, self.method, self.horizon, self.max_iter = feeder, method, horizon, max_iter
        self._compiled: _Compiled | None = None
        self._prev: tuple[int, datetime, tuple[int, ...], EmpcResult] | None = None
        self.lock = threading.Lock()

    def _solver(self, key: tuple[int, ...], net: Network) -> tuple[Any, float]:
        c = self._compiled
        if c is not None and c.key == key:
            return c.solver, 0.0
        if c is not None:
            c.solver.close()
        t0 = time.perf_counter()
        solver = make_solver(self.method, net, self.horizon, run_inputs.DT_H,
                             max_iter=self.max_iter)
        self._compiled = _Compiled(key, solver, time.perf_counter() - t0)
        self._prev = None
        log.info("compiled the %s solver for %d participants in %.2f s", self.method,
                 len(key), self._compiled.build_seconds)
        return solver, self._compiled.build_seconds

    def solve(self, run_id: int, t: datetime, key: tuple[int, ...], net: Network,
              inp: EmpcInputs) -> tuple[EmpcResult, float, int | None]:
        """Solve; returns (result, build seconds, the run it was warm-started from)."""
        with self.lock:
            solver, build = self._solver(key, net)
            warm, warm_from = None, None
            prev = self._prev
            if prev is not None and prev[2] == key and prev[1] == t - INTERVAL:
                warm, warm_from = solver.shifted(prev[3]), prev[0]
            res = solver.solve(inp, warm)
            if res.ok:
                self._prev = (run_id, t, key, res)
            return res, build, warm_from

    def close(self) -> None:
        if self._compiled is not None:
            self._compiled.solver.close()
            self._compiled = None


def request_run(db: Session, feeder: Feeder, who: Principal | str, now: datetime,
                lead_s: float, method: str, horizon: int,
                interval_start: datetime | None = None) -> Run:
    """A queued run for ``interval_start`` (default: the next interval whose gate is open);
    creating it closes that gate. Conflict (with the existing run) if t has one."""
    t = interval_start if interval_start is not None else next_open_interval(now, lead_s)
    existing = run_for(db, feeder.id, t)
    if existing is not None:
        raise Conflict(f"interval {iso(t)} already has run {existing.id} ({existing.status})",
                       None, run_id=existing.id)
    if not gate_open(db, feeder.id, t, now, lead_s):
        raise GateClosed(f"the gate of interval {iso(t)} has closed", "/interval_start")
    run = Run(feeder_id=feeder.id, interval_start=t, horizon=horizon, status="queued",
              method=method, late=False, created_at=now,
              requested_by=who if isinstance(who, str) else who.client_id,
              solver_version=solver_version(),
              settings={"method": method, "horizon": horizon, "gate_lead_seconds": lead_s})
    db.add(run)
    db.flush()  # the unique (feeder, interval) row: a concurrent request fails here
    audit(db, who, "run.request", f"run/{run.id}", now, {"interval_start": iso(t)})
    return run


def abandon_interrupted(db: Session, feeder_id: str, now: datetime) -> list[int]:
    """Runs left queued or running by a process that stopped: marked abandoned (their
    interval's gate stays closed; the past is never solved)."""
    left = list(db.scalars(select(Run).where(Run.feeder_id == feeder_id,
                                             Run.status.in_(("queued", "running")))))
    for r in left:
        r.status, r.finished_at = "abandoned", now
        r.failure_reason = "the service stopped before this run finished"
        log.warning("run %d (%s) abandoned: the service stopped during it", r.id,
                    iso(r.interval_start))
    return [r.id for r in left]


def execute_run(factory: sessionmaker[Session], engine: ClearingEngine, run_id: int,
                clock: Clock) -> Run:
    """Resolve the inputs, solve and store the outcome; never raises for a failed solve."""
    feeder = engine.feeder
    with factory() as db, db.begin():
        run = db.get(Run, run_id)
        if run is None:
            raise NotFound(f"no run {run_id}")
        started = clock.now()
        run.status, run.started_at = "running", started
        participants = active(db, feeder)
        run.inputs = run_inputs.resolve(db, feeder, participants, run.interval_start,
                                        run.horizon, started)
        rec, t = run.inputs, run.interval_start
    log.info("run %d: clearing %s with %d participants", run_id, iso(t), len(participants))
    result: EmpcResult | None = None
    reason = None
    build, warm_from = 0.0, None
    try:
        net, inp = run_inputs.to_empc(feeder, rec)
        key = tuple(int(p["bus"]) for p in rec["participants"])
        result, build, warm_from = engine.solve(run_id, t, key, net, inp)
        if not result.ok:
            reason = f"{result.method} solve ended {result.status}: {result.message}".strip()
    except Exception as exc:  # a numerical breakdown is a failed run, not a crash
        log.exception("run %d: the solve raised", run_id)
        reason = f"the solve raised {type(exc).__name__}: {exc}"
    with factory() as db, db.begin():
        run = db.get(Run, run_id)
        assert run is not None
        finished = clock.now()
        run.finished_at, run.late = finished, finished > t
        run.build_seconds = build
        run.settings = run.settings | {"warm_start_from_run_id": warm_from}
        if result is not None:
            run.iterations = int(result.iterations)
            run.consensus_violation = _finite(result.consensus_violation)
            run.objective_usd_per_h = _finite(result.objective)
            run.solve_seconds = float(result.solve_seconds)
            run.history = json_safe(list(result.history))
        if reason is None and result is not None:
            persist_results(db, feeder, run, rec, net, result)
            run.status, run.price_source = "succeeded", result.method
        else:
            run.status, run.failure_reason = "failed", reason
            log.warning("run %d (%s) failed: %s", run_id, iso(t), reason)
    return run


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def persist_results(db: Session, feeder: Feeder, run: Run, rec: dict[str, Any], net: Network,
                    res: EmpcResult) -> None:
    """Dispatch, LMPs, cleared virtual generation per interval; settlements for t."""
    ts = intervals(run.interval_start, run.horizon)
    bus_ids = [int(b) for b in net.buses.ids]
    g = net.gens
    parts = rec["participants"]
    bids = {(b["interval_start"], b["participant_id"]): b for b in rec["bids"]}
    for k, t in enumerate(ts):
        binding = k == 0
        for j, b in enumerate(bus_ids):
            db.add(BusResult(run_id=run.id, interval_start=t, bus=b, binding=binding,
                             vm_pu=float(res.vm_pu[k, j]), va_deg=float(res.va_deg[k, j]),
                             lmp_usd_per_mwh=float(res.lmp_usd_per_mwh[k, j]),
                             lmp_q_usd_per_mvarh=float(res.lmp_q_usd_per_mvarh[k, j]),
                             energy_state_pu_h=float(res.x_pu_h[k + 1, j])))
        for j, gid in enumerate(g.ids):
            db.add(GeneratorResult(run_id=run.id, interval_start=t, generator=gid,
                                   bus=bus_ids[int(g.bus[j])], binding=binding,
                                   pg_mw=float(res.pg_mw[k, j]), qg_mvar=float(res.qg_mvar[k, j])))
        db.add(IntervalResult(run_id=run.id, interval_start=t, binding=binding,
                              losses_mw=float(res.losses_mw[k]), demand_mw=float(res.demand_mw[k]),
                              virtual_generation_mw=float(res.pvg_mw[k].sum())))
        for j, p in enumerate(parts):
            bid = bids[(iso(t), p["participant_id"])]
            lmp = float(res.lmp_usd_per_mwh[k, bus_ids.index(p["bus"])])
            vg = float(res.pvg_mw[k, j])
            db.add(ClearedVirtualGeneration(
                run_id=run.id, interval_start=t, participant_id=p["participant_id"],
                binding=binding, bus=p["bus"], p_mw=vg, q_mvar=float(res.qvg_mvar[k, j]),
                offered_mw=float(bid["offered_mw"]), lmp_usd_per_mwh=lmp))
            if binding and bid["source"] != "none":
                amt = interval_amounts(lmp, vg, bid["a_usd_per_mw2h"], bid["b_usd_per_mwh"],
                                       bid["c_usd_per_h"])
                db.add(Settlement(feeder_id=feeder.id, run_id=run.id,
                                  participant_id=p["participant_id"], interval_start=t,
                                  bid_id=bid["bid_id"], lmp_usd_per_mwh=lmp,
                                  virtual_generation_mw=vg, payment_usd=amt.payment_usd,
                                  cost_usd=amt.cost_usd, surplus_usd=amt.surplus_usd))
