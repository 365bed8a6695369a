"""OpenADR 3.1 objects (the specification's JSON shapes, camelCase as on the wire).

Inputs forbid unknown fields (a misspelt field is a 422, not silently dropped); the
VTN-provisioned fields (``id``, ``createdDateTime``, ``modificationDateTime``,
``objectType``) may be sent back and are ignored."""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from app.timestamps import Time

# objectID in the specification: 1-128 characters of letters, digits, '_' and '-'.
ObjectID = Annotated[str, Field(pattern=r"^[a-zA-Z0-9_-]+$", min_length=1, max_length=128,
                                examples=["run-42-bus-3"])]
_DURATION = re.compile(r"^P(?!$)(\d+Y)?(\d+M)?(\d+W)?(\d+D)?"
                       r"(T(?=\d)(\d+H)?(\d+M)?(\d+(\.\d+)?S)?)?$")


def _duration(v: str) -> str:
    if not _DURATION.match(v):
        raise ValueError("expected an ISO 8601 duration, e.g. PT5M")
    return v


Duration = Annotated[str, AfterValidator(_duration), Field(examples=["PT5M"])]
ObjectType = Literal["PROGRAM", "EVENT", "REPORT", "SUBSCRIPTION", "VEN", "RESOURCE"]
Operation = Literal["CREATE", "UPDATE", "DELETE"]
Value = float | int | str | bool
Name = Annotated[str, Field(min_length=1, max_length=128)]


class Oadr(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Provisioned(Oadr):
    """The fields the VTN sets: accepted in a request body, and ignored."""

    id: ObjectID | None = None
    createdDateTime: Time | None = None
    modificationDateTime: Time | None = None


class IntervalPeriod(Oadr):
    start: Time | None = Field(None, examples=["2026-07-15T15:00:00Z"])
    duration: Duration | None = None
    randomizeStart: Duration | None = None


class ValuesMap(Oadr):
    type: Name = Field(examples=["PRICE"])
    values: list[Value] = Field(max_length=1000, examples=[[0.0634]])


class Interval(Oadr):
    id: int = Field(ge=0, le=2**31 - 1)
    intervalPeriod: IntervalPeriod | None = None
    payloads: list[ValuesMap] = Field(max_length=100)


class EventPayloadDescriptor(Oadr):
    objectType: Literal["EVENT_PAYLOAD_DESCRIPTOR"] = "EVENT_PAYLOAD_DESCRIPTOR"
    payloadType: Name
    units: str | None = None
    currency: str | None = None


class ReportPayloadDescriptor(Oadr):
    objectType: Literal["REPORT_PAYLOAD_DESCRIPTOR"] = "REPORT_PAYLOAD_DESCRIPTOR"
    payloadType: Name = Field(examples=["USAGE"])
    readingType: str | None = Field(None, examples=["DIRECT_READ"])
    units: str | None = Field(None, examples=["KWH"])
    accuracy: float | None = None
    confidence: int | None = Field(None, ge=0, le=100)


class ProgramDescription(Oadr):
    URL: str


class Program(Provisioned):
    objectType: Literal["PROGRAM"] = "PROGRAM"
    programName: Name
    intervalPeriod: IntervalPeriod | None = None
    programDescriptions: list[ProgramDescription] | None = None
    payloadDescriptors: list[EventPayloadDescriptor | ReportPayloadDescriptor] | None = None
    attributes: list[ValuesMap] | None = None
    targets: list[str] | None = None


class ReportDescriptor(Oadr):
    payloadType: Name
    readingType: str | None = None
    units: str | None = None
    targets: list[str] | None = None
    aggregate: bool = False
    startInterval: int = -1
    numIntervals: int = -1
    historical: bool = True
    frequency: int = -1
    repeat: int = 1


class Event(Provisioned):
    objectType: Literal["EVENT"] = "EVENT"
    programID: ObjectID
    eventName: str | None = None
    duration: Duration | None = None
    priority: int | None = None
    targets: list[str] | None = None
    reportDescriptors: list[ReportDescriptor] | None = None
    payloadDescriptors: list[EventPayloadDescriptor] | None = None
    intervalPeriod: IntervalPeriod | None = None
    intervals: list[Interval]


class Ven(Provisioned):
    objectType: Literal["VEN"] = "VEN"
    venName: Name
    clientID: str | None = None
    attributes: list[ValuesMap] | None = None
    targets: list[str] | None = None


class Resource(Provisioned):
    objectType: Literal["RESOURCE"] = "RESOURCE"
    resourceName: Name
    venID: ObjectID
    clientID: str | None = None
    attributes: list[ValuesMap] | None = None
    targets: list[str] | None = None


class ReportResource(Oadr):
    resourceName: Name
    intervalPeriod: IntervalPeriod | None = None
    intervals: list[Interval] = Field(max_length=2016)


class Report(Provisioned):
    objectType: Literal["REPORT"] = "REPORT"
    programID: ObjectID | None = None
    eventID: ObjectID
    clientName: Name
    clientID: str | None = None
    reportName: str | None = None
    payloadDescriptors: list[ReportPayloadDescriptor] | None = None
    resources: list[ReportResource] = Field(max_length=100)


class ObjectOperation(Oadr):
    objects: list[ObjectType] = Field(min_length=1, examples=[["EVENT"]])
    operations: list[Operation] = Field(min_length=1, examples=[["CREATE"]])
    mechanism: Literal["WEBHOOK"] = Field("WEBHOOK", description="Only webhooks are offered")
    callbackUrl: Annotated[str, Field(max_length=2000, pattern=r"^https?://[^\s]+$",
                                      examples=["https://ven.example/openadr/notify"])]
    bearerToken: str | None = Field(None, max_length=2000)


class Subscription(Provisioned):
    objectType: Literal["SUBSCRIPTION"] = "SUBSCRIPTION"
    clientName: Name
    clientID: str | None = None
    programID: ObjectID | None = None
    objectOperations: list[ObjectOperation] = Field(min_length=1, max_length=15)
    targets: list[str] | None = None


class Notification(BaseModel):
    """What a subscription's callback receives."""

    id: str = Field(description="The id of the operation (one per event created): a VEN "
                    "told twice, by a retry or two subscriptions, can drop the second")
    objectType: ObjectType
    operation: Operation
    object: dict[str, Any]
    targets: list[str] | None = None


class AuthServerInfo(BaseModel):
    tokenURL: str = Field(examples=["https://market.example/openadr3/auth/token"])


# Request bodies are the objects themselves (the VTN-provisioned fields are ignored).
ReportIn = Report
SubscriptionIn = Subscription
