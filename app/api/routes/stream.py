"""``GET /v1/stream``: server-sent events of the market's new runs.

The operator receives ``run`` (interval, status, source, and the market's health as the
event is sent) for every run that reaches its final state, and ``market`` (the health, its
reason, the fallbacks in a row, since when) whenever the health differs from what that
connection last said: each connection starts at ``ok`` (one opened on a degraded market
begins with a ``market`` event), and a change comes, with no id of its own, just before the
``run`` it came with. A participant receives ``prices`` (its bus's LMPs, binding and
advisory) and ``dispatch`` (its cleared virtual generation) for every run that published.
Event ids are the outbox's (``app.market.announcements``): a client reconnecting with
``Last-Event-ID`` gets everything after it, so nothing is lost across a dropped connection
(a participant's ``prices`` carry no id of their own: the ``dispatch`` that follows carries
the run's, so a connection lost between the two repeats the prices rather than dropping the
dispatch; so with the operator's ``market`` and the ``run`` after it)."""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Header, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.sse import EventSourceResponse, ServerSentEvent
from sqlalchemy.orm import Session

from app.api.common import AUTH_ERRORS, errors, local
from app.api.deps import MarketDep, PrincipalDep, lookup_principal
from app.auth import AuthError, Principal
from app.clock import iso
from app.enums import ParticipantKind, RunStatus
from app.market import announcements, results
from app.market.state import Health, health
from app.models import ClearedVirtualGeneration, DeviceResult, Participant, Run
from app.runtime import Market

router = APIRouter(tags=["stream"])
POLL_S = 0.5  # how often the outbox is read (any process may have written it)
GAP_WAIT_S = 3.0  # a missing id younger than this is waited for (a commit still to land)
REAUTH_S = 30.0  # the token is checked again this often; the stream ends when it fails

EXAMPLE = (
    "id: 17\nevent: run\ndata: {\"run_id\": 42, \"interval_start\": \"2026-07-15T15:00:00Z\","
    " \"status\": \"succeeded\", \"price_source\": \"aladin\", \"late\": false, ..., "
    "\"health\": \"ok\", \"health_reason\": null}\n\n"
    "event: market\ndata: {\"health\": \"degraded\", \"reason\": \"3 runs in a row without "
    "the aladin method's own prices since 2026-07-15T15:05:00Z; the latest, run 45 "
    "(2026-07-15T15:15:00Z): prices from previous_plan\", \"fallbacks_in_a_row\": 3, "
    "\"since\": \"2026-07-15T15:05:00Z\", \"since_local\": \"2026-07-15T11:05:00-04:00\"}\n\n"
    "id: 20\nevent: run\ndata: {\"run_id\": 45, \"interval_start\": \"2026-07-15T15:15:00Z\","
    " \"status\": \"succeeded\", \"price_source\": \"previous_plan\", \"fallback\": true, ..., "
    "\"health\": \"degraded\", \"health_reason\": \"3 runs in a row ...\"}\n\n"
    "event: prices\ndata: {\"run_id\": 42, \"bus\": 3, \"prices\": [{\"interval_start\": "
    "\"2026-07-15T15:00:00Z\", \"binding\": true, \"lmp_usd_per_mwh\": 65.21}, ...]}\n\n"
    "id: 17\nevent: dispatch\ndata: {\"run_id\": 42, \"participant_id\": 7, \"intervals\": "
    "[{\"interval_start\": \"2026-07-15T15:00:00Z\", \"binding\": true, "
    "\"virtual_generation_mw\": 0.031, ...}]}\n\n")


class Cursor:
    """The last id delivered, and the ids skipped over a gap only once it is old."""

    def __init__(self, last: int) -> None:
        self.last = last
        self.gap_since: float | None = None
        self.health = "ok"  # the market's health as this stream last told it (operator)

    def take(self, ids: list[int]) -> list[int]:
        out = []
        for i in ids:
            if i != self.last + 1:
                now = time.monotonic()
                self.gap_since = self.gap_since or now
                if now - self.gap_since < GAP_WAIT_S:
                    break
            self.gap_since = None
            out.append(i)
            self.last = i
        return out


def _health(market: Market, db: Session) -> Health:
    return health(db, market.feeder.id, market.settings.degraded_after_fallbacks)


def _market_event(h: Health, tz: Any) -> ServerSentEvent:
    since = h.degraded_since
    return ServerSentEvent(event="market", data={
        "health": h.state, "reason": h.reason,
        "fallbacks_in_a_row": h.fallbacks_in_a_row, "since": iso(since) if since else None,
        "since_local": local(since, tz).isoformat() if since else None})


def _run(r: Run, tz: Any) -> dict[str, Any]:
    return {"run_id": r.id, "interval_start": iso(r.interval_start),
            "interval_start_local": local(r.interval_start, tz).isoformat(),
            "status": r.status, "price_source": r.price_source, "late": r.late,
            "fallback": r.price_source is not None and r.price_source != r.method,
            "iterations": r.iterations, "consensus_violation": r.consensus_violation,
            "finished_at": iso(r.finished_at) if r.finished_at else None,
            "failure_reason": r.failure_reason}


def _interval(v: ClearedVirtualGeneration | DeviceResult) -> dict[str, Any]:
    """One interval of a participant's cleared response, with its kind's quantities."""
    row = {"interval_start": iso(v.interval_start), "binding": v.binding}
    if isinstance(v, ClearedVirtualGeneration):
        return row | {"virtual_generation_mw": v.p_mw, "offered_mw": v.offered_mw,
                      "lmp_usd_per_mwh": v.lmp_usd_per_mwh}
    quantities = (("p_mw", "q_mvar", "offered_mw") if v.kind == ParticipantKind.GENERATOR
                  else ("p_mw", "q_mvar", "charge_mw", "discharge_mw", "soc_mwh"))
    return row | {n: getattr(v, n) for n in quantities} | {
        "lmp_usd_per_mwh": v.lmp_usd_per_mwh}


def _for_participant(market: Market, p: Participant, r: Run, eid: str
                     ) -> list[ServerSentEvent]:
    with market.factory() as db:
        prices, vg = results.of_participant(db, r.id, p)
    head = {"run_id": r.id, "interval_start": iso(r.interval_start),
            "price_source": r.price_source, "late": r.late}
    return [
        ServerSentEvent(event="prices", data=head | {"bus": p.bus, "prices": [
            {"interval_start": iso(b.interval_start), "binding": b.binding,
             "lmp_usd_per_mwh": b.lmp_usd_per_mwh} for b in prices]}),
        ServerSentEvent(event="dispatch", id=eid, data=head | {
            "participant_id": p.id, "kind": p.kind, "bus": p.bus,
            "intervals": [_interval(v) for v in vg]}),
    ]


def _next(market: Market, who: Principal, cursor: Cursor) -> list[ServerSentEvent]:
    tz = market.feeder.tz
    with market.factory() as db:
        rows = announcements.after(db, market.feeder.id, cursor.last)
        p = db.get(Participant, who.participant_id) if who.participant_id else None
        by_id = {e.id: (e, r) for e, r in rows}
        taken = cursor.take(sorted(by_id))
        # The operator's: the health as these events are sent (one query for them all).
        h = _health(market, db) if who.is_operator and taken else None
    out: list[ServerSentEvent] = []
    for i in taken:
        _, r = by_id[i]
        if h is not None:
            now = h.state
            if now != cursor.health:
                out.append(_market_event(h, tz))
                cursor.health = now
            out.append(ServerSentEvent(event="run", id=str(i), data=_run(r, tz) | {
                "health": now, "health_reason": h.reason}))
        elif p is not None and r.status == RunStatus.SUCCEEDED:
            out.extend(_for_participant(market, p, r, str(i)))
    return out


def _start(market: Market, who: Principal, last_event_id: str | None
           ) -> tuple[Cursor, list[ServerSentEvent]]:
    """Where the stream starts, and (the operator's, on a degraded market) its first event."""
    with market.factory() as db:
        if last_event_id is not None and last_event_id.strip().isdigit():
            cursor = Cursor(int(last_event_id.strip()))
        else:
            cursor = Cursor(announcements.latest(db, market.feeder.id))
        h = _health(market, db) if who.is_operator else None
    if h is None or not h.degraded:
        return cursor, []
    cursor.health = h.state
    return cursor, [_market_event(h, market.feeder.tz)]


def _still_valid(market: Market, token: str) -> bool:
    try:
        lookup_principal(market, token)
        return True
    except AuthError:
        return False


@router.get(
    "/stream", response_class=EventSourceResponse, operation_id="stream_events",
    summary="Server-sent events of new runs",
    description="`text/event-stream`. The operator: `run` for each run that reaches its "
    "final state (succeeded, failed, missed, suspended, abandoned), with the market's "
    "`health` (`ok`, `degraded`) and `health_reason` as the event is sent; and `market` "
    "(`health`, `reason`, `fallbacks_in_a_row`, `since`, `since_local`, as `GET /v1/market` "
    "has them) whenever the health differs from what the stream last said: the stream "
    "starts at `ok` (so one opened on a degraded market begins with a `market` event), and "
    "a change comes before the `run` it came with, without an id of its own. The market is "
    "degraded after `DEMPC_DEGRADED_AFTER_FALLBACKS` runs in a row without the market "
    "method's own prices. A participant: `prices` "
    "(its bus's LMPs of the run's intervals, binding and advisory) and `dispatch` (its "
    "cleared virtual generation) for each run that published. Reconnect with "
    "`Last-Event-ID` to get every event after that id; without it the stream starts with "
    "the next run. Comments keep the connection alive; the stream ends when the token "
    "expires (reconnect with a new one).",
    responses=errors(*AUTH_ERRORS) | {200: {"description": "The event stream", "content": {
        "text/event-stream": {"schema": {"type": "string"}, "example": EXAMPLE}}}},
)
async def stream(
    request: Request, market: MarketDep, who: PrincipalDep,
    last_event_id: Annotated[str | None, Header(
        alias="Last-Event-ID", max_length=20, description="The id of the last event seen",
        examples=["17"])] = None,
) -> AsyncIterator[ServerSentEvent]:
    cursor, first = await run_in_threadpool(_start, market, who, last_event_id)
    token = request.state.token  # the bearer token or the pages' session
    checked = time.monotonic()
    yield ServerSentEvent(comment="dempc-market stream", retry=2000)
    for ev in first:
        yield ev
    while not market.closed:
        for ev in await run_in_threadpool(_next, market, who, cursor):
            yield ev
        if time.monotonic() - checked > REAUTH_S:
            if not await run_in_threadpool(_still_valid, market, token):
                return
            checked = time.monotonic()
        await anyio.sleep(POLL_S)
