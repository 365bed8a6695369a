"""Bids (``app.market.bids``) as plain functions on a real database session, on SQLite and
PostgreSQL (one database per module and kind, each test in a transaction rolled back at its
end): a bid is stored as posted; a later bid for the same participant and interval replaces
the earlier one (``replaced_by``), a new standing bid the earlier standing bid; a batch is
all-or-nothing; an active bid is withdrawn only before its gate; and ``bid_for``, the bid a
run uses: the latest active interval bid accepted before the run started, else the standing
bid, else none. (The Idempotency-Key is the API's, ``app.api.common``: no market function
has one.)"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest
from conftest import default_bounds
from market_api import STEP, T0
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.feeder import load_feeder
from app.market import bids as svc
from app.market.clearing import new_run
from app.market.errors import Conflict, Forbidden, GateClosed, Invalid, NotFound
from app.market.participants import disable, register
from app.models import Bid
from app.settings import DEFAULT_TIMEZONE

FEEDER = load_feeder("lebanon13", DEFAULT_TIMEZONE)
OPERATOR = Principal(0, "operator", "operator", None)
LEAD = 60.0
GATE = datetime(2026, 7, 15, 14, 59, tzinfo=UTC)  # T0 - 60 s
T_1 = datetime(2026, 7, 15, 14, 50, tzinfo=UTC)  # the clock of the first bids
T_2 = datetime(2026, 7, 15, 14, 52, tzinfo=UTC)  # ... and of the later ones
T_3 = datetime(2026, 7, 15, 14, 54, tzinfo=UTC)
BOUNDS = default_bounds()




def _participant(db: Session, bus: int = 2) -> Principal:
    p, client, _ = register(db, FEEDER, OPERATOR, f"bus {bus}", bus, "flexible_load",
                            T_1 - timedelta(hours=1))
    return Principal(client.id, client.client_id, "participant", p.id)


def _bid(t: datetime | None, b: float = 35.0, a: float = 40.0, c: float = 0.0,
         p_flex_mw: float = 0.1) -> svc.BidIn:
    return svc.BidIn(t, a, b, c, p_flex_mw)


def _submit(db: Session, who: Principal, items: list[svc.BidIn], now: datetime = T_1
            ) -> list[Bid]:
    """A single bid (pointer prefix "") or a batch ("/bids/k"), as the API calls it."""
    prefix = [""] if len(items) == 1 else [f"/bids/{k}" for k in range(len(items))]
    return svc.submit(db, FEEDER, who, items, now, LEAD, prefix, BOUNDS)


def _one(db: Session, who: Principal, t: datetime | None, now: datetime = T_1,
         **kw: float) -> Bid:
    (b,) = _submit(db, who, [_bid(t, **kw)], now)
    return b


def _state(db: Session, *bids: Bid) -> list[tuple[str, int | None]]:
    """(status, replaced_by) of each bid, as the database has them now (what the session
    holds is written first, as the caller's commit would)."""
    db.flush()
    out = []
    for b in bids:
        db.refresh(b)
        out.append((svc.status(b), b.replaced_by))
    return out


def _count(db: Session) -> int:
    return db.scalar(select(func.count()).select_from(Bid))


# ------------------------------------------------------------------------ posting


def test_a_bid_is_stored_as_posted_and_active(db):
    who = _participant(db, bus=3)
    b = _one(db, who, T0, a=12.5, b=-20.0, c=0.75, p_flex_mw=0.3)
    s = _one(db, who, None, now=T_2, a=0.0, b=1.0, c=0.0, p_flex_mw=0.2)
    db.flush()
    db.expire_all()
    got = [(r.id, r.feeder_id, r.participant_id, r.interval_start, r.a_usd_per_mw2h,
            r.b_usd_per_mwh, r.c_usd_per_h, r.p_flex_mw, r.created_at, r.replaced_by,
            r.withdrawn_at) for r in db.scalars(select(Bid).order_by(Bid.id))]
    assert got == [
        (b.id, "lebanon13", who.participant_id, T0, 12.5, -20.0, 0.75, 0.3, T_1, None, None),
        (s.id, "lebanon13", who.participant_id, None, 0.0, 1.0, 0.0, 0.2, T_2, None, None)]
    assert svc.status(b) == svc.status(s) == "active"


def test_only_an_enabled_participant_bids(db):
    with pytest.raises(Forbidden) as exc:
        _submit(db, OPERATOR, [_bid(T0)])
    assert exc.value.status == 403
    assert exc.value.detail == "only a participant bids; an operator has no demand to offer"
    who = _participant(db)
    disable(db, FEEDER, OPERATOR, who.participant_id, T_1, "moved away")
    with pytest.raises(Forbidden) as exc:
        _submit(db, who, [_bid(T0)], T_2)
    assert exc.value.detail == "this participant is disabled"
    assert _count(db) == 0


# ------------------------------------------------------------------------ replacing


def test_a_newer_bid_for_the_same_interval_replaces_the_older(db):
    a, other = _participant(db, bus=2), _participant(db, bus=3)
    first = _one(db, a, T0, b=30.0)
    next_interval = _one(db, a, T0 + STEP, b=30.0)
    standing = _one(db, a, None, b=50.0)
    others = _one(db, other, T0, b=30.0)
    second = _one(db, a, T0, now=T_2, b=31.0)
    assert _state(db, first, second) == [("replaced", second.id), ("active", None)]
    third = _one(db, a, T0, now=T_3, b=32.0)
    assert _state(db, first, second, third) == [
        ("replaced", second.id), ("replaced", third.id), ("active", None)]
    # Another interval, the standing bid and another participant's bid are untouched.
    assert _state(db, next_interval, standing, others) == [("active", None)] * 3


def test_a_new_standing_bid_replaces_only_the_standing_bid(db):
    a = _participant(db)
    s1 = _one(db, a, None, b=50.0)
    interval = _one(db, a, T0, b=30.0)
    s2 = _one(db, a, None, now=T_2, b=45.0)
    assert _state(db, s1, interval, s2) == [("replaced", s2.id), ("active", None),
                                            ("active", None)]
    again = _one(db, a, T0, now=T_3, b=29.0)  # an interval bid leaves the standing one
    assert _state(db, interval, s2, again) == [("replaced", again.id), ("active", None),
                                               ("active", None)]


def test_a_batch_replaces_the_active_bid_of_each_of_its_intervals(db):
    a = _participant(db)
    old = [_one(db, a, T0), _one(db, a, T0 + STEP), _one(db, a, None), _one(db, a, T0 + 2 * STEP)]
    new = _submit(db, a, [_bid(T0 + STEP, b=20.0), _bid(None, b=21.0), _bid(T0, b=22.0)], T_2)
    assert [(b.interval_start, b.b_usd_per_mwh) for b in new] == [
        (T0 + STEP, 20.0), (None, 21.0), (T0, 22.0)]
    assert _state(db, *old) == [("replaced", new[2].id), ("replaced", new[0].id),
                                ("replaced", new[1].id), ("active", None)]
    assert _state(db, *new) == [("active", None)] * 3


BAD_BATCHES = [  # (the batch after a good bid for T0 + 5 min, error, pointer, detail)
    ([_bid(None), _bid(T0)], GateClosed, "/bids/2/interval_start",
     "the gate of interval 2026-07-15T15:00:00Z has closed"),
    ([_bid(None, b=-150.5)], Invalid, "/bids/1/b_usd_per_mwh", None),
    ([_bid(None), _bid(T0 + STEP, b=20.0)], Invalid, "/bids/2/interval_start",
     "2026-07-15T15:05:00Z appears twice in this batch (bids 0 and 2)"),
    ([_bid(None), _bid(None, b=20.0)], Invalid, "/bids/2/interval_start",
     "a standing bid appears twice in this batch (bids 1 and 2)"),
    ([_bid(T0 + timedelta(days=7, minutes=5))], Invalid, "/bids/1/interval_start", None),
]


@pytest.mark.parametrize(("rest", "error", "pointer", "detail"), BAD_BATCHES,
                         ids=["closed-gate", "below-the-floor", "interval-twice",
                              "standing-twice", "beyond-max-days-ahead"])
def test_a_batch_is_all_or_nothing(db, rest, error, pointer, detail):
    """At 14:59 (T0's gate): one refused bid refuses the batch; nothing is stored and the
    bids it would have replaced stay active."""
    a = _participant(db)
    before = [_one(db, a, T0 + STEP), _one(db, a, None)]
    with pytest.raises(error) as exc:
        _submit(db, a, [_bid(T0 + STEP, b=36.0), *rest], GATE)
    assert exc.value.errors[0]["pointer"] == pointer
    if detail is not None:
        assert exc.value.detail == detail
    assert _count(db) == 2
    assert _state(db, *before) == [("active", None)] * 2


# ------------------------------------------------------------------------ withdrawing


def test_an_active_bid_is_withdrawn_before_its_gate(db):
    a = _participant(db)
    b = _one(db, a, T0)
    out = svc.withdraw(db, FEEDER, a, b.id, GATE - timedelta(seconds=1), LEAD)
    assert out.id == b.id
    db.flush()
    db.expire_all()
    again = db.get(Bid, b.id)
    assert again.withdrawn_at == GATE - timedelta(seconds=1)
    assert (svc.status(again), again.replaced_by) == ("withdrawn", None)
    # A new bid for the interval is simply active: the withdrawn one is not "replaced".
    new = _one(db, a, T0, now=GATE - timedelta(seconds=1))
    assert _state(db, again, new) == [("withdrawn", None), ("active", None)]


def test_withdrawal_is_refused_after_the_gate_or_the_run_and_for_a_bid_not_active(db):
    a, other = _participant(db, bus=2), _participant(db, bus=3)
    at_t0, later, gone = _one(db, a, T0), _one(db, a, T0 + 2 * STEP), _one(db, a, T0 + STEP)
    replaced = _one(db, a, T0 + 3 * STEP)
    _one(db, a, T0 + 3 * STEP, now=T_2)
    svc.withdraw(db, FEEDER, a, gone.id, T_2, LEAD)
    with pytest.raises(GateClosed) as exc:  # 15:00's gate is at 14:59:00
        svc.withdraw(db, FEEDER, a, at_t0.id, GATE, LEAD)
    assert exc.value.detail == "the gate of interval 2026-07-15T15:00:00Z has closed"
    assert exc.value.errors == []  # the bid's id is in the path: no field to name
    new_run(db, FEEDER, "scheduler", T_2, LEAD, "centralized", 5, T0 + 2 * STEP)
    with pytest.raises(GateClosed):  # its run has closed 15:10's gate at 14:52
        svc.withdraw(db, FEEDER, a, later.id, T_3, LEAD)
    with pytest.raises(Conflict) as exc:
        svc.withdraw(db, FEEDER, a, gone.id, T_3, LEAD)
    assert exc.value.detail == (f"bid {gone.id} is withdrawn; only an active bid can be "
                                "withdrawn")
    with pytest.raises(Conflict) as exc:
        svc.withdraw(db, FEEDER, a, replaced.id, T_3, LEAD)
    assert exc.value.detail == (f"bid {replaced.id} is replaced; only an active bid can be "
                                "withdrawn")
    with pytest.raises(NotFound) as exc:  # another participant's bid: as if none
        svc.withdraw(db, FEEDER, other, at_t0.id, T_3, LEAD)
    assert (exc.value.status, exc.value.detail) == (404, f"no bid {at_t0.id}")
    assert _state(db, at_t0, later) == [("active", None)] * 2


def test_a_standing_bid_is_withdrawn_whenever(db):
    a = _participant(db)
    s = _one(db, a, None)
    for k in range(3):
        new_run(db, FEEDER, "scheduler", T_1, LEAD, "centralized", 5, T0 + k * STEP)
    svc.withdraw(db, FEEDER, a, s.id, T0 + timedelta(minutes=2), LEAD)
    assert _state(db, s) == [("withdrawn", None)]


# ------------------------------------------------------------------------ the listing


def test_the_listing_filters_by_status_and_shows_a_participant_its_own(db):
    a, other = _participant(db, bus=2), _participant(db, bus=3)
    r1 = _one(db, a, T0)
    r2 = _one(db, a, T0, now=T_2)
    w = _one(db, a, T0 + STEP)
    svc.withdraw(db, FEEDER, a, w.id, T_2, LEAD)
    s = _one(db, a, None)
    o = _one(db, other, T0)

    def ids(who: Principal, **kw) -> list[int]:
        return [b.id for b in svc.listing(db, who, 0, 100, None, None, **kw)]

    assert ids(a) == [r1.id, r2.id, w.id, s.id]
    assert ids(a, status_="active") == [r2.id, s.id]
    assert ids(a, status_="replaced") == [r1.id]
    assert ids(a, status_="withdrawn") == [w.id]
    assert ids(OPERATOR) == [r1.id, r2.id, w.id, s.id, o.id]
    assert ids(OPERATOR, participant_id=other.participant_id) == [o.id]
    # A window keeps the standing bid (it covers every interval) and the window's bids.
    got = svc.listing(db, a, 0, 100, T0 + STEP, T0 + 2 * STEP)
    assert [b.id for b in got] == [w.id, s.id]
    assert [b.id for b in svc.listing(db, a, r2.id, 2, None, None)] == [w.id, s.id]


# ------------------------------------------------------------------------ the bid a run uses


def test_bid_for_takes_the_interval_bid_then_the_standing_bid_then_none(db):
    """A: an interval bid for 15:00 and a standing bid; B: a standing bid only; C: nothing;
    D: an interval bid it withdrew, and a standing bid; E: an interval bid it withdrew."""
    a, b, c, d, e = (_participant(db, bus) for bus in (2, 3, 6, 9, 10))
    a_t0, a_std = _one(db, a, T0, b=30.0), _one(db, a, None, b=60.0)
    b_std = _one(db, b, None)
    d_t0, d_std = _one(db, d, T0), _one(db, d, None)
    e_t0 = _one(db, e, T0)
    svc.withdraw(db, FEEDER, d, d_t0.id, T_2, LEAD)
    svc.withdraw(db, FEEDER, e, e_t0.id, T_2, LEAD)

    def used(who: Principal, t: datetime) -> int | None:
        got = svc.bid_for(db, who.participant_id, t, GATE)
        return None if got is None else got.id

    assert [used(a, T0), used(a, T0 + STEP)] == [a_t0.id, a_std.id]
    assert [used(b, T0), used(b, T0 + 4 * STEP)] == [b_std.id, b_std.id]
    assert [used(c, T0), used(d, T0), used(e, T0)] == [None, d_std.id, None]


def test_bid_for_takes_the_latest_bid_accepted_before_the_run_started(db):
    """A bid accepted after the run started (created_at > as_of) is not the run's: the
    run that started at 14:51 uses the standing bid (the interval bid came at 14:52); one
    that started at 14:52:00 exactly uses the interval bid."""
    a = _participant(db)
    s = _one(db, a, None, now=T_1)
    b = _one(db, a, T0, now=T_2)
    assert svc.bid_for(db, a.participant_id, T0, T_1 + timedelta(minutes=1)).id == s.id
    assert svc.bid_for(db, a.participant_id, T0, T_2).id == b.id
    assert svc.bid_for(db, a.participant_id, T0, T_1 - timedelta(seconds=1)) is None
    # The newer of two interval bids (the older was replaced).
    b2 = _one(db, a, T0, now=T_3, b=20.0)
    assert svc.bid_for(db, a.participant_id, T0, GATE).id == b2.id


def test_bid_for_takes_the_latest_of_two_active_bids(db):
    """Two submits racing in two processes can each find no bid to replace and leave two
    active bids for one interval: the run takes the later one."""
    a = _participant(db)
    rows = [Bid(feeder_id=FEEDER.id, participant_id=a.participant_id, interval_start=T0,
                a_usd_per_mw2h=40.0, b_usd_per_mwh=b, c_usd_per_h=0.0, p_flex_mw=0.1,
                created_at=T_1) for b in (30.0, 31.0)]
    db.add_all(rows)
    db.flush()
    assert svc.bid_for(db, a.participant_id, T0, GATE).b_usd_per_mwh == 31.0


@pytest.mark.parametrize("change", ["replaced", "withdrawn"])
def test_bid_for_uses_the_bid_that_was_active_when_the_run_started(db, change):
    """The docstring's rule, "the bid a run that started at as_of uses": the standing bid
    S1 (14:50) was the active one at 14:51, whatever happened to it at 14:52. (It matters
    when the run's read and a bid's commit race: a standing bid posted by another process
    a moment after the run started, committed before the run reads the bids.)"""
    a = _participant(db)
    s1 = _one(db, a, None, now=T_1)
    if change == "replaced":
        _one(db, a, None, now=T_2, b=20.0)
    else:
        svc.withdraw(db, FEEDER, a, s1.id, T_2, LEAD)
    got = svc.bid_for(db, a.participant_id, T0, T_1 + timedelta(minutes=1))
    assert got is not None and got.id == s1.id
