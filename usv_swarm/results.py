"""The results folder of a run, written as the run goes.

One recorder serves the in-process run and the recorder node, so both write the
same files. Rows are streamed to disk (memory stays flat over a run's length) and
flushed about once a second; `metrics.json` is written first with
``"complete": false, "incomplete_reason": "running"`` and rewritten after every
flush, with ``file_bytes``, the size of each CSV file it describes. So a run that
dies leaves a consistent result: its CSV files cut to ``file_bytes`` hold exactly
the ``steps`` of metrics.json (`close_abandoned` does the cut and names the reason).

A write that fails (a full disk, a quota, an I/O error) ends the run with
`ResultsWriteError`: the CSV files are cut back to the last flush and metrics.json
says so in ``incomplete_reason``. A reserve file (``.reserve``, `RESERVE_BYTES`),
written first and deleted before the last metrics.json is written, leaves room
for that on a full disk. metrics.json is strict JSON (RFC 8259): a figure that is
not finite is ``null``, and its key is listed in ``non_finite``.

Files (SI units, NED, rad):

- ``trajectory.csv``: ``t, usv, x, y, psi, u, v, r, tau_u, tau_r, psi_err``, one row
  per recorded step per USV; tau is the control computed from that state and held
  over the following step;
- ``obstacles.csv``: ``t, obstacle, x, y, radius_safe_m, radius_avoid_m``;
- ``task_errors.csv``: ``t, e1, e2, e3`` (Eq. 6) plus the target ``target_x, target_y``;
- ``metrics.json``, ``scenario.toml``; ``plots/`` is drawn from these files.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial import cKDTree

#: Room kept free in the results folder during a run, so that a full disk still leaves
#: space for the final metrics.json (which, with the nodes' statistics, stays below 16 KiB).
RESERVE_BYTES = 64 * 1024
_RESERVE = ".reserve"
CSV_FILES = ("trajectory.csv", "obstacles.csv", "task_errors.csv")


class ResultsWriteError(RuntimeError):
    """The results folder cannot be written; the message names the folder, the file and the OS error."""

TRAJECTORY_COLUMNS = ("t", "usv", "x", "y", "psi", "u", "v", "r", "tau_u", "tau_r", "psi_err")
OBSTACLE_COLUMNS = ("t", "obstacle", "x", "y", "radius_safe_m", "radius_avoid_m")
TASK_ERROR_COLUMNS = ("t", "e1", "e2", "e3", "target_x", "target_y")
#: Centre-tracking statistics are also given after this time, once the swarm has gathered.
SETTLED_AFTER_S = 20.0
_FLUSH_PERIOD_S = 1.0
#: Also flushed after this many bytes, well below the files' buffers: so the buffers never
#: write to disk on their own, and every byte on disk belongs to a flush metrics.json counts.
_FLUSH_BYTES = 256 * 1024
_BUFFER_BYTES = 1 << 20


def _fmt(values) -> str:
    # repr gives the shortest text that reads back to the same double: files compare bit for bit.
    return ",".join(repr(float(v)) for v in values)


@dataclass
class RunMetrics:
    """Invariants and tracking quality, accumulated step by step."""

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

    def add(self, t: float, positions: np.ndarray, obstacle_positions: np.ndarray,
            obstacle_safe_radius_m: np.ndarray, e_h: np.ndarray, target: np.ndarray,
            saturated_u: np.ndarray, saturated_r: np.ndarray, *, safety=None, usv_ids=None,
            obstacle_ids=None):
        """One step; `safety` = (active, unavoidable_usv, unavoidable_obstacle, evading, evasion_late), bool (n,)."""
        if safety is not None:
            self._add_safety(t, positions, obstacle_positions, obstacle_safe_radius_m, safety, usv_ids,
                             obstacle_ids)
        self.steps += 1
        n = len(positions)
        if n >= 2:
            nearest, _ = cKDTree(positions).query(positions, k=2)
            sep = float(nearest[:, 1].min())
            self.min_separation_m = min(self.min_separation_m, sep)
            self.separation_violations += sep < self.usv_safe_radius_m
        if len(obstacle_positions):
            d = np.linalg.norm(positions[:, None, :] - obstacle_positions[None, :, :], axis=2)
            self.min_obstacle_distance_m = min(self.min_obstacle_distance_m, float(d.min()))
            clearance = float((d - obstacle_safe_radius_m[None, :]).min())
            self.min_obstacle_clearance_m = min(self.min_obstacle_clearance_m, clearance)
            self.clearance_violations += clearance < 0.0
        err = float(np.hypot(*(positions.mean(axis=0) - target)))
        self._sq_err += err * err
        self.max_tracking_error_m = max(self.max_tracking_error_m, err)
        if t >= SETTLED_AFTER_S:
            self._sq_err_settled += err * err
            self._n_settled += 1
            self.max_tracking_error_settled_m = max(self.max_tracking_error_settled_m, err)
        self.saturated_u += int(np.count_nonzero(saturated_u))
        self.saturated_r += int(np.count_nonzero(saturated_r))
        self.usv_steps += n
        self.final_e_h = [float(v) for v in e_h]

    def _add_safety(self, t, positions, obstacle_positions, obstacle_safe_radius_m, safety, usv_ids,
                    obstacle_ids):
        active, with_usv, with_obstacle, evading, late = (np.asarray(a, dtype=bool) for a in safety)
        self.safety_interventions += int(np.count_nonzero(active))
        self.safety_intervention_steps += bool(active.any())
        self.safety_evasions += int(np.count_nonzero(evading))
        self.safety_evasion_steps += bool(evading.any())
        self.safety_evasions_late += int(np.count_nonzero(late))
        unavoidable = with_usv | with_obstacle
        self.safety_unavoidable += int(np.count_nonzero(unavoidable))
        self.safety_unavoidable_steps += bool(unavoidable.any())
        if self.safety_unavoidable_first is not None or not unavoidable.any():
            return
        # The pair is read back from the flags: the nearest other flagged USV, or the obstacle
        # with the least clearance (docs/safety.md, "What the results say").
        ids = list(range(1, len(positions) + 1)) if usv_ids is None else [int(v) for v in usv_ids]
        i = int(np.flatnonzero(unavoidable)[0])
        first = {"t_s": t, "step": self.steps, "usv": ids[i]}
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
        self.safety_unavoidable_first = first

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


def _finite_or_none(value, path: str, found: list[str]):
    if isinstance(value, float) and not math.isfinite(value):
        found.append(path)
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v, f"{path}.{k}" if path else str(k), found) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v, f"{path}[{i}]", found) for i, v in enumerate(value)]
    return value


def metrics_json(doc: dict) -> str:
    """`doc` as strict JSON: non-finite figures become null, their key paths listed in ``non_finite``."""
    found: list[str] = []
    clean = _finite_or_none(doc, "", found)
    if found:
        clean["non_finite"] = found
    return json.dumps(clean, indent=2, allow_nan=False) + "\n"


def write_metrics(out_dir: Path, doc: dict):
    """Replace ``out_dir/metrics.json`` atomically (a reader never sees half a file)."""
    tmp = out_dir / "metrics.json.tmp"
    try:
        tmp.write_text(metrics_json(doc), encoding="utf-8")
        os.replace(tmp, out_dir / "metrics.json")
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def close_abandoned(out_dir: Path, reason: str) -> dict | None:
    """Close the results of a writer that died while running (metrics.json still says "running").

    Cuts the CSV files back to the ``file_bytes`` metrics.json gives, so they hold
    exactly its ``steps``, and records `reason`. Returns the metrics document (None
    without metrics.json); a folder that was closed properly is left as it is.
    """
    path = out_dir / "metrics.json"
    if not path.is_file():
        return None
    doc = json.loads(path.read_text(encoding="utf-8"))
    if doc.get("incomplete_reason") != "running":
        return doc
    for name, size in doc.get("file_bytes", {}).items():
        if name in CSV_FILES and (out_dir / name).is_file():
            os.truncate(out_dir / name, size)
    doc["incomplete_reason"] = reason
    (out_dir / _RESERVE).unlink(missing_ok=True)
    write_metrics(out_dir, doc)
    return doc


class MetricsOnly:
    """The `ResultsWriter` interface without files: for studies that run many scenarios."""

    def __init__(self, usv_safe_radius_m: float):
        self.metrics = RunMetrics(usv_safe_radius_m=usv_safe_radius_m)
        self._started = time.perf_counter()

    def record(self, t, usv_ids, states, tau, psi_err, obstacle_ids, obstacle_positions,
               obstacle_safe_radius_m, obstacle_avoid_radius_m, e_h, target, saturated_u, saturated_r, *,
               safety=None):
        self.metrics.add(t, states[:, :2], obstacle_positions, obstacle_safe_radius_m, e_h, target,
                         saturated_u, saturated_r, safety=safety, usv_ids=usv_ids, obstacle_ids=obstacle_ids)

    def finish(self, **extra) -> dict:
        self.metrics.extra.update(extra)
        return {"complete": True, "wall_time_s": time.perf_counter() - self._started,
                **self.metrics.as_dict()}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


class ResultsWriter:
    """Streams one run's results into `out_dir`; use as a context manager.

    Call `record` once per step, in step order, then `finish`. Leaving the
    context without `finish` (an exception, a lost node) closes the files and
    marks the run incomplete with the reason. Any call that cannot write raises
    `ResultsWriteError` after cutting the files back to the last flush (see the
    module's docstring); a writer that could not even start leaves nothing.
    """

    def __init__(self, out_dir: str | Path, scenario_document: dict, usv_safe_radius_m: float):
        self.out_dir = Path(out_dir)
        self.metrics = RunMetrics(usv_safe_radius_m=usv_safe_radius_m)
        self._started = time.perf_counter()
        self._last_flush = self._started
        self._finished = False
        self._files = {}
        self._t = None
        self._pending = 0
        created = []
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            for name in (_RESERVE, "scenario.toml", *CSV_FILES):
                created.append(self.out_dir / name)
            with open(self.out_dir / _RESERVE, "wb") as f:
                f.write(bytes(RESERVE_BYTES))
            (self.out_dir / "scenario.toml").write_text(tomli_w.dumps(scenario_document), encoding="utf-8")
            for name, cols in zip(CSV_FILES, (TRAJECTORY_COLUMNS, OBSTACLE_COLUMNS, TASK_ERROR_COLUMNS)):
                f = open(self.out_dir / name, "w", encoding="utf-8", buffering=_BUFFER_BYTES)
                self._files[name] = f
                f.write(",".join(cols) + "\n")
            for f in self._files.values():
                f.flush()
            self._committed = self._snapshot()
            created.append(self.out_dir / "metrics.json")
            write_metrics(self.out_dir, self._document(False, "running"))
        except OSError as exc:
            self._close_files()
            for path in created:
                path.unlink(missing_ok=True)
            raise ResultsWriteError(f"cannot write the results folder {self.out_dir}: {exc} "
                                    "(nothing written)") from None

    def record(self, t: float, usv_ids, states: np.ndarray, tau: np.ndarray, psi_err: np.ndarray,
               obstacle_ids, obstacle_positions: np.ndarray, obstacle_safe_radius_m: np.ndarray,
               obstacle_avoid_radius_m: np.ndarray, e_h: np.ndarray, target: np.ndarray,
               saturated_u: np.ndarray, saturated_r: np.ndarray, *, safety=None):
        """Append one step: states (n, 6), tau (n, 2), psi_err (n,), obstacles (m, 2), e_h (3,).

        `safety` = (active, unavoidable_usv, unavoidable_obstacle, evading, evasion_late), bool (n,) each: what the
        safety layer did (the ``safety_*`` keys of metrics.json).
        """
        self._t = t
        traj = "".join(f"{t!r},{int(uid)},{_fmt(states[i])},{_fmt(tau[i])},{float(psi_err[i])!r}\n"
                       for i, uid in enumerate(usv_ids))
        obs = "".join(f"{t!r},{int(oid)},{_fmt(obstacle_positions[j])},"
                      f"{float(obstacle_safe_radius_m[j])!r},{float(obstacle_avoid_radius_m[j])!r}\n"
                      for j, oid in enumerate(obstacle_ids))
        errors = f"{t!r},{_fmt(e_h)},{_fmt(target)}\n"
        try:
            self._files["trajectory.csv"].write(traj)
            self._files["obstacles.csv"].write(obs)
            self._files["task_errors.csv"].write(errors)
        except OSError as exc:
            self._write_failed(exc)
        self._pending += len(traj) + len(obs) + len(errors)
        self.metrics.add(t, states[:, :2], obstacle_positions, obstacle_safe_radius_m, e_h, target,
                         saturated_u, saturated_r, safety=safety, usv_ids=usv_ids, obstacle_ids=obstacle_ids)
        now = time.perf_counter()
        if now - self._last_flush > _FLUSH_PERIOD_S or self._pending > _FLUSH_BYTES:
            self.flush()
            self._last_flush = now

    def flush(self):
        """Write out every row recorded so far and a metrics.json describing exactly them."""
        self._commit()
        try:
            write_metrics(self.out_dir, self._document(False, "running"))
        except OSError as exc:
            self._write_failed(exc)

    def finish(self, **extra) -> dict:
        """Close the files, write the final metrics with `extra` entries as complete, return them."""
        self.metrics.extra.update(extra)
        return self._close(complete=True, reason=None)

    def abort(self, reason: str):
        """Close the files and mark the run incomplete, keeping everything recorded so far."""
        self._close(complete=False, reason=reason)

    # -- internals --------------------------------------------------------------------

    def _commit(self):
        """Flush the CSV files; keep their sizes and the metrics, which now describe each other."""
        try:
            for f in self._files.values():
                f.flush()
        except OSError as exc:
            self._write_failed(exc)
        self._committed = self._snapshot()
        self._pending = 0

    def _snapshot(self) -> dict:
        """The flushed files' sizes and the metrics of the steps in them."""
        return {"file_bytes": {name: f.tell() for name, f in self._files.items()}, "metrics": self.metrics.as_dict()}

    def _document(self, complete: bool, reason: str | None) -> dict:
        return {"complete": complete, **({"incomplete_reason": reason} if not complete else {}),
                "wall_time_s": time.perf_counter() - self._started, **self._committed["metrics"],
                "file_bytes": self._committed["file_bytes"]}

    def _close_files(self):
        for f in self._files.values():
            try:
                f.close()
            except OSError:
                pass  # its rows past the last flush are cut off anyway
        self._files = {}

    def _close(self, complete: bool, reason: str | None) -> dict | None:
        if self._finished:
            return None
        self._commit()
        self._close_files()
        self._finished = True
        doc = self._document(complete, reason)
        try:
            (self.out_dir / _RESERVE).unlink(missing_ok=True)
            write_metrics(self.out_dir, doc)
        except OSError as exc:
            self._write_failed(exc)
        return doc

    def _write_failed(self, exc: OSError):
        """Cut the files back to the last flush, say why in metrics.json, raise `ResultsWriteError`."""
        self._finished = True
        self._close_files()
        (self.out_dir / _RESERVE).unlink(missing_ok=True)
        when = "at the start" if self._t is None else f"at t = {self._t:.6g} s"
        file = f" ({exc.filename})" if exc.filename else ""
        steps = self._committed["metrics"]["steps"]
        reason = (f"writing the results failed {when}: {exc.strerror or exc}{file}; the files hold the "
                  f"{steps} steps written before, up to the sizes in file_bytes")
        try:
            for name, size in self._committed["file_bytes"].items():
                os.truncate(self.out_dir / name, size)
            write_metrics(self.out_dir, self._document(False, reason))
        except OSError as again:
            # metrics.json of the last flush stays: it describes the files as cut, or says
            # "running" with their sizes if the cut itself failed.
            reason += f"; marking the results incomplete failed too: {again}"
        raise ResultsWriteError(f"{self.out_dir}: {reason}") from None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if not self._finished:
            self.abort(f"{exc_type.__name__}: {exc}" if exc_type else "closed before the run finished")
