"""``GET /metrics``: the Prometheus text format (no token: scrape it from the operations
network, or put it behind the proxy's access rules)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.api.deps import MarketDep
from app.market.state import health

router = APIRouter(tags=["health"])

EXAMPLE = ("# HELP dempc_runs_total Runs that reached their final state\n"
           "# TYPE dempc_runs_total counter\n"
           'dempc_runs_total{price_source="aladin",status="succeeded"} 12.0\n'
           "# HELP dempc_aladin_iterations ALADIN iterations of a run\n"
           "# TYPE dempc_aladin_iterations histogram\n"
           'dempc_aladin_iterations_bucket{le="5.0"} 11.0\n'
           "# HELP dempc_market_degraded 1 while the market is degraded (a run of fallbacks: "
           "DEMPC_DEGRADED_AFTER_FALLBACKS runs in a row without the market method's own "
           "prices), else 0; from the database at scrape time\n"
           "# TYPE dempc_market_degraded gauge\n"
           "dempc_market_degraded 0.0\n")


@router.get("/metrics", operation_id="get_metrics", summary="Prometheus metrics",
            response_class=Response,
            description="Runs (duration, ALADIN iterations, consensus violation, fallbacks, "
            "late), missed intervals, bids accepted and refused by reason, HTTP latency by "
            "route, webhook notifications; counted per process. The market's health, "
            "`dempc_market_degraded` (1/0) and `dempc_fallbacks_in_a_row`, is read from the "
            "database at each scrape: every replica reports the same value.",
            responses={200: {"description": "The Prometheus text exposition format",
                             "content": {"text/plain": {"schema": {"type": "string"},
                                                        "example": EXAMPLE}}}})
def metrics(market: MarketDep) -> Response:
    with market.factory() as db:
        h = health(db, market.feeder.id, market.settings.degraded_after_fallbacks)
    market.metrics.market_health(h)
    return Response(generate_latest(market.metrics.registry), media_type=CONTENT_TYPE_LATEST)
