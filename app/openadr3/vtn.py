"""The market as OpenADR 3.1 objects: plain functions over the database, called by the
``/openadr3`` routes and by the webhook notifier.

- **Program**: one per feeder (its id is the feeder's id): the 5-minute real-time market.
- **Events**: each succeeded run's LMPs as one ``PRICE`` event per bus (id
  ``run-<run>-bus-<bus>``, targets ``["bus-<bus>"]``): one interval per 5-minute interval
  of the run's horizon, ``intervalPeriod`` start and ``PT5M``; the price in USD per kWh
  (``units`` KWH, ``currency`` USD: the LMP in $/MWh / 1000). Each interval also carries
  ``x-DEMPC_MARKET_INTERVAL``: ``BINDING`` (interval t of the run: dispatched and settled)
  or ``ADVISORY`` (t+1 .. t+T-1). A newer run's event supersedes an older one's for the
  intervals both cover; events are listed newest first.
- **VENs and resources**: a participant is a VEN (``ven-<id>``, targets its bus) with one
  resource, its flexible load (``resource-<id>``).
- **Reports**: a VEN reports its measured ``USAGE`` (kWh per 5-minute interval) against one
  of its events; each value is stored as a meter reading (``app.market.meters.usage``).
- **Subscriptions**: a client's webhooks, called when a run creates new events.

A participant's VEN sees only its own VEN, resource, reports, subscriptions and the events
targeted at its bus (as OpenADR 3.1 requires); the operator (the business logic) sees all.
"""

from __future__ import annotations

import re
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.clock import INTERVAL, on_grid
from app.enums import RunStatus
from app.feeder import Feeder
from app.market import meters
from app.market.bounds import Bounds
from app.market.errors import Forbidden, Invalid, NotFound
from app.models import (
    BusResult,
    Client,
    OadrReport,
    OadrSubscription,
    Participant,
    Run,
)
from app.openadr3.callbacks import refusal
from app.openadr3.schemas import (
    Event,
    EventPayloadDescriptor,
    Interval,
    IntervalPeriod,
    Program,
    ProgramDescription,
    Report,
    ReportIn,
    Resource,
    Subscription,
    SubscriptionIn,
    ValuesMap,
    Ven,
)

MARKET_INTERVAL = "x-DEMPC_MARKET_INTERVAL"  # BINDING | ADVISORY
PT5M = "PT5M"
USAGE_UNITS_KWH = {"KWH": 1.0, "WH": 1e-3, "MWH": 1e3}
MAX_LIMIT = 50


# ---------------------------------------------------------------------------- names


def program_id(feeder: Feeder) -> str:
    return re.sub(r"[^a-zA-Z0-9_-]", "_", feeder.id)


def target(bus: int) -> str:
    return f"bus-{bus}"


def event_id(run_id: int, bus: int) -> str:
    return f"run-{run_id}-bus-{bus}"


def _number(pattern: str, text: str, what: str, pointer: str | None = None) -> int:
    m = re.fullmatch(pattern, text)
    if m is None:
        raise NotFound(f"no {what} {text!r}", pointer)
    return int(m.group(1))


def _bus_of_target(t: str) -> int | None:
    m = re.fullmatch(r"bus-(\d{1,9})", t)
    return int(m.group(1)) if m else None


# ---------------------------------------------------------------------------- program


def program(feeder: Feeder, docs_url: str) -> Program:
    return Program(
        id=program_id(feeder), programName=f"{feeder.id} real-time market",
        intervalPeriod=IntervalPeriod(duration=PT5M),
        programDescriptions=[ProgramDescription(URL=docs_url)],
        payloadDescriptors=[
            EventPayloadDescriptor(payloadType="PRICE", units="KWH", currency="USD"),
            EventPayloadDescriptor(payloadType=MARKET_INTERVAL),
        ],
        attributes=[ValuesMap(type="x-DEMPC_TIME_ZONE", values=[str(feeder.tz)]),
                    ValuesMap(type="x-DEMPC_BUSES", values=list(feeder.bus_ids))],
        targets=[target(b) for b in feeder.bus_ids],
    )


def check_program(feeder: Feeder, pid: str) -> None:
    if pid != program_id(feeder):
        raise NotFound(f"no program {pid!r}")


# ---------------------------------------------------------------------------- events


def _participant(db: Session, who: Principal) -> Participant:
    p = db.get(Participant, who.participant_id) if who.participant_id is not None else None
    if p is None:
        raise Forbidden("this client has no participant")
    return p


def visible_buses(db: Session, who: Principal) -> set[int] | None:
    """The buses whose events ``who`` may read (None: all, for the operator)."""
    return None if who.is_operator else {_participant(db, who).bus}


def _event(feeder: Feeder, run: Run, bus: int, rows: list[BusResult]) -> Event:
    rows = sorted(rows, key=lambda r: r.interval_start)
    return Event(
        id=event_id(run.id, bus), createdDateTime=run.finished_at,
        modificationDateTime=run.finished_at, programID=program_id(feeder),
        eventName=f"LMP bus {bus}, run {run.id} ({run.price_source})", priority=0,
        targets=[target(bus)],
        payloadDescriptors=[
            EventPayloadDescriptor(payloadType="PRICE", units="KWH", currency="USD"),
            EventPayloadDescriptor(payloadType=MARKET_INTERVAL)],
        intervalPeriod=IntervalPeriod(start=run.interval_start, duration=PT5M),
        intervals=[Interval(
            id=k, intervalPeriod=IntervalPeriod(start=r.interval_start, duration=PT5M),
            payloads=[ValuesMap(type="PRICE", values=[r.lmp_usd_per_mwh / 1000.0]),
                      ValuesMap(type=MARKET_INTERVAL,
                                values=["BINDING" if r.binding else "ADVISORY"])])
            for k, r in enumerate(rows)],
    )


def _events_of(db: Session, feeder: Feeder, pairs: list[tuple[int, int]]) -> list[Event]:
    if not pairs:
        return []
    run_ids = sorted({r for r, _ in pairs})
    runs = {r.id: r for r in db.scalars(select(Run).where(Run.id.in_(run_ids)))}
    buses = sorted({b for _, b in pairs})
    rows: dict[tuple[int, int], list[BusResult]] = {}
    for b in db.scalars(select(BusResult).where(BusResult.run_id.in_(run_ids),
                                                BusResult.bus.in_(buses))):
        rows.setdefault((b.run_id, b.bus), []).append(b)
    return [_event(feeder, runs[r], bus, rows[(r, bus)]) for r, bus in pairs
            if (r, bus) in rows]


def events(db: Session, feeder: Feeder, who: Principal, program: str | None,
           targets: list[str] | None, skip: int, limit: int) -> list[Event]:
    """The events ``who`` may read, newest run first (then by bus)."""
    if program is not None and program != program_id(feeder):
        return []
    buses, wanted = visible_buses(db, who), _target_buses(targets)
    if wanted is not None:
        buses = wanted if buses is None else buses & wanted
    q = (select(BusResult.run_id, BusResult.bus).join(Run, Run.id == BusResult.run_id)
         .where(Run.feeder_id == feeder.id, Run.status == RunStatus.SUCCEEDED).distinct())
    if buses is not None:
        q = q.where(BusResult.bus.in_(sorted(buses)))
    q = q.order_by(BusResult.run_id.desc(), BusResult.bus).offset(skip).limit(limit)
    return _events_of(db, feeder, [(int(r), int(b)) for r, b in db.execute(q)])


def event(db: Session, feeder: Feeder, who: Principal, eid: str) -> Event:
    m = re.fullmatch(r"run-(\d{1,9})-bus-(\d{1,9})", eid)
    if m is None:
        raise NotFound(f"no event {eid!r}")
    run_id, bus = int(m.group(1)), int(m.group(2))
    buses = visible_buses(db, who)
    run = db.get(Run, run_id)
    visible = (buses is None or bus in buses) and run is not None and \
        run.feeder_id == feeder.id and run.status == RunStatus.SUCCEEDED
    found = _events_of(db, feeder, [(run_id, bus)]) if visible else []
    if not found:
        raise NotFound(f"no event {eid!r}")
    return found[0]


def run_events(db: Session, feeder: Feeder, run_id: int) -> list[Event]:
    """Every bus's event of one run (for the notifier)."""
    buses = db.scalars(select(BusResult.bus).where(BusResult.run_id == run_id).distinct()
                       .order_by(BusResult.bus))
    return _events_of(db, feeder, [(run_id, int(b)) for b in buses])


# ---------------------------------------------------------------------------- VENs


def ven_id(participant_id: int) -> str:
    return f"ven-{participant_id}"


def resource_id(participant_id: int) -> str:
    return f"resource-{participant_id}"


def resource_name(participant_id: int) -> str:
    return f"flexible-load-{participant_id}"


def _clients(db: Session, ids: list[int]) -> dict[int, str]:
    rows = db.scalars(select(Client).where(Client.participant_id.in_(ids)))
    return {int(c.participant_id): c.client_id for c in rows if c.participant_id is not None}


def _participants(db: Session, feeder: Feeder, who: Principal, skip: int, limit: int,
                  pid: int | None = None, bus: set[int] | None = None) -> list[Participant]:
    q = select(Participant).where(Participant.feeder_id == feeder.id,
                                  Participant.enabled.is_(True))
    if not who.is_operator:
        q = q.where(Participant.id == _participant(db, who).id)
    if pid is not None:
        q = q.where(Participant.id == pid)
    if bus is not None:
        q = q.where(Participant.bus.in_(sorted(bus)))
    return list(db.scalars(q.order_by(Participant.id).offset(skip).limit(limit)))


def _ven(p: Participant, client_id: str | None) -> Ven:
    return Ven(id=ven_id(p.id), createdDateTime=p.created_at, modificationDateTime=p.created_at,
               venName=p.name, clientID=client_id, targets=[target(p.bus)],
               attributes=[ValuesMap(type="x-DEMPC_PARTICIPANT_ID", values=[p.id]),
                           ValuesMap(type="x-DEMPC_BUS", values=[p.bus])])


def _resource(p: Participant, client_id: str | None) -> Resource:
    return Resource(id=resource_id(p.id), createdDateTime=p.created_at,
                    modificationDateTime=p.created_at, resourceName=resource_name(p.id),
                    venID=ven_id(p.id), clientID=client_id, targets=[target(p.bus)],
                    attributes=[ValuesMap(type="x-DEMPC_KIND", values=[p.kind])])


def _target_buses(targets: list[str] | None) -> set[int] | None:
    if not targets:
        return None
    return {b for b in map(_bus_of_target, targets) if b is not None}


def vens(db: Session, feeder: Feeder, who: Principal, targets: list[str] | None,
         ven_name: str | None, skip: int, limit: int) -> list[Ven]:
    ps = _participants(db, feeder, who, skip, limit, bus=_target_buses(targets))
    ps = [p for p in ps if ven_name is None or p.name == ven_name]
    cs = _clients(db, [p.id for p in ps])
    return [_ven(p, cs.get(p.id)) for p in ps]


def ven(db: Session, feeder: Feeder, who: Principal, vid: str) -> Ven:
    pid = _number(r"ven-(\d{1,9})", vid, "VEN")
    ps = _participants(db, feeder, who, 0, 1, pid=pid)
    if not ps:
        raise NotFound(f"no VEN {vid!r}")
    return _ven(ps[0], _clients(db, [pid]).get(pid))


def resources(db: Session, feeder: Feeder, who: Principal, vid: str | None,
              targets: list[str] | None, skip: int, limit: int) -> list[Resource]:
    pid = None
    if vid is not None:  # a filter: an unknown VEN has no resources
        m = re.fullmatch(r"ven-(\d{1,9})", vid)
        if m is None:
            return []
        pid = int(m.group(1))
    ps = _participants(db, feeder, who, skip, limit, pid=pid, bus=_target_buses(targets))
    cs = _clients(db, [p.id for p in ps])
    return [_resource(p, cs.get(p.id)) for p in ps]


def resource(db: Session, feeder: Feeder, who: Principal, rid: str) -> Resource:
    pid = _number(r"resource-(\d{1,9})", rid, "resource")
    ps = _participants(db, feeder, who, 0, 1, pid=pid)
    if not ps:
        raise NotFound(f"no resource {rid!r}")
    return _resource(ps[0], _clients(db, [pid]).get(pid))


# ---------------------------------------------------------------------------- reports


def _report_out(r: OadrReport) -> Report:
    return Report.model_validate(r.body | {
        "id": f"report-{r.id}", "createdDateTime": r.created_at,
        "modificationDateTime": r.modified_at})


def _duration_s(d: str | None) -> float | None:
    if d is None:
        return None
    m = re.fullmatch(r"PT(?:(\d+)H)?(?:(\d+)M)?(?:(\d+(?:\.\d+)?)S)?", d)
    if m is None or not any(m.groups()):
        return -1.0  # a duration in days, weeks, months: not a market interval
    h, mi, s = (float(g) if g else 0.0 for g in m.groups())
    return h * 3600 + mi * 60 + s


def usage_of(body: ReportIn, resource: str, now: datetime
             ) -> list[tuple[datetime, float, str]]:
    """The (interval start, kWh, the value's pointer) measurements in a report; Invalid
    naming the field when a usage value is not a measurement of one past 5-minute interval
    of ``resource``."""
    kwh_per_unit = 1.0
    for i, d in enumerate(body.payloadDescriptors or []):
        if d.payloadType == "USAGE" and d.units is not None:
            if d.units not in USAGE_UNITS_KWH:
                raise Invalid(f"USAGE units {d.units!r}: use KWH, WH or MWH",
                              f"/payloadDescriptors/{i}/units")
            kwh_per_unit = USAGE_UNITS_KWH[d.units]
    out: list[tuple[datetime, float, str]] = []
    for i, res in enumerate(body.resources):
        where = f"/resources/{i}"
        if res.resourceName != resource:
            raise Invalid(f"resourceName {res.resourceName!r} is not this VEN's resource "
                          f"({resource!r})", where + "/resourceName")
        default = res.intervalPeriod or IntervalPeriod()
        start = default.start
        for j, iv in enumerate(res.intervals):
            at = f"{where}/intervals/{j}"
            period = iv.intervalPeriod or IntervalPeriod()
            t = period.start or start
            seconds = _duration_s(period.duration or default.duration or PT5M)
            if t is None:
                raise Invalid("the interval has no start (give intervalPeriod.start here or "
                              "on the resource)", at + "/intervalPeriod/start")
            if seconds != INTERVAL.total_seconds():
                raise Invalid("usage is measured per 5-minute market interval: the duration "
                              "must be PT5M", at + "/intervalPeriod/duration")
            if not on_grid(t):
                raise Invalid("interval starts are on the 5-minute grid (:00, :05, ...)",
                              at + "/intervalPeriod/start")
            if t + INTERVAL > now:
                raise Invalid(f"the interval starting {t.isoformat()} has not ended: usage "
                              "is reported after the fact", at + "/intervalPeriod/start")
            start = t + timedelta(seconds=seconds)
            for k, pl in enumerate(iv.payloads):
                if pl.type != "USAGE":
                    continue
                v = pl.values[0] if len(pl.values) == 1 else None
                if isinstance(v, bool) or not isinstance(v, int | float) or not \
                        0 <= v < 1e9:
                    raise Invalid("a USAGE payload has one value, a finite number of kWh "
                                  ">= 0", f"{at}/payloads/{k}/values")
                out.append((t, float(v) * kwh_per_unit, f"{at}/payloads/{k}/values"))
    return out


def create_report(db: Session, feeder: Feeder, who: Principal, body: ReportIn,
                  now: datetime, bounds: Bounds) -> Report:
    """Store a VEN's report and its USAGE values, each within the bus's range
    (``app.market.bounds.check_usage``)."""
    if who.is_operator:
        raise Forbidden("reports come from a participant's VEN")
    p = _participant(db, who)
    if body.programID is not None and body.programID != program_id(feeder):
        raise Invalid(f"no program {body.programID!r}", "/programID")
    try:
        event(db, feeder, who, body.eventID)
    except NotFound as exc:
        raise Invalid(f"no event {body.eventID!r} for this VEN", "/eventID") from exc
    values = usage_of(body, resource_name(p.id), now)
    for k, (t, _, pointer) in enumerate(values):  # one value an interval
        if any(t == u for u, _, _ in values[:k]):
            raise Invalid(f"interval {t.isoformat()} has two USAGE values in this report",
                          pointer)
    stored = body.model_dump(mode="json", exclude_none=True,
                             exclude={"id", "createdDateTime", "modificationDateTime"})
    stored |= {"objectType": "REPORT", "programID": program_id(feeder),
               "clientID": _clients(db, [p.id]).get(p.id)}
    r = OadrReport(feeder_id=feeder.id, participant_id=p.id, event_id=body.eventID,
                   body=stored, created_at=now, modified_at=now)
    db.add(r)
    db.flush()
    meters.usage(db, feeder, who, p, values, now, bounds, r.id)
    return _report_out(r)


def _reports_q(feeder: Feeder, who: Principal, db: Session) -> Any:
    q = select(OadrReport).where(OadrReport.feeder_id == feeder.id)
    if not who.is_operator:
        q = q.where(OadrReport.participant_id == _participant(db, who).id)
    return q


def reports(db: Session, feeder: Feeder, who: Principal, event: str | None,
            client_name: str | None, skip: int, limit: int) -> list[Report]:
    q = _reports_q(feeder, who, db)
    if event is not None:
        q = q.where(OadrReport.event_id == event)
    q = q.order_by(OadrReport.id)
    if client_name is None:  # else the name is inside each stored body: filtered here
        rows = list(db.scalars(q.offset(skip).limit(limit)))
    else:
        rows = [r for r in db.scalars(q)
                if r.body.get("clientName") == client_name][skip:skip + limit]
    return [_report_out(r) for r in rows]


def report(db: Session, feeder: Feeder, who: Principal, rid: str) -> Report:
    n = _number(r"report-(\d{1,9})", rid, "report")
    r = db.scalar(_reports_q(feeder, who, db).where(OadrReport.id == n))
    if r is None:
        raise NotFound(f"no report {rid!r}")
    return _report_out(r)


# ---------------------------------------------------------------------------- subscriptions


def _sub_out(s: OadrSubscription, client_id: str) -> Subscription:
    return Subscription(
        id=f"subscription-{s.id}", createdDateTime=s.created_at,
        modificationDateTime=s.modified_at, clientName=s.client_name, clientID=client_id,
        programID=s.program_id, objectOperations=s.object_operations, targets=s.targets)


def _sub_fields(feeder: Feeder, body: SubscriptionIn, private_ok: bool) -> dict[str, Any]:
    if body.programID is not None and body.programID != program_id(feeder):
        raise Invalid(f"no program {body.programID!r}", "/programID")
    for i, op in enumerate(body.objectOperations):
        why = refusal(op.callbackUrl, private_ok)
        if why is not None:
            raise Invalid(why, f"/objectOperations/{i}/callbackUrl")
    return {"client_name": body.clientName, "program_id": body.programID,
            "object_operations": [o.model_dump(mode="json") for o in body.objectOperations],
            "targets": body.targets}


def create_subscription(db: Session, feeder: Feeder, who: Principal, body: SubscriptionIn,
                        now: datetime, private_ok: bool = False) -> Subscription:
    s = OadrSubscription(feeder_id=feeder.id, client_pk=who.client_pk,
                         participant_id=who.participant_id, created_at=now, modified_at=now,
                         **_sub_fields(feeder, body, private_ok))
    db.add(s)
    db.flush()
    return _sub_out(s, who.client_id)


def _own_sub(db: Session, feeder: Feeder, who: Principal, sid: str) -> OadrSubscription:
    n = _number(r"subscription-(\d{1,9})", sid, "subscription")
    s = db.get(OadrSubscription, n)
    if s is None or s.feeder_id != feeder.id or (not who.is_operator
                                                 and s.client_pk != who.client_pk):
        raise NotFound(f"no subscription {sid!r}")
    return s


def _client_ids(db: Session, subs: list[OadrSubscription]) -> dict[int, str]:
    pks = sorted({s.client_pk for s in subs})
    return {c.id: c.client_id for c in db.scalars(select(Client).where(Client.id.in_(pks)))}


def subscriptions(db: Session, feeder: Feeder, who: Principal, program: str | None,
                  client_name: str | None, skip: int, limit: int) -> list[Subscription]:
    q = select(OadrSubscription).where(OadrSubscription.feeder_id == feeder.id)
    if not who.is_operator:
        q = q.where(OadrSubscription.client_pk == who.client_pk)
    if program is not None:
        q = q.where(OadrSubscription.program_id == program)
    if client_name is not None:
        q = q.where(OadrSubscription.client_name == client_name)
    subs = list(db.scalars(q.order_by(OadrSubscription.id).offset(skip).limit(limit)))
    ids = _client_ids(db, subs)
    return [_sub_out(s, ids[s.client_pk]) for s in subs]


def subscription(db: Session, feeder: Feeder, who: Principal, sid: str) -> Subscription:
    s = _own_sub(db, feeder, who, sid)
    return _sub_out(s, _client_ids(db, [s])[s.client_pk])


def update_subscription(db: Session, feeder: Feeder, who: Principal, sid: str,
                        body: SubscriptionIn, now: datetime, private_ok: bool = False
                        ) -> Subscription:
    s = _own_sub(db, feeder, who, sid)
    for k, v in _sub_fields(feeder, body, private_ok).items():
        setattr(s, k, v)
    s.modified_at = now
    return _sub_out(s, _client_ids(db, [s])[s.client_pk])


def delete_subscription(db: Session, feeder: Feeder, who: Principal, sid: str
                        ) -> Subscription:
    s = _own_sub(db, feeder, who, sid)
    out = _sub_out(s, _client_ids(db, [s])[s.client_pk])
    db.delete(s)
    return out


def deliveries(db: Session, feeder: Feeder, run_id: int
               ) -> list[tuple[dict[str, Any], Event]]:
    """For a run just published: (webhook, event) pairs to notify, one per subscription's
    object operation that asks for created events and each event its owner may read."""
    evs = run_events(db, feeder, run_id)
    if not evs:
        return []
    out = []
    subs = db.scalars(select(OadrSubscription).where(OadrSubscription.feeder_id == feeder.id)
                      .order_by(OadrSubscription.id))
    for s in subs:
        if s.program_id not in (None, program_id(feeder)):
            continue
        if s.participant_id is not None:
            p = db.get(Participant, s.participant_id)
            if p is None or not p.enabled:
                continue
            buses: set[int] | None = {p.bus}
        else:
            buses = None
        wanted = _target_buses(s.targets)
        for op in s.object_operations:
            if "EVENT" not in op["objects"] or "CREATE" not in op["operations"]:
                continue
            for ev in evs:
                bus = _bus_of_target((ev.targets or [""])[0])
                if (buses is None or bus in buses) and (wanted is None or bus in wanted):
                    out.append((op, ev))
    return out
