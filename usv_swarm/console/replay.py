"""A finished results folder as the console replays it: one JSON document, frames on a common time axis.

The page gets every frame at once and moves through them with its time slider, so the
server does nothing while a person scrubs. Runs longer than `MAX_FRAMES` steps are thinned
to every k-th step (k the smallest that fits); a frame is always a step of the files, its
values exactly theirs, never interpolated.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from usv_swarm.results.plots import ResultsFolderError, read_results_table

#: Frames sent to the page at most: about 20 MB of JSON for 6 USVs and a few obstacles.
MAX_FRAMES = 20_000


def load_replay(results_dir: Path) -> dict:
    """The document the page replays: time axis, per-USV and per-obstacle tracks, the target.

    `ResultsFolderError` when the folder lacks trajectory.csv (or its Parquet twin) or it has no row.
    """
    if not results_dir.is_dir():
        raise ResultsFolderError(f"{results_dir}: not a folder")
    try:
        trajectory = read_results_table(results_dir, "trajectory.csv")
    except FileNotFoundError:
        raise ResultsFolderError(f"{results_dir}: no trajectory.csv (not a folder written by usv-swarm run)") from None
    if trajectory is None:
        raise ResultsFolderError(f"{results_dir}: trajectory.csv has no rows (or is missing)")
    t_all = np.asarray(trajectory["t"], dtype=float)
    times = np.unique(t_all)
    stride = max(1, math.ceil(len(times) / MAX_FRAMES))
    frames = times[::stride]
    if frames[-1] != times[-1]:
        frames = np.append(frames, times[-1])  # the run's last state is always shown
    doc = {"kind": "replay", "folder": str(results_dir), "t": frames.tolist(), "stride": stride,
           "usv": _tracks(trajectory, "usv", frames, ("x", "y", "psi")), "obstacles": [], "target": None}
    obstacles = _optional(results_dir, "obstacles.csv")
    if obstacles is not None:
        doc["obstacles"] = _tracks(obstacles, "obstacle", frames, ("x", "y", "radius_safe_m", "radius_avoid_m"))
    errors = _optional(results_dir, "task_errors.csv")
    if errors is not None:
        index = _frame_index(np.asarray(errors["t"], dtype=float), frames)
        doc["target"] = {name: _values(np.asarray(errors[col], dtype=float), index)
                         for name, col in (("x", "target_x"), ("y", "target_y"))}
    return doc


def _optional(results_dir: Path, name: str):
    """A table the replay draws without: None when it is missing or empty."""
    try:
        return read_results_table(results_dir, name)
    except FileNotFoundError:
        return None


def _frame_index(t: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Row of `t` at each frame time, -1 where the table has no row at that time (a run cut short)."""
    order = np.argsort(t, kind="stable")
    pos = np.clip(np.searchsorted(t[order], frames), 0, len(t) - 1)
    found = t[order][pos] == frames
    return np.where(found, order[pos], -1)


def _values(column: np.ndarray, index: np.ndarray) -> list:
    """The column at `index`, None where there is no row or the value is not finite (strict JSON)."""
    out = column[np.maximum(index, 0)]
    return [float(v) if i >= 0 and math.isfinite(v) else None for v, i in zip(out.tolist(), index.tolist())]


def _tracks(table, id_column: str, frames: np.ndarray, columns: tuple[str, ...]) -> list[dict]:
    ids = np.asarray(table[id_column]).astype(np.int64)
    t = np.asarray(table["t"], dtype=float)
    tracks = []
    for ident in dict.fromkeys(ids.tolist()):  # in the files' order
        rows = np.flatnonzero(ids == ident)
        index = _frame_index(t[rows], frames)
        track = {"id": ident}
        for name in columns:
            track[name] = _values(np.asarray(table[name], dtype=float)[rows], index)
        tracks.append(track)
    return tracks
