"""Steps taken one at a time or several at once, gathered into blocks and measured a block at a time.

`BlockRecorder` is what the results writer (`usv_swarm.results`) and `MetricsOnly` share: the blocks
of `usv_swarm.results.block` and the figures of `usv_swarm.results.metrics`.
"""

from __future__ import annotations

import time

import numpy as np

from usv_swarm.results.block import StepBlock
from usv_swarm.results.metrics import RunMetrics

__all__ = ["BlockRecorder", "MetricsOnly"]


class BlockRecorder:
    """Takes steps one at a time (`record`) or several at once (`record_steps`), hands on whole blocks."""

    def __init__(self, usv_safe_radius_m: float):
        self.metrics = RunMetrics(usv_safe_radius_m=usv_safe_radius_m)
        self._block: StepBlock | None = None
        self._usv_ids_seen = self._obstacle_ids_seen = None
        self._t = None

    def record(self, t: float, usv_ids, states: np.ndarray, tau: np.ndarray, psi_err: np.ndarray,
               obstacle_ids, obstacle_positions: np.ndarray, obstacle_safe_radius_m: np.ndarray,
               obstacle_avoid_radius_m: np.ndarray, e_h: np.ndarray, target: np.ndarray,
               saturated_u: np.ndarray, saturated_r: np.ndarray, *, safety=None, sigma=None):
        """Append one step: states (n, 6), tau (n, 2), psi_err (n,), obstacles (m, 2), e_h (3,).

        `safety` = (active, unavoidable_usv, unavoidable_obstacle, evading, evasion_late), bool (n,) each: what the
        safety layer did (the ``safety_*`` keys of metrics.json). `sigma`: the commanded sigma_d [m^2], X_h[2]
        (run.mcap draws the spread it asks for).
        """
        block = self._block_for(usv_ids, obstacle_ids)
        block.put(block.size, t, states, tau, psi_err, obstacle_positions, obstacle_safe_radius_m,
                  obstacle_avoid_radius_m, e_h, target, saturated_u, saturated_r, safety, sigma)
        block.size += 1
        self._t = t
        self._recorded()

    def record_steps(self, t_s: np.ndarray, usv_ids, states: np.ndarray, tau: np.ndarray, psi_err: np.ndarray,
                     obstacle_ids, obstacle_positions: np.ndarray, obstacle_safe_radius_m: np.ndarray,
                     obstacle_avoid_radius_m: np.ndarray, e_h: np.ndarray, target: np.ndarray,
                     saturated_u: np.ndarray, saturated_r: np.ndarray, *, safety=None, sigma=None):
        """Append B consecutive steps: `record`'s arrays with a leading step axis, t_s (B,)."""
        done = 0
        while done < len(t_s):
            block = self._block_for(usv_ids, obstacle_ids)
            take = min(len(t_s) - done, block.capacity - block.size)
            rows = slice(done, done + take)
            block.put(slice(block.size, block.size + take), t_s[rows], states[rows], tau[rows], psi_err[rows],
                      obstacle_positions[rows], obstacle_safe_radius_m[rows], obstacle_avoid_radius_m[rows],
                      e_h[rows], target[rows], saturated_u[rows], saturated_r[rows],
                      None if safety is None else [a[rows] for a in safety], None if sigma is None else sigma[rows])
            block.size += take
            done += take
            self._t = float(t_s[done - 1])
            self._recorded()

    @property
    def recorded_steps(self) -> int:
        """Steps measured so far and those in the block (not those queued for a background writer)."""
        return self.metrics.steps + (self._block.size if self._block is not None else 0)

    def _block_for(self, usv_ids, obstacle_ids) -> StepBlock:
        """The block to add to: the current one (never full: `_recorded` writes it) unless it holds
        other USVs or obstacles."""
        block = self._block
        # The same tuples as the last call's: a loop's ids, compared once (np.array_equal twice is 6 us a step).
        if block is not None and usv_ids is self._usv_ids_seen and obstacle_ids is self._obstacle_ids_seen:
            return block
        if block is None or not block.holds(usv_ids, obstacle_ids):
            self._write_block()
            self._block = block = StepBlock(usv_ids, obstacle_ids)
        # Tuples only: a list may change between two calls and still be the same object.
        immutable = isinstance(usv_ids, tuple) and isinstance(obstacle_ids, tuple)
        self._usv_ids_seen, self._obstacle_ids_seen = (usv_ids, obstacle_ids) if immutable else (None, None)
        return block

    def _write_block(self):
        """Hand on the steps held (measure them; `ResultsWriter` writes them too) and empty the block."""
        self._measure(self._block)

    def _measure(self, block: StepBlock | None):
        if block is not None and block.size:
            self.metrics.add_block(*block.metrics_arguments())
            block.size = 0

    def _recorded(self):
        if self._block.size == self._block.capacity:
            self._write_block()


class MetricsOnly(BlockRecorder):
    """The `ResultsWriter` interface without files: for studies that run many scenarios."""

    def __init__(self, usv_safe_radius_m: float):
        super().__init__(usv_safe_radius_m)
        self._started = time.perf_counter()

    def finish(self, **extra) -> dict:
        self._write_block()
        self.metrics.extra.update(extra)
        return {"complete": True, "wall_time_s": time.perf_counter() - self._started,
                **self.metrics.as_dict()}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None
