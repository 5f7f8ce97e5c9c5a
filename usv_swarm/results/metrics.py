"""The figures of metrics.json: invariants and tracking quality, accumulated over blocks of steps.

A block is B consecutive steps, each array with a leading step axis. Every figure is the one
the steps give taken one at a time (the same float operations on the same values, sums in
step order), so metrics.json does not depend on how a run's steps were grouped into blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller.neighbours import least_separation_m

#: Centre-tracking statistics are also given after this time, once the swarm has gathered.
SETTLED_AFTER_S = 20.0
#: Up to this many USVs the separations of a block come from every pair at once (a few array
#: operations for all its steps); beyond, from the controller's compiled grid search, step by step.
ALL_PAIRS_MAX_USVS = 64


def nearest_separation_m(positions: np.ndarray, guess_m: float | None = None) -> np.ndarray:
    """The least distance between two USVs at each step [m], from positions (B, n, 2) with n >= 2.

    Both ways compute a distance as sqrt(dx^2 + dy^2), summed in that order: bit for bit the same.
    `guess_m`, the grid's first search radius (the step before's separation, say), changes only the cost.
    """
    n = positions.shape[1]
    if n > ALL_PAIRS_MAX_USVS:
        if guess_m is None or not math.isfinite(guess_m) or guess_m <= 0.0:
            finite = positions[0][np.isfinite(positions[0]).all(axis=1)]
            guess_m = float(np.ptp(finite, axis=0).max()) / math.sqrt(n) if len(finite) > 1 else 1.0
        return least_separation_m(np.ascontiguousarray(positions, dtype=float), max(guess_m * 1.25, 1e-6))
    d = positions[:, :, None, :] - positions[:, None, :, :]
    square_m2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    square_m2[:, np.arange(n), np.arange(n)] = np.inf
    return np.sqrt(square_m2.min(axis=(1, 2)))


def _least(current: float, values: np.ndarray) -> float:
    # fmin skips NaN as Python's min(current, nan) did step by step.
    return float(np.fmin.reduce(values, initial=current)) if values.size else current


def _greatest(current: float, values: np.ndarray) -> float:
    return float(np.fmax.reduce(values, initial=current)) if values.size else current


@dataclass
class RunMetrics:
    """Invariants and tracking quality of the steps added so far."""

    usv_safe_radius_m: float
    steps: int = 0
    min_separation_m: float = math.inf
    separation_violations: int = 0
    min_obstacle_distance_m: float = math.inf
    min_obstacle_clearance_m: float = math.inf
    clearance_violations: int = 0
    saturated_u: int = 0
    saturated_r: int = 0
    usv_steps: int = 0
    _sq_err: float = 0.0
    _sq_err_settled: float = 0.0
    _n_settled: int = 0
    max_tracking_error_m: float = 0.0
    max_tracking_error_settled_m: float = 0.0
    final_e_h: list = field(default_factory=list)
    safety_interventions: int = 0
    safety_intervention_steps: int = 0
    safety_unavoidable: int = 0
    safety_unavoidable_steps: int = 0
    safety_unavoidable_first: dict | None = None
    safety_evasions: int = 0
    safety_evasion_steps: int = 0
    safety_evasions_late: int = 0
    extra: dict = field(default_factory=dict)
    #: The last step's separation: where the next block's grid search starts (cost only, not figures).
    _separation_guess_m: float = math.nan

    def add_block(self, t_s: np.ndarray, positions: np.ndarray, obstacle_positions: np.ndarray,
                  obstacle_safe_radius_m: np.ndarray, e_h: np.ndarray, target: np.ndarray,
                  saturated_u: np.ndarray, saturated_r: np.ndarray, safety: tuple, usv_ids, obstacle_ids):
        """B steps: t (B,), positions (B, n, 2), obstacles (B, m, 2) and radii (B, m), e_h (B, 3),
        target (B, 2), saturation flags (B, n); `safety` = (active, unavoidable_usv,
        unavoidable_obstacle, evading, evasion_late), bool (B, n) each, what the safety layer did."""
        n_steps, n = positions.shape[:2]
        if not n_steps:
            return
        self._add_safety(t_s, positions, obstacle_positions, obstacle_safe_radius_m, safety, usv_ids,
                         obstacle_ids)
        if n >= 2:
            separation = nearest_separation_m(positions, self._separation_guess_m)
            self._separation_guess_m = float(separation[-1])
            self.min_separation_m = _least(self.min_separation_m, separation)
            self.separation_violations += int(np.count_nonzero(separation < self.usv_safe_radius_m))
        if obstacle_positions.shape[1]:
            d = np.linalg.norm(positions[:, :, None, :] - obstacle_positions[:, None, :, :], axis=3)
            self.min_obstacle_distance_m = _least(self.min_obstacle_distance_m, d.min(axis=(1, 2)))
            clearance = (d - obstacle_safe_radius_m[:, None, :]).min(axis=(1, 2))
            self.min_obstacle_clearance_m = _least(self.min_obstacle_clearance_m, clearance)
            self.clearance_violations += int(np.count_nonzero(clearance < 0.0))
        centre_error = positions.mean(axis=1) - target
        err = np.hypot(centre_error[:, 0], centre_error[:, 1])
        settled = t_s >= SETTLED_AFTER_S
        for e, late in zip(err.tolist(), settled.tolist()):
            self._sq_err += e * e
            if late:
                self._sq_err_settled += e * e
        self.max_tracking_error_m = _greatest(self.max_tracking_error_m, err)
        self._n_settled += int(np.count_nonzero(settled))
        self.max_tracking_error_settled_m = _greatest(self.max_tracking_error_settled_m, err[settled])
        self.saturated_u += int(np.count_nonzero(saturated_u))
        self.saturated_r += int(np.count_nonzero(saturated_r))
        self.usv_steps += n_steps * n
        self.final_e_h = [float(v) for v in e_h[-1]]
        self.steps += n_steps

    def _add_safety(self, t_s, positions, obstacle_positions, obstacle_safe_radius_m, safety, usv_ids,
                    obstacle_ids):
        active, with_usv, with_obstacle, evading, late = (np.asarray(a, dtype=bool) for a in safety)
        self.safety_interventions += int(np.count_nonzero(active))
        self.safety_intervention_steps += int(np.count_nonzero(active.any(axis=1)))
        self.safety_evasions += int(np.count_nonzero(evading))
        self.safety_evasion_steps += int(np.count_nonzero(evading.any(axis=1)))
        self.safety_evasions_late += int(np.count_nonzero(late))
        unavoidable = with_usv | with_obstacle
        self.safety_unavoidable += int(np.count_nonzero(unavoidable))
        steps_unavoidable = unavoidable.any(axis=1)
        self.safety_unavoidable_steps += int(np.count_nonzero(steps_unavoidable))
        if self.safety_unavoidable_first is not None or not steps_unavoidable.any():
            return
        k = int(np.flatnonzero(steps_unavoidable)[0])
        self.safety_unavoidable_first = _first_unavoidable(
            float(t_s[k]), self.steps + k, positions[k], obstacle_positions[k], obstacle_safe_radius_m[k],
            unavoidable[k], with_usv[k], with_obstacle[k], usv_ids, obstacle_ids)

    def as_dict(self) -> dict:
        def finite(v):
            return None if not math.isfinite(v) else v

        return {
            "steps": self.steps,
            "min_separation_m": finite(self.min_separation_m),
            "separation_violations": self.separation_violations,
            "min_obstacle_distance_m": finite(self.min_obstacle_distance_m),
            "min_obstacle_clearance_m": finite(self.min_obstacle_clearance_m),
            "clearance_violations": self.clearance_violations,
            "tracking_error_rms_m": math.sqrt(self._sq_err / self.steps) if self.steps else None,
            "tracking_error_max_m": self.max_tracking_error_m,
            f"tracking_error_rms_after_{SETTLED_AFTER_S:g}s_m":
                math.sqrt(self._sq_err_settled / self._n_settled) if self._n_settled else None,
            f"tracking_error_max_after_{SETTLED_AFTER_S:g}s_m": self.max_tracking_error_settled_m,
            "final_e_h": self.final_e_h,
            "saturated_tau_u_fraction": self.saturated_u / self.usv_steps if self.usv_steps else 0.0,
            "saturated_tau_r_fraction": self.saturated_r / self.usv_steps if self.usv_steps else 0.0,
            "safety_interventions": self.safety_interventions,
            "safety_intervention_steps": self.safety_intervention_steps,
            "safety_unavoidable": self.safety_unavoidable,
            "safety_unavoidable_steps": self.safety_unavoidable_steps,
            "safety_unavoidable_first": self.safety_unavoidable_first,
            "safety_evasions": self.safety_evasions,
            "safety_evasion_steps": self.safety_evasion_steps,
            "safety_evasions_late": self.safety_evasions_late,
            **self.extra,
        }


def _first_unavoidable(t_s: float, step: int, positions, obstacle_positions, obstacle_safe_radius_m,
                       unavoidable, with_usv, with_obstacle, usv_ids, obstacle_ids) -> dict:
    """metrics.json's ``safety_unavoidable_first``: the first flagged USV of the step and what it met.

    The pair is read back from the flags: the nearest other flagged USV, or the obstacle with the
    least clearance (docs/safety.md, "What the results say").
    """
    ids = list(range(1, len(positions) + 1)) if usv_ids is None else [int(v) for v in usv_ids]
    i = int(np.flatnonzero(unavoidable)[0])
    first = {"t_s": t_s, "step": step, "usv": ids[i]}
    if with_usv[i] and np.count_nonzero(with_usv) > 1:
        others = np.flatnonzero(with_usv & (np.arange(len(positions)) != i))
        d = np.hypot(*(positions[others] - positions[i]).T)
        first.update(other_usv=ids[int(others[d.argmin()])], distance_m=float(d.min()),
                     reason="the barrier of this USV pair fails even with both at full reverse thrust")
    elif with_obstacle[i] and len(obstacle_positions):
        d = np.hypot(*(obstacle_positions - positions[i]).T)
        o = int((d - obstacle_safe_radius_m).argmin())
        oids = list(range(1, len(d) + 1)) if obstacle_ids is None else [int(v) for v in obstacle_ids]
        first.update(obstacle=oids[o], distance_m=float(d[o]),
                     reason="the barrier with this obstacle fails even at full reverse thrust: its closing "
                            "rate (the obstacle's motion, the USV's turn or sway) is beyond what braking absorbs")
    return first
