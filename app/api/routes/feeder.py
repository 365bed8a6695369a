"""The feeder as a one-line diagram (topology, areas, tie lines, where participants are),
and a local day of it at a glance (the operator's dashboard reads both)."""

from __future__ import annotations

from datetime import date
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from app.api.common import AUTH_ERRORS, errors
from app.api.deps import DbDep, MarketDep, OperatorDep, PrincipalDep
from app.api.schemas import Day, FeederOut, OverviewOut
from app.market.diagram import feeder_diagram
from app.market.overview import day_overview
from app.runtime import Market

router = APIRouter(tags=["feeder"])


@router.get("/feeder", response_model=FeederOut, operation_id="get_feeder",
            summary="The feeder's one-line diagram",
            description="Buses placed from the topology alone (a tree drawn down from the "
            "substation), their control areas, branches with the tie lines between areas "
            "marked, and the participants at their buses.",
            responses=errors(*AUTH_ERRORS))
def feeder(db: DbDep, market: MarketDep, who: PrincipalDep) -> FeederOut:
    return FeederOut(**feeder_diagram(db, market.feeder, who))


@router.get("/overview", response_model=OverviewOut, operation_id="get_day_overview",
            summary="A local day at a glance (operator)",
            description="Per interval of the feeder's local day, what is published for it "
            "(binding if its run cleared it, else the latest advisory): LMPs and |V| per "
            "bus, demand, PV, net load, the substation import, the wholesale price, "
            "virtual generation cleared and offered, losses. Intervals with nothing "
            "published are null. Default: today (the market clock's).",
            responses=errors(*AUTH_ERRORS, 422))
async def overview(market: MarketDep, who: OperatorDep,
                   day: Annotated[Day | None, Query(description="YYYY-MM-DD, local",
                                                    examples=["2026-07-15"])] = None
                   ) -> Response:
    day = day or market.clock.now().astimezone(market.feeder.tz).date()
    key = ("overview", day, market.results_version())
    body = market.responses.get(key)
    if body is None:
        body = await run_in_threadpool(_overview_body, market, day)
        market.responses.put(key, body)
    return Response(body, media_type="application/json")


def _overview_body(market: Market, day: date) -> bytes:
    with market.factory() as db:
        data = day_overview(db, market.feeder, day)
    return OverviewOut(**data).model_dump_json().encode()
