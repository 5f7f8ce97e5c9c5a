"""docs/scenarios.md: its example loads, and its worked example does what the page says."""

from __future__ import annotations

import re

import pytest

from conftest import PROJECT_ROOT
from fmu_build import build_fmu
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import ScenarioError, load_scenario

PAGE = (PROJECT_ROOT / "docs" / "scenarios.md").read_text()
BLOCKS = re.findall(r"```toml\n(.*?)```", PAGE, re.S)


def test_the_complete_example_loads(tmp_path):
    path = tmp_path / "two_hulls.toml"
    path.write_text(BLOCKS[0])
    scenario = load_scenario(path)
    assert [scenario.hull_of(i).name for i in scenario.usv_ids] == ["default", "otter"]


def test_the_worked_example_fails_as_shown_then_runs_once_fixed(tmp_path):
    build_fmu("usv3dof_enu_deg", tmp_path / "hulls")
    first, fix = BLOCKS[1], BLOCKS[2]
    path = tmp_path / "my_hull.toml"
    path.write_text(first)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    shown = re.search(r"3 problem\(s\) in the scenario:\n((?:      - .*\n)+)", PAGE)[1]
    assert info.value.problems == [line.strip()[2:] for line in shown.splitlines()]

    fixed = first.replace('v0 = "speed_sway_port"\n', "")
    fixed = fixed.replace('m33 = "inertia_yaw"\n', 'm33 = "inertia_yaw"\n' + fix)
    path.write_text(fixed)
    scenario = load_scenario(path)
    metrics = run_inprocess(scenario, None, progress=False)
    assert metrics["complete"] and metrics["separation_violations"] == 0
