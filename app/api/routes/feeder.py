"""The feeder as a one-line diagram (topology, areas, tie lines, where participants are),
and a local day of it at a glance (the operator's dashboard reads both)."""

from __future__ import annotations

from datetime import date
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from app.api.common import AUTH_ERRORS, errors
from app.api.deps import DbDep, MarketDep, OperatorDep, PrincipalDep
from app.api.schemas import Day
from app.layout import one_line
from app.market.overview import day_overview
from app.market.participants import active
from app.runtime import Market

router = APIRouter(tags=["feeder"])


class BusOut(BaseModel):
    bus: int
    area: int = Field(description="The control area (an ALADIN agent) the bus belongs to")
    x: float = Field(description="One-line diagram column, from the topology (tidy tree)")
    y: int = Field(description="One-line diagram row: branches from the substation")
    parent: int | None = Field(None, description="The bus it hangs from in the diagram's tree")
    substation: bool
    load_mw: float = Field(description="The case's nominal load at the bus")
    pv_mw: float = Field(description="The PV capacity at the bus")


class BranchOut(BaseModel):
    from_bus: int
    to_bus: int
    tie_line: bool = Field(description="It joins two control areas")


class FeederParticipantOut(BaseModel):
    participant_id: int
    name: str
    bus: int


class FeederOut(BaseModel):
    feeder_id: str
    base_mva: float
    areas: list[int]
    buses: list[BusOut]
    branches: list[BranchOut]
    participants: list[FeederParticipantOut] = Field(
        description="Enabled participants (a participant sees only itself)")

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "feeder_id": "lebanon13", "base_mva": 10.0, "areas": [1, 2],
        "buses": [{"bus": 0, "area": 1, "x": 1.75, "y": 0, "parent": None,
                   "substation": True, "load_mw": 0.0, "pv_mw": 0.0},
                  {"bus": 4, "area": 1, "x": 1.75, "y": 1, "parent": 0,
                   "substation": False, "load_mw": 0.0, "pv_mw": 0.3}],
        "branches": [{"from_bus": 0, "to_bus": 4, "tie_line": False},
                     {"from_bus": 4, "to_bus": 5, "tie_line": True}],
        "participants": [{"participant_id": 3, "name": "Lebanon High School", "bus": 6}]}]})


@router.get("/feeder", response_model=FeederOut, operation_id="get_feeder",
            summary="The feeder's one-line diagram",
            description="Buses placed from the topology alone (a tree drawn down from the "
            "substation), their control areas, branches with the tie lines between areas "
            "marked, and the participants at their buses.",
            responses=errors(*AUTH_ERRORS))
def feeder(db: DbDep, market: MarketDep, who: PrincipalDep) -> FeederOut:
    net = market.feeder.net
    area = {int(b): int(a) for b, a in zip(net.buses.ids, net.buses.area, strict=True)}
    load: dict[int, float] = {}
    for i, p in zip(net.loads.bus, net.loads.p_mw, strict=True):
        load[int(net.buses.ids[i])] = load.get(int(net.buses.ids[i]), 0.0) + float(p)
    pv: dict[int, float] = {}
    for i, p in zip(net.solar.bus, net.solar.p_max_mw, strict=True):
        pv[int(net.buses.ids[i])] = pv.get(int(net.buses.ids[i]), 0.0) + float(p)
    refs = {int(net.buses.ids[i]) for i in net.refs}
    shown = [p for p in active(db, market.feeder)
             if who.is_operator or p.id == who.participant_id]
    ids = net.buses.ids
    return FeederOut(
        feeder_id=market.feeder.id, base_mva=net.base_mva, areas=sorted(set(area.values())),
        buses=[BusOut(bus=p.bus, area=area[p.bus], x=p.x, y=p.y, parent=p.parent,
                      substation=p.bus in refs, load_mw=load.get(p.bus, 0.0),
                      pv_mw=pv.get(p.bus, 0.0)) for p in one_line(net)],
        branches=[BranchOut(from_bus=int(ids[f]), to_bus=int(ids[t]),
                            tie_line=area[int(ids[f])] != area[int(ids[t])])
                  for f, t in zip(net.branches.f, net.branches.t, strict=True)],
        participants=[FeederParticipantOut(participant_id=p.id, name=p.name, bus=p.bus)
                      for p in shown])


Series = list[float | None]


class OverviewOut(BaseModel):
    day: date
    timezone: str
    start: str = Field(description="The local day's first interval, UTC")
    end: str = Field(description="The end of the local day, UTC (23 or 25 hours on DST days)")
    intervals: list[str] = Field(description="Every interval of the day; the series align")
    run_id: list[int | None] = Field(description="The run published for each (None: none)")
    binding: list[bool | None] = Field(description="Cleared by its run (else advisory)")
    stale: list[bool | None] = Field(description="A newer run for the interval failed")
    buses: list[int]
    lmp_usd_per_mwh: dict[str, Series] = Field(description="Per bus")
    vm_pu: dict[str, Series] = Field(description="|V| per bus")
    demand_mw: Series = Field(description="Load forecast used, before virtual generation")
    pv_mw: Series = Field(description="PV forecast used")
    virtual_generation_mw: Series = Field(description="Cleared, all participants")
    offered_mw: Series = Field(description="Offered by the bids, after the bus share")
    net_load_mw: Series = Field(description="demand - PV - virtual generation")
    import_mw: Series = Field(description="The substation's import")
    other_generation_mw: Series = Field(description="Every generator but the substation")
    losses_mw: Series
    storage_mw: Series = Field(description="Taken in by the buses' energy states (the P state "
                               "equation's (x[k+1] - x[k]) / dT); import + other generation = "
                               "net load + losses + storage")
    wholesale_usd_per_mwh: Series = Field(description="The substation's price used")

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "day": "2026-07-15", "timezone": "America/New_York", "start": "2026-07-15T04:00:00Z",
        "end": "2026-07-16T04:00:00Z",
        "intervals": ["2026-07-15T15:00:00Z", "2026-07-15T15:05:00Z"],
        "run_id": [42, None], "binding": [True, None], "stale": [False, None],
        "buses": [0, 6], "lmp_usd_per_mwh": {"0": [41.2, None], "6": [44.9, None]},
        "vm_pu": {"0": [1.0, None], "6": [0.981, None]}, "demand_mw": [3.91, None],
        "pv_mw": [0.62, None], "virtual_generation_mw": [0.12, None],
        "offered_mw": [0.7, None], "net_load_mw": [3.17, None], "import_mw": [3.22, None],
        "other_generation_mw": [0.0, None], "losses_mw": [0.05, None],
        "storage_mw": [0.0, None],
        "wholesale_usd_per_mwh": [41.2, None]}]})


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
