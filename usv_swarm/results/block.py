"""Steps gathered into blocks: what `usv_swarm.results` writes and measures a block at a time.

A block holds consecutive steps of one swarm and one obstacle set as arrays with a leading
step axis, and gives them as the columns of the three CSV files and as CSV text. The text is
the one a row-by-row ``repr`` of each value gives, so files compare bit for bit whatever the
block boundaries were (tests/test_results_blocks.py).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

TRAJECTORY_COLUMNS = ("t", "usv", "x", "y", "psi", "u", "v", "r", "tau_u", "tau_r", "psi_err")
OBSTACLE_COLUMNS = ("t", "obstacle", "x", "y", "radius_safe_m", "radius_avoid_m")
TASK_ERROR_COLUMNS = ("t", "e1", "e2", "e3", "target_x", "target_y")
CSV_COLUMNS = {"trajectory.csv": TRAJECTORY_COLUMNS, "obstacles.csv": OBSTACLE_COLUMNS,
               "task_errors.csv": TASK_ERROR_COLUMNS}
_ID_COLUMNS = ("usv", "obstacle")
#: Rows of trajectory.csv and obstacles.csv in a block: about 200 kB of text, so an abort
#: or a failed write loses no more than that (docs/reliability.md).
BLOCK_ROWS = 1024
#: Safety-layer flags per USV and step: active, unavoidable with a USV / an obstacle, evading, late.
SAFETY_FLAGS = 5
#: Arrow writes a float of magnitude below 1e10 as repr does (the shortest digits that read
#: back to the same double, positional), but for integers without ".0" (100.0 as 100); from
#: 1e10 on and below 1e-4 it chooses another notation (1e+10 for 1e10, 0.00001 for 1e-05).
_ARROW_BELOW = 1e10
_REPR_BELOW = 1e-4


def csv_text(columns: dict[str, np.ndarray]) -> str:
    """The CSV rows of equal-length `columns`, in their order; ids as integers, floats as repr writes them.

    Arrow formats and joins a whole block in C, three times faster than a repr per value: the
    CSV text is most of what the recorder does (docs/performance.md).
    """
    rows = len(next(iter(columns.values())))
    if not rows:
        return ""
    # One cast for all float columns: a call into Arrow costs as much as a few hundred values.
    floats = [name for name in columns if name not in _ID_COLUMNS]
    float_texts = repr_texts(np.concatenate([columns[name] for name in floats]))
    texts = {name: float_texts.slice(i * rows, rows) for i, name in enumerate(floats)}
    texts.update((name, pc.cast(pa.array(np.ascontiguousarray(columns[name])), pa.string()))
                 for name in columns if name in _ID_COLUMNS)
    return "\n".join(pc.binary_join_element_wise(*(texts[name] for name in columns), ",").to_pylist()) + "\n"


def repr_texts(values: np.ndarray) -> pa.StringArray:
    """Each float of `values` as ``repr`` writes it (NaN as "nan"), formatted in C."""
    texts = pc.cast(pa.array(values), pa.string())
    magnitude = np.abs(values)
    integer = (values == np.trunc(values)) & (magnitude < _ARROW_BELOW)
    if integer.any():
        texts = pc.if_else(pa.array(integer), pc.binary_join_element_wise(texts, ".0", ""), texts)
    # NaN fails every comparison and lands here too.
    by_repr = ~(magnitude < _ARROW_BELOW) | ((magnitude < _REPR_BELOW) & ~integer)
    if by_repr.any():
        texts = pc.replace_with_mask(texts, pa.array(by_repr), pa.array([repr(v) for v in values[by_repr].tolist()]))
    return texts


class StepBlock:
    """Up to `capacity` consecutive steps of the USVs `usv_ids` among the obstacles `obstacle_ids`."""

    def __init__(self, usv_ids, obstacle_ids):
        self.usv_ids = np.array(usv_ids, dtype=np.int64)
        self.obstacle_ids = np.array(obstacle_ids, dtype=np.int64)
        n, m = len(self.usv_ids), len(self.obstacle_ids)
        self.capacity = c = max(1, BLOCK_ROWS // max(1, n + m))
        self.size = 0
        self.t_s = np.empty(c)
        self.states = np.empty((c, n, 6))
        self.tau = np.empty((c, n, 2))
        self.psi_err = np.empty((c, n))
        self.obstacle_positions = np.empty((c, m, 2))
        self.obstacle_safe_radius_m = np.empty((c, m))
        self.obstacle_avoid_radius_m = np.empty((c, m))
        self.e_h = np.empty((c, 3))
        self.target = np.empty((c, 2))
        #: The commanded sigma_d [m^2] (X_h[2]), NaN where the caller did not give it: for run.mcap only.
        self.sigma = np.empty(c)
        self.saturated = np.empty((2, c, n), dtype=bool)
        self.safety = np.empty((SAFETY_FLAGS, c, n), dtype=bool)

    def holds(self, usv_ids, obstacle_ids) -> bool:
        """Whether steps of these USVs and obstacles belong in this block."""
        return np.array_equal(self.usv_ids, usv_ids) and np.array_equal(self.obstacle_ids, obstacle_ids)

    def put(self, at, t_s, states, tau, psi_err, obstacle_positions, obstacle_safe_radius_m,
            obstacle_avoid_radius_m, e_h, target, saturated_u, saturated_r, safety, sigma=None):
        """Store at index `at` (one step) or slice `at` (as many steps as the arrays' first axis)."""
        self.t_s[at] = t_s
        self.states[at] = states
        self.tau[at] = tau
        self.psi_err[at] = psi_err
        self.obstacle_positions[at] = obstacle_positions
        self.obstacle_safe_radius_m[at] = obstacle_safe_radius_m
        self.obstacle_avoid_radius_m[at] = obstacle_avoid_radius_m
        self.e_h[at] = e_h
        self.target[at] = target
        self.sigma[at] = np.nan if sigma is None else sigma
        self.saturated[0, at] = saturated_u
        self.saturated[1, at] = saturated_r
        if safety is None:
            self.safety[:, at] = False
        else:
            for j in range(SAFETY_FLAGS):
                self.safety[j, at] = safety[j]

    def metrics_arguments(self) -> tuple:
        """The arguments of `RunMetrics.add_block` for the steps held."""
        k = self.size
        return (self.t_s[:k], self.states[:k, :, :2], self.obstacle_positions[:k], self.obstacle_safe_radius_m[:k],
                self.e_h[:k], self.target[:k], self.saturated[0, :k], self.saturated[1, :k], self.safety[:, :k],
                self.usv_ids, self.obstacle_ids)

    def tables(self) -> dict[str, dict[str, np.ndarray]]:
        """The steps held as the columns of each CSV file, rows in file order."""
        k = self.size
        n, m = len(self.usv_ids), len(self.obstacle_ids)
        t_s = self.t_s[:k]
        trajectory = {"t": np.repeat(t_s, n), "usv": np.tile(self.usv_ids, k)}
        trajectory.update((c, self.states[:k, :, j].ravel()) for j, c in enumerate(TRAJECTORY_COLUMNS[2:8]))
        trajectory.update(tau_u=self.tau[:k, :, 0].ravel(), tau_r=self.tau[:k, :, 1].ravel(),
                          psi_err=self.psi_err[:k].ravel())
        obstacles = {"t": np.repeat(t_s, m), "obstacle": np.tile(self.obstacle_ids, k),
                     "x": self.obstacle_positions[:k, :, 0].ravel(), "y": self.obstacle_positions[:k, :, 1].ravel(),
                     "radius_safe_m": self.obstacle_safe_radius_m[:k].ravel(),
                     "radius_avoid_m": self.obstacle_avoid_radius_m[:k].ravel()}
        errors = {"t": t_s, "e1": self.e_h[:k, 0], "e2": self.e_h[:k, 1], "e3": self.e_h[:k, 2],
                  "target_x": self.target[:k, 0], "target_y": self.target[:k, 1]}
        return {"trajectory.csv": trajectory, "obstacles.csv": obstacles, "task_errors.csv": errors}
