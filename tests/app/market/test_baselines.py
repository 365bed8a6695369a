"""Customer baselines (``app.market.baselines``) as plain functions over small synthetic
data: the x-of-y baseline (like days, ranking, the same-day adjustment, its cap, the floor at
0, the daylight-saving days), the meter-before baseline, and ``event_start``.

The data are built here from local wall-clock times in America/New_York (the stdlib turns
them into UTC keys); every expected number is worked out by hand in its comment.

The weekday example (``example()``), loads in MW at local wall-clock times, 2026-07:

    day          13:45 13:50 13:55 | 14:00 14:05 14:10 | mean over 14:00-14:10
    Thu 07-09      3     3     3   |   3     4     5   |  4
    Fri 07-10      6     6     9   |   6     7     8   |  7
    Sat 07-11     30    30    30   |  30    30    30   | 30   (weekend)
    Sun 07-12     40    40    40   |  40    40    40   | 40   (weekend)
    Mon 07-13    100   100   100   |   2     3     4   |  3
    Tue 07-14      4     4     1   |   4     5     6   |  5
    Wed 07-15    5.2   5.5   5.8   |   1     1     1   |      (the event day, metered)

The event: Wed 07-15 14:00, 14:05, 14:10 dispatched. With x = 2 of y = 3 and a 15-minute
adjustment window (13:45, 13:50, 13:55), the like days are the three most recent weekdays
before it: Tue 14, Mon 13, Fri 10 (the weekend's 30 and 40 would otherwise rank first).
Ranked by their event means: Fri 7, Tue 5, Mon 3, so the two highest are Fri and Tue.
"""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, date, datetime, timedelta
from zoneinfo import ZoneInfo

import pytest

from app.market.baselines import (
    DISPATCHED,
    MISSING_LIKE_DAY_READING,
    MISSING_READING,
    OFF,
    BaselineSettings,
    declared,
    event_start,
    meter_before,
    x_of_y,
)

TZ = ZoneInfo("America/New_York")
S = BaselineSettings(x=2, y=3, adjustment_hours=0.25)  # cap 0.2, lookback 45 days
NO_ADJ = replace(S, adjustment_hours=0.0)
BEFORE = ((13, 45), (13, 50), (13, 55))
EVENT = ((14, 0), (14, 5), (14, 10))


def at(y: int, m: int, d: int, hh: int, mm: int, fold: int = 0) -> datetime:
    """A local wall-clock time in New York as a UTC datetime (fold 1: a repeated time's
    second occurrence)."""
    return datetime(y, m, d, hh, mm, tzinfo=TZ, fold=fold).astimezone(UTC)


def jul(d: int, hh: int, mm: int) -> datetime:
    return at(2026, 7, d, hh, mm)


def put(load: dict[datetime, float], d: int, times: tuple[tuple[int, int], ...],
        values: tuple[float, ...]) -> None:
    for (hh, mm), v in zip(times, values, strict=True):
        load[jul(d, hh, mm)] = v


def example() -> tuple[dict[datetime, float], set[datetime]]:
    """The weekday example of the module's docstring: (load, dispatched)."""
    load: dict[datetime, float] = {}
    put(load, 9, BEFORE + EVENT, (3, 3, 3, 3, 4, 5))
    put(load, 10, BEFORE + EVENT, (6, 6, 9, 6, 7, 8))
    put(load, 11, BEFORE + EVENT, (30,) * 6)
    put(load, 12, BEFORE + EVENT, (40,) * 6)
    put(load, 13, BEFORE + EVENT, (100, 100, 100, 2, 3, 4))
    put(load, 14, BEFORE + EVENT, (4, 4, 1, 4, 5, 6))
    put(load, 15, BEFORE + EVENT, (5.2, 5.5, 5.8, 1, 1, 1))
    return load, {jul(15, hh, mm) for hh, mm in EVENT}


T = jul(15, 14, 5)


def test_x_of_y_with_the_adjustment() -> None:
    load, dispatched = example()
    b = x_of_y(load, dispatched, T, TZ, S)
    assert b is not None
    assert b.method == "x_of_y"
    assert b.like_days == (date(2026, 7, 10), date(2026, 7, 13), date(2026, 7, 14))
    assert b.days == (date(2026, 7, 10), date(2026, 7, 14))  # Fri (7) and Tue (5), not Mon (3)
    assert b.event_start == jul(15, 14, 0)
    # unadjusted at 14:05: (Fri 7 + Tue 5) / 2 = 6 (all three days would give 5, Mon+Tue 4)
    assert b.unadjusted_mw == pytest.approx(6.0)
    # adjustment window 13:45-13:55: baselines (6+4)/2 = 5, (6+4)/2 = 5, (9+1)/2 = 5, mean 5
    # (Mon's 100s are not among the two days); metered (5.2+5.5+5.8)/3 = 5.5; 5.5 - 5 = 0.5,
    # within the cap 0.2 x 6 = 1.2
    assert b.adjustment_mw == pytest.approx(0.5)
    assert b.uncapped_adjustment_mw == pytest.approx(0.5)
    assert not b.capped and b.no_adjustment is None
    assert b.mw == pytest.approx(6.5)  # 6 + 0.5
    # 14:10: (Fri 8 + Tue 6) / 2 = 7, the same adjustment 0.5 -> 7.5; 14:00: (6+4)/2 + 0.5
    b10 = x_of_y(load, dispatched, jul(15, 14, 10), TZ, S)
    b00 = x_of_y(load, dispatched, jul(15, 14, 0), TZ, S)
    assert b10 is not None and b10.mw == pytest.approx(7.5)
    assert b00 is not None and b00.mw == pytest.approx(5.5)


def test_x_of_y_without_the_adjustment() -> None:
    load, dispatched = example()
    b = x_of_y(load, dispatched, T, TZ, NO_ADJ)
    assert b is not None
    assert b.mw == pytest.approx(6.0)  # (7 + 5) / 2, nothing added
    assert b.adjustment_mw == 0.0 and b.uncapped_adjustment_mw is None
    assert b.no_adjustment == OFF and not b.capped


def test_the_cap_bites_both_ways() -> None:
    load, dispatched = example()
    put(load, 15, BEFORE, (8, 8, 8))
    up = x_of_y(load, dispatched, T, TZ, S)
    # 8 - 5 = 3 > the cap 0.2 x 6 = 1.2: 6 + 1.2 = 7.2
    assert up is not None and up.capped
    assert up.uncapped_adjustment_mw == pytest.approx(3.0)
    assert up.adjustment_mw == pytest.approx(1.2)
    assert up.mw == pytest.approx(7.2)
    put(load, 15, BEFORE, (2, 2, 2))
    down = x_of_y(load, dispatched, T, TZ, S)
    # 2 - 5 = -3, capped to -1.2: 6 - 1.2 = 4.8
    assert down is not None and down.capped
    assert down.adjustment_mw == pytest.approx(-1.2)
    assert down.mw == pytest.approx(4.8)


def test_a_weekday_event_ignores_weekend_days() -> None:
    load, dispatched = example()
    b = x_of_y(load, dispatched, T, TZ, NO_ADJ)
    assert b is not None
    # Sat 07-11 (30) and Sun 07-12 (40) are more recent than Fri 07-10 and would rank first
    assert date(2026, 7, 11) not in b.like_days and date(2026, 7, 12) not in b.like_days
    assert b.mw == pytest.approx(6.0)  # not (40 + 30) / 2 = 35


def test_a_weekend_event_uses_weekend_days() -> None:
    load, _ = example()
    put(load, 18, BEFORE + EVENT, (20, 20, 20, 20, 21, 22))  # Sat 07-18, event mean 21
    put(load, 19, BEFORE + EVENT, (36, 36, 36, 1, 1, 1))  # Sun 07-19, the event day
    dispatched = {jul(19, hh, mm) for hh, mm in EVENT}
    b = x_of_y(load, dispatched, jul(19, 14, 5), TZ, S)
    assert b is not None
    # weekend like days: Sat 18 (21), Sun 12 (40), Sat 11 (30); the weekdays 13-17 are not
    assert b.like_days == (date(2026, 7, 11), date(2026, 7, 12), date(2026, 7, 18))
    assert b.days == (date(2026, 7, 11), date(2026, 7, 12))  # 40 and 30 rank above 21
    # unadjusted (30 + 40) / 2 = 35; window baselines 35 each; metered 36: +1 (cap 7): 36
    assert b.unadjusted_mw == pytest.approx(35.0)
    assert b.adjustment_mw == pytest.approx(1.0)
    assert b.mw == pytest.approx(36.0)


def test_a_day_with_a_dispatch_is_skipped() -> None:
    load, dispatched = example()
    dispatched.add(jul(14, 9, 0))  # Tue 07-14 dispatched at 09:00, outside the window
    b = x_of_y(load, dispatched, T, TZ, S)
    assert b is not None
    # like days: Mon 13 (3), Fri 10 (7), Thu 09 (4): the two highest Fri and Thu
    assert b.like_days == (date(2026, 7, 9), date(2026, 7, 10), date(2026, 7, 13))
    assert b.days == (date(2026, 7, 9), date(2026, 7, 10))
    # unadjusted (7 + 4) / 2 = 5.5; window baselines (6+3)/2 = 4.5, 4.5, (9+3)/2 = 6, mean
    # 5; metered 5.5: +0.5 (cap 1.1): 6.0
    assert b.unadjusted_mw == pytest.approx(5.5)
    assert b.adjustment_mw == pytest.approx(0.5)
    assert b.mw == pytest.approx(6.0)


def test_an_incomplete_day_is_skipped() -> None:
    load, dispatched = example()
    del load[jul(14, 14, 10)]  # Tue 07-14 lacks 14:10
    b = x_of_y(load, dispatched, T, TZ, S)
    assert b is not None
    # as with Tue dispatched: Fri and Thu, (7 + 4) / 2 + 0.5 = 6.0
    assert b.like_days == (date(2026, 7, 9), date(2026, 7, 10), date(2026, 7, 13))
    assert b.days == (date(2026, 7, 9), date(2026, 7, 10))
    assert b.mw == pytest.approx(6.0)


def test_fewer_than_y_like_days_is_none() -> None:
    load, dispatched = example()
    # four weekday like days (09, 10, 13, 14): y = 4 has a baseline, y = 5 none
    b4 = x_of_y(load, dispatched, T, TZ, replace(S, y=4))
    assert b4 is not None and b4.mw == pytest.approx(6.5)  # Fri, Tue again: 6 + 0.5
    assert x_of_y(load, dispatched, T, TZ, replace(S, y=5)) is None
    # lookback 5 days: 07-10 .. 07-14 holds Fri, Mon, Tue; 4 days: 07-11 .. 07-14, two
    assert x_of_y(load, dispatched, T, TZ, replace(S, lookback_days=5)) is not None
    assert x_of_y(load, dispatched, T, TZ, replace(S, lookback_days=4)) is None


def test_a_missing_reading_in_the_adjustment_window_means_no_adjustment() -> None:
    load, dispatched = example()
    del load[jul(15, 13, 50)]
    b = x_of_y(load, dispatched, T, TZ, S)
    assert b is not None
    assert b.no_adjustment == MISSING_READING
    assert b.adjustment_mw == 0.0 and b.uncapped_adjustment_mw is None and not b.capped
    assert b.mw == pytest.approx(6.0)  # the unadjusted (7 + 5) / 2


def test_a_like_day_lacking_the_adjustment_window_means_no_adjustment() -> None:
    load, dispatched = example()
    del load[jul(10, 13, 45)]  # Fri is one of the two days (its event window is complete)
    b = x_of_y(load, dispatched, T, TZ, S)
    assert b is not None
    assert b.days == (date(2026, 7, 10), date(2026, 7, 14))
    assert b.no_adjustment == MISSING_LIKE_DAY_READING
    assert b.mw == pytest.approx(6.0)


def test_a_dispatch_in_the_adjustment_window_means_no_adjustment() -> None:
    load, dispatched = example()
    dispatched.add(jul(15, 13, 45))  # a separate run (13:50 is not dispatched)
    b = x_of_y(load, dispatched, T, TZ, S)
    assert b is not None
    assert b.event_start == jul(15, 14, 0)
    assert b.no_adjustment == DISPATCHED
    assert b.mw == pytest.approx(6.0)


def test_a_negative_result_is_floored_at_zero() -> None:
    load, dispatched = example()
    put(load, 10, BEFORE, (12, 12, 12))  # Fri's window
    put(load, 14, BEFORE, (8, 8, 8))  # Tue's window
    put(load, 15, BEFORE, (1, 1, 1))
    b = x_of_y(load, dispatched, T, TZ, replace(S, adjustment_cap=2.0))
    assert b is not None
    # window baselines (12 + 8) / 2 = 10; metered 1: -9, within the cap 2 x 6 = 12;
    # unadjusted still (7 + 5) / 2 = 6 (the window is not ranked): 6 - 9 = -3 -> 0
    assert b.unadjusted_mw == pytest.approx(6.0)
    assert b.adjustment_mw == pytest.approx(-9.0) and not b.capped
    assert b.mw == 0.0


def test_x_of_y_needs_a_dispatched_interval() -> None:
    load, dispatched = example()
    with pytest.raises(ValueError):
        x_of_y(load, dispatched, jul(15, 13, 55), TZ, S)


def test_meter_before() -> None:
    load, dispatched = example()
    for hh, mm in EVENT:  # held over the whole event: the 13:55 reading, 5.8
        b = meter_before(load, dispatched, jul(15, hh, mm))
        assert b is not None
        assert b.method == "meter_before"
        assert b.mw == 5.8
        assert b.reference_interval == jul(15, 13, 55)
        assert b.event_start == jul(15, 14, 0)
    del load[jul(15, 13, 55)]
    assert meter_before(load, dispatched, T) is None


def test_event_start_of_a_run() -> None:
    runs = {jul(15, 14, 0), jul(15, 14, 5), jul(15, 14, 10), jul(15, 14, 20)}
    assert event_start(runs, jul(15, 14, 10)) == jul(15, 14, 0)
    assert event_start(runs, jul(15, 14, 0)) == jul(15, 14, 0)
    assert event_start(runs, jul(15, 14, 20)) == jul(15, 14, 20)  # 14:15 breaks the run
    # the same instant given in local time: 14:10 EDT is 18:10 UTC
    assert event_start(runs, datetime(2026, 7, 15, 14, 10, tzinfo=TZ)) == \
        datetime(2026, 7, 15, 18, 0, tzinfo=UTC)
    with pytest.raises(ValueError):
        event_start(runs, jul(15, 14, 15))


def test_the_fall_back_sunday_matches_the_second_0130_to_the_like_days_0130() -> None:
    # Sun 2026-11-01: 01:00-01:59 occurs twice, EDT (UTC-4) then EST (UTC-5). The event is
    # the second 01:30 alone: 06:30 UTC.
    t = datetime(2026, 11, 1, 6, 30, tzinfo=UTC)
    assert t == at(2026, 11, 1, 1, 30, fold=1)
    load: dict[datetime, float] = {}
    # weekend like days, all on EDT: 01:15-01:30 local at 3 (Sat 10-31), 2 (Sun 10-25),
    # 1 (Sat 10-24); at 02:15-02:30 local (the same UTC times of day as the event's) 90
    for d, v in ((31, 3.0), (25, 2.0), (24, 1.0)):
        for mm in (15, 20, 25, 30):
            load[at(2026, 10, d, 1, mm)] = v
            load[at(2026, 10, d, 2, mm)] = 90.0
    # the event day: the first 01:15-01:25 (EDT, 05:15-05:25 UTC) at 9, the second (EST,
    # 06:15-06:25 UTC, just before the event) at 2.7
    for mm in (15, 20, 25):
        load[datetime(2026, 11, 1, 5, mm, tzinfo=UTC)] = 9.0
        load[datetime(2026, 11, 1, 6, mm, tzinfo=UTC)] = 2.7
    b = x_of_y(load, {t}, t, TZ, S)
    assert b is not None
    assert b.like_days == (date(2026, 10, 24), date(2026, 10, 25), date(2026, 10, 31))
    assert b.days == (date(2026, 10, 25), date(2026, 10, 31))  # 3 and 2 rank above 1
    # unadjusted at 01:30: (3 + 2) / 2 = 2.5 (at 02:30 it would be 90)
    assert b.unadjusted_mw == pytest.approx(2.5)
    # window: the 15 minutes before 06:30 UTC, the second 01:15-01:25, metered 2.7; their
    # like days' 01:15-01:25 give (3 + 2) / 2 = 2.5; +0.2 (cap 0.5): 2.7
    assert b.adjustment_mw == pytest.approx(0.2)
    assert b.mw == pytest.approx(2.7)


def test_a_fall_back_like_day_is_read_at_the_first_occurrence() -> None:
    # Sun 2026-11-08 01:30 EST (06:30 UTC); like days Sat 11-07, Sun 11-01 (fall-back), Sat
    # 10-31. On 11-01, 01:30 is read at its first occurrence (EDT, 05:30 UTC): 10, not the
    # second's (06:30 UTC) 0.
    t = at(2026, 11, 8, 1, 30)
    load = {at(2026, 11, 7, 1, 30): 4.0, at(2026, 10, 31, 1, 30): 2.0,
            datetime(2026, 11, 1, 5, 30, tzinfo=UTC): 10.0,
            datetime(2026, 11, 1, 6, 30, tzinfo=UTC): 0.0}
    b = x_of_y(load, {t}, t, TZ, NO_ADJ)
    assert b is not None
    assert b.days == (date(2026, 11, 1), date(2026, 11, 7))  # 10 and 4 above 2
    assert b.mw == pytest.approx(7.0)  # (10 + 4) / 2


def test_a_spring_forward_like_day_lacks_0230() -> None:
    # Sun 2026-03-15 02:30 EDT (06:30 UTC). Weekend days before: Sat 03-14, Sun 03-08, Sat
    # 03-07, Sun 03-01. On 03-08 02:00-02:59 does not occur (01:59 EST is followed by 03:00
    # EDT), so that day is not complete for a 02:30 event, though it has a reading in every
    # interval it has (99, which would rank first).
    t = at(2026, 3, 15, 2, 30)
    assert t == datetime(2026, 3, 15, 6, 30, tzinfo=UTC)
    load = {at(2026, 3, 14, 2, 30): 4.0, at(2026, 3, 7, 2, 30): 6.0,
            at(2026, 3, 1, 2, 30): 2.0}
    start = datetime(2026, 3, 8, 5, 0, tzinfo=UTC)  # 03-08 00:00 EST
    for k in range(12 * 23):  # the day's 23 hours, 05:00 UTC to 04:00 UTC the next day
        load[start + k * timedelta(minutes=5)] = 99.0
    b = x_of_y(load, {t}, t, TZ, NO_ADJ)
    assert b is not None
    assert b.like_days == (date(2026, 3, 1), date(2026, 3, 7), date(2026, 3, 14))
    assert b.days == (date(2026, 3, 7), date(2026, 3, 14))  # 6 and 4 above 2
    assert b.mw == pytest.approx(5.0)  # (6 + 4) / 2


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError):
        BaselineSettings(x=4, y=3)
    with pytest.raises(ValueError):
        BaselineSettings(adjustment_hours=0.1)  # not a whole number of 5-minute intervals
    with pytest.raises(ValueError):
        BaselineSettings(adjustment_cap=-0.1)
    assert BaselineSettings().adjustment_intervals == 24  # 2 h


def test_declared() -> None:
    b = declared(3.25)
    assert b.mw == 3.25 and b.method == "declared" and b.adjustment_mw is None
