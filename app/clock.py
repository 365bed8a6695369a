"""The one clock and the 5-minute grid.

Everything that asks "what time is it" (gate closure, which interval a run clears, which
intervals are past) reads a :class:`Clock`: the wall clock in service, a set clock in tests,
the replay clock of the demo. Times are timezone-aware UTC datetimes.
"""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta
from typing import Protocol

INTERVAL = timedelta(minutes=5)
DT_H = INTERVAL.total_seconds() / 3600.0


class Clock(Protocol):
    def now(self) -> datetime: ...

    def wall_seconds(self, delta: timedelta) -> float:
        """How long ``delta`` of this clock's time lasts in wall time (inf: it stands still
        until it is set)."""
        ...


class WallClock:
    def now(self) -> datetime:
        return datetime.now(UTC)

    def wall_seconds(self, delta: timedelta) -> float:
        return delta.total_seconds()


class ReplayClock:
    """Simulated time that runs ``speed`` times faster than the wall clock from ``start``
    (speed 60: five minutes in five seconds)."""

    def __init__(self, start: datetime, speed: float) -> None:
        if speed <= 0:
            raise ValueError("a replay clock's speed is positive (0 is a stepped clock)")
        self.start, self.speed = to_utc(start), float(speed)
        self._wall0 = time.monotonic()

    def now(self) -> datetime:
        return self.start + timedelta(seconds=(time.monotonic() - self._wall0) * self.speed)

    def restart(self) -> None:
        """Begin again at ``start`` from this moment (when the market starts, not when the
        clock was made)."""
        self._wall0 = time.monotonic()

    def wall_seconds(self, delta: timedelta) -> float:
        return delta.total_seconds() / self.speed


class SetClock:
    """A clock that stands still until it is set or advanced (tests, and the replay at
    speed 0, which the scheduler steps from gate to gate)."""

    def __init__(self, now: datetime) -> None:
        self._now = to_utc(now)
        self._lock = threading.Lock()

    def now(self) -> datetime:
        with self._lock:
            return self._now

    def set(self, now: datetime) -> None:
        with self._lock:
            self._now = to_utc(now)

    def advance(self, delta: timedelta) -> None:
        with self._lock:
            self._now += delta

    def wall_seconds(self, delta: timedelta) -> float:
        return float("inf")


def to_utc(t: datetime) -> datetime:
    if t.tzinfo is None:
        raise ValueError("a time needs a UTC offset")
    return t.astimezone(UTC)


def on_grid(t: datetime) -> bool:
    t = to_utc(t)
    return t.second == 0 and t.microsecond == 0 and t.minute % 5 == 0


def floor_grid(t: datetime) -> datetime:
    t = to_utc(t)
    return t.replace(minute=t.minute - t.minute % 5, second=0, microsecond=0)


def intervals(start: datetime, n: int) -> list[datetime]:
    return [start + k * INTERVAL for k in range(n)]


def iso(t: datetime) -> str:
    """ISO 8601 UTC with a Z."""
    return to_utc(t).isoformat().replace("+00:00", "Z")
