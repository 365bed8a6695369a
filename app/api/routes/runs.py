"""Runs: clear the next open interval (operator), and read runs, their inputs and history."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Header, Query
from fastapi.responses import JSONResponse
from sqlalchemy.exc import IntegrityError

from app.api.common import AUTH_ERRORS, cursor_of, errors, idempotent, local, located, page
from app.api.deps import DbDep, MarketDep, OperatorDep, PrincipalDep
from app.api.problems import problem
from app.api.schemas import (
    CancelIn,
    Id,
    Page,
    RunBody,
    RunHistoryOut,
    RunInputsOut,
    RunOut,
    Time,
)
from app.clock import intervals
from app.db import transaction
from app.enums import RunStatus
from app.market import runs
from app.market.bounds import Bounds
from app.market.clearing import cancel_run, request_run
from app.market.errors import Conflict
from app.models import Run

router = APIRouter(tags=["runs"])


def out(r: Run, tz: object) -> RunOut:
    ts = intervals(r.interval_start, r.horizon)
    return RunOut(
        id=r.id, feeder_id=r.feeder_id, interval_start=r.interval_start,
        interval_start_local=local(r.interval_start, tz), binding_interval=ts[0],
        advisory_intervals=ts[1:], horizon=r.horizon, status=r.status, method=r.method,
        price_source=r.price_source, late=r.late, created_at=r.created_at,
        started_at=r.started_at, finished_at=r.finished_at, iterations=r.iterations,
        consensus_violation=r.consensus_violation, objective_usd_per_h=r.objective_usd_per_h,
        solve_seconds=r.solve_seconds, build_seconds=r.build_seconds,
        failure_reason=r.failure_reason, solver_version=r.solver_version, settings=r.settings,
        fallback=r.price_source is not None and r.price_source != r.method,
        attempts=r.attempts or [], centralized_check=r.centralized_check,
        superseded_by=r.superseded_by)


@router.post(
    "/runs", status_code=202, response_model=RunOut, operation_id="request_run",
    summary="Clear the next open interval",
    description="Closes the gate of the next open interval t (the first whose gate time is "
    "ahead and that has no run yet, as `GET /v1/clock` names it; at most "
    "`DEMPC_MAX_DAYS_AHEAD` days ahead, else 409), or of `interval_start` (at most that far "
    "ahead, else 422), and solves t .. t+T-1 on the solver thread; answers at once with the "
    "queued run and its `Location`. Poll `GET /v1/runs/{id}` until it has succeeded or "
    "failed. 409 with the existing run if t already has one. With `Idempotency-Key`, a "
    "retry returns the first answer (the same run) and clears nothing again.",
    responses=errors(*AUTH_ERRORS, 409, 413, 422) | located(
        "The queued run: `/v1/runs/{id}`", "/v1/runs/12", 202),
)
def post(market: MarketDep, who: OperatorDep,
         body: Annotated[RunBody, Body()] = None,
         idempotency_key: Annotated[str | None, Header(max_length=255)] = None
         ) -> JSONResponse:
    now, tz = market.clock.now(), market.feeder.tz
    queued: list[int] = []
    try:
        with transaction(market.factory) as db:
            def produce() -> RunOut:
                run = request_run(db, market.feeder, who, now,
                                  market.settings.gate_lead_seconds, market.settings.method,
                                  market.settings.horizon,
                                  body.interval_start if body else None,
                                  Bounds.of(market.settings))
                queued.append(run.id)
                return out(run, tz)

            answer = idempotent(db, who, idempotency_key,
                                body.model_dump(mode="json") if body else None, 202, now,
                                produce, lambda run: f"/v1/runs/{run['id']}")
    except IntegrityError:  # another request created t's run meanwhile
        return _conflict(market, None, Conflict("this interval already has a run"))
    except Conflict as exc:
        return _conflict(market, exc.extra.get("run_id"), exc)
    for run_id in queued:  # committed: the solver thread finds it (none on a replay)
        market.submit_run(run_id)
    return answer


def _conflict(market: MarketDep, run_id: int | None, exc: Conflict) -> JSONResponse:
    """409 with the existing run of the interval."""
    existing = None
    with market.factory() as db:
        fid = market.feeder.id
        r = runs.find(db, fid, run_id) if run_id is not None else runs.latest(db, fid)
        existing = out(r, market.feeder.tz).model_dump(mode="json") if r else None
    return problem(409, exc.title, exc.detail, "conflict", errors=exc.errors or None,
                   run=existing)


@router.get("/runs", response_model=Page[RunOut], operation_id="list_runs",
            summary="List runs (newest first)",
            responses=errors(*AUTH_ERRORS, 422))
def listing(db: DbDep, market: MarketDep, who: PrincipalDep,
            start: Annotated[Time | None, Query()] = None,
            end: Annotated[Time | None, Query()] = None,
            status: RunStatus | None = None,
            limit: Annotated[int, Query(ge=1, le=1000)] = 100,
            cursor: str | None = None) -> Page[RunOut]:
    rows = runs.listing(db, market.feeder.id, cursor_of(cursor), limit, start, end, status)
    return Page[RunOut](**page(rows, limit, lambda r: out(r, market.feeder.tz)))


@router.post(
    "/runs/{run_id}/cancel", response_model=RunOut, operation_id="cancel_run",
    summary="Cancel a stuck run (operator)",
    description="A queued or running run becomes `cancelled` (price source none; the reason "
    "stored and audited); a solve still under way is dropped when it ends. Its interval can "
    "then be run again, until the interval ends, with `POST /v1/runs` and its "
    "`interval_start`: that run supersedes it (`superseded_by`), and is the interval's one "
    "run that publishes. 409 for a run that has already ended.",
    responses=errors(*AUTH_ERRORS, 404, 409, 413, 422))
def cancel(run_id: Id, body: CancelIn, db: DbDep, market: MarketDep,
           who: OperatorDep) -> RunOut:
    runs.get(db, market.feeder.id, run_id)
    return out(cancel_run(db, who, run_id, body.reason, market.clock.now()), market.feeder.tz)


@router.get("/runs/{run_id}", response_model=RunOut, operation_id="get_run", summary="One run",
            responses=errors(*AUTH_ERRORS, 404))
def one(run_id: Id, db: DbDep, market: MarketDep, who: PrincipalDep) -> RunOut:
    return out(runs.get(db, market.feeder.id, run_id), market.feeder.tz)


@router.get("/runs/{run_id}/inputs", response_model=RunInputsOut, operation_id="get_run_inputs",
            summary="Every input a run used, and where each came from (operator)",
            description="Bids (interval, standing or none, and the MW offered after the bus "
            "share), forecasts and wholesale prices (posted, participant, profile, persisted "
            "or case) and the measured state; `dempc rerun` solves them again.",
            responses=errors(*AUTH_ERRORS, 404))
def inputs(run_id: Id, db: DbDep, market: MarketDep, who: OperatorDep) -> RunInputsOut:
    return RunInputsOut(run_id=run_id, inputs=runs.get(db, market.feeder.id, run_id).inputs)


@router.get("/runs/{run_id}/history", response_model=RunHistoryOut,
            operation_id="get_run_history",
            summary="The solver's iterations (ALADIN: objective, consensus, step per "
            "iteration)", responses=errors(*AUTH_ERRORS, 404))
def history(run_id: Id, db: DbDep, market: MarketDep, who: PrincipalDep) -> RunHistoryOut:
    r = runs.get(db, market.feeder.id, run_id)
    return RunHistoryOut(run_id=r.id, method=r.method, iterations=r.history or [])
