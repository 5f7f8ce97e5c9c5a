"""Boats in one frame: GPS telemetry projected into the scenario's `[geo]` frame, the start check, tlogs on a map.

The fake autopilots here report, like real ones booted at their own places, a
LOCAL_POSITION_NED relative to their own EKF origin (0, 0 for every boat) and their true
position in GLOBAL_POSITION_INT. Issue 10 measured the first being used: three boats
17.3 m apart were recorded on top of each other.
"""

import argparse
import csv
import json
import math
import time
import uuid
from contextlib import ExitStack

import numpy as np
import pytest

from bridge.export import ExportError, export_tlogs
from usv_swarm.cli.bridge import results_origin
from bridge.params import VesselState
from bridge.sim_autopilot import FakeAutopilot
from bridge.telemetry import state_from_global_position, state_from_telemetry, telemetry_messages
from bridge.tlog import read_tlog
from usv_swarm.distributed import DistributedRunError, run_distributed
from runtime.geo import GeoOrigin
from usv_swarm.scenario import load_scenario

ORIGIN = GeoOrigin(43.0, 5.0)
#: A ring of radius 10 m: 17.3 m between any two boats.
STARTS = {1: (10.0, 0.0), 2: (-5.0, 8.660254), 3: (-5.0, -8.660254)}


def test_global_position_round_trip_far_from_the_origin():
    state = VesselState(x=6000.0, y=-7000.0, psi=2.5, u=1.7, v=-0.2, r=0.03)
    _, attitude, global_position = telemetry_messages(state, 1000, ORIGIN)
    back = state_from_global_position(global_position, attitude, ORIGIN)
    # GLOBAL_POSITION_INT carries 1e-7 degree (1.1 cm) and 1 cm/s.
    np.testing.assert_allclose([back.x, back.y], [state.x, state.y], atol=0.02)
    np.testing.assert_allclose([back.u, back.v], [state.u, state.v], atol=0.015)
    assert (back.psi, back.r) == (pytest.approx(state.psi, abs=1e-6), pytest.approx(state.r, abs=1e-6))


def test_a_local_north_velocity_is_turned_by_the_meridians_convergence():
    """10 km east of the origin, due north there is turned west in the origin's frame by
    gamma = delta_lon sin(lat) (the grid convergence of a tangent plane, to first order)."""
    lat, lon = (float(c) for c in ORIGIN.geodetic_from_north_east(0.0, 10_000.0))
    north_there = ORIGIN.velocity_ned(lat, lon, (1.0, 0.0, 0.0))
    gamma = math.radians(lon - ORIGIN.lon_deg) * math.sin(math.radians(ORIGIN.lat_deg))
    assert north_there[1] == pytest.approx(-math.sin(gamma), rel=2e-3)
    assert np.linalg.norm(north_there) == pytest.approx(1.0, abs=1e-12)


def test_without_an_origin_the_state_is_the_ekf_frame():
    state = VesselState(x=5.0, y=-2.0, psi=0.3, u=1.5, v=0.1, r=0.02)
    local_position, attitude = telemetry_messages(state, 500, ekf_origin_m=(4.0, -1.0))
    assert (state_from_telemetry(local_position, attitude).x, local_position.y) == (pytest.approx(1.0),
                                                                                    pytest.approx(-1.0))


def write_scenario(folder, urls, starts, **bridge_settings):
    usvs = "".join(f'[[usv]]\nid = {u}\nx = {x}\ny = {y}\npsi = 0.0\nplant = "mavlink"\n'
                   for u, (x, y) in starts.items())
    bridge = ('[bridge]\nprofile = "ardupilot-guided"\ncommand_ack_timeout_s = 0.3\nconfirm_timeout_s = 1.0\n'
              'heartbeat_timeout_s = 5.0\nread_vehicle_params = false\n'
              + "".join(f"{k} = {json.dumps(v)}\n" for k, v in bridge_settings.items()))
    bridge += "".join(f'[[bridge.links]]\nusv = {u}\nurl = "{url}"\ntarget_system = {u}\n' for u, url in urls.items())
    text = (f'[run]\nname = "geo"\nswarm = "geo{uuid.uuid4().hex[:10]}"\nstep_s = 0.05\nduration_s = 1.5\n\n'
            f"[geo]\norigin = [{ORIGIN.lat_deg}, {ORIGIN.lon_deg}]\n\n"
            "[operator]\nsigma_m2 = 80.0\ntarget = [[0.0, 0.0, 0.0], [30.0, 30.0, 0.0]]\n\n" + usvs + bridge)
    path = folder / "geo.toml"
    path.write_text(text, encoding="utf-8")
    return path


def boats_at(stack, positions):
    """A fake autopilot per USV at `positions`, each with its EKF origin where it stands."""
    return {u: stack.enter_context(FakeAutopilot(
        system=u, heartbeat_period_s=0.1, telemetry_period_s=0.05, origin=ORIGIN, ekf_origin_m=(x, y),
        telemetry_state=VesselState(x=x, y=y))) for u, (x, y) in positions.items()}


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_boats_booted_apart_are_recorded_apart(tmp_path):
    with ExitStack() as stack:
        autopilots = boats_at(stack, STARTS)
        assert all(a.ekf_origin_m == (a.telemetry_state.x, a.telemetry_state.y) for a in autopilots.values())
        scenario = load_scenario(write_scenario(tmp_path, {u: a.url for u, a in autopilots.items()}, STARTS))
        metrics = run_distributed(scenario, tmp_path / "out", "realtime", argparse.Namespace(quiet=True))
    assert metrics["complete"], metrics.get("incomplete_reason")
    with open(tmp_path / "out" / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for usv, start in STARTS.items():
        recorded = [(float(r["x"]), float(r["y"])) for r in rows if r["usv"] == str(usv)]
        assert recorded and max(math.dist(p, start) for p in recorded) < 0.02
    assert metrics["min_separation_m"] == pytest.approx(10 * math.sqrt(3), abs=0.03)
    # The bridge is a plant node of a realtime run: it takes SCHED_FIFO as the others do.
    scheduling = metrics["nodes"]["plant/bridge"]["scheduling"]
    assert scheduling == "SCHED_FIFO 10" or scheduling.startswith("normal (SCHED_FIFO 10 refused"), scheduling
    # Row t of trajectory.csv is at t0_wall_ns + t: step 0 was due just before the run's last minute.
    assert 0 < time.time_ns() - metrics["t0_wall_ns"] < 60e9
    # The live tlogs carry the vehicles' GLOBAL_POSITION_INT, for a ground station's map.
    logged = {m.get_type() for _, m in read_tlog(tmp_path / "out" / "mavlink" / "usv2.tlog") if m.get_srcSystem() == 2}
    assert "GLOBAL_POSITION_INT" in logged


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_a_boat_away_from_its_start_keeps_the_run_from_starting(tmp_path):
    where = {**STARTS, 3: (STARTS[3][0] + 18.0, STARTS[3][1] + 24.0)}  # 30 m from its start
    with ExitStack() as stack:
        autopilots = boats_at(stack, where)
        urls = {u: a.url for u, a in autopilots.items()}
        scenario = load_scenario(write_scenario(tmp_path, urls, STARTS))
        with pytest.raises(DistributedRunError, match=r"USV 3 is 30\.0 m from its \[\[usv\]\] start "
                                                      r"\(more than \[bridge\] start_tolerance_m = 5 m\)"):
            run_distributed(scenario, tmp_path / "refused", "realtime", argparse.Namespace(quiet=True))
        assert not (tmp_path / "refused" / "trajectory.csv").exists()
        # Taking the boats where they are is an explicit choice.
        scenario = load_scenario(write_scenario(tmp_path, urls, STARTS, start_anywhere=True))
        metrics = run_distributed(scenario, tmp_path / "anywhere", "realtime", argparse.Namespace(quiet=True))
    assert metrics["complete"], metrics.get("incomplete_reason")


def test_export_puts_the_boats_on_the_map(tmp_path):
    path = write_scenario(tmp_path, {1: "udpout:127.0.0.1:14550"}, {1: STARTS[1]})
    (tmp_path / "scenario.toml").write_text(path.read_text())
    (tmp_path / "trajectory.csv").write_text("t,usv,x,y,psi,u,v,r,tau_u,tau_r\n"
                                            "0,1,1200.0,-800.0,0.5,1.0,0.0,0.0,0,0\n"
                                            "0.2,1,1200.2,-799.9,0.5,1.0,0.0,0.0,0,0\n")
    (written,) = export_tlogs(tmp_path, "ardupilot-guided", origin=results_origin(tmp_path))
    fixes = [m for _, m in read_tlog(written) if m.get_type() == "GLOBAL_POSITION_INT"]
    assert fixes
    north_east = ORIGIN.north_east(fixes[0].lat / 1e7, fixes[0].lon / 1e7)
    np.testing.assert_allclose(north_east, [1200.0, -800.0], atol=0.02)


def test_export_names_a_bad_origin_in_the_results(tmp_path):
    path = write_scenario(tmp_path, {1: "udpout:127.0.0.1:14550"}, {1: STARTS[1]})
    (tmp_path / "scenario.toml").write_text(path.read_text().replace(
        f"origin = [{ORIGIN.lat_deg}, {ORIGIN.lon_deg}]", "origin = [95.0, 5.0]"))
    (tmp_path / "trajectory.csv").write_text("t,usv,x,y,psi,u,v,r,tau_u,tau_r\n0,1,0,0,0,0,0,0,0,0\n")
    with pytest.raises(ExportError, match=r"(?s)scenario\.toml.*geo\.origin = \[95\.0, 5\.0\]: latitude"):
        export_tlogs(tmp_path, "ardupilot-guided", origin=results_origin(tmp_path))
    assert not (tmp_path / "mavlink" / "usv1.tlog").exists()
