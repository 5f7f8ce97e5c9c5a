"""The safety layer in closed loop on the hull FMU: the stress cases of issue 11 (scenarios/stress_*.toml).

With the layer on (the default) no run may go below r_r between USVs or inside r_o of an
obstacle; with it off, no circulation (C1) and the centre rows of J_s^T the controller is the one
before the layer, as issue 11 found it.
"""

import dataclasses

import numpy as np
import pytest

from conftest import PROJECT_ROOT, SCENARIOS
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import load_scenario

JITTER = ["stress_sim1_jitter_seed1", "stress_sim1_jitter_seed2", "stress_sim1_jitter_seed3"]


def as_found(scenario, duration_s=None):
    """The controller as issue 11 found it: the layer off, no circulation, the centre rows of J_s^T."""
    run = scenario.run if duration_s is None else dataclasses.replace(scenario.run, duration_s=duration_s)
    controller = dataclasses.replace(scenario.controller, safety_filter="off", obstacle_circulation=0.0,
                                     centre_feedback="transpose")
    return dataclasses.replace(scenario, run=run, controller=controller)


def assert_safe(scenario, m):
    assert m["complete"]
    assert m["separation_violations"] == 0 and m["min_separation_m"] >= scenario.controller.usv_safe_radius_m
    assert m["clearance_violations"] == 0 and m["min_obstacle_clearance_m"] >= 0.0


@pytest.mark.parametrize("name", JITTER)
def test_jittered_starts_keep_r_r_and_r_o_with_the_layer_on(name, usv3dof_fmu):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    assert scenario.controller.safety_filter == "braking_barrier"  # the file runs the default
    m = run_inprocess(scenario, None, progress=False)
    assert_safe(scenario, m)


def test_faster_target_in_sim2_no_longer_collides(usv3dof_fmu):
    """Issue 11 measured 1.69 m (273 steps below r_r) and 19.2 m from a ship's centre with the layer off."""
    scenario = load_scenario(SCENARIOS / "stress_sim2_fast_target.toml")
    off = run_inprocess(as_found(scenario), None, progress=False)
    assert off["separation_violations"] == 273 and off["min_separation_m"] == pytest.approx(1.69, abs=0.01)
    assert off["clearance_violations"] > 0
    on = run_inprocess(scenario, None, progress=False)
    assert_safe(scenario, on)
    # Braking alone left USVs in the ships' way (docs/safety.md): they are steered out of it.
    assert on["safety_interventions"] > 0 and on["safety_evasions"] > 0


@pytest.mark.parametrize("seed", [1, 3, 5])
def test_ships_at_other_angles_and_timings_are_escaped(seed, usv3dof_fmu):
    """The ship_crossings runs whose ships ran USVs down with braking alone (136-267 steps inside r_o)."""
    scenario = load_scenario(SCENARIOS / f"stress_sim2_ship_crossing_seed{seed}.toml")
    off = run_inprocess(as_found(scenario), None, progress=False)
    assert off["clearance_violations"] > 0
    on = run_inprocess(scenario, None, progress=False)
    assert_safe(scenario, on)
    assert on["safety_evasions"] > 0


def test_obstacle_on_the_target_path(usv3dof_fmu):
    scenario = load_scenario(SCENARIOS / "stress_sim1_obstacle_on_path.toml")
    m = run_inprocess(scenario, None, progress=False)
    assert_safe(scenario, m)


# Every 10th step of the first 20 s of trajectory.csv of the paper's simulations, run with the
# controller before the safety layer (commit 5d39dfe, numpy) on the machine of 2026-12-23; that
# controller had no circulation (C1) either. A digest of the file held only on the machine that
# made it: numpy's transcendental functions differ in the last bit between CPUs (the recorded
# controller cases of another machine differ from this one's by up to 3.2e-14), so the check is
# within 1e-9, far below any change of the law. Made by checking out 5d39dfe, running each scene
# for 20 s with usv_swarm.inprocess.run_inprocess and keeping the columns below of every 10th step
# of its trajectory.csv. If you change the law on purpose, record anew; the safety layer must
# never change it.
BEFORE_THE_LAYER = PROJECT_ROOT / "tests" / "data" / "before_the_layer.npz"
SCENES = ("paper_sim1_static_obstacles", "paper_sim2_moving_obstacles")


@pytest.mark.parametrize("name", SCENES)
def test_off_reproduces_the_results_before_the_layer(name, tmp_path, usv3dof_fmu):
    scenario = as_found(load_scenario(SCENARIOS / f"{name}.toml"), duration_s=20.0)
    m = run_inprocess(scenario, tmp_path, progress=False)
    assert m["safety_interventions"] == 0 and m["safety_unavoidable_first"] is None
    with np.load(BEFORE_THE_LAYER) as ref:
        columns, want = [str(c) for c in ref[name + "_columns"]], ref[name]
    got = np.genfromtxt(tmp_path / "trajectory.csv", delimiter=",", names=True)
    got = got.reshape(-1, len(scenario.usvs))[::10].reshape(-1)
    have = np.column_stack([got[c] for c in columns])
    assert have.shape == want.shape
    np.testing.assert_allclose(have, want, rtol=1e-9, atol=1e-9)
