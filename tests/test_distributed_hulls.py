"""A swapped and a mixed fleet of hulls over Zenoh: lockstep equals the in-process run bit for bit."""

import argparse
import uuid

import pytest

from conftest import SCENARIOS
from usv_swarm.distributed import run_distributed
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import load_scenario

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]


def shortened(source, folder, duration_s=3.0):
    """The shipped scenario cut to `duration_s`, with a swarm name of its own."""
    text = source.read_text(encoding="utf-8")
    lines = []
    for line in text.splitlines():
        if line.startswith("duration_s ="):
            line = f"duration_s = {duration_s}"
        elif line.startswith("snapshot_times_s ="):
            line = f"snapshot_times_s = [{duration_s}]"
        elif line.startswith("swarm ="):
            line = f'swarm = "h{uuid.uuid4().hex[:10]}"'
        lines.append(line)
    path = folder / source.name
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("name, plant_nodes", [("otter_sim1_static_obstacles", 1), ("mixed_fleet", 2),
                                              ("mixed_fleet_hull_limits", 2)])
def test_swapped_and_mixed_hulls_run_over_zenoh_as_in_process(tmp_path, name, plant_nodes):
    scenario = load_scenario(shortened(SCENARIOS / f"{name}.toml", tmp_path))
    reference = run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    metrics = run_distributed(scenario, tmp_path / "lockstep", "lockstep",
                              argparse.Namespace(plant_nodes=plant_nodes, quiet=True))
    assert reference["complete"] and metrics["complete"]
    for file in ("trajectory.csv", "obstacles.csv", "task_errors.csv"):
        assert (tmp_path / "inprocess" / file).read_bytes() == (tmp_path / "lockstep" / file).read_bytes(), file
