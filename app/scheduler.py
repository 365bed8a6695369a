"""The market clock: every interval's run starts at its gate, exactly once.

Each pass (``tick``) looks at the clock: the latest interval t whose gate (t - lead) has come
is cleared now if it has not started yet, and every earlier interval since the last run that
never got one is recorded as ``missed`` (the past is never solved); while the operator has
suspended the market, intervals are recorded as ``suspended``. The run row is unique per
(feeder, interval), so however many processes share the database, one of them creates it
and the others skip it. Solves run on the market's solver thread; the scheduler never waits
for one, so a late run does not delay the next (it gives up at its interval's start and the
next falls back, see ``app.market.clearing.execute_run``).

On a stepped clock (the replay at speed 0) the scheduler moves the clock itself: to the
next gate once the last run is published and the simulated devices have posted for it.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future
from datetime import datetime, timedelta

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from app.clock import INTERVAL, ReplayClock, SetClock, floor_grid, iso
from app.db import transaction
from app.enums import RunStatus
from app.market.bids import bid_for
from app.market.clearing import abandon_interrupted, new_run
from app.market.gate import gate_time
from app.market.participants import active
from app.market.state import suspended
from app.models import Forecast, Measurement, Run, WholesalePrice
from app.runtime import Market

log = logging.getLogger("dempc.scheduler")
MAX_MISSED = 288  # at most a day of missed intervals is recorded after a long outage
READY_WAIT = ("bids", "prices", "forecasts", "measurements")
DEADLINE_PASSED = ("still open when its interval ended (its deadline): ended by the clock "
                   "(its process stopped or its solve hung)")


class Scheduler:
    def __init__(self, market: Market, wait_for: tuple[str, ...] = ("bids",),
                 ready_timeout_s: float = 30.0) -> None:
        self.market = market
        self.started = market.clock.now()
        self.wait_for, self.ready_timeout_s = wait_for, ready_timeout_s
        self.futures: dict[int, Future] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def lead(self) -> timedelta:
        return timedelta(seconds=self.market.settings.gate_lead_seconds)

    # ------------------------------------------------------------------ one pass

    def tick(self) -> list[int]:
        """Record the missed intervals and start the due run; returns the runs started."""
        m = self.market
        now = m.clock.now()
        # A run still open once its interval has ended (its deadline) is ended by the clock,
        # whoever owns it: a replica that died mid-run, or a solve that hangs.
        with transaction(m.factory) as db:
            abandon_interrupted(db, m.feeder.id, now - INTERVAL, DEADLINE_PASSED)
        due = floor_grid(now + self.lead)  # the latest interval whose gate has come
        with m.factory() as db:
            last = db.scalar(select(func.max(Run.interval_start)).where(
                Run.feeder_id == m.feeder.id))
        if last is None:  # a fresh market: from the first gate after the scheduler started
            first = floor_grid(self.started + self.lead) + INTERVAL
        else:
            first = max(last + INTERVAL, due - MAX_MISSED * INTERVAL)
        started = []
        t = first
        while t <= due:
            run_id = self._clear_or_record(t, now)
            if run_id is not None:
                started.append(run_id)
            t += INTERVAL
        return started

    def _clear_or_record(self, t: datetime, now: datetime) -> int | None:
        m = self.market
        s = m.settings
        try:
            with transaction(m.factory) as db:
                if t <= now:
                    status, reason = RunStatus.MISSED, "no run before the interval started"
                elif suspended(db, m.feeder.id):
                    status, reason = RunStatus.SUSPENDED, "the operator suspended the market"
                else:
                    status, reason = RunStatus.QUEUED, None
                run = new_run(db, m.feeder, "scheduler", now, s.gate_lead_seconds, s.method,
                              s.horizon, t, status, reason)
                run_id = run.id
        except IntegrityError:  # another process has this interval
            return None
        ctx = {"run_id": run_id, "interval_start": iso(t)}
        if status != RunStatus.QUEUED:
            log.warning("interval %s %s: %s", iso(t), status, reason, extra=ctx)
            m.metrics.interval_recorded(status)
            return None
        log.info("run %d for %s started at its gate", run_id, iso(t), extra=ctx)
        self.futures[run_id] = m.submit_run(run_id)
        return run_id

    # ------------------------------------------------------------------ the loop

    def start(self) -> None:
        clock = self.market.clock
        if isinstance(clock, ReplayClock):  # the replay begins now, not when it was made
            clock.restart()
        self.started = clock.now()
        self._thread = threading.Thread(target=self._loop, name="dempc-scheduler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def _loop(self) -> None:
        stepped = isinstance(self.market.clock, SetClock)
        while not self._stop.is_set():
            try:
                if stepped:
                    self._step()
                else:
                    self.tick()
                    self.market.prepare()  # a new participant's solver: compiled now
                    self._sleep_to_next_gate()
            except Exception:  # the clock must keep going: log, wait a little, go on
                log.exception("scheduler pass failed")
                self._stop.wait(1.0)

    def _sleep_to_next_gate(self) -> None:
        m = self.market
        now = m.clock.now()
        nxt = gate_time(floor_grid(now + self.lead) + INTERVAL, m.settings.gate_lead_seconds)
        wall = m.clock.wall_seconds(nxt - now)
        self._stop.wait(min(max(wall, 0.0) + 0.001, 1.0))

    # ------------------------------------------------------------------ stepped replay

    def _step(self) -> None:
        """Speed 0: wait for the devices' posts for the next interval, move the clock to
        its gate, clear it, wait for the publication, then open the following one."""
        m = self.market
        clock = m.clock
        assert isinstance(clock, SetClock)
        t = floor_grid(clock.now() + self.lead) + INTERVAL
        deadline = time.monotonic() + self.ready_timeout_s
        while not self._stop.is_set() and not self.ready(t):
            self.market.prepare()
            if time.monotonic() > deadline:
                log.warning("interval %s: the devices have not all posted after %.0f s; "
                            "clearing it anyway", iso(t), self.ready_timeout_s,
                            extra={"interval_start": iso(t)})
                break
            self._stop.wait(0.02)
        if self._stop.is_set():
            return
        clock.set(gate_time(t, m.settings.gate_lead_seconds))
        for run_id in self.tick():
            self.futures[run_id].result()
        # Half a lead before the next gate: devices post for t + 5 min, and interval t - 5
        # min has ended, so its measurement can come in.
        clock.set(gate_time(t + INTERVAL, m.settings.gate_lead_seconds) - self.lead / 2)

    def ready(self, t: datetime) -> bool:
        """Whether the devices have posted what interval t's run waits for."""
        m = self.market
        now = m.clock.now()
        with m.factory() as db:
            if "bids" in self.wait_for:
                for p in active(db, m.feeder):
                    if bid_for(db, p.id, t, now) is None:
                        return False
            if "prices" in self.wait_for and db.scalar(select(WholesalePrice.id).where(
                    WholesalePrice.feeder_id == m.feeder.id,
                    WholesalePrice.interval_start == t).limit(1)) is None:
                return False
            if "forecasts" in self.wait_for and db.scalar(select(Forecast.id).where(
                    Forecast.feeder_id == m.feeder.id, Forecast.participant_id.is_(None),
                    Forecast.interval_start == t).limit(1)) is None:
                return False
            if "measurements" in self.wait_for:
                s = t - 2 * INTERVAL  # the latest interval that has ended at t's gate
                ran = db.scalar(select(Run.id).where(
                    Run.feeder_id == m.feeder.id, Run.interval_start == s,
                    Run.status == RunStatus.SUCCEEDED))
                if ran is not None and db.scalar(select(Measurement.id).where(
                        Measurement.feeder_id == m.feeder.id,
                        Measurement.interval_start == s).limit(1)) is None:
                    return False
        return True
