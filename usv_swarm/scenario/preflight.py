"""Checks of `usv-swarm run` before anything starts, and the results folder it writes into.

Each check raises `RunRefused` with one message naming the option or the scenario
field and its value; the command line turns it into exit code 2 (bad input).

- The results folder: a folder holding files (an earlier run) is refused unless
  ``--overwrite``; then the new run is written beside it, in a hidden staging folder
  ``.<name>.new-<pid>``, and replaces it whole once it has recorded a step. A run that
  fails to start leaves the earlier results as they were. A folder that cannot be
  created or written is refused before any node starts.
- The run's length: more than `MAX_STEPS` steps, or results estimated at more than
  `MAX_RESULT_BYTES`, need ``--long-run``; the message gives the estimate.
- ``--plant-nodes``: between 1 and the number of USVs that plant nodes serve.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the command line's --help reads this module's limits: no controller import for them
    from usv_swarm.scenario import Scenario

#: Runs longer than this need --long-run: 10^6 steps is 2.8 h of simulated time at the
#: paper's 0.01 s step, 125 times its longest simulation.
MAX_STEPS = 1_000_000
#: Results estimated above this need --long-run too.
MAX_RESULT_BYTES = 10**9
#: Typical row sizes of the CSV files [bytes], measured on paper simulation 1.
ROW_BYTES = {"trajectory.csv": 200, "obstacles.csv": 100, "task_errors.csv": 110}
#: Steps per second of wall time, paper simulation 1 (6 USVs) on the machine of docs/performance.md.
STEPS_PER_S = {"inprocess": 3300.0, "lockstep": 1900.0}


class RunRefused(ValueError):
    """`usv-swarm run` will not start this run; the message says why and what to change."""


@dataclass(frozen=True)
class RunEstimate:
    steps: int
    result_bytes: int
    wall_s: float

    def text(self) -> str:
        return (f"{self.steps:,} steps, about {_size(self.result_bytes)} of results and "
                f"{_duration(self.wall_s)} of wall time")


def _size(n: float) -> str:
    units = ("B", "kB", "MB", "GB", "TB")
    i = 0
    while n >= 1000 and i < len(units) - 1:
        n /= 1000
        i += 1
    return f"{n:.3g} {units[i]}"


def _duration(s: float) -> str:
    for unit, length in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if s >= length:
            return f"{s / length:.3g} {unit}"
    return f"{s:.3g} s"


def estimate_run(scenario: Scenario, mode: str) -> RunEstimate:
    """Steps, bytes of results and wall time of `scenario` in `mode` (realtime: its duration)."""
    rows = scenario.run.n_steps + 1
    result_bytes = rows * (len(scenario.usvs) * ROW_BYTES["trajectory.csv"]
                           + len(scenario.obstacles) * ROW_BYTES["obstacles.csv"] + ROW_BYTES["task_errors.csv"])
    wall_s = scenario.run.duration_s if mode == "realtime" else rows / STEPS_PER_S[mode]
    return RunEstimate(scenario.run.n_steps, result_bytes, wall_s)


def check_run_length(scenario: Scenario, mode: str, long_run: bool) -> RunEstimate:
    """The estimate; `RunRefused` if the run is absurdly long and `long_run` does not confirm it."""
    estimate = estimate_run(scenario, mode)
    if not long_run and (estimate.steps > MAX_STEPS or estimate.result_bytes > MAX_RESULT_BYTES):
        raise RunRefused(
            f"{scenario.source}: run.step_s = {scenario.run.step_s!r} s over run.duration_s = "
            f"{scenario.run.duration_s!r} s is {estimate.text()} ({mode}); runs of more than {MAX_STEPS:,} "
            f"steps or {_size(MAX_RESULT_BYTES)} of results need --long-run")
    return estimate


def check_plant_nodes(scenario: Scenario, plant_nodes: int):
    n = len(scenario.fmu_usv_ids)
    if n and not 1 <= plant_nodes <= n:
        raise RunRefused(f"--plant-nodes {plant_nodes}: must be between 1 and {n}, the number of USVs "
                         f"plant nodes serve in {scenario.source}")


class OutputFolder:
    """The results folder of one run: `path` is where the run writes; call `close` at the end.

    Without `overwrite` the target must not hold any file. With it, a target that holds
    files is replaced by the new run's folder at `close`, if that run recorded a step
    (its metrics.json counts at least one); else the new folder is deleted.
    """

    def __init__(self, target: str | Path, overwrite: bool):
        self.target = Path(target)
        if self.target.exists() and not self.target.is_dir():
            raise RunRefused(f"--out {self.target}: exists and is not a folder")
        earlier = sorted(p.name for p in self.target.iterdir()) if self.target.is_dir() else []
        if earlier and not overwrite:
            shown = ", ".join(earlier[:5]) + (", ..." if len(earlier) > 5 else "")
            raise RunRefused(f"--out {self.target}: holds an earlier run's files ({shown}); give --overwrite "
                             "to replace it whole, or another --out")
        self.path = (self.target.parent / f".{self.target.name}.new-{os.getpid()}") if earlier else self.target
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            probe = self.path / ".write-test"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise RunRefused(f"--out {self.target}: cannot write the results folder there: "
                             f"{exc.strerror or exc} ({exc.filename or self.path})") from None

    def close(self):
        """Put the new run in place of the earlier one, or drop it if it recorded nothing."""
        if self.path == self.target:
            return
        if not _recorded_a_step(self.path):
            shutil.rmtree(self.path, ignore_errors=True)
            return
        old = self.target.parent / f".{self.target.name}.old-{os.getpid()}"
        os.replace(self.target, old)
        os.replace(self.path, self.target)
        shutil.rmtree(old, ignore_errors=True)


def _recorded_a_step(folder: Path) -> bool:
    try:
        return bool(json.loads((folder / "metrics.json").read_text(encoding="utf-8")).get("steps"))
    except (OSError, ValueError):
        return False
