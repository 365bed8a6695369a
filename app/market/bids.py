"""Bids: accepted while the interval's gate is open; a later bid for the same interval (or a
new standing bid) replaces the earlier one; a batch is all-or-nothing; a bid is withdrawn
only before its gate. A bid is a quadratic cost (A P^2 + B P + C up to ``p_flex_mw``) or up
to ``MAX_STEPS`` price-quantity steps, not both; a generator's is its cost of producing (A,
B, C, or steps it sells at or above their prices), optionally derated by ``p_max_mw``; a
battery's is its wear B (the cost of a MWh discharged) and optionally a state of charge to
hold at the interval's end. The bid a run uses: the one for the interval active when the run
started, else the participant's standing bid, else no offer."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime
from decimal import Decimal
from typing import TypeVar

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.clock import iso
from app.enums import ParticipantKind
from app.feeder import Feeder
from app.market.bounds import (
    Bounds,
    check_ahead,
    check_bid,
    check_curve,
    check_steps,
    flexible_step_limit,
    num,
    within,
)
from app.market.errors import Conflict, Forbidden, GateClosed, Invalid, NotFound
from app.market.gate import closed, gate_open
from app.models import Bid, Participant

N = TypeVar("N", float, Decimal)
MAX_STEPS = 10  # the most steps a step bid has (the solver's K when a run has step bids)
QUADRATIC = ("a_usd_per_mw2h", "b_usd_per_mwh", "c_usd_per_h", "p_flex_mw")


@dataclass(frozen=True)
class Step:
    """One step of a step bid: ``mw`` given up (virtual generation) once the price reaches
    ``usd_per_mwh``."""

    mw: float
    usd_per_mwh: float


@dataclass(frozen=True)
class BidIn:
    """A bid as posted: the quadratic fields, or ``segments`` (then the others None)."""

    interval_start: datetime | None  # None: a standing bid
    a_usd_per_mw2h: float | None = None
    b_usd_per_mwh: float | None = None
    c_usd_per_h: float | None = None
    p_flex_mw: float | None = None
    segments: tuple[Step, ...] | None = None
    p_max_mw: float | None = None  # a generator's derate for the interval
    soc_target_mwh: float | None = None  # a battery's least state of charge at its end


# The fields each kind's bid may have (a field of another kind's is refused).
FIELDS = {
    ParticipantKind.FLEXIBLE_LOAD: (*QUADRATIC, "segments"),
    ParticipantKind.GENERATOR: ("a_usd_per_mw2h", "b_usd_per_mwh", "c_usd_per_h", "segments",
                                "p_max_mw"),
    ParticipantKind.STORAGE: ("b_usd_per_mwh", "soc_target_mwh"),
}
OPTIONAL = (*QUADRATIC, "segments", "p_max_mw", "soc_target_mwh")  # in the body's order


def _check_form(bounds: Bounds, feeder: Feeder, p: Participant, b: BidIn, where: str) -> None:
    """The form of the participant's kind, within the market's bounds."""
    allowed = FIELDS[ParticipantKind(p.kind)]
    for name in OPTIONAL:
        if getattr(b, name) is not None and name not in allowed:
            raise Invalid(f"{name}: a {p.kind} participant's bid has no {name} (its fields: "
                          f"{', '.join(allowed)})", f"{where}/{name}")
    if p.kind == ParticipantKind.GENERATOR:
        _check_generator(bounds, p, b, where)
    elif p.kind == ParticipantKind.STORAGE:
        _check_storage(bounds, p, b, where)
    else:
        _check_flexible(bounds, feeder, p.bus, b, where)


def _form(b: BidIn, quad: tuple[str, ...], what: str, where: str
          ) -> list[tuple[float, float]] | None:
    """A bid's steps (MW, $/MWh), or None for a quadratic one with every field of ``quad``:
    one form or the other (Invalid naming the field otherwise; ``what``: "bid", "offer")."""
    given = [n for n in quad if getattr(b, n) is not None]
    if b.segments is not None:
        if given:
            raise Invalid(f"segments: a step {what} has no {given[0]} (quadratic or steps, "
                          "not both)", f"{where}/segments")
        return [(x.mw, x.usd_per_mwh) for x in b.segments]
    missing = [n for n in quad if getattr(b, n) is None]
    if missing:
        raise Invalid(f"{missing[0]}: required for a quadratic {what} (or give segments "
                      "instead)", f"{where}/{missing[0]}")
    return None


def _check_generator(bounds: Bounds, p: Participant, b: BidIn, where: str) -> None:
    """A generator's cost of producing up to its p_max_mw (or the bid's derate)."""
    assert p.p_max_mw is not None and p.p_min_mw is not None
    if b.p_max_mw is not None:
        within(b.p_max_mw, p.p_min_mw, p.p_max_mw, f"p_max_mw: the derate is within its "
               f"p_min_mw and p_max_mw ({num(p.p_min_mw)} .. {num(p.p_max_mw)} MW):",
               f"{where}/p_max_mw")
    steps = _form(b, ("a_usd_per_mw2h", "b_usd_per_mwh", "c_usd_per_h"), "offer", where)
    if steps is not None:
        check_steps(bounds, steps, where, MAX_STEPS, p.p_max_mw,
                    f"at most the generator's p_max_mw ({num(p.p_max_mw)} MW);")
        if sum(mw for mw, _ in steps) < p.p_min_mw:
            raise Invalid(f"segments: the steps' MW together are below the generator's "
                          f"p_min_mw ({num(p.p_min_mw)} MW): it could not run",
                          f"{where}/segments")
        return
    assert b.a_usd_per_mw2h is not None and b.b_usd_per_mwh is not None
    assert b.c_usd_per_h is not None
    size = p.p_max_mw if b.p_max_mw is None else b.p_max_mw
    check_curve(bounds, b.a_usd_per_mw2h, b.b_usd_per_mwh, b.c_usd_per_h, size, "p_max",
                where)


def _check_storage(bounds: Bounds, p: Participant, b: BidIn, where: str) -> None:
    """A battery's wear (a MWh discharged costs it b) and its optional target."""
    if b.b_usd_per_mwh is None:
        raise Invalid("b_usd_per_mwh: required for a battery's bid (the cost of a MWh "
                      "discharged, its wear; 0 for none)", f"{where}/b_usd_per_mwh")
    within(b.b_usd_per_mwh, 0.0, bounds.offer_cap_usd_per_mwh, "b_usd_per_mwh: a battery's "
           "wear is within [0, the offer cap] (DEMPC_OFFER_CAP_USD_PER_MWH);",
           f"{where}/b_usd_per_mwh")
    if b.soc_target_mwh is not None:
        assert p.soc_min_mwh is not None and p.soc_max_mwh is not None
        within(b.soc_target_mwh, p.soc_min_mwh, p.soc_max_mwh, "soc_target_mwh: within the "
               f"battery's soc_min_mwh and soc_max_mwh ({num(p.soc_min_mwh)} .. "
               f"{num(p.soc_max_mwh)} MWh):", f"{where}/soc_target_mwh")


def _check_flexible(bounds: Bounds, feeder: Feeder, bus: int, b: BidIn, where: str) -> None:
    """One form or the other, each within the market's bounds."""
    steps = _form(b, QUADRATIC, "bid", where)
    if steps is not None:
        most, why = flexible_step_limit(bounds, feeder, bus)
        check_steps(bounds, steps, where, MAX_STEPS, most, why)
        return
    assert b.a_usd_per_mw2h is not None and b.b_usd_per_mwh is not None
    assert b.c_usd_per_h is not None and b.p_flex_mw is not None
    check_bid(bounds, feeder, bus, b.a_usd_per_mw2h, b.b_usd_per_mwh, b.c_usd_per_h,
              b.p_flex_mw, where)


def taken(widths: list[N], total: N) -> list[N]:
    """How much of each step ``total`` MW takes, the cheapest step first (``widths``: the
    steps' MW in price order): the one rule for cutting a step bid to its offer and for the
    area under its steps (floats for the solver, Decimals for settlement)."""
    out, left, zero = [], total, type(total)(0)
    for width in widths:
        take = min(width, max(left, zero))
        out.append(take)
        left -= take
    return out


def step_dicts(steps: Iterable[Step]) -> list[dict[str, float]]:
    """Steps as stored and recorded: [{"mw", "usd_per_mwh"}, ...]."""
    return [{"mw": x.mw, "usd_per_mwh": x.usd_per_mwh} for x in steps]


def steps_of(b: Bid) -> list[Step] | None:
    """A stored bid's steps (None: a quadratic bid)."""
    if b.segments is None:
        return None
    return [Step(float(x["mw"]), float(x["usd_per_mwh"])) for x in b.segments]


def status(b: Bid) -> str:
    if b.withdrawn_at is not None:
        return "withdrawn"
    return "replaced" if b.replaced_by is not None else "active"


def submit(db: Session, feeder: Feeder, who: Principal, bids: list[BidIn], now: datetime,
           lead_s: float, pointer_prefix: list[str], bounds: Bounds) -> list[Bid]:
    """Accept every bid or none (raises before anything is written); each within the
    market's bounds (``app.market.bounds``)."""
    if who.participant_id is None:
        raise Forbidden("only a participant bids; an operator has no demand to offer")
    p = db.get(Participant, who.participant_id)
    if p is None or not p.enabled:
        raise Forbidden("this participant is disabled")
    ts = [b.interval_start for b in bids if b.interval_start is not None]
    shut = closed(db, feeder.id, ts, now, lead_s)  # one query for the batch
    seen: dict[datetime | None, int] = {}
    for k, b in enumerate(bids):
        where = pointer_prefix[k]
        if b.interval_start in seen:
            what = "a standing bid" if b.interval_start is None else iso(b.interval_start)
            raise Invalid(f"{what} appears twice in this batch (bids {seen[b.interval_start]} "
                          f"and {k})", f"{where}/interval_start")
        seen[b.interval_start] = k
        _check_form(bounds, feeder, p, b, where)
        if b.interval_start is not None:
            check_ahead(bounds, b.interval_start, now, f"{where}/interval_start")
        if b.interval_start in shut:
            raise GateClosed(f"the gate of interval {iso(b.interval_start)} has closed",
                             f"{where}/interval_start")
    # The bids these replace: one query for the batch (the latest active one per interval).
    which = [Bid.interval_start.in_(ts)] if ts else []
    if None in seen:
        which.append(Bid.interval_start.is_(None))
    old: dict[datetime | None, Bid] = {}
    for b in db.scalars(select(Bid).where(
            Bid.participant_id == p.id, Bid.withdrawn_at.is_(None), Bid.replaced_by.is_(None),
            or_(*which)).order_by(Bid.id)):
        old[b.interval_start] = b
    out = [Bid(feeder_id=feeder.id, participant_id=p.id, interval_start=b.interval_start,
               a_usd_per_mw2h=b.a_usd_per_mw2h, b_usd_per_mwh=b.b_usd_per_mwh,
               c_usd_per_h=b.c_usd_per_h, p_flex_mw=b.p_flex_mw, created_at=now,
               p_max_mw=b.p_max_mw, soc_target_mwh=b.soc_target_mwh,
               segments=None if b.segments is None else step_dicts(b.segments))
           for b in bids]
    db.add_all(out)
    db.flush()
    for new in out:
        if new.interval_start in old:
            old[new.interval_start].replaced_by = new.id
    return out


def withdraw(db: Session, feeder: Feeder, who: Principal, bid_id: int, now: datetime,
             lead_s: float) -> Bid:
    b = get(db, who, bid_id)
    if status(b) != "active":
        raise Conflict(f"bid {bid_id} is {status(b)}; only an active bid can be withdrawn")
    if b.interval_start is not None and not gate_open(db, feeder.id, b.interval_start, now,
                                                      lead_s):
        raise GateClosed(f"the gate of interval {iso(b.interval_start)} has closed")
    b.withdrawn_at = now
    return b


def get(db: Session, who: Principal, bid_id: int) -> Bid:
    b = db.get(Bid, bid_id)
    if b is None or (not who.is_operator and b.participant_id != who.participant_id):
        raise NotFound(f"no bid {bid_id}")
    return b


def listing(db: Session, who: Principal, after: int, limit: int, start: datetime | None,
            end: datetime | None, participant_id: int | None = None,
            status_: str | None = None) -> list[Bid]:
    q = select(Bid).where(Bid.id > after)
    if not who.is_operator:
        q = q.where(Bid.participant_id == who.participant_id)
    elif participant_id is not None:
        q = q.where(Bid.participant_id == participant_id)
    if start is not None:
        q = q.where(or_(Bid.interval_start.is_(None), Bid.interval_start >= start))
    if end is not None:
        q = q.where(or_(Bid.interval_start.is_(None), Bid.interval_start < end))
    if status_ == "active":
        q = q.where(Bid.withdrawn_at.is_(None), Bid.replaced_by.is_(None))
    elif status_ == "withdrawn":
        q = q.where(Bid.withdrawn_at.is_not(None))
    elif status_ == "replaced":
        q = q.where(Bid.replaced_by.is_not(None))
    return list(db.scalars(q.order_by(Bid.id).limit(limit)))


def bid_for(db: Session, participant_id: int, t: datetime, as_of: datetime) -> Bid | None:
    """The bid a run that started at ``as_of`` uses for interval t (None: no offer): the
    interval's bid that was active at ``as_of``, else the standing bid active then. Active at
    ``as_of``: the latest posted by then and not withdrawn by then (what happened to it
    later, a replacement or a withdrawal posted after the run started, does not count)."""
    for interval in (t, None):
        q = select(Bid).where(
            Bid.participant_id == participant_id, Bid.created_at <= as_of,
            Bid.interval_start.is_(None) if interval is None else Bid.interval_start == t,
        )
        b = db.scalar(q.order_by(Bid.id.desc()).limit(1))
        if b is not None and (b.withdrawn_at is None or b.withdrawn_at > as_of):
            return b
    return None
