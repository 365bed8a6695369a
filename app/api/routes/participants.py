"""Participants: the operator registers, lists, edits, disables, enables and rotates; a
participant reads itself."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Query, Response

from app.api.common import AUTH_ERRORS, cursor_of, errors, located, page
from app.api.deps import DbDep, MarketDep, OperatorDep, PrincipalDep
from app.api.schemas import (
    RATING_FIELDS,
    DisableBody,
    EnableBody,
    Id,
    Page,
    ParticipantCredentials,
    ParticipantIn,
    ParticipantOut,
    ParticipantPatch,
)
from app.market import participants as svc
from app.market.bounds import Bounds
from app.models import Client, Participant

router = APIRouter(tags=["participants"])
MERGE_PATCH = "application/merge-patch+json"  # RFC 7396


def out(p: Participant, c: Client) -> ParticipantOut:
    return ParticipantOut(id=p.id, name=p.name, bus=p.bus, kind=p.kind, enabled=p.enabled,
                          client_id=c.client_id, created_at=p.created_at,
                          disabled_at=p.disabled_at, baseline=p.baseline, **svc.ratings(p))


@router.post("/participants", status_code=201, response_model=ParticipantCredentials,
             operation_id="register_participant",
             summary="Register a participant (operator)",
             description="A flexible load at one bus that has load, or a generator or a "
             "battery (`kind`) with its ratings at any bus but the substation's (each rating "
             "at most DEMPC_DEVICE_RATING_FACTOR times the feeder's peak load; a rating of "
             "another kind is 422). The answer carries the "
             "participant's `client_id` and `client_secret`; the secret is shown only here. "
             "`Location` is the participant's URL.",
             responses=errors(*AUTH_ERRORS, 413, 422) | located(
                 "The participant's URL, `/v1/participants/{id}`", "/v1/participants/3"))
def register(body: ParticipantIn, response: Response, db: DbDep, market: MarketDep,
             who: OperatorDep) -> ParticipantCredentials:
    p, c, secret = svc.register(db, market.feeder, who, body.name, body.bus, body.kind,
                                market.clock.now(), Bounds.of(market.settings),
                                {n: getattr(body, n) for n in RATING_FIELDS})
    response.headers["Location"] = f"/v1/participants/{p.id}"
    return ParticipantCredentials(**out(p, c).model_dump(), client_secret=secret)


@router.get("/participants", response_model=Page[ParticipantOut],
            operation_id="list_participants",
            summary="List participants (a participant sees itself)",
            responses=errors(*AUTH_ERRORS, 422))
def listing(db: DbDep, market: MarketDep, who: PrincipalDep,
            limit: Annotated[int, Query(ge=1, le=1000)] = 100,
            cursor: Annotated[str | None, Query(description="From `next_cursor`")] = None,
            enabled: bool | None = None) -> Page[ParticipantOut]:
    rows = svc.listing(db, market.feeder, who, cursor_of(cursor), limit, enabled)
    return Page[ParticipantOut](**page(rows, limit, lambda p: out(p, svc.client_of(db, p.id))))


@router.get("/participants/{participant_id}", response_model=ParticipantOut,
            operation_id="get_participant",
            summary="One participant", responses=errors(*AUTH_ERRORS, 404))
def one(participant_id: Id, db: DbDep, market: MarketDep, who: PrincipalDep
        ) -> ParticipantOut:
    p = svc.get(db, market.feeder, who, participant_id)
    return out(p, svc.client_of(db, p.id))


@router.patch("/participants/{participant_id}", response_model=ParticipantOut,
              operation_id="edit_participant",
              summary="Edit a participant's name, bus or baseline method (operator)",
              description="A JSON merge patch (RFC 7396, `application/merge-patch+json`; "
              "`application/json` is taken too): the members sent change, those left out "
              "stay, `null` is 422 (a participant always has a name and a bus). The bus must "
              "be one of the feeder's with load, as at registration. A run takes its "
              "participants when it starts, so a new bus counts from the next run that "
              "starts; a run under way and the results and settlements of earlier runs keep "
              "the old one. `baseline` (a flexible load's) says how its delivery is "
              "measured, the operator's choice, never the participant's. Each change goes to "
              "the audit log.",
              responses=errors(*AUTH_ERRORS, 404, 413, 422))
def edit(participant_id: Id, body: Annotated[ParticipantPatch, Body(media_type=MERGE_PATCH)],
         db: DbDep, market: MarketDep, who: OperatorDep) -> ParticipantOut:
    p = svc.edit(db, market.feeder, who, participant_id, market.clock.now(), body.name,
                 body.bus, body.baseline)
    return out(p, svc.client_of(db, p.id))


@router.post("/participants/{participant_id}/disable", response_model=ParticipantOut,
             operation_id="disable_participant",
             summary="Disable a participant (operator)",
             description="It leaves the market from the next run; its tokens stop working.",
             responses=errors(*AUTH_ERRORS, 404, 413, 422))
def disable(participant_id: Id, db: DbDep, market: MarketDep, who: OperatorDep,
            body: Annotated[DisableBody, Body()] = None) -> ParticipantOut:
    p = svc.disable(db, market.feeder, who, participant_id, market.clock.now(),
                    body.reason if body else None)
    market.principals.clear()  # its tokens: refused from now on in this process
    return out(p, svc.client_of(db, p.id))


@router.post("/participants/{participant_id}/enable", response_model=ParticipantOut,
             operation_id="enable_participant",
             summary="Enable a disabled participant (operator)",
             description="It is back in the market from the next run; its client may request "
             "tokens again with the secret it had (the tokens revoked when it was disabled "
             "stay revoked). Enabling an enabled participant changes nothing (200, as "
             "disabling a disabled one). The reason goes to the audit log.",
             responses=errors(*AUTH_ERRORS, 404, 413, 422))
def enable(participant_id: Id, db: DbDep, market: MarketDep, who: OperatorDep,
           body: Annotated[EnableBody, Body()] = None) -> ParticipantOut:
    p = svc.enable(db, market.feeder, who, participant_id, market.clock.now(),
                   body.reason if body else None)
    return out(p, svc.client_of(db, p.id))


@router.post("/participants/{participant_id}/secret", response_model=ParticipantCredentials,
             operation_id="rotate_participant_secret",
             summary="Rotate a participant's client secret (operator)",
             description="A new secret, shown once; the old one and its tokens stop working.",
             responses=errors(*AUTH_ERRORS, 404))
def rotate(participant_id: Id, db: DbDep, market: MarketDep, who: OperatorDep
           ) -> ParticipantCredentials:
    p, c, secret = svc.rotate(db, market.feeder, who, participant_id, market.clock.now())
    market.principals.clear()  # the old tokens: refused from now on in this process
    return ParticipantCredentials(**out(p, c).model_dump(), client_secret=secret)
