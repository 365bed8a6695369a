"""Published prices (LMPs per bus) and dispatch."""

from __future__ import annotations

import json
from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from app.api.common import AUTH_ERRORS, errors, local, participant_scope
from app.api.deps import DbDep, MarketDep, PrincipalDep
from app.api.schemas import (
    BusDispatchOut,
    DispatchOut,
    GeneratorDispatchOut,
    Id,
    Page,
    ParticipantDispatchOut,
    PriceOut,
    Time,
    VirtualGenerationOut,
)
from app.clock import INTERVAL, floor_grid, iso
from app.enums import ParticipantKind
from app.market import results as svc
from app.market import runs
from app.market.errors import Invalid
from app.runtime import Market

router = APIRouter(tags=["prices and dispatch"])
MAX_WINDOW_H = 7 * 24


def _window(market: MarketDep, start: datetime | None, end: datetime | None,
            db: DbDep | None = None, run_id: int | None = None) -> tuple[datetime, datetime]:
    """The window asked for; without one, the run's horizon (with ``run_id``) or the
    current interval through the next two hours."""
    if run_id is not None and start is None and end is None and db is not None:
        run = runs.find(db, market.feeder.id, run_id)
        if run is not None:
            return run.interval_start, run.interval_start + run.horizon * INTERVAL
    d0, d1 = svc.default_window(market.clock.now())
    start = start or (d0 if end is None else end - (d1 - d0))
    end = end or start + (d1 - d0)
    if end <= start:
        raise Invalid("end must be after start", None,
                      errors=[{"parameter": "end", "detail": "not after start"}])
    if (end - start).total_seconds() > MAX_WINDOW_H * 3600:
        raise Invalid(f"at most {MAX_WINDOW_H} hours at a time", None,
                      errors=[{"parameter": "end", "detail": "window too long"}])
    return start, end


def _offset(cursor: str | None) -> int:
    if not cursor:
        return 0
    if not cursor.isdigit():
        raise Invalid("not a cursor from this API", None,
                      errors=[{"parameter": "cursor", "detail": "not a cursor"}])
    return int(cursor)


@router.get(
    "/prices", response_model=Page[PriceOut], operation_id="list_prices",
    summary="Locational marginal prices",
    description="Per bus and interval, from the latest good run that covers the interval: "
    "`binding` if that run cleared it, advisory otherwise; `stale` if a newer run for it "
    "failed. Default window: the current interval through the next two hours. With "
    "`run_id`, that run's own prices for every interval it solved (its whole horizon "
    "unless `start` / `end` say otherwise).",
    responses=errors(*AUTH_ERRORS, 422),
)
async def prices(market: MarketDep, who: PrincipalDep,
                 start: Annotated[Time | None, Query()] = None,
                 end: Annotated[Time | None, Query()] = None,
                 bus: Id | None = None, binding: bool | None = None,
                 run_id: Annotated[Id | None, Query(description="One run's own prices")] = None,
                 limit: Annotated[int, Query(ge=1, le=10000)] = 1000,
                 cursor: str | None = None) -> Response:
    off = _offset(cursor)
    # Everyone reads the same prices, and they change only when a run ends: the answer is
    # cached under its query and the newest announcement of the outbox. That one indexed
    # read (a fraction of a millisecond; readers never wait for writers, in WAL SQLite and
    # in PostgreSQL) runs on the event loop: a worker thread for it cost more than the
    # query (0.27x the bare endpoint's throughput that way, 0.41x this way).
    now = floor_grid(market.clock.now()) if start is None or end is None else None
    args = (start, end, bus, binding, run_id, limit, off)
    key = ("prices", now, *args, market.results_version())
    body = market.responses.get(key)
    if body is None:
        body = await run_in_threadpool(_prices_body, market, *args)
        market.responses.put(key, body)
    return Response(body, media_type="application/json")


def _prices_body(market: Market, start: datetime | None, end: datetime | None,
                 bus: int | None, binding: bool | None, run_id: int | None, limit: int,
                 off: int) -> bytes:
    with market.factory() as db:
        start, end = _window(market, start, end, db, run_id)
        rows = svc.prices(db, market.feeder.id, start, end, bus, binding, run_id)
    tz = market.feeder.tz
    items = [{"interval_start": iso(r.interval_start),
              "interval_start_local": local(r.interval_start, tz).isoformat(),
              "bus": r.bus, "lmp_usd_per_mwh": r.lmp_usd_per_mwh,
              "lmp_q_usd_per_mvarh": r.lmp_q_usd_per_mvarh, "binding": s.binding,
              "run_id": s.run.id, "stale": s.stale} for r, s in rows[off:off + limit]]
    nxt = str(off + limit) if off + limit < len(rows) else None
    return json.dumps({"items": items, "next_cursor": nxt}, allow_nan=False).encode()


@router.get(
    "/dispatch", response_model=Page[DispatchOut], operation_id="list_dispatch",
    summary="Dispatch per interval",
    description="The operator sees the whole feeder (|V|, angles, the case's generators, "
    "losses, and every participant's cleared response); a participant only its own. "
    "`participants` has one row per participant with its kind's quantities: a flexible "
    "load's virtual generation, a generator's P and Q, a battery's charge, discharge, net P, "
    "Q and state of charge; `virtual_generation` lists the flexible loads' as before. "
    "`participant_id`: that participant's rows only (a participant naming another is 403).",
    responses=errors(*AUTH_ERRORS, 422),
)
def dispatch(db: DbDep, market: MarketDep, who: PrincipalDep,
             start: Annotated[Time | None, Query()] = None,
             end: Annotated[Time | None, Query()] = None, binding: bool | None = None,
             run_id: Annotated[Id | None, Query(description="One run's own dispatch")] = None,
             participant_id: Annotated[Id | None, Query(
                 description="One participant's cleared response (the operator; a "
                 "participant: only its own, another's is 403)")] = None,
             limit: Annotated[int, Query(ge=1, le=1000)] = 100,
             cursor: str | None = None) -> Page[DispatchOut]:
    scope = participant_scope(who, participant_id)
    start, end = _window(market, start, end, db, run_id)
    rows = svc.dispatch(db, market.feeder.id, start, end, binding, scope, run_id)
    off = _offset(cursor)
    tz = market.feeder.tz
    items = []
    for d in rows[off:off + limit]:
        items.append(DispatchOut(
            interval_start=d.t, interval_start_local=local(d.t, tz), run_id=d.source.run.id,
            binding=d.source.binding, stale=d.source.stale,
            losses_mw=d.totals.losses_mw if d.totals else None,
            demand_mw=d.totals.demand_mw if d.totals else None,
            buses=[BusDispatchOut(bus=b.bus, vm_pu=b.vm_pu, va_deg=b.va_deg,
                                  energy_state_pu_h=b.energy_state_pu_h) for b in d.buses],
            generators=[GeneratorDispatchOut(generator=g.generator, bus=g.bus, pg_mw=g.pg_mw,
                                             qg_mvar=g.qg_mvar) for g in d.generators],
            virtual_generation=[VirtualGenerationOut(
                participant_id=v.participant_id, bus=v.bus, p_mw=v.p_mw, q_mvar=v.q_mvar,
                offered_mw=v.offered_mw, lmp_usd_per_mwh=v.lmp_usd_per_mwh)
                for v in d.virtual_generation],
            participants=sorted([ParticipantDispatchOut(  # every VG row is a flexible load's
                participant_id=v.participant_id, kind=ParticipantKind.FLEXIBLE_LOAD, bus=v.bus,
                lmp_usd_per_mwh=v.lmp_usd_per_mwh, virtual_generation_mw=v.p_mw,
                offered_mw=v.offered_mw) for v in d.virtual_generation] + [
                ParticipantDispatchOut(
                    participant_id=x.participant_id, kind=ParticipantKind(x.kind), bus=x.bus,
                    lmp_usd_per_mwh=x.lmp_usd_per_mwh, offered_mw=x.offered_mw,
                    virtual_generation_mw=None, p_mw=x.p_mw, q_mvar=x.q_mvar,
                    charge_mw=x.charge_mw, discharge_mw=x.discharge_mw, soc_mwh=x.soc_mwh)
                for x in d.devices], key=lambda r: r.participant_id)))
    nxt = str(off + limit) if off + limit < len(rows) else None
    return Page[DispatchOut](items=items, next_cursor=nxt)
