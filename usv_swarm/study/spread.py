"""Paper simulation 1's course flown by n USVs: the scenes that measure how the spread command scales with n.

The target, obstacles, hull and gains are those of `scenarios/paper_sim1_static_obstacles.toml`;
only the fleet (n USVs at rest on a square grid around the target's start), the operator's
RMS radius, the sigma normalisation and the duration change. Used by
`tests/test_controller_spread.py` and `bench/bench_spread.py` (docs/paper-reproduction.md,
"sigma for any n").
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from usv_swarm.scenario import Scenario, parse_scenario, read_toml

__all__ = ["SIM1_FILE", "paper_rms_radius_m", "settled_rms_radius", "sim1_course_document", "sim1_course_with_n"]

SIM1_FILE = Path(__file__).resolve().parents[2] / "scenarios" / "paper_sim1_static_obstacles.toml"
#: Grid spacing of the start [m]: beyond R_r = 20 m, so no barrier acts at t = 0, and about the
#: 22 m spacing of a swarm at the paper's density (sigma_d = 80 m^2 for n = 6).
START_SPACING_M = 25.0


def paper_rms_radius_m(n: int, sigma_m2: float = 80.0) -> float:
    """RMS distance from the centre that the print's sigma_d asks of n USVs, sqrt(n sigma_d) (Eq. 5)."""
    return math.sqrt(n * sigma_m2)


def sim1_course_document(n: int, rms_radius_m: float, *, sigma_normalisation: str = "printed",
                         duration_s: float = 80.0) -> dict:
    """Simulation 1 with n >= 2 USVs asked for `rms_radius_m` [m], as the raw document a TOML file gives.

    The USVs start at rest on a square grid of `START_SPACING_M` centred on the target's
    start, heading along its first leg, as the paper's six do on their ring.
    """
    raw = read_toml(SIM1_FILE)
    (t0, x0, y0), (t1, x1, y1) = raw["operator"]["target"][:2]
    heading = math.atan2(y1 - y0, x1 - x0)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    cells = [(r, c) for r in range(rows) for c in range(cols)][:n]
    raw["usv"] = [{"id": k + 1, "x": x0 + (r - (rows - 1) / 2) * START_SPACING_M,
                   "y": y0 + (c - (cols - 1) / 2) * START_SPACING_M, "psi": heading}
                  for k, (r, c) in enumerate(cells)]
    raw["operator"] = {"rms_radius_m": rms_radius_m, "target": raw["operator"]["target"]}
    raw["controller"]["sigma_normalisation"] = sigma_normalisation
    raw["run"].update(name=f"sim1_n{n}_{sigma_normalisation}", duration_s=duration_s,
                      snapshot_times_s=[duration_s])
    return raw


def sim1_course_with_n(n: int, rms_radius_m: float, *, sigma_normalisation: str = "printed",
                       duration_s: float = 80.0) -> Scenario:
    """`sim1_course_document`, loaded."""
    raw = sim1_course_document(n, rms_radius_m, sigma_normalisation=sigma_normalisation, duration_s=duration_s)
    return parse_scenario(raw, f"{SIM1_FILE} with n = {n}", SIM1_FILE.parent)


class _RadiusProbe:
    """The plant, recording the swarm's RMS distance from its centre at every state the run reads."""

    def __init__(self, plant):
        self._plant = plant
        self.rms_m: list[float] = []

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def state(self):
        states = self._plant.state()
        dev = states[:, :2] - states[:, :2].mean(axis=0)
        self.rms_m.append(math.sqrt(float(np.einsum("ij,ij->", dev, dev)) / len(dev)))
        return states


def settled_rms_radius(scenario: Scenario, settled_from_s: float) -> tuple[float, dict]:
    """Run `scenario` in process (no files): the mean RMS radius from `settled_from_s` on [m], and the metrics."""
    from usv_swarm.inprocess import make_plant, run_inprocess

    probe = _RadiusProbe(make_plant(scenario))
    try:
        metrics = run_inprocess(scenario, None, progress=False, plant=probe)
    finally:
        probe.close()
    return float(np.mean(probe.rms_m[round(settled_from_s / scenario.run.step_s):])), metrics
