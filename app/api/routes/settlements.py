"""Settlement statements of a local day, as JSON or CSV."""

from __future__ import annotations

import csv
import io
from typing import Annotated

from fastapi import APIRouter, Header, Query
from fastapi.responses import Response

from app.api.common import AUTH_ERRORS, errors, local, participant_scope
from app.api.deps import DbDep, MarketDep, PrincipalDep
from app.api.schemas import Day, Id, ParticipantStatementOut, SettlementIntervalOut, StatementOut
from app.market.settlement import statement

router = APIRouter(tags=["settlements"])


@router.get(
    "/settlements", response_model=StatementOut, operation_id="get_settlements",
    summary="A day's settlement statement",
    description="Per participant and binding interval of `day` (the feeder's local day: 23 "
    "or 25 hours on the DST days): LMP, virtual generation, payment = LMP x VG x 5/60 h, "
    "the bid's cost and the surplus, unrounded; day totals rounded to the cent. A "
    "participant sees its own (naming another in `participant_id` is 403). `format=csv` "
    "(or `Accept: text/csv`) gives the same as CSV.",
    responses=errors(*AUTH_ERRORS, 404, 422) | {200: {"content": {
        "text/csv": {"schema": {"type": "string"}}}}},
)
def settlements(db: DbDep, market: MarketDep, who: PrincipalDep,
                day: Annotated[Day, Query(description="YYYY-MM-DD, the feeder's local day",
                                           examples=["2026-07-15"])],
                participant_id: Annotated[Id | None, Query(
                    description="One participant's (the operator; a participant: only its "
                    "own, another's is 403)")] = None,
                as_format: Annotated[str | None, Query(alias="format",
                                                       pattern="^(json|csv)$")] = None,
                accept: Annotated[str | None, Header(include_in_schema=False)] = None,
                ) -> Response:
    st = statement(db, market.feeder.id, market.feeder.tz, day,
                   participant_scope(who, participant_id))
    tz = market.feeder.tz
    body = StatementOut(
        day=day.isoformat(), timezone=str(tz), start=st["start"], end=st["end"],
        hours=st["hours"], payment_usd=st["payment_usd"], cost_usd=st["cost_usd"],
        surplus_usd=st["surplus_usd"],
        participants=[ParticipantStatementOut(
            participant_id=p["participant_id"], name=p["name"], kind=p["kind"],
            virtual_generation_mwh=p["virtual_generation_mwh"],
            energy_out_mwh=p["energy_out_mwh"], energy_in_mwh=p["energy_in_mwh"],
            payment_usd=p["payment_usd"],
            cost_usd=p["cost_usd"], surplus_usd=p["surplus_usd"],
            intervals=[SettlementIntervalOut(
                interval_start=r.interval_start,
                interval_start_local=local(r.interval_start, tz), run_id=r.run_id,
                bid_id=r.bid_id, lmp_usd_per_mwh=r.lmp_usd_per_mwh,
                virtual_generation_mw=r.virtual_generation_mw, p_out_mw=r.p_out_mw,
                p_in_mw=r.p_in_mw, payment_usd=r.payment_usd,
                cost_usd=r.cost_usd, surplus_usd=r.surplus_usd) for r in p["intervals"]],
        ) for p in st["participants"]])
    want_csv = as_format == "csv" or (as_format is None and accept is not None
                                   and "text/csv" in accept)
    if not want_csv:
        return Response(body.model_dump_json(), media_type="application/json")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["participant_id", "name", "interval_start", "interval_start_local", "run_id",
                "bid_id", "lmp_usd_per_mwh", "virtual_generation_mw", "p_out_mw", "p_in_mw",
                "payment_usd", "cost_usd", "surplus_usd"])
    for p in body.participants:
        for r in p.intervals:
            w.writerow([p.participant_id, p.name, r.interval_start.isoformat(),
                        r.interval_start_local.isoformat(), r.run_id, r.bid_id,
                        repr(r.lmp_usd_per_mwh), repr(r.virtual_generation_mw),
                        repr(r.p_out_mw), repr(r.p_in_mw),
                        *(format(x, "f") for x in (r.payment_usd, r.cost_usd, r.surplus_usd))])
        w.writerow([p.participant_id, p.name, "day total", "", "", "", "", "", "", "",
                    *(format(x, "f") for x in (p.payment_usd, p.cost_usd, p.surplus_usd))])
    w.writerow(["", "all participants", "day total", "", "", "", "", "", "", "",
                *(format(x, "f") for x in (body.payment_usd, body.cost_usd, body.surplus_usd))])
    return Response(buf.getvalue(), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="settlements-'
                             f'{day.isoformat()}.csv"'})
