"""The OpenADR 3.1 VTN view of the market (``/openadr3``): HTTP in, ``app.openadr3.vtn``
calls, OpenADR objects out. The same OAuth2 client credentials as ``/v1`` (the token
endpoint is also at ``/openadr3/auth/token``, discoverable at ``/openadr3/auth/server``)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Request, Response

from app.api.common import AUTH_ERRORS, errors, located
from app.api.deps import DbDep, MarketDep, PrincipalDep
from app.api.routes import auth
from app.market.bounds import Bounds
from app.openadr3 import vtn
from app.openadr3.schemas import (
    AuthServerInfo,
    Event,
    ObjectID,
    Program,
    Report,
    ReportIn,
    Resource,
    Subscription,
    SubscriptionIn,
    Ven,
)

router = APIRouter(prefix="/openadr3", tags=["openadr3"])

Skip = Annotated[int, Query(ge=0, le=2**31 - 1, description="Objects to skip")]
Limit = Annotated[int, Query(ge=1, le=vtn.MAX_LIMIT, description="At most this many")]
Targets = Annotated[list[str] | None, Query(max_length=50, description="Only objects "
                                            "targeted at one of these (e.g. bus-3)",
                                            examples=[["bus-3"]])]
ProgramQ = Annotated[str | None, Query(alias="programID", max_length=128,
                                       examples=["lebanon13"])]
OUT: dict[str, Any] = {"response_model_exclude_none": True}

_T = "2026-07-15T15:00:00Z"
EVENT_EXAMPLE = {
    "id": "run-42-bus-3", "createdDateTime": "2026-07-15T14:59:02Z",
    "modificationDateTime": "2026-07-15T14:59:02Z", "objectType": "EVENT",
    "programID": "lebanon13", "eventName": "LMP bus 3, run 42 (aladin)", "priority": 0,
    "targets": ["bus-3"],
    "payloadDescriptors": [{"objectType": "EVENT_PAYLOAD_DESCRIPTOR", "payloadType": "PRICE",
                            "units": "KWH", "currency": "USD"},
                           {"objectType": "EVENT_PAYLOAD_DESCRIPTOR",
                            "payloadType": vtn.MARKET_INTERVAL}],
    "intervalPeriod": {"start": _T, "duration": "PT5M"},
    "intervals": [{"id": 0, "intervalPeriod": {"start": _T, "duration": "PT5M"},
                   "payloads": [{"type": "PRICE", "values": [0.06521]},
                                {"type": vtn.MARKET_INTERVAL, "values": ["BINDING"]}]},
                  {"id": 1, "intervalPeriod": {"start": "2026-07-15T15:05:00Z",
                                               "duration": "PT5M"},
                   "payloads": [{"type": "PRICE", "values": [0.06487]},
                                {"type": vtn.MARKET_INTERVAL, "values": ["ADVISORY"]}]}],
}
PROGRAM_EXAMPLE = {
    "id": "lebanon13", "objectType": "PROGRAM", "programName": "lebanon13 real-time market",
    "intervalPeriod": {"duration": "PT5M"},
    "programDescriptions": [{"URL": "https://market.example/docs"}],
    "payloadDescriptors": EVENT_EXAMPLE["payloadDescriptors"],
    "attributes": [{"type": "x-DEMPC_TIME_ZONE", "values": ["America/New_York"]}],
    "targets": ["bus-1", "bus-2", "bus-3"],
}
VEN_EXAMPLE = {"id": "ven-7", "createdDateTime": "2026-07-15T14:00:00Z",
               "modificationDateTime": "2026-07-15T14:00:00Z", "objectType": "VEN",
               "venName": "bakery on bus 3", "clientID": "participant-7-3fa2c9d1",
               "targets": ["bus-3"],
               "attributes": [{"type": "x-DEMPC_PARTICIPANT_ID", "values": [7]},
                              {"type": "x-DEMPC_BUS", "values": [3]}]}
RESOURCE_EXAMPLE = {"id": "resource-7", "createdDateTime": "2026-07-15T14:00:00Z",
                    "modificationDateTime": "2026-07-15T14:00:00Z", "objectType": "RESOURCE",
                    "resourceName": "flexible-load-7", "venID": "ven-7",
                    "clientID": "participant-7-3fa2c9d1", "targets": ["bus-3"],
                    "attributes": [{"type": "x-DEMPC_KIND", "values": ["flexible_load"]}]}
REPORT_IN = {
    "eventID": "run-42-bus-3", "clientName": "bakery-ven", "reportName": "metered usage",
    "payloadDescriptors": [{"objectType": "REPORT_PAYLOAD_DESCRIPTOR", "payloadType": "USAGE",
                            "readingType": "DIRECT_READ", "units": "KWH"}],
    "resources": [{"resourceName": "flexible-load-7",
                   "intervalPeriod": {"start": _T, "duration": "PT5M"},
                   "intervals": [{"id": 0, "payloads": [{"type": "USAGE",
                                                         "values": [41.7]}]}]}],
}
REPORT_EXAMPLE = REPORT_IN | {"id": "report-5", "createdDateTime": "2026-07-15T15:06:00Z",
                              "modificationDateTime": "2026-07-15T15:06:00Z",
                              "objectType": "REPORT", "programID": "lebanon13",
                              "clientID": "participant-7-3fa2c9d1"}
SUB_IN = {"clientName": "bakery-ven", "programID": "lebanon13",
          "objectOperations": [{"objects": ["EVENT"], "operations": ["CREATE"],
                                "mechanism": "WEBHOOK",
                                "callbackUrl": "https://ven.example/openadr/notify",
                                "bearerToken": "a-token-the-ven-checks"}]}
SUB_EXAMPLE = SUB_IN | {"id": "subscription-2", "createdDateTime": "2026-07-15T14:10:00Z",
                        "modificationDateTime": "2026-07-15T14:10:00Z",
                        "objectType": "SUBSCRIPTION", "clientID": "participant-7-3fa2c9d1"}


def ok(example: Any, code: int = 200) -> dict[int | str, dict[str, Any]]:
    return {code: {"content": {"application/json": {"example": example}}}}


def created(example: dict[str, Any], kind: str) -> dict[int | str, dict[str, Any]]:
    """A 201 with the created object and its URL in ``Location`` (RFC 9110; OpenADR 3 names
    no header, its clients read the body)."""
    return located(f"The {kind[:-1]}'s URL, `/openadr3/{kind}/{{id}}`",
                   f"/openadr3/{kind}/{example['id']}",
                   content={"application/json": {"example": example}})


def _docs(request: Request) -> str:
    return str(request.base_url) + "docs"


# ---------------------------------------------------------------------------- auth

router.add_api_route(
    "/auth/token", auth.token, methods=["POST"], name="openadr3_token",
    response_model=auth.TokenOut, summary="Exchange client credentials for a token (OpenADR 3)",
    description="The same endpoint as `POST /v1/auth/token`, where OpenADR 3 clients look.",
    responses=errors(400, 401, 413, 422, 429), tags=["openadr3"])


@router.get("/auth/server", response_model=AuthServerInfo, summary="Where to get a token",
            description="OpenADR 3's discovery of the OAuth2 token endpoint (no token needed).",
            responses=ok({"tokenURL": "https://market.example/openadr3/auth/token"}))
def auth_server(request: Request) -> AuthServerInfo:
    return AuthServerInfo(tokenURL=str(request.url_for("openadr3_token")))


# ---------------------------------------------------------------------------- programs


@router.get("/programs", response_model=list[Program], summary="Programs (one: this feeder's "
            "real-time market)", responses=errors(*AUTH_ERRORS) | ok([PROGRAM_EXAMPLE]), **OUT)
def programs(request: Request, market: MarketDep, who: PrincipalDep, skip: Skip = 0,
             limit: Limit = vtn.MAX_LIMIT) -> list[Program]:
    return [vtn.program(market.feeder, _docs(request))][skip:skip + limit]


@router.get("/programs/{programID}", response_model=Program, summary="The program",
            responses=errors(*AUTH_ERRORS, 404) | ok(PROGRAM_EXAMPLE), **OUT)
def program(programID: ObjectID, request: Request, market: MarketDep, who: PrincipalDep
            ) -> Program:
    vtn.check_program(market.feeder, programID)
    return vtn.program(market.feeder, _docs(request))


# ---------------------------------------------------------------------------- events


@router.get(
    "/events", response_model=list[Event], summary="PRICE events (a VEN: its bus's only)",
    description="Each succeeded run's LMPs, one event per bus, newest run first: one "
    "interval per 5-minute interval of the run's horizon, the price in USD per kWh, and "
    f"`{vtn.MARKET_INTERVAL}` BINDING (interval t) or ADVISORY (t+1 .. t+T-1). A newer "
    "run's event supersedes an older one's for the intervals both cover.",
    responses=errors(*AUTH_ERRORS) | ok([EVENT_EXAMPLE]), **OUT)
def events(db: DbDep, market: MarketDep, who: PrincipalDep, programID: ProgramQ = None,
           targets: Targets = None, skip: Skip = 0, limit: Limit = vtn.MAX_LIMIT
           ) -> list[Event]:
    return vtn.events(db, market.feeder, who, programID, targets, skip, limit)


@router.get("/events/{eventID}", response_model=Event, summary="One event",
            responses=errors(*AUTH_ERRORS, 404) | ok(EVENT_EXAMPLE), **OUT)
def event(eventID: ObjectID, db: DbDep, market: MarketDep, who: PrincipalDep) -> Event:
    return vtn.event(db, market.feeder, who, eventID)


# ---------------------------------------------------------------------------- VENs


@router.get("/vens", response_model=list[Ven], summary="VENs (a VEN: itself)",
            description="Each participant is a VEN targeted at its bus.",
            responses=errors(*AUTH_ERRORS) | ok([VEN_EXAMPLE]), **OUT)
def vens(db: DbDep, market: MarketDep, who: PrincipalDep, targets: Targets = None,
         venName: Annotated[str | None, Query(max_length=128)] = None, skip: Skip = 0,
         limit: Limit = vtn.MAX_LIMIT) -> list[Ven]:
    return vtn.vens(db, market.feeder, who, targets, venName, skip, limit)


@router.get("/vens/{venID}", response_model=Ven, summary="One VEN",
            responses=errors(*AUTH_ERRORS, 404) | ok(VEN_EXAMPLE), **OUT)
def ven(venID: ObjectID, db: DbDep, market: MarketDep, who: PrincipalDep) -> Ven:
    return vtn.ven(db, market.feeder, who, venID)


@router.get("/resources", response_model=list[Resource], summary="Resources (a VEN: its own)",
            description="Each participant's flexible load is one resource of its VEN.",
            responses=errors(*AUTH_ERRORS) | ok([RESOURCE_EXAMPLE]), **OUT)
def resources(db: DbDep, market: MarketDep, who: PrincipalDep,
              venID: Annotated[str | None, Query(max_length=128)] = None,
              targets: Targets = None, skip: Skip = 0, limit: Limit = vtn.MAX_LIMIT
              ) -> list[Resource]:
    return vtn.resources(db, market.feeder, who, venID, targets, skip, limit)


@router.get("/resources/{resourceID}", response_model=Resource, summary="One resource",
            responses=errors(*AUTH_ERRORS, 404) | ok(RESOURCE_EXAMPLE), **OUT)
def resource(resourceID: ObjectID, db: DbDep, market: MarketDep, who: PrincipalDep
             ) -> Resource:
    return vtn.resource(db, market.feeder, who, resourceID)


# ---------------------------------------------------------------------------- reports


@router.post(
    "/reports", status_code=201, response_model=Report, summary="Report measured usage (VEN)",
    description="`USAGE` in kWh (or WH, MWH by the payload descriptor's `units`) of the "
    "VEN's resource per past 5-minute interval, against one of its events. Each value is "
    "stored as the participant's measured usage of that interval.",
    responses=errors(*AUTH_ERRORS, 413) | created(REPORT_EXAMPLE, "reports"), **OUT)
def create_report(body: Annotated[ReportIn, Body(openapi_examples={
        "usage": {"summary": "Metered usage of one interval", "value": REPORT_IN}})],
        response: Response, db: DbDep, market: MarketDep, who: PrincipalDep) -> Report:
    r = vtn.create_report(db, market.feeder, who, body, market.clock.now(),
                          Bounds.of(market.settings))
    response.headers["Location"] = f"/openadr3/reports/{r.id}"
    return r


@router.get("/reports", response_model=list[Report], summary="Reports (a VEN: its own)",
            responses=errors(*AUTH_ERRORS) | ok([REPORT_EXAMPLE]), **OUT)
def reports(db: DbDep, market: MarketDep, who: PrincipalDep,
            eventID: Annotated[str | None, Query(max_length=128)] = None,
            clientName: Annotated[str | None, Query(max_length=128)] = None,
            skip: Skip = 0, limit: Limit = vtn.MAX_LIMIT) -> list[Report]:
    return vtn.reports(db, market.feeder, who, eventID, clientName, skip, limit)


@router.get("/reports/{reportID}", response_model=Report, summary="One report",
            responses=errors(*AUTH_ERRORS, 404) | ok(REPORT_EXAMPLE), **OUT)
def report(reportID: ObjectID, db: DbDep, market: MarketDep, who: PrincipalDep) -> Report:
    return vtn.report(db, market.feeder, who, reportID)


# ---------------------------------------------------------------------------- subscriptions

_SUB_BODY = Body(openapi_examples={"webhook": {"summary": "Be told of new events",
                                               "value": SUB_IN}})


@router.post(
    "/subscriptions", status_code=201, response_model=Subscription,
    summary="Subscribe a webhook to new events",
    description="When a run publishes, the VTN POSTs a notification (`objectType` EVENT, "
    "`operation` CREATE, the event) to `callbackUrl` for each new event the subscriber may "
    "read, with `Authorization: Bearer <bearerToken>` when one is given. A callback host "
    "that does not resolve, or is inside a private network (unless the service allows "
    "that), is 422.",
    responses=errors(*AUTH_ERRORS, 413) | created(SUB_EXAMPLE, "subscriptions"), **OUT)
def create_subscription(body: Annotated[SubscriptionIn, _SUB_BODY], response: Response,
                        db: DbDep, market: MarketDep, who: PrincipalDep) -> Subscription:
    s = vtn.create_subscription(db, market.feeder, who, body, market.clock.now(),
                                market.settings.webhook_private_networks)
    response.headers["Location"] = f"/openadr3/subscriptions/{s.id}"
    return s


@router.get("/subscriptions", response_model=list[Subscription],
            summary="Subscriptions (one's own; the operator: all)",
            responses=errors(*AUTH_ERRORS) | ok([SUB_EXAMPLE]), **OUT)
def subscriptions(db: DbDep, market: MarketDep, who: PrincipalDep, programID: ProgramQ = None,
                  clientName: Annotated[str | None, Query(max_length=128)] = None,
                  skip: Skip = 0, limit: Limit = vtn.MAX_LIMIT) -> list[Subscription]:
    return vtn.subscriptions(db, market.feeder, who, programID, clientName, skip, limit)


@router.get("/subscriptions/{subscriptionID}", response_model=Subscription,
            summary="One subscription", responses=errors(*AUTH_ERRORS, 404) | ok(SUB_EXAMPLE),
            **OUT)
def subscription(subscriptionID: ObjectID, db: DbDep, market: MarketDep, who: PrincipalDep
                 ) -> Subscription:
    return vtn.subscription(db, market.feeder, who, subscriptionID)


@router.put("/subscriptions/{subscriptionID}", response_model=Subscription,
            summary="Replace a subscription",
            responses=errors(*AUTH_ERRORS, 404, 413) | ok(SUB_EXAMPLE), **OUT)
def update_subscription(subscriptionID: ObjectID, body: Annotated[SubscriptionIn, _SUB_BODY],
                        db: DbDep, market: MarketDep, who: PrincipalDep) -> Subscription:
    return vtn.update_subscription(db, market.feeder, who, subscriptionID, body,
                                   market.clock.now(), market.settings.webhook_private_networks)


@router.delete("/subscriptions/{subscriptionID}", response_model=Subscription,
               summary="End a subscription",
               responses=errors(*AUTH_ERRORS, 404) | ok(SUB_EXAMPLE), **OUT)
def delete_subscription(subscriptionID: ObjectID, db: DbDep, market: MarketDep,
                        who: PrincipalDep) -> Subscription:
    return vtn.delete_subscription(db, market.feeder, who, subscriptionID)


# The OpenADR 3 specification's names for its operations (a generated client's functions).
OPERATION_IDS = {
    ("POST", "/auth/token"): "fetchToken", ("GET", "/auth/server"): "getAuthServerInfo",
    ("GET", "/programs"): "searchAllPrograms",
    ("GET", "/programs/{programID}"): "searchProgramByProgramId",
    ("GET", "/events"): "searchAllEvents", ("GET", "/events/{eventID}"): "searchEventsById",
    ("GET", "/vens"): "searchVens", ("GET", "/vens/{venID}"): "searchVenByID",
    ("GET", "/resources"): "searchAllResources",
    ("GET", "/resources/{resourceID}"): "searchResourceByID",
    ("POST", "/reports"): "createReport", ("GET", "/reports"): "searchAllReports",
    ("GET", "/reports/{reportID}"): "searchReportsByReportID",
    ("POST", "/subscriptions"): "createSubscription",
    ("GET", "/subscriptions"): "searchSubscriptions",
    ("GET", "/subscriptions/{subscriptionID}"): "searchSubscriptionByID",
    ("PUT", "/subscriptions/{subscriptionID}"): "updateSubscription",
    ("DELETE", "/subscriptions/{subscriptionID}"): "deleteSubscription",
}
for _route in router.routes:
    for _method in _route.methods:  # type: ignore[attr-defined]
        _route.operation_id = OPERATION_IDS[  # type: ignore[attr-defined]
            (_method, _route.path.removeprefix(router.prefix))]  # type: ignore[attr-defined]
