"""One router per resource; ``include`` mounts them under /v1 (health at the root)."""

from __future__ import annotations

from fastapi import FastAPI

from app.api.routes import (
    audit,
    auth,
    bids,
    feed,
    health,
    market,
    participants,
    results,
    runs,
    settlements,
)


def include(app: FastAPI) -> None:
    app.include_router(health.router)
    for r in (auth, participants, bids, feed, runs, results, settlements, market, audit):
        app.include_router(r.router, prefix="/v1")
