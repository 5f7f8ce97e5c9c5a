"""The scenario's `[environment]`: validated, given to every hull that takes it, said once of those
that do not, and the same in lockstep as in process.

Through real FMUs on fmpy and real node processes. The physics of a hull in a current and in wind
is tests/test_fmu_sea.py's; here it is the plant layer and the run that carry it.
"""

import argparse
import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import PROJECT_ROOT
from test_distributed_lockstep import assert_same_results, write_scenario
from test_scenario_hulls import ENU_DEG
from usv_swarm.distributed import run_distributed
from usv_swarm.inprocess import make_plant, run_inprocess
from usv_swarm.scenario import ScenarioError, load_scenario, scenario_to_dict

SEA = "\n[environment]\ncurrent_north_mps = 0.8\ncurrent_east_mps = -0.6\nwind_speed_mps = 12.0\nwind_from_rad = 2.0\n"


def subfolder(tmp_path, name: str):
    (tmp_path / name).mkdir()
    return tmp_path / name


def with_table(path, text: str):
    path.write_text(path.read_text(encoding="utf-8") + text, encoding="utf-8")
    return path


def test_the_environment_table_is_validated_naming_each_field(tmp_path):
    path = with_table(write_scenario(tmp_path, 1.0), "\n[environment]\nwind_speed_mps = -3.0\nwind_from_rad = "
                                                     "\"north\"\nrequire = 1\ngusts = true\n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    text = str(err.value)
    for wrong in ("environment.gusts = True: unknown key", "environment.wind_speed_mps = -3.0: must be >= 0",
                  "environment.wind_from_rad = 'north': expected a number", "environment.require = 1: expected"):
        assert wrong in text, text


def test_a_scenario_written_back_keeps_its_environment(tmp_path):
    import tomli_w

    scenario = load_scenario(with_table(write_scenario(tmp_path, 1.0), SEA))
    again = tmp_path / "again.toml"
    again.write_bytes(tomli_w.dumps(scenario_to_dict(scenario)).encode())
    assert load_scenario(again).environment == scenario.environment
    assert "environment" not in scenario_to_dict(load_scenario(write_scenario(tmp_path, 1.0)))


def test_a_hull_without_the_inputs_is_named_and_refused_where_the_scenario_requires_them(tmp_path):
    base = write_scenario(tmp_path, 1.0, obstacles=False)
    path = with_table(base, ENU_DEG + SEA)
    assert load_scenario(path).environment.ignored_by == ("default",)
    with pytest.raises(ScenarioError, match=r"hull\.fmu = 'builtin:usv3dof_enu_deg': has no environment inputs "
                                            r"\(current_north, current_east, wind_speed, wind_from\), and "
                                            r"\[environment\] require = true"):
        load_scenario(with_table(path, "require = true\n"))


def test_the_run_says_once_which_hull_ignores_the_environment(tmp_path):
    path = with_table(write_scenario(tmp_path, 0.2, obstacles=False), ENU_DEG + SEA)
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "run", str(path), "--mode", "inprocess", "--out",
                           str(tmp_path / "out"), "--quiet", "--no-plots"], capture_output=True, text=True,
                          cwd=PROJECT_ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("ignores [environment]") == 1 and "hull 'default'" in proc.stderr, proc.stderr


def test_in_a_uniform_current_every_hull_without_thrust_drifts_with_it(tmp_path):
    scenario = load_scenario(with_table(write_scenario(tmp_path, 1.0, obstacles=False),
                                        "\n[environment]\ncurrent_north_mps = 0.8\ncurrent_east_mps = -0.6\n"))
    plant = make_plant(scenario)
    try:
        start = scenario.initial_states()
        psi = start[:, 2]
        # At rest in the water: the velocity over ground is the current, in each body frame.
        start[:, 3] = 0.8 * np.cos(psi) - 0.6 * np.sin(psi)
        start[:, 4] = -0.8 * np.sin(psi) - 0.6 * np.cos(psi)
        start[:, 5] = 0.0
        plant.setup(start)
        for _ in range(500):
            plant.step(np.zeros((len(start), 2)), 0.01)
        moved = plant.state()[:, :2] - start[:, :2]
    finally:
        plant.close()
    np.testing.assert_allclose(moved, np.tile([0.8 * 5.0, -0.6 * 5.0], (len(start), 1)), atol=1e-9)


def test_a_calm_environment_table_leaves_every_result_as_it_was(tmp_path):
    plain = load_scenario(write_scenario(tmp_path, 2.0))
    calm = load_scenario(with_table(write_scenario(subfolder(tmp_path, "calm"), 2.0),
                                    "\n[environment]\nwind_from_rad = 1.0\n"))
    run_inprocess(plain, tmp_path / "plain", progress=False)
    run_inprocess(calm, tmp_path / "calm_out", progress=False)
    for name in ("trajectory.csv", "task_errors.csv", "obstacles.csv"):
        assert (tmp_path / "plain" / name).read_bytes() == (tmp_path / "calm_out" / name).read_bytes(), name


def test_the_sea_moves_the_run_and_lockstep_still_equals_in_process_byte_for_byte(tmp_path):
    scenario = load_scenario(with_table(write_scenario(tmp_path, 3.0), SEA))
    calm = load_scenario(write_scenario(subfolder(tmp_path, "calm"), 3.0))
    at_sea = run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    still = run_inprocess(calm, tmp_path / "still", progress=False)
    assert not math.isclose(at_sea["tracking_error_rms_m"], still["tracking_error_rms_m"], rel_tol=1e-6)
    metrics = run_distributed(scenario, tmp_path / "lockstep", "lockstep", argparse.Namespace(plant_nodes=2, quiet=True))
    assert metrics["complete"]
    assert_same_results(tmp_path / "inprocess", tmp_path / "lockstep")
