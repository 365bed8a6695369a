"""The service: one feeder, its database, its clock, its clearing engine, and the FastAPI
application that exposes them (``create_app``)."""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

from fastapi import FastAPI
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.api.common import ResponseCache
from app.auth import PrincipalCache, RateLimiter, ensure_operator
from app.clock import Clock, WallClock
from app.db import make_engine, session_factory, transaction, upgrade
from app.feeder import Feeder, load_feeder
from app.market.clearing import ClearingEngine, abandon_interrupted, execute_run
from app.metrics import Metrics
from app.models import Run
from app.openadr3.notify import Notifier
from app.settings import Settings

log = logging.getLogger("dempc.service")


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
        from app.market.participants import active

        with self.factory() as db:
            key = tuple(p.bus for p in active(db, self.feeder))
        self.engine.prepare(key, self.feeder.with_participants(list(key)))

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
        if run.status not in ("succeeded", "failed"):  # abandoned meanwhile
            return
        self.metrics.run_finished(run, self.engine.method, seconds)
        if run.status == "succeeded" and not self.closed:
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
        if len(settings.operator_client_secret) < 16:
            raise ValueError("DEMPC_OPERATOR_CLIENT_SECRET needs at least 16 characters")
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
                            ray_address=settings.ray_address)
    metrics = Metrics()
    notifier = Notifier(factory, feeder, on_delivery=lambda ok: metrics.webhooks.labels(
        "delivered" if ok else "failed").inc(), private_ok=settings.webhook_private_networks)
    return Market(settings, feeder, clock, factory, engine,
                  RateLimiter(settings.rate_limit_per_minute), metrics, notifier)


def create_app(settings: Settings | None = None, clock: Clock | None = None) -> FastAPI:
    from app.api import routes
    from app.api.common import tidy_openapi
    from app.api.limits import Admission, BodyLimits
    from app.api.observe import Observe
    from app.api.problems import install

    settings = settings or Settings()
    market = open_market(settings, clock)

    scheduler = None
    if settings.scheduler:
        from app.scheduler import Scheduler

        wait = tuple(w.strip() for w in settings.replay_wait_for.split(",") if w.strip())
        scheduler = Scheduler(market, wait_for=wait)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if scheduler is not None:
            scheduler.start()
        yield
        if scheduler is not None:
            scheduler.stop()
        market.close()

    app = FastAPI(
        title="dempc-market",
        version="0.1.0",
        summary="A transactive energy market for a Community Choice Aggregator",
        description=(
            "Participants' devices bid flexible demand (virtual generation) per 5-minute "
            "interval; each run solves the feeder's multi-period AC optimal power flow "
            "(economic MPC, distributed with ALADIN) and publishes dispatch, locational "
            "marginal prices and each participant's cleared demand response. Interval t of "
            "a run is **binding** (dispatched and settled); t+1 .. t+T-1 are **advisory**.\n\n"
            "Authenticate with OAuth2 client credentials at `POST /v1/auth/token` and send "
            "`Authorization: Bearer <access_token>`. Errors are RFC 9457 "
            "`application/problem+json`; `errors[].pointer` names the field. Times are ISO "
            "8601 in UTC (responses add the feeder's local time in `*_local`)."
        ),
        lifespan=lifespan,
        docs_url=None,  # app.api.routes.docs serves /docs and /redoc without a CDN
        redoc_url=None,
    )
    app.state.market = market
    app.state.scheduler = scheduler
    install(app)
    routes.include(app)
    tidy_openapi(app)
    app.add_middleware(BodyLimits, max_bytes=settings.max_body_bytes,
                       max_depth=settings.max_json_depth)
    app.add_middleware(Admission, limit=settings.max_concurrent_requests)
    app.add_middleware(Observe, metrics=market.metrics,
                       paths=lambda: list(app.openapi()["paths"]))
    return app
