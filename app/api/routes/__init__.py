"""One router per resource; ``include`` mounts them under /v1 (health and metrics at the
root, the OpenADR 3 view under /openadr3)."""

from __future__ import annotations

from fastapi import FastAPI

from app.api.routes import (
    audit,
    auth,
    bids,
    feed,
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
    app.include_router(health.router)
    app.include_router(metrics.router)
    for r in (auth, participants, bids, feed, runs, results, settlements, market, audit,
              stream):
        app.include_router(r.router, prefix="/v1")
    app.include_router(openadr3.router)
