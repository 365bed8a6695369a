"""Gate closure (``app.market.gate``) as plain functions on a real database session, on
SQLite and PostgreSQL (one database per module and kind, each test in a transaction rolled
back at its end): interval t's gate closes at t - lead or when its run is created, whichever
comes first (a cancelled run does not count); past intervals are closed; ``next_open`` is
the first interval whose gate is ahead of the clock and that has no run. A bid for a closed
interval is refused (GateClosed, 409, naming ``interval_start``); a forecast or a wholesale
price only once its interval is over (Conflict, 409). The expected times are worked out by
hand from the rule, with the default lead of 60 s unless a test says otherwise."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from zoneinfo import ZoneInfo

import pytest
from conftest import default_bounds
from market_api import STEP, T0
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.feeder import load_feeder
from app.market import bids as bids_svc
from app.market import forecasts as fc_svc
from app.market.clearing import new_run, request_run
from app.market.errors import Conflict, GateClosed
from app.market.gate import closed, gate_open, gate_time, next_open, next_open_interval
from app.market.participants import register
from app.models import Bid, Forecast, Run, WholesalePrice
from app.settings import DEFAULT_TIMEZONE

FEEDER = load_feeder("lebanon13", DEFAULT_TIMEZONE)
OPERATOR = Principal(0, "operator", "operator", None)
LEAD = 60.0
GATE = datetime(2026, 7, 15, 14, 59, tzinfo=UTC)  # T0 - 60 s
BEFORE = datetime(2026, 7, 15, 14, 58, 30, tzinfo=UTC)  # 30 s before T0's gate
US = timedelta(microseconds=1)
BOUNDS = default_bounds()




def _participant(db: Session, bus: int = 2) -> Principal:
    p, client, _ = register(db, FEEDER, OPERATOR, f"bus {bus}", bus, "flexible_load",
                            BEFORE - timedelta(hours=1))
    return Principal(client.id, client.client_id, "participant", p.id)


def _bid(t: datetime | None, b: float = 35.0) -> bids_svc.BidIn:
    return bids_svc.BidIn(t, 40.0, b, 0.0, 0.1)


def _submit(db: Session, who: Principal, items: list[bids_svc.BidIn], now: datetime,
            prefix: list[str] | None = None) -> list[Bid]:
    return bids_svc.submit(db, FEEDER, who, items, now, LEAD, prefix or [""] * len(items),
                           BOUNDS)


def _run(db: Session, t: datetime, status: str = "queued") -> Run:
    """Interval t's run row, created queued and then given ``status``."""
    run = new_run(db, FEEDER, "scheduler", BEFORE - timedelta(hours=1), LEAD, "centralized",
                  5, t)
    run.status = status
    db.flush()
    return run


def _count(db: Session, model: type) -> int:
    return db.scalar(select(func.count()).select_from(model))


# ------------------------------------------------------------------------ the clock


@pytest.mark.parametrize(("lead_s", "expected"), [
    (60.0, datetime(2026, 7, 15, 14, 59, tzinfo=UTC)),
    (0.0, T0),
    (600.0, datetime(2026, 7, 15, 14, 50, tzinfo=UTC)),
    (0.5, datetime(2026, 7, 15, 14, 59, 59, 500000, tzinfo=UTC)),
])
def test_the_gate_time_is_lead_seconds_before_the_interval(lead_s, expected):
    assert gate_time(T0, lead_s) == expected


@pytest.mark.parametrize(("now", "t", "is_closed"), [
    (BEFORE, T0, False),
    (GATE - US, T0, False),  # a microsecond before t - lead: still open
    (GATE, T0, True),  # exactly t - lead: closed
    (GATE + US, T0, True),
    (GATE, T0 + STEP, False),  # the next interval's gate is at 15:04
    (T0 + STEP - timedelta(seconds=60) - US, T0 + STEP, False),
    (T0 + STEP - timedelta(seconds=60), T0 + STEP, True),
    (GATE, T0 - STEP, True),  # the interval under way
    (GATE, T0 - timedelta(hours=3), True),  # the past
    (T0 + timedelta(minutes=2), T0, True),
], ids=["30s-before", "1us-before", "at-the-gate", "1us-after", "next-still-open",
        "next-1us-before", "next-at-its-gate", "current", "past", "during"])
def test_the_clock_closes_a_gate_at_t_minus_lead(db, now, t, is_closed):
    assert gate_open(db, FEEDER.id, t, now, LEAD) is (not is_closed)
    assert closed(db, FEEDER.id, [t], now, LEAD) == ({t} if is_closed else set())


def test_with_no_lead_the_gate_closes_when_the_interval_starts(db):
    assert gate_open(db, FEEDER.id, T0, T0 - US, 0.0)
    assert not gate_open(db, FEEDER.id, T0, T0, 0.0)


# ------------------------------------------------------------------------ runs


# Every status of a run but "cancelled" (docs/market.md, "Run status").
@pytest.mark.parametrize("status", ["queued", "running", "succeeded", "failed", "missed",
                                    "abandoned", "suspended"])
def test_a_run_closes_its_gate_at_once_whatever_its_status(db, status):
    t = T0 + 2 * STEP  # its gate is at 15:09, far ahead of 14:58:30
    assert gate_open(db, FEEDER.id, t, BEFORE, LEAD)
    _run(db, t, status)
    assert not gate_open(db, FEEDER.id, t, BEFORE, LEAD)
    assert gate_open(db, FEEDER.id, t + STEP, BEFORE, LEAD)  # only its own interval


def test_a_cancelled_run_does_not_close_the_gate(db):
    t = T0 + 2 * STEP
    _run(db, t, "cancelled")
    assert gate_open(db, FEEDER.id, t, BEFORE, LEAD)
    assert closed(db, FEEDER.id, [t], BEFORE, LEAD) == set()


def test_another_feeders_run_does_not_close_this_feeders_gate(db):
    t = T0 + 2 * STEP
    run = _run(db, t)
    run.feeder_id = "another-feeder"
    db.flush()
    assert gate_open(db, FEEDER.id, t, BEFORE, LEAD)
    assert not gate_open(db, "another-feeder", t, BEFORE, LEAD)


def test_closed_answers_for_a_batch_of_intervals(db):
    """At 14:59:00 with a run for 15:10 and a cancelled one for 15:15: 14:55 (under way),
    15:00 (its gate has just closed) and 15:10 (its run) are closed; 15:05, 15:15 open."""
    _run(db, T0 + 2 * STEP)
    _run(db, T0 + 3 * STEP, "cancelled")
    ts = [T0 - STEP, T0, T0 + STEP, T0 + 2 * STEP, T0 + 3 * STEP]
    assert closed(db, FEEDER.id, ts, GATE, LEAD) == {T0 - STEP, T0, T0 + 2 * STEP}
    assert closed(db, FEEDER.id, [], GATE, LEAD) == set()


# ------------------------------------------------------------------------ next open


@pytest.mark.parametrize(("now", "lead_s", "expected"), [
    (BEFORE, 60.0, T0),
    (GATE - US, 60.0, T0),
    (GATE, 60.0, T0 + STEP),  # T0's gate is now: closed
    (T0, 60.0, T0 + STEP),
    (T0 - timedelta(seconds=1), 0.0, T0),
    (T0, 0.0, T0 + STEP),
    (BEFORE, 600.0, T0 + 2 * STEP),  # 15:05's gate was 14:55: passed; 15:10's is 15:00
    (datetime(2026, 7, 15, 14, 49, 59, tzinfo=UTC), 600.0, T0),  # 15:00's gate: 14:50
    (BEFORE, 301.0, T0 + STEP),  # 15:00's gate 14:54:59 passed; 15:05's 14:59:59 ahead
    (datetime(2026, 7, 15, 10, 58, 30, tzinfo=ZoneInfo("America/New_York")), 60.0, T0),
])
def test_next_open_interval_by_the_clock_alone(now, lead_s, expected):
    got = next_open_interval(now, lead_s)
    assert got == expected
    assert got.tzinfo is not None and got.utcoffset() == timedelta(0)


def test_next_open_skips_the_intervals_that_have_a_run(db):
    """Runs for 14:55 (before it), 15:00 (succeeded) and 15:05 (queued), a cancelled one
    for 15:10: the next open interval at 14:58:30 is 15:10."""
    _run(db, T0 - STEP, "succeeded")
    assert next_open(db, FEEDER.id, BEFORE, LEAD) == T0  # a run before it changes nothing
    _run(db, T0, "succeeded")
    _run(db, T0 + STEP)
    _run(db, T0 + 2 * STEP, "cancelled")
    assert next_open(db, FEEDER.id, BEFORE, LEAD) == T0 + 2 * STEP
    assert next_open_interval(BEFORE, LEAD) == T0  # the clock alone does not look at runs
    assert next_open(db, "another-feeder", BEFORE, LEAD) == T0


def test_next_open_is_none_when_every_interval_up_to_max_ahead_has_a_run(db):
    """At 14:55:00 (lead 60 s) the first open gate is 15:00's; 10 minutes ahead is 15:05,
    which may still be cleared (t <= now + max_ahead) but 15:10 may not."""
    now = datetime(2026, 7, 15, 14, 55, tzinfo=UTC)
    ahead = timedelta(minutes=10)
    assert next_open(db, FEEDER.id, now, LEAD, ahead) == T0
    _run(db, T0)
    assert next_open(db, FEEDER.id, now, LEAD, ahead) == T0 + STEP
    _run(db, T0 + STEP)
    assert next_open(db, FEEDER.id, now, LEAD, ahead) is None
    assert next_open(db, FEEDER.id, now, LEAD, ahead + STEP) == T0 + 2 * STEP
    assert next_open(db, FEEDER.id, now, LEAD) == T0 + 2 * STEP  # no bound


def test_request_run_clears_the_next_open_interval_and_refuses_a_closed_gate(db):
    first = request_run(db, FEEDER, OPERATOR, BEFORE, LEAD, "centralized", 5)
    second = request_run(db, FEEDER, OPERATOR, BEFORE, LEAD, "centralized", 5)
    assert (first.interval_start, second.interval_start) == (T0, T0 + STEP)
    assert (first.status, first.horizon) == ("queued", 5)
    with pytest.raises(GateClosed) as exc:  # 15:10's gate at 15:09:00 exactly
        request_run(db, FEEDER, OPERATOR, T0 + 2 * STEP - timedelta(seconds=60), LEAD,
                    "centralized", 5, T0 + 2 * STEP)
    assert exc.value.status == 409
    assert exc.value.errors == [{"pointer": "/interval_start",
                                 "detail": "the gate of interval 2026-07-15T15:10:00Z has "
                                 "closed"}]
    with pytest.raises(Conflict) as exc:  # 15:00 has its run
        request_run(db, FEEDER, OPERATOR, BEFORE, LEAD, "centralized", 5, T0)
    assert exc.value.extra == {"run_id": first.id}
    assert _count(db, Run) == 2


# ------------------------------------------------------------------------ bids


def test_a_bid_for_a_closed_interval_is_refused_naming_the_field(db):
    who = _participant(db)
    with pytest.raises(GateClosed) as exc:
        _submit(db, who, [_bid(T0)], GATE)
    assert (exc.value.status, exc.value.title) == (409, "Gate closed")
    assert exc.value.detail == "the gate of interval 2026-07-15T15:00:00Z has closed"
    assert exc.value.errors == [{"pointer": "/interval_start", "detail": exc.value.detail}]
    for past in (T0 - STEP, T0 - timedelta(hours=3)):
        with pytest.raises(GateClosed):
            _submit(db, who, [_bid(past)], GATE)
    # In a batch, the pointer names the bid; nothing of the batch is stored.
    with pytest.raises(GateClosed) as exc:
        _submit(db, who, [_bid(T0 + STEP), _bid(None), _bid(T0)], GATE,
                ["/bids/0", "/bids/1", "/bids/2"])
    assert exc.value.errors[0]["pointer"] == "/bids/2/interval_start"
    assert _count(db, Bid) == 0
    # A microsecond earlier the same bid is accepted.
    (ok,) = _submit(db, who, [_bid(T0)], GATE - US)
    assert (ok.interval_start, ok.created_at) == (T0, GATE - US)


def test_a_bid_is_refused_once_its_interval_has_a_run_before_the_lead(db):
    who = _participant(db)
    t = T0 + 2 * STEP
    _submit(db, who, [_bid(t)], BEFORE)
    _run(db, t)
    with pytest.raises(GateClosed) as exc:
        _submit(db, who, [_bid(t, b=20.0)], BEFORE)
    assert exc.value.errors[0]["pointer"] == "/interval_start"
    assert "2026-07-15T15:10:00Z" in exc.value.detail
    (later,) = _submit(db, who, [_bid(t + STEP)], BEFORE)  # the next one is open
    assert later.interval_start == t + STEP
    assert _count(db, Bid) == 2


def test_a_standing_bid_has_no_gate(db):
    """A standing bid names no interval: accepted whatever the clock, and with a run for
    every interval up to an hour ahead."""
    who = _participant(db)
    for k in range(12):
        _run(db, T0 + k * STEP)
    (b,) = _submit(db, who, [_bid(None)], T0 + timedelta(minutes=2))
    assert b.interval_start is None and bids_svc.status(b) == "active"


# ------------------------------------------------------------------------ forecasts


def test_a_forecast_is_refused_only_once_its_interval_is_over(db):
    """Forecasts and wholesale prices have no gate: one of interval t is taken until t
    ends (after t's gate it can only serve later runs), and at t + 5 min it is 409."""
    item = fc_svc.ForecastIn(T0, 2, load_p_mw=0.5)
    end = T0 + STEP
    rows = fc_svc.post_forecasts(db, FEEDER, OPERATOR, [item], end - US, [""], BOUNDS)
    assert [(r.interval_start, r.value) for r in rows] == [(T0, 0.5)]
    with pytest.raises(Conflict) as exc:
        fc_svc.post_forecasts(db, FEEDER, OPERATOR, [fc_svc.ForecastIn(T0 + STEP, 2, load_p_mw=0.4),
                                                     item], end, ["/forecasts/0",
                                                                  "/forecasts/1"], BOUNDS)
    assert exc.value.status == 409 and not isinstance(exc.value, GateClosed)
    assert exc.value.errors == [{
        "pointer": "/forecasts/1/interval_start",
        "detail": "interval 2026-07-15T15:00:00Z is over: a forecast of it can no longer "
                  "be used"}]
    assert _count(db, Forecast) == 1
    prices = fc_svc.post_prices(db, FEEDER, OPERATOR, [(T0, 40.0)], end - US, [""], BOUNDS)
    assert [p.price_usd_per_mwh for p in prices] == [40.0]
    with pytest.raises(Conflict) as exc:
        fc_svc.post_prices(db, FEEDER, OPERATOR, [(T0 + STEP, 41.0), (T0, 40.0)], end,
                           ["/prices/0", "/prices/1"], BOUNDS)
    assert exc.value.errors[0]["pointer"] == "/prices/1/interval_start"
    assert _count(db, WholesalePrice) == 1


def test_a_participants_forecast_follows_the_same_rule(db):
    who = _participant(db, bus=3)
    _run(db, T0)  # a run closes the bids' gate, not the forecasts'
    rows = fc_svc.post_forecasts(db, FEEDER, who, [fc_svc.ForecastIn(T0, 3, load_p_mw=0.3)],
                                 GATE, [""], BOUNDS)
    assert [(r.participant_id, r.value) for r in rows] == [(who.participant_id, 0.3)]
    with pytest.raises(Conflict) as exc:
        fc_svc.post_forecasts(db, FEEDER, who, [fc_svc.ForecastIn(T0 - STEP, 3, load_p_mw=0.3)],
                              T0, [""], BOUNDS)
    assert exc.value.errors[0]["pointer"] == "/interval_start"

