"""Timing of the nodes: streaming duration statistics and the realtime tick clock."""

from __future__ import annotations

import math
import os
import time

import numpy as np

#: Realtime: how far ahead of its own clock a node accepts a message [s]; covers the clock
#: offsets of hosts kept in step by NTP. Later steps are dropped and counted.
REALTIME_AHEAD_S = 0.5
#: Realtime: the nodes whose ticks a step waits for, run under SCHED_FIFO (`use_fifo_scheduling`).
#: The recorder stays at nice 10: nothing waits for it.
REALTIME_PATH_ROLES = ("plant", "controller", "operator")
#: How this process is scheduled, for its node's stats (metrics.json: nodes.*.scheduling).
scheduling = "normal"


def use_fifo_scheduling(priority: int) -> str | None:
    """Run this process under SCHED_FIFO at `priority` (0: leave it); None, or why the OS refused.

    A 200-USV realtime run on 2 loaded cores (2026-12-23): p99 step jitter by the plants' stamps
    2.1-2.7 ms under the normal scheduler, 0.5-0.6 ms under SCHED_FIFO 10, and the controller's tick
    lateness p99 1.5-2.8 ms against 0.1 ms. Linux keeps 5 % of each second for other tasks
    (sched_rt_runtime_us), so a node stuck in a loop cannot lock a core.
    """
    global scheduling
    if priority == 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # EPERM without CAP_SYS_NICE; no SCHED_FIFO off Linux
        scheduling = f"normal (SCHED_FIFO {priority} refused: {exc})"
        return (f"realtime priority: the OS refused SCHED_FIFO {priority} ({exc}); this node runs under the "
                "normal scheduler and its ticks may be late on a busy host (grant CAP_SYS_NICE or an rtprio "
                "limit, or pass --realtime-priority 0 to say so)")
    scheduling = f"SCHED_FIFO {priority}"
    return None


class Stats:
    """Streaming statistics of a duration in microseconds: mean, std, percentiles from 1 us bins, max."""

    _BINS = 100_000

    def __init__(self):
        self.n = 0
        self._sum = 0.0
        self._sq = 0.0
        self.max = 0.0
        self._hist = np.zeros(self._BINS + 1, dtype=np.int64)

    def add(self, value_us: float):
        self.n += 1
        self._sum += value_us
        self._sq += value_us * value_us
        self.max = max(self.max, value_us)
        self._hist[min(max(int(value_us), 0), self._BINS)] += 1

    def percentile(self, q: float) -> float:
        rank = math.ceil(q / 100.0 * self.n)
        return float(np.searchsorted(np.cumsum(self._hist), rank))

    def as_dict(self) -> dict:
        if not self.n:
            return {"n": 0}
        mean = self._sum / self.n
        return {"n": self.n, "mean_us": round(mean, 1),
                "std_us": round(math.sqrt(max(self._sq / self.n - mean * mean, 0.0)), 1),
                "p50_us": self.percentile(50), "p99_us": self.percentile(99),
                "max_us": round(self.max, 1)}


class Clock:
    """Ticks at t0 + (k + phase) dt on the monotonic clock, started from a wall-clock instant.

    The wall-clock start lets nodes on several hosts (with synchronised clocks) tick
    together; a tick found late by more than one period is skipped, not caught up.
    """

    def __init__(self, t0_wall_ns: int, dt_s: float, phase: float = 0.0):
        self.t0 = time.monotonic() + (t0_wall_ns - time.time_ns()) * 1e-9
        self.dt = dt_s
        self.phase = phase
        self.lateness = Stats()
        self.skipped = 0

    def deadline(self, k: int) -> float:
        return self.t0 + (k + self.phase) * self.dt

    def latest_acceptable_step(self) -> int:
        """The last step a message may carry now: this tick, plus `REALTIME_AHEAD_S` and one step."""
        return int((time.monotonic() - self.t0) / self.dt) + 1 + math.ceil(REALTIME_AHEAD_S / self.dt)

    def late_ticks(self, k: int) -> int:
        """Ticks after k whose deadline has passed too; the caller skips them."""
        behind = (time.monotonic() - self.deadline(k)) / self.dt
        return max(0, int(behind))
