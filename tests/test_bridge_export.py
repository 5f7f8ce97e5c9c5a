"""Offline export of a finished run's trajectory.csv to .tlog files, in simulated time."""

from collections import Counter

import numpy as np
import pytest

from bridge.config import parse_bridge_config
from bridge.export import EXPORT_EPOCH_US, ExportError, export_tlogs
from bridge.params import RoverMode
from bridge.profiles import UnknownProfileError
from bridge.tlog import read_tlog

DT_S = 0.05
END_S = 2.0


def write_trajectory(directory, usvs=(0, 3)):
    """Rows every 50 ms to 2 s; tau_u ramps with time so that each setpoint shows which row it came from."""
    lines = ["t,usv,x,y,psi,u,v,r,tau_u,tau_r,psi_err"]
    for step in range(round(END_S / DT_S) + 1):
        t_s = step * DT_S
        for usv in usvs:
            lines.append(f"{t_s:.2f},{usv},{10 * t_s},{usv},0.5,1.0,0.0,0.0,{1000 * step},4.01e6,0.0")
    (directory / "trajectory.csv").write_text("\n".join(lines) + "\n")


def test_export_writes_the_bridge_and_vehicle_messages_at_their_rates(tmp_path):
    write_trajectory(tmp_path)
    written = export_tlogs(tmp_path, "ardupilot-guided")
    assert written == [tmp_path / "mavlink" / "usv0.tlog", tmp_path / "mavlink" / "usv3.tlog"]
    messages = read_tlog(written[1])
    counts = Counter((msg.get_srcSystem(), msg.get_type()) for _, msg in messages)
    # 21 ticks at 10 Hz (t = 0..2 s), then a zero setpoint and HOLD at 2.1 s; heartbeats at t = 0..3 s.
    assert counts == {(255, "HEARTBEAT"): 4, (255, "SET_ATTITUDE_TARGET"): 22, (255, "COMMAND_LONG"): 1,
                      (4, "HEARTBEAT"): 4, (4, "LOCAL_POSITION_NED"): 21, (4, "ATTITUDE"): 21}
    stamps = [stamp for stamp, _ in messages]
    assert stamps[0] == EXPORT_EPOCH_US and stamps == sorted(stamps)
    setpoints = [(stamp, msg) for stamp, msg in messages if msg.get_type() == "SET_ATTITUDE_TARGET"]
    assert [stamp - EXPORT_EPOCH_US for stamp, _ in setpoints] == [100_000 * k for k in range(22)]
    # Tick k at t = 0.1 k s holds row 2k: tau_u = 2000 k N at u = 1 m/s, so u_sp = 2000 k / 21500 m/s.
    thrusts = np.array([msg.thrust for _, msg in setpoints])
    np.testing.assert_allclose(thrusts[:21], np.arange(21) * 2000 / 21500 / 2.0, rtol=1e-6)
    assert thrusts[21] == 0.0 and setpoints[21][1].body_yaw_rate == 0.0
    assert all(msg.target_system == 4 for _, msg in setpoints)
    modes = [msg.custom_mode for _, msg in messages if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 4]
    assert modes == [RoverMode.GUIDED] * 3 + [RoverMode.HOLD]
    positions = [msg for _, msg in messages if msg.get_type() == "LOCAL_POSITION_NED"]
    np.testing.assert_allclose([p.x for p in positions], np.arange(21) * 1.0, rtol=1e-6)


def test_export_is_deterministic(tmp_path):
    write_trajectory(tmp_path)
    first = [path.read_bytes() for path in export_tlogs(tmp_path, "ardupilot-manual")]
    second = [path.read_bytes() for path in export_tlogs(tmp_path, "ardupilot-manual")]
    assert first == second


def test_export_uses_the_bridge_config_for_ids_rates_and_parameters(tmp_path):
    write_trajectory(tmp_path, usvs=(3,))
    config = parse_bridge_config({
        "profile": "ardupilot-guided",
        "autopilot": {"thruster_spacing_m": 4.0, "thruster_max_force_n": 5e4},
        "links": [{"usv": 3, "url": "udpout:10.0.0.3:14550", "target_system": 42, "own_system": 250,
                   "stream_rate_hz": 5}],
    }, "scenario.toml")
    (path,) = export_tlogs(tmp_path, "differential-thrust", config)
    counts = Counter((msg.get_srcSystem(), msg.get_type()) for _, msg in read_tlog(path))
    assert counts[250, "RC_CHANNELS_OVERRIDE"] == 11 + 1 and counts[42, "LOCAL_POSITION_NED"] == 11


def test_export_errors_name_the_problem(tmp_path):
    (tmp_path / "trajectory.csv").write_text("t,usv,x,y,psi\n0,0,0,0,0\n")
    with pytest.raises(ExportError, match=r"trajectory\.csv: missing columns u, v, r, tau_u, tau_r"):
        export_tlogs(tmp_path, "ardupilot-guided")
    write_trajectory(tmp_path)
    with pytest.raises(ExportError, match=r"profile 'differential-thrust' needs thruster_spacing_m, "
                                          r"thruster_max_force_n for USV 0"):
        export_tlogs(tmp_path, "differential-thrust")
    with pytest.raises(UnknownProfileError, match="unknown mapping profile 'guided'"):
        export_tlogs(tmp_path, "guided")
    with pytest.raises(ExportError, match=r"No such file"):
        export_tlogs(tmp_path / "nowhere", "ardupilot-guided")
