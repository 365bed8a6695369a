"""The FastAPI application (``create_app``): the market of ``app.runtime``, the scheduler if
the settings ask for it, the API's routers (``app.api``), the pages (``app.web``), the
problem responses and the middleware. The only module that imports ``app.api`` and
``app.web`` (import-linter's contracts in pyproject.toml)."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from app.api import routes
from app.api.common import tidy_openapi
from app.api.limits import Admission, BodyLimits
from app.api.observe import Observe
from app.api.problems import install
from app.clock import Clock
from app.runtime import open_market
from app.scheduler import Scheduler
from app.settings import Settings
from app.version import package_version
from app.web import views


def create_app(settings: Settings | None = None, clock: Clock | None = None) -> FastAPI:
    """The application over the market of ``settings`` (default: from the environment) on
    ``clock`` (default: the wall clock)."""
    settings = settings or Settings()
    market = open_market(settings, clock)

    scheduler = None
    if settings.scheduler:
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
        version=package_version(),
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
    app.include_router(views.router)  # the pages (not in the OpenAPI document)
    app.mount("/static", StaticFiles(directory=views.STATIC), name="static")
    tidy_openapi(app)
    app.add_middleware(BodyLimits, max_bytes=settings.max_body_bytes,
                       max_depth=settings.max_json_depth)
    app.add_middleware(Admission, limit=settings.max_concurrent_requests)
    app.add_middleware(Observe, metrics=market.metrics,
                       paths=lambda: list(app.openapi()["paths"]))
    return app
