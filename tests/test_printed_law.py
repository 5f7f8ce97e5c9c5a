"""The paper's law from a scenario file: `[controller] preset = "paper-printed"` and
`task_speed_limit_mps = false`, recorded in the results' scenario.toml so a rerun of it
reproduces the run byte for byte."""

import dataclasses
import json
import tomllib

import pytest

from conftest import SCENARIOS
from controller import ControllerParams, InsideSafeRadius, VirtualControl, YawSwitching
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import ScenarioError, load_scenario

RESULT_FILES = ("trajectory.csv", "task_errors.csv", "obstacles.csv")
WALL_TIME_KEYS = {"wall_time_s", "loop_wall_time_s"}

SCENE = """
[run]
step_s = 0.01
duration_s = 1.0

[operator]
sigma_m2 = 80.0
target = [[0.0, 0.0, 0.0], [1.0, 10.0, 0.0]]

[[usv]]
id = 1
x = 0.0
y = 20.0

[[usv]]
id = 2
x = 0.0
y = -20.0
"""


def with_controller(tmp_path, lines: str):
    path = tmp_path / "s.toml"
    path.write_text(SCENE + "\n[controller]\n" + lines + "\n")
    return path


def test_preset_selects_every_part_of_the_printed_law(tmp_path):
    c = load_scenario(with_controller(tmp_path, 'preset = "paper-printed"')).controller
    assert c.virtual_control is VirtualControl.PRINTED
    assert c.yaw_switching is YawSwitching.SIGN
    assert c.inside_safe_radius is InsideSafeRadius.VANISH
    assert c.task_speed_limit_mps is None
    assert c.safety_filter == "off"
    assert c.obstacle_circulation == 0.0
    assert c.centre_feedback == "transpose"
    # Only the law changes: the gains and distances stay the paper's.
    assert dataclasses.replace(c, virtual_control="feedforward", yaw_switching="boundary_layer",
                               inside_safe_radius="clamp", task_speed_limit_mps=5.0,
                               safety_filter="braking_barrier", centre_feedback="pseudo_inverse") == ControllerParams()


def test_keys_beside_the_preset_override_it(tmp_path):
    c = load_scenario(with_controller(tmp_path, 'preset = "paper-printed"\nk2 = 10.0\n'
                                                'task_speed_limit_mps = 3.0')).controller
    assert c.k2 == 10.0 and c.task_speed_limit_mps == 3.0 and c.virtual_control is VirtualControl.PRINTED
    assert c.preset is None


def test_false_turns_the_speed_limit_off_without_a_preset(tmp_path):
    c = load_scenario(with_controller(tmp_path, "task_speed_limit_mps = false")).controller
    assert c.task_speed_limit_mps is None and c.virtual_control is VirtualControl.FEEDFORWARD


@pytest.mark.parametrize(("lines", "expected"), [
    ('preset = "paper"', "controller.preset = 'paper': unknown preset; known: 'paper-printed'"),
    ("preset = 3", "controller.preset = 3: unknown preset"),
    ("task_speed_limit_mps = true", "controller.task_speed_limit_mps = True: expected a speed in m/s, "
                                    "or false for no limit"),
    ('task_speed_limit_mps = "none"', "task_speed_limit_mps must be None or a positive finite number, "
                                      "got 'none'"),
])
def test_bad_preset_or_limit_is_named_with_file_and_value(tmp_path, lines, expected):
    path = with_controller(tmp_path, lines + "\nk1 = -1.0" * ("preset" in lines))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(path) in str(err.value) and expected in str(err.value)
    if "preset" in lines:  # a bad preset does not hide the table's other problems
        assert "ControllerParams.k1 must be a positive finite number, got -1.0" in str(err.value)


@pytest.mark.parametrize(("default_name", "printed_name"), [
    ("paper_sim1_static_obstacles", "paper_sim1_printed_law"),
    ("paper_sim2_moving_obstacles", "paper_sim2_printed_law"),
])
def test_printed_law_files_are_the_paper_scenes_under_the_printed_law(default_name, printed_name):
    default = load_scenario(SCENARIOS / f"{default_name}.toml")
    printed = load_scenario(SCENARIOS / f"{printed_name}.toml")
    assert printed.controller == ControllerParams.from_preset("paper-printed")
    assert printed.controller.preset == "paper-printed" and default.controller.preset is None
    for field in ("usvs", "obstacles", "operator", "hulls", "geo", "bridge"):
        assert getattr(printed, field) == getattr(default, field), field
    assert dataclasses.replace(printed.run, name="", swarm="") == dataclasses.replace(default.run, name="", swarm="")


def test_saved_scenario_reruns_the_printed_law_byte_for_byte(tmp_path, usv3dof_fmu):
    # Sim 2 under the printed law: every printed part acts (USVs cross inside r_r, sgn(S)
    # switches, the pull is unlimited), so a part lost on reload changes the files.
    scenario = load_scenario(SCENARIOS / "paper_sim2_printed_law.toml")
    scenario = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, duration_s=12.0,
                                                                     snapshot_times_s=(12.0,)))
    first = run_inprocess(scenario, tmp_path / "first", progress=False)
    assert first["complete"] and first["separation_violations"] > 0

    saved = tomllib.loads((tmp_path / "first" / "scenario.toml").read_text(encoding="utf-8"))["controller"]
    assert saved["preset"] == "paper-printed" and saved["task_speed_limit_mps"] is False
    again = load_scenario(tmp_path / "first" / "scenario.toml")
    assert again.controller == scenario.controller
    run_inprocess(again, tmp_path / "second", progress=False)

    for name in (*RESULT_FILES, "scenario.toml"):
        assert (tmp_path / "first" / name).read_bytes() == (tmp_path / "second" / name).read_bytes(), name
    a, b = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("first", "second"))
    assert WALL_TIME_KEYS <= set(a) and set(a) == set(b)
    assert {k: v for k, v in a.items() if k not in WALL_TIME_KEYS} == {
        k: v for k, v in b.items() if k not in WALL_TIME_KEYS}


def test_saved_default_scenario_keeps_the_speed_limit_and_names_no_preset(tmp_path):
    scenario = load_scenario(with_controller(tmp_path, ""))
    run_inprocess(scenario, tmp_path / "out", progress=False)
    saved = tomllib.loads((tmp_path / "out" / "scenario.toml").read_text(encoding="utf-8"))["controller"]
    assert "preset" not in saved and saved["task_speed_limit_mps"] == 5.0
    assert load_scenario(tmp_path / "out" / "scenario.toml").controller == ControllerParams()
