"""One router per resource; ``include`` mounts them under /v1 (health and metrics at the
root, the OpenADR 3 view under /openadr3, the API's documentation pages at /docs and /redoc;
``app.main`` mounts the pages of ``app.web``). Every operation of /v1 and /openadr3 with a
body refuses content of another media type (415, ``app.api.common.body_media_type``)."""

from __future__ import annotations

from fastapi import FastAPI

from app.api.common import BODY_MEDIA_TYPE
from app.api.routes import (
    audit,
    auth,
    bids,
    docs,
    feed,
    feeder,
    health,
    market,
    meters,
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
    for r in (auth, participants, bids, feed, meters, runs, results, settlements, market,
              audit, stream, feeder):
        app.include_router(r.router, prefix="/v1", dependencies=[BODY_MEDIA_TYPE])
    app.include_router(openadr3.router, dependencies=[BODY_MEDIA_TYPE])
    app.include_router(docs.router)  # /docs and /redoc on the vendored assets (not in it)
