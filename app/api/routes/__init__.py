"""One router per resource; ``include`` mounts them under /v1 (health and metrics at the
root, the OpenADR 3 view under /openadr3, the pages and their static files at the root)."""

from __future__ import annotations

from fastapi import FastAPI

from app.api.routes import (
    audit,
    auth,
    bids,
    feed,
    feeder,
    health,
    market,
    metrics,
    openadr3,
    participants,
    results,
    runs,
    settlements,
    stream,
)


def include(app: FastAPI) -> None:
    from fastapi.staticfiles import StaticFiles

    from app.web import views

    app.include_router(health.router)
    app.include_router(metrics.router)
    for r in (auth, participants, bids, feed, runs, results, settlements, market, audit,
              stream, feeder):
        app.include_router(r.router, prefix="/v1")
    app.include_router(openadr3.router)
    app.include_router(views.router)  # the pages (not in the OpenAPI document)
    app.mount("/static", StaticFiles(directory=views.STATIC), name="static")
