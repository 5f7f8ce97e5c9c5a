"""docs/scenarios.md: its example loads, and its worked example does what the page says."""

from __future__ import annotations

import math
import re

import pytest

from conftest import PROJECT_ROOT
from fmu_build import build_fmu
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import ScenarioError, load_scenario

PAGE = (PROJECT_ROOT / "docs" / "scenarios.md").read_text()
BLOCKS = re.findall(r"```toml\n(.*?)```", PAGE, re.S)


def block(marker: str) -> str:
    """The one example of the page that holds `marker`."""
    (found,) = [b for b in BLOCKS if marker in b]
    return found


def test_the_complete_example_loads(tmp_path):
    path = tmp_path / "two_hulls.toml"
    path.write_text(block('name = "two_hulls"'))
    scenario = load_scenario(path)
    assert [scenario.hull_of(i).name for i in scenario.usv_ids] == ["default", "otter"]


def test_the_worked_example_fails_as_shown_then_runs_once_fixed(tmp_path):
    build_fmu("usv3dof_enu_deg", tmp_path / "hulls")
    first, fix = block('name = "my_hull"'), block('v0 = "speed_sway_port_start"')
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


def test_the_geo_example_loads_in_metres_of_its_origin(tmp_path):
    from geographiclib.geodesic import Geodesic

    path = tmp_path / "off_marseille.toml"
    path.write_text(block("[geo]"))
    scenario = load_scenario(path)
    assert (scenario.geo.lat_deg, scenario.geo.lon_deg) == (43.25, 5.30)
    # As its comment says: usv 1 is 22.2 m south and 24.4 m east of the origin.
    line = Geodesic.WGS84.Inverse(43.25, 5.30, 43.2498, 5.3003)
    expected = line["s12"] * math.cos(math.radians(line["azi1"])), line["s12"] * math.sin(math.radians(line["azi1"]))
    assert scenario.usvs[0].initial_state[:2] == pytest.approx(expected, abs=0.01)
    assert [round(c, 1) for c in expected] == [-22.2, 24.4]
    assert scenario.usvs[1].initial_state[:2] == (-25.0, -10.0)
