"""The paper's two simulations, in process on the hull FMU, in the default configuration.

The invariants the paper claims: no two USVs closer than r_r, no USV closer than r_o to
an obstacle, and the swarm's centre tracking the moving target (RMS distance over
t >= 20 s within 25 m). Also the results folder's layout and the plot command.
"""

import csv
import json
import subprocess
import sys

import pytest

from conftest import PROJECT_ROOT, SCENARIOS
from usv_swarm.inprocess import run_inprocess
from usv_swarm.results.block import TRAJECTORY_COLUMNS
from usv_swarm.scenario import load_scenario

PAPER = ["paper_sim1_static_obstacles", "paper_sim2_moving_obstacles"]


@pytest.fixture(scope="module", params=PAPER)
def paper_run(request, tmp_path_factory, usv3dof_fmu):
    out = tmp_path_factory.mktemp(request.param)
    scenario = load_scenario(SCENARIOS / f"{request.param}.toml")
    metrics = run_inprocess(scenario, out, progress=False)
    return scenario, out, metrics


def test_no_separation_or_clearance_violation(paper_run):
    scenario, _, m = paper_run
    assert m["complete"] and m["steps"] == scenario.run.n_steps + 1
    assert m["separation_violations"] == 0 and m["min_separation_m"] > scenario.controller.usv_safe_radius_m
    assert m["clearance_violations"] == 0 and m["min_obstacle_clearance_m"] > 0.0


def test_centre_tracks_the_moving_target(paper_run):
    _, _, m = paper_run
    assert m["tracking_error_rms_after_20s_m"] < 25.0


def test_results_folder_layout(paper_run):
    scenario, out, m = paper_run
    with open(out / "trajectory.csv") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == TRAJECTORY_COLUMNS
    assert len(rows) - 1 == (scenario.run.n_steps + 1) * len(scenario.usvs)
    first = dict(zip(rows[0], rows[1]))
    assert float(first["x"]) == scenario.usvs[0].initial_state[0]
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["min_separation_m"] == m["min_separation_m"]
    again = load_scenario(out / "scenario.toml")
    assert again.controller == scenario.controller and again.usvs == scenario.usvs


def test_plot_command_redraws_the_figures(paper_run):
    _, out, _ = paper_run
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "plot", str(out)], capture_output=True,
                          text=True, cwd=PROJECT_ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    names = {p.name for p in (out / "plots").glob("*.png")}
    assert {"paths.png", "task_errors.png", "yaw_error_usv1.png", "thrust_usv1.png",
            "yaw_moment_usv1.png"} <= names
