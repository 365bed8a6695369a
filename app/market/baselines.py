"""Customer baselines: what a flexible load would have used in a dispatched interval had it not
been dispatched, so that its delivery can be measured (delivered = baseline - metered load).

Pure functions over plain data (no database, no HTTP), for the settlement to call. Times are
timezone-aware UTC 5-minute interval starts (``app.clock``); loads are MW, each the average
over its 5 minutes, as a mapping from interval start to value (a missing key, or a value that
is not a finite number, is a missing reading); ``dispatched`` is the collection of the load's
dispatched interval starts. An *event* is a contiguous run of dispatched intervals.

- ``x_of_y``, as the ISO customer baselines (NYISO's CBL, CAISO's 10-in-10) do it:
  1. the event is the run of dispatched intervals containing t, taken on t's local day (the
     feeder's time zone); its *window* is the local wall-clock times of those intervals;
  2. the like days are the local calendar days among the ``lookback_days`` days before t's
     day (t's day - 1 ... t's day - lookback_days), of t's day's type (weekday Mon-Fri or
     weekend Sat-Sun; holidays are not told apart), with no dispatched interval at all, and
     with a reading at every wall-clock time of the window; the ``y`` most recent of them,
     and with fewer than ``y``, no baseline (None: the caller uses ``meter_before``);
  3. those days are ranked by their mean load over the window (each of the event's
     intervals counted once; on a tie the more recent day ranks higher); of the ``x``
     highest, the mean load at t's wall-clock time is the unadjusted baseline of t;
  4. the same-day additive adjustment: over the ``adjustment_hours`` of intervals just before
     the event's first interval on t's day, the mean metered load minus the mean of those
     intervals' unadjusted baselines (the same x days at the same wall-clock times; a time
     before t's local midnight is read on the day before each of those days). No adjustment
     (0, and ``no_adjustment`` says why) when ``adjustment_hours`` is 0 (``OFF``), when that
     window has a dispatched interval (``DISPATCHED``), when a metered reading in it is
     missing (``MISSING_READING``), or when one of the x days lacks a reading at one of its
     wall-clock times (``MISSING_LIKE_DAY_READING``). The adjustment's size is capped at
     ``adjustment_cap`` x |the unadjusted baseline of t|; the baseline is
     max(unadjusted + adjustment, 0).

  Wall-clock times are matched by local time, across the daylight-saving changes: a time
  that does not occur on a like day (the spring-forward gap) has no reading there, so that
  day is not complete for a window covering it; a time that occurs twice on a like day (the
  fall-back hour) is read at its first occurrence. On t's own day the window holds the
  wall-clock times of the event's intervals, so on a fall-back day the second 01:30 matches
  the like days' 01:30 as the first does.
- ``meter_before``: the metered load of the interval just before the event's first interval
  (the whole run, across midnight too), held for the whole event; None without that reading.
- ``declared``: the participant's own forecast at gate closure.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from datetime import UTC, date, datetime, timedelta
from zoneinfo import ZoneInfo

from app.clock import DT_H, INTERVAL, intervals, iso, on_grid, to_utc

# Baseline.method
X_OF_Y, METER_BEFORE, DECLARED = "x_of_y", "meter_before", "declared"
# Baseline.no_adjustment: why an x_of_y baseline has no same-day adjustment
OFF = "off"  # adjustment_hours is 0
DISPATCHED = "dispatched"  # the adjustment window has a dispatched interval
MISSING_READING = "missing_reading"  # a metered reading of the adjustment window is missing
MISSING_LIKE_DAY_READING = "missing_like_day_reading"  # one of the x days lacks one there


@dataclass(frozen=True)
class BaselineSettings:
    """The x_of_y method's parameters: the ``x`` highest of the ``y`` most recent like days
    among the ``lookback_days`` days before the event's; the same-day adjustment over the
    ``adjustment_hours`` before the event (a whole number of 5-minute intervals; 0: none),
    its size at most ``adjustment_cap`` (a fraction) of the unadjusted baseline."""

    x: int = 10
    y: int = 10
    adjustment_hours: float = 2.0
    adjustment_cap: float = 0.2
    lookback_days: int = 45

    def __post_init__(self) -> None:
        if not 1 <= self.x <= self.y:
            raise ValueError(f"x of y needs 1 <= x <= y (x={self.x}, y={self.y})")
        if self.lookback_days < 1:
            raise ValueError(f"lookback_days must be at least 1 ({self.lookback_days})")
        n = self.adjustment_hours / DT_H
        if not (n >= 0 and abs(n - round(n)) < 1e-9):
            raise ValueError("adjustment_hours must be a whole number of 5-minute intervals, "
                             f">= 0 ({self.adjustment_hours})")
        if not self.adjustment_cap >= 0:
            raise ValueError(f"adjustment_cap must be >= 0 ({self.adjustment_cap})")

    @property
    def adjustment_intervals(self) -> int:
        """How many 5-minute intervals the adjustment window has."""
        return round(self.adjustment_hours / DT_H)


@dataclass(frozen=True)
class Baseline:
    """One interval's baseline and what it came from.

    - ``mw``: the baseline (MW, the interval's average);
    - ``method``: ``"x_of_y"``, ``"meter_before"`` or ``"declared"``;
    - ``event_start``: the event's first interval (x_of_y: its first on t's local day;
      meter_before: the run's first); None for declared;
    - ``like_days``: x_of_y's y like days, oldest first;
    - ``days``: the x of them the baseline averages (the highest ranked), oldest first;
    - ``unadjusted_mw``: x_of_y's mean of those days' load at t's wall-clock time;
    - ``adjustment_mw``: the same-day adjustment applied, after the cap (0.0 when there is
      none: see ``no_adjustment``); None for the other methods;
    - ``uncapped_adjustment_mw``: the adjustment before the cap (None when there is none);
    - ``capped``: whether the cap cut the adjustment;
    - ``no_adjustment``: why there is no adjustment (``OFF``, ``DISPATCHED``,
      ``MISSING_READING``, ``MISSING_LIKE_DAY_READING``), None when there is one;
    - ``reference_interval``: meter_before's interval, the one just before the event.
    """

    mw: float
    method: str
    event_start: datetime | None = None
    like_days: tuple[date, ...] = ()
    days: tuple[date, ...] = ()
    unadjusted_mw: float | None = None
    adjustment_mw: float | None = None
    uncapped_adjustment_mw: float | None = None
    capped: bool = False
    no_adjustment: str | None = None
    reference_interval: datetime | None = None


def _interval(t: datetime) -> datetime:
    t = to_utc(t)
    if not on_grid(t):
        raise ValueError(f"{iso(t)} is not the start of a 5-minute interval")
    return t


def _run(ds: set[datetime], t: datetime) -> list[datetime]:
    """The contiguous run of dispatched intervals (``ds``, UTC) that contains t."""
    if t not in ds:
        raise ValueError(f"{iso(t)} is not a dispatched interval")
    first = last = t
    while first - INTERVAL in ds:
        first -= INTERVAL
    while last + INTERVAL in ds:
        last += INTERVAL
    return intervals(first, (last - first) // INTERVAL + 1)


def event_start(dispatched: Collection[datetime], t: datetime) -> datetime:
    """The first interval of the contiguous run of dispatched intervals that contains t
    (ValueError if t is not dispatched)."""
    return _run({to_utc(u) for u in dispatched}, _interval(t))[0]


def _wall(u: datetime, tz: ZoneInfo) -> datetime:
    """u's local wall-clock time, naive (which occurrence of a repeated time it was is
    dropped)."""
    return u.astimezone(tz).replace(tzinfo=None, fold=0)


def _instant(wall: datetime, tz: ZoneInfo) -> datetime | None:
    """The UTC instant of a local wall-clock time: its first occurrence if it occurs twice,
    None if it does not occur (the spring-forward gap)."""
    u = wall.replace(tzinfo=tz, fold=0).astimezone(UTC)
    return u if _wall(u, tz) == wall else None


def _reading(load_mw: Mapping[datetime, float], u: datetime | None) -> float | None:
    v = None if u is None else load_mw.get(u)
    return float(v) if v is not None and math.isfinite(v) else None


def _like(load_mw: Mapping[datetime, float], wall: datetime, shift: timedelta,
          tz: ZoneInfo) -> float | None:
    """The reading ``shift`` (whole days) from t's day at the wall-clock time ``wall``."""
    return _reading(load_mw, _instant(wall + shift, tz))


def _mean(values: list[float]) -> float:
    return math.fsum(values) / len(values)


def x_of_y(load_mw: Mapping[datetime, float], dispatched: Collection[datetime], t: datetime,
           tz: ZoneInfo, s: BaselineSettings) -> Baseline | None:
    """Interval t's baseline by the x highest of the y most recent like days with the
    same-day adjustment (the module's docstring has the rules); None with fewer than y like
    days. t must be dispatched (ValueError otherwise)."""
    t = _interval(t)
    ds = {to_utc(u) for u in dispatched}
    day = t.astimezone(tz).date()
    event = [u for u in _run(ds, t) if u.astimezone(tz).date() == day]
    window = [_wall(u, tz) for u in event]
    busy = {u.astimezone(tz).date() for u in ds}
    weekend = day.weekday() >= 5

    like: list[tuple[date, list[float]]] = []  # most recent first, readings along the window
    for k in range(1, s.lookback_days + 1):
        if len(like) == s.y:
            break
        d = day - timedelta(days=k)
        if (d.weekday() >= 5) != weekend or d in busy:
            continue
        got = [_like(load_mw, w, d - day, tz) for w in window]
        if all(v is not None for v in got):
            like.append((d, [v for v in got if v is not None]))
    if len(like) < s.y:
        return None
    top = sorted(like, key=lambda dv: _mean(dv[1]), reverse=True)[: s.x]  # stable: ties recent
    unadjusted = _mean([vals[event.index(t)] for _, vals in top])

    first = event[0]
    n = s.adjustment_intervals
    before = intervals(first - n * INTERVAL, n)
    raw: float | None = None
    reason: str | None = None
    if n == 0:
        reason = OFF
    elif any(u in ds for u in before):
        reason = DISPATCHED
    else:
        metered = [_reading(load_mw, u) for u in before]
        shifts = [d - day for d, _ in top]
        base = [[_like(load_mw, _wall(u, tz), sh, tz) for sh in shifts] for u in before]
        if any(v is None for v in metered):
            reason = MISSING_READING
        elif any(v is None for row in base for v in row):
            reason = MISSING_LIKE_DAY_READING
        else:
            raw = (_mean([v for v in metered if v is not None])
                   - _mean([_mean([v for v in row if v is not None]) for row in base]))
    limit = s.adjustment_cap * abs(unadjusted)
    adjustment = 0.0 if raw is None else max(-limit, min(limit, raw))
    return Baseline(
        mw=max(unadjusted + adjustment, 0.0), method=X_OF_Y, event_start=first,
        like_days=tuple(sorted(d for d, _ in like)), days=tuple(sorted(d for d, _ in top)),
        unadjusted_mw=unadjusted, adjustment_mw=adjustment, uncapped_adjustment_mw=raw,
        capped=raw is not None and abs(raw) > limit, no_adjustment=reason)


def meter_before(load_mw: Mapping[datetime, float], dispatched: Collection[datetime],
                 t: datetime) -> Baseline | None:
    """The metered load of the interval just before the first interval of t's event (its
    contiguous dispatched run), held for the whole event; None if that reading is missing.
    t must be dispatched (ValueError otherwise)."""
    first = event_start(dispatched, t)
    ref = first - INTERVAL
    v = _reading(load_mw, ref)
    if v is None:
        return None
    return Baseline(mw=v, method=METER_BEFORE, event_start=first, reference_interval=ref)


def declared(forecast_mw: float) -> Baseline:
    """The participant's own forecast of its load at gate closure, as the baseline."""
    mw = float(forecast_mw)
    if not math.isfinite(mw):
        raise ValueError(f"a declared baseline is a finite number of MW ({forecast_mw})")
    return Baseline(mw=mw, method=DECLARED)
