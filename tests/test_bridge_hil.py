"""Hardware in the loop on loopback: a realtime run with one FMU USV and one USV on a (fake) autopilot.

The bridge node takes the part of the mavlink USV's plant node (token, probes, hull
reply, STATE from telemetry); the controller and the recorder are the unchanged nodes.
"""

import argparse
import csv
import uuid
from contextlib import ExitStack

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.hil import hull_reply
from bridge.params import PAPER_HULL_13M, RoverMode, VesselState
from bridge.sim_autopilot import FakeAutopilot
from bridge.tlog import read_tlog
from usv_swarm.distributed import Cluster, DistributedRunError, run_distributed, start_run
from runtime.geo import GeoOrigin
from usv_swarm.scenario import ScenarioError, load_scenario

pytestmark = [pytest.mark.timeout(90), pytest.mark.slow]

#: Where the fake autopilot's boat sits (it is no vehicle model: its telemetry never changes).
BOAT = VesselState(x=32.5, y=168.0, psi=0.9093, u=0.5, v=0.0, r=0.01)


def write_scenario(folder, urls, *, mavlink_ids=(2,), duration_s=2.0, links=True):
    """Two USVs; `urls` maps each linked USV to its autopilot's URL."""
    usvs = ""
    for uid, (x, y) in ((1, (45.0, 160.0)), (2, (BOAT.x, BOAT.y))):
        usvs += f"[[usv]]\nid = {uid}\nx = {x}\ny = {y}\npsi = 0.9093\n"
        if uid in mavlink_ids:
            usvs += 'plant = "mavlink"\n'
    bridge = ('[bridge]\nprofile = "ardupilot-guided"\ncommand_ack_timeout_s = 0.3\nconfirm_timeout_s = 1.0\n'
              'heartbeat_timeout_s = 5.0\n')
    for uid, url in urls.items():
        bridge += f'[[bridge.links]]\nusv = {uid}\nurl = "{url}"\ntarget_system = {uid}\n'
    text = (f'[run]\nname = "hil"\nswarm = "hil{uuid.uuid4().hex[:10]}"\nstep_s = 0.05\n'
            f"duration_s = {duration_s}\n\n[geo]\norigin = [43.0, 5.0]\n\n[operator]\nsigma_m2 = 80.0\n"
            "target = [[0.0, 40.0, 180.0], [30.0, 250.0, 450.0]]\n\n" + usvs + (bridge if links else ""))
    path = folder / "hil.toml"
    path.write_text(text, encoding="utf-8")
    return path


FMU_START = (45.0, 160.0)
#: The scenario's [geo] origin: the fake boats report their GPS position in its frame.
ORIGIN = GeoOrigin(43.0, 5.0)
#: The fake boat of USV 1 when it is on mavlink too, away from USV 2's.
BOAT_1 = VesselState(x=FMU_START[0], y=FMU_START[1], psi=0.9093)


@pytest.mark.parametrize("mavlink_ids", [(2,), (1, 2)], ids=["fmu+mavlink", "mavlink+mavlink"])
def test_realtime_run_closes_the_loop_on_the_autopilot(tmp_path, mavlink_ids):
    boats = {2: BOAT, 1: BOAT_1}
    with ExitStack() as stack:
        autopilots = {uid: stack.enter_context(FakeAutopilot(system=uid, heartbeat_period_s=0.1, origin=ORIGIN,
                                                             telemetry_state=boats[uid], telemetry_period_s=0.05))
                      for uid in mavlink_ids}
        scenario = load_scenario(write_scenario(tmp_path, {u: a.url for u, a in autopilots.items()},
                                                mavlink_ids=mavlink_ids))
        assert scenario.mavlink_usv_ids == mavlink_ids
        assert all(link.telemetry for link in scenario.bridge.links)  # implied by plant = "mavlink"
        out = tmp_path / "rt"
        metrics = run_distributed(scenario, out, "realtime", argparse.Namespace(quiet=True))
        # Zero setpoints, HOLD and disarming once the run is done.
        assert all(a.mode == RoverMode.HOLD for a in autopilots.values())
        for autopilot in autopilots.values():
            last = autopilot.messages("COMMAND_LONG")[-1].msg
            assert (last.command, last.param1) == (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
    assert metrics["complete"], metrics.get("incomplete_reason")
    assert metrics["plant_nodes"] == (2 if len(mavlink_ids) == 1 else 1)
    assert metrics["steps"] + metrics["steps_skipped"] == scenario.run.n_steps + 1
    with open(out / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for uid in mavlink_ids:  # the recorded state of a mavlink USV is its vehicle's telemetry
        boat = boats[uid]
        recorded = [r for r in rows if r["usv"] == str(uid)]
        assert len(recorded) == metrics["steps"]
        for row in recorded:
            # Through GLOBAL_POSITION_INT: 1e-7 degree (1.1 cm), 1 cm/s.
            np.testing.assert_allclose([float(row[k]) for k in ("x", "y", "u", "v")],
                                       [boat.x, boat.y, boat.u, boat.v], atol=0.015)
            np.testing.assert_allclose([float(row[k]) for k in ("psi", "r")], [boat.psi, boat.r], rtol=1e-5)
    if 1 not in mavlink_ids:
        assert any(float(r["x"]) != FMU_START[0] for r in rows if r["usv"] == "1")  # the FMU USV moved
    for uid, autopilot in autopilots.items():
        # The controller's tau reached the autopilot as setpoints, and the tlog has them.
        setpoints = [r.msg for r in autopilot.messages("SET_ATTITUDE_TARGET")]
        assert any(m.thrust != 0.0 or m.body_yaw_rate != 0.0 for m in setpoints)
        assert autopilot.bad_frames == 0
        logged = {msg.get_type() for _, msg in read_tlog(out / "mavlink" / f"usv{uid}.tlog")
                  if msg.get_srcSystem() == 255}
        assert {"HEARTBEAT", "SET_ATTITUDE_TARGET"} <= logged


def test_hull_reply_is_the_bridge_hull_as_a_plant_gives_it():
    import json

    doc = json.loads(hull_reply("bridge", [2, 5], PAPER_HULL_13M))
    assert doc["node"] == "bridge" and doc["usv"] == [2, 5]
    assert doc["parameters"]["m11"] == [120e3, 120e3] and doc["parameters"]["dr"] == [802e4, 802e4]


def test_mavlink_plant_needs_a_link_and_a_realtime_run(tmp_path):
    with pytest.raises(ScenarioError, match=r"usv\[1\]\.plant.*needs a \[\[bridge.links\]\] entry with usv = 2"):
        load_scenario(write_scenario(tmp_path, {}, links=False))
    path = write_scenario(tmp_path, {2: "udpout:127.0.0.1:14550"})
    path.write_text(path.read_text().replace('plant = "mavlink"', 'plant = "px4"'))
    with pytest.raises(ScenarioError, match="unknown plant kind"):
        load_scenario(path)
    scenario = load_scenario(write_scenario(tmp_path, {2: "udpout:127.0.0.1:14550"}))
    with Cluster(scenario.source, "lockstep", tmp_path / "logs") as cluster:
        with pytest.raises(DistributedRunError, match="needs --mode realtime"):
            start_run(cluster, scenario, tmp_path / "out", progress=False)
        assert cluster.nodes == []
