"""Time for periodic sends, injected so that tests (and simulated time) can drive it."""

from __future__ import annotations

import math
import time
from typing import Protocol


class Clock(Protocol):
    def now_s(self) -> float:
        """Seconds on a clock that never goes back; only differences matter."""


class MonotonicClock:
    """The process's monotonic clock."""

    def now_s(self) -> float:
        return time.monotonic()


def wall_clock_us() -> int:
    """Microseconds since the Unix epoch, the timestamp a live .tlog records."""
    return time.time_ns() // 1000


class PeriodicTimer:
    """Ticks at start_s + k period_s, k = 0, 1, ...; a late poll skips the missed ticks rather than bursting.

    Times are computed from the tick count, never accumulated, so they do not drift.
    """

    def __init__(self, period_s: float, start_s: float):
        if not period_s > 0:
            raise ValueError(f"period must be > 0 s, got {period_s}")
        self.period_s = period_s
        self.start_s = start_s
        self._tick = 0

    @property
    def next_due_s(self) -> float:
        return self.start_s + self._tick * self.period_s

    def poll(self, now_s: float) -> bool:
        """True once per tick whose time has come; then the next tick is the first after `now_s`."""
        if now_s < self.next_due_s:
            return False
        tick = max(self._tick + 1, math.floor((now_s - self.start_s) / self.period_s) + 1)
        # The division can round down across a tick boundary (0.3 / 0.1 = 2.999...).
        while self.start_s + tick * self.period_s <= now_s:
            tick += 1
        self._tick = tick
        return True
