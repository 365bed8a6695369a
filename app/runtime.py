"""What a running market is, shared by the API, the pages and the scheduler: ``Market`` (one
feeder, its database, its clock, its clearing engine, its webhooks and metrics, and the
caches of answers and of principals) and ``open_market``, which migrates the database and
builds it. The FastAPI application is built in ``app.main``."""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.auth import MIN_SECRET_LENGTH, PrincipalCache, RateLimiter, ensure_operator
from app.clock import Clock, WallClock
from app.db import make_engine, session_factory, transaction, upgrade
from app.enums import RunStatus
from app.feeder import Feeder, load_feeder
from app.market.clearing import (
    ClearingEngine,
    abandon_interrupted,
    execute_run,
)
from app.metrics import Metrics
from app.models import Run
from app.openadr3.notify import Notifier
from app.settings import Settings

log = logging.getLogger("dempc.service")


class ResponseCache:
    """Serialized answers of read-only queries, keyed by everything they depend on (the
    caller puts the newest announcement of the outbox in the key: results change only when
    a run reaches its final state). Least recently used entries go first."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._items: OrderedDict[Any, bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Any) -> bytes | None:
        with self._lock:
            body = self._items.get(key)
            if body is not None:
                self._items.move_to_end(key)
            return body

    def put(self, key: Any, body: bytes) -> None:
        with self._lock:
            self._items[key] = body
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)


@dataclass
class Market:
    """What every request and the scheduler share."""

    settings: Settings
    feeder: Feeder
    clock: Clock
    factory: sessionmaker[Session]
    engine: ClearingEngine
    limiter: RateLimiter
    metrics: Metrics
    notifier: Notifier
    responses: ResponseCache = field(default_factory=ResponseCache)
    principals: PrincipalCache = field(default_factory=PrincipalCache)
    # Runs start on time even while an earlier one still solves (they share one solver,
    # and a run still waiting for it when its interval starts falls back).
    executor: ThreadPoolExecutor = field(
        default_factory=lambda: ThreadPoolExecutor(4, thread_name_prefix="dempc-run"))

    def results_version(self) -> int:
        """The newest announcement of the outbox: results change only with it (one indexed
        query on a bare connection: this is on every cached read's path)."""
        from app.market.announcements import latest_query

        with self.factory.kw["bind"].connect() as c:
            return int(c.execute(latest_query(self.feeder.id)).scalar() or 0)

    def prepare(self) -> None:
        """Compile the solvers for the current participants, so the next run does not."""
        from app.market.inputs import network_of, roster, solver_key, steps_ahead
        from app.market.participants import active

        with self.factory() as db:
            ps = active(db, self.feeder)
            parts = roster(ps)
            steps = steps_ahead(db, ps, self.clock.now())
        self.engine.prepare(solver_key(parts, *steps), network_of(self.feeder, parts, *steps))

    def submit_run(self, run_id: int) -> Future:
        """Solve a queued run on the solver thread (the event loop keeps answering)."""
        future = self.executor.submit(self._execute, run_id)
        future.add_done_callback(self._published)
        return future

    def _execute(self, run_id: int) -> tuple[Run, float]:
        t0 = time.perf_counter()
        run = execute_run(self.factory, self.engine, run_id, self.clock)
        return run, time.perf_counter() - t0

    def _published(self, future: Future) -> None:
        """After a run's last write: count it, and notify the OpenADR subscribers."""
        if future.cancelled() or future.exception() is not None:
            return
        run, seconds = future.result()
        if run.status not in (RunStatus.SUCCEEDED, RunStatus.FAILED):  # abandoned meanwhile
            return
        self.metrics.run_finished(run, self.engine.method, seconds)
        if run.status == RunStatus.SUCCEEDED and not self.closed:
            self.notifier.run_published(run.id)

    closed: bool = False

    def close(self) -> None:
        self.closed = True
        self.executor.shutdown(wait=True)
        self.notifier.close()
        self.engine.close()


def open_market(settings: Settings, clock: Clock | None = None) -> Market:
    """Migrate the database, load the feeder, create the first operator."""
    feeder = load_feeder(settings.feeder, settings.timezone)
    upgrade(settings.database_url)
    # A connection for each request handled at once (app.api.limits.Admission), and for the
    # runs, webhooks and event streams.
    factory = session_factory(make_engine(settings.database_url,
                                          settings.max_concurrent_requests + 12))
    clock = clock or WallClock()
    if settings.operator_client_id and settings.operator_client_secret:
        if len(settings.operator_client_secret) < MIN_SECRET_LENGTH:
            raise ValueError(f"DEMPC_OPERATOR_CLIENT_SECRET needs at least {MIN_SECRET_LENGTH} "
                             "characters")
        for k in range(3):  # another process starting now may create it first
            try:
                with transaction(factory) as db:
                    ensure_operator(db, settings.operator_client_id,
                                    settings.operator_client_secret, clock.now())
                break
            except IntegrityError:
                if k == 2:
                    raise
    else:
        log.warning("no DEMPC_OPERATOR_CLIENT_ID / DEMPC_OPERATOR_CLIENT_SECRET: no operator "
                    "can sign in")
    with transaction(factory) as db:
        abandon_interrupted(db, feeder.id, clock.now())  # only runs past their interval
    engine = ClearingEngine(feeder, settings.method, settings.horizon,
                            check=settings.centralized_check, executor=settings.executor,
                            ray_address=settings.ray_address,
                            storage_value_usd_per_mwh=settings.storage_value_usd_per_mwh)
    metrics = Metrics()
    notifier = Notifier(factory, feeder, on_delivery=lambda ok: metrics.webhooks.labels(
        "delivered" if ok else "failed").inc(), private_ok=settings.webhook_private_networks)
    return Market(settings, feeder, clock, factory, engine,
                  RateLimiter(settings.rate_limit_per_minute), metrics, notifier)
