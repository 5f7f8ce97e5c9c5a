"""The bridge node end to end over Zenoh (loopback, no scouting), and its command-line entry points."""

import argparse
import json
from contextlib import contextmanager
import socket
import threading
import time

import numpy as np
import pytest
import zenoh
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.config import parse_bridge_config
from bridge.node import EXIT_CONFIG, EXIT_NO_HEARTBEAT, EXIT_OK, main
from usv_swarm.cli.bridge import (add_bridge_arguments, add_export_arguments, run_export_from_args, run_from_args,
                                  zenoh_config)
from bridge.params import RoverMode, VesselState
from bridge.sim_autopilot import FakeAutopilot
from bridge.tlog import read_tlog
from runtime.wire import TAU_DTYPE, Keys, MsgType, decode, encode

SWARM = "bridgetest"
KEYS = Keys(SWARM)


def free_tcp_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s, what):
    deadline_s = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline_s:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def tau_payload(step, usv, tau_u, tau_r):
    records = np.array([(usv, tau_u, tau_r, 0.0, 0), (usv + 1, 1e5, 0.0, 0.0, 0)], dtype=TAU_DTYPE)
    return encode(MsgType.TAU, records, epoch_ns=123, step=step, t_s=0.1 * step, wall_ns=time.time_ns())


@contextmanager
def bridge_node(port: int, config, out_dir):
    """The bridge node's `main` on a thread of its own, connected to the test's session on `port`.

    Yields the list its failures go to; at exit the node is stopped and must have ended cleanly.
    """
    stop, failures = threading.Event(), []

    def run_bridge():
        try:
            main(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"], listen=[], config_file=None), SWARM, config,
                 out_dir, stop=stop)
        except Exception as exc:  # reported by the test thread
            failures.append(exc)

    bridge = threading.Thread(target=run_bridge)
    bridge.start()
    try:
        yield failures
    finally:
        stop.set()
        bridge.join(20.0)
    assert not bridge.is_alive() and failures == []


def test_node_streams_mapped_tau_publishes_telemetry_and_holds_when_tau_stops(tmp_path):
    port = free_tcp_port()
    boat = VesselState(x=5.0, y=-2.0, psi=0.3, u=1.5, v=0.1, r=0.02)
    events, states, alive = [], [], threading.Event()
    with FakeAutopilot(heartbeat_period_s=0.1, telemetry_state=boat, params={"WP_SPEED": 4.0}) as autopilot, \
            zenoh.open(zenoh_config(connect=[], listen=[f"tcp/127.0.0.1:{port}"], config_file=None)) as session:
        session.declare_subscriber(KEYS.event("bridge", "bridge"), lambda s: events.append(json.loads(s.payload.to_bytes())))
        session.declare_subscriber(KEYS.state("bridge"), lambda s: states.append(decode(s.payload.to_bytes())))
        session.liveliness().declare_subscriber(KEYS.alive("bridge", "bridge"), lambda s: alive.set())
        config = parse_bridge_config({
            "profile": "ardupilot-guided", "staleness_timeout_s": 0.4, "command_ack_timeout_s": 0.3,
            "confirm_timeout_s": 1.0, "autopilot": {"wp_speed_m_s": 4.0},
            "links": [{"usv": 7, "url": autopilot.url, "target_system": 1, "telemetry": True}],
        }, "test.toml")
        with bridge_node(port, config, tmp_path) as failures:
            assert alive.wait(10.0), f"bridge never became alive: {failures}"
            assert autopilot.mode == RoverMode.GUIDED  # set and confirmed before the token
            # tau through the hull at the boat's own telemetry state (coupling terms of Eq. 1):
            # u_sp = (43000 + 177.9e3 * 0.1 * 0.02) / 21500, r_sp = (4.01e6 - 57.9e3 * 1.5 * 0.1) / 8.02e6
            expected = np.array([43355.8 / 21500 / 4.0, 4001315.0 / 8.02e6])
            publishing = threading.Event()
            publishing.set()

            def publish_tau():
                step = 0
                while publishing.is_set():
                    session.put(KEYS.tau, tau_payload(step, 7, 43e3, 4.01e6))
                    step += 1
                    time.sleep(0.05)  # the controller's 20 Hz, not a synchronisation

            publisher = threading.Thread(target=publish_tau)
            publisher.start()
            mapped = autopilot.wait_for(
                lambda m: m.get_type() == "SET_ATTITUDE_TARGET"
                and np.allclose([m.thrust, m.body_yaw_rate], expected, rtol=1e-5), 10.0, "the mapped setpoint")
            publishing.clear()
            publisher.join()
            hold = autopilot.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.param2 == RoverMode.HOLD,
                                      5.0, "the HOLD request")
            wait_until(lambda: autopilot.mode == RoverMode.HOLD, 5.0, "HOLD")
            between = autopilot.received[autopilot.received.index(mapped):autopilot.received.index(hold)]
            last_setpoint = [r.msg for r in between if r.msg.get_type() == "SET_ATTITUDE_TARGET"][-1]
            assert (last_setpoint.thrust, last_setpoint.body_yaw_rate) == (0.0, 0.0)
            wait_until(lambda: states, 5.0, "a telemetry STATE")
            (record,) = states[-1].records
            assert record["usv"] == 7 and states[-1].epoch_ns == 123  # the run's epoch, from its TAU
            np.testing.assert_allclose([record[f] for f in ("x", "y", "psi", "u", "v", "r")],
                                       [5.0, -2.0, 0.3, 1.5, 0.1, 0.02], rtol=1e-6)
            wait_until(lambda: {"event": "hold", "usv": 7, "result": "confirmed"} in events, 5.0,
                       "the HOLD confirmed event")
        assert {"event": "streaming", "usv": 7} in events
    assert autopilot.bad_frames == 0  # the peer decoded every frame the bridge sent
    requests = [r.msg for r in autopilot.messages("COMMAND_LONG")]
    assert [(c.command, c.param1) for c in requests if c.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL] == [
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 32.0), (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 33.0),
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 30.0)]
    logged = {msg.get_type() for _, msg in read_tlog(tmp_path / "mavlink" / "usv7.tlog") if msg.get_srcSystem() == 255}
    assert logged == {"HEARTBEAT", "PARAM_REQUEST_READ", "COMMAND_LONG", "SET_ATTITUDE_TARGET"}


def write_scenario(path, url, **bridge):
    lines = ["[bridge]"] + [f"{key} = {json.dumps(value)}" for key, value in bridge.items()]
    lines += ["[[bridge.links]]", "usv = 0", f'url = "{url}"', "target_system = 1"]
    path.write_text("\n".join(lines) + "\n")


def node_args(*argv):
    return add_bridge_arguments(argparse.ArgumentParser()).parse_args([str(a) for a in argv])


def test_cli_silent_vehicle_exits_with_its_own_code(tmp_path, capsys):
    with FakeAutopilot(send_heartbeats=False) as silent:
        url = silent.url
        write_scenario(tmp_path / "s.toml", url, profile="ardupilot-guided", heartbeat_timeout_s=0.3)
        code = run_from_args(node_args(tmp_path / "s.toml", "--out", tmp_path, "--listen",
                                       f"tcp/127.0.0.1:{free_tcp_port()}"))
    assert code == EXIT_NO_HEARTBEAT
    assert f"USV 0: {url}: no HEARTBEAT from system 1 component 1 within 0.3 s" in capsys.readouterr().err


def test_cli_vehicle_unlike_the_scenario_exits_with_the_config_code(tmp_path, capsys):
    with FakeAutopilot(heartbeat_period_s=0.1) as autopilot:  # WP_SPEED 2 m/s, as Rover's default
        url = autopilot.url
        path = tmp_path / "s.toml"
        write_scenario(path, url, profile="ardupilot-guided", command_ack_timeout_s=0.3)
        path.write_text(path.read_text() + "[bridge.links.autopilot]\nwp_speed_m_s = 4.0\n")
        code = run_from_args(node_args(path, "--out", tmp_path, "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"))
        assert autopilot.messages("COMMAND_LONG") == []  # refused before any mode change
    assert code == EXIT_CONFIG
    assert (f"USV 0: {url}: vehicle 1 is not the boat the scenario describes: WP_SPEED = 2 on the vehicle, "
            "wp_speed_m_s = 4 in the scenario") in capsys.readouterr().err


def test_cli_bad_config_exits_with_the_config_code(tmp_path, capsys):
    write_scenario(tmp_path / "s.toml", "udpout:127.0.0.1:14550", profile="ardupilot-guided", own_system=0)
    assert run_from_args(node_args(tmp_path / "s.toml")) == EXIT_CONFIG
    assert "bridge.own_system = 0: MAVLink system id must be in 1..255" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        node_args(tmp_path / "s.toml", "--profile", "px4")  # argparse lists the choices


def test_cli_export(tmp_path, capsys):
    (tmp_path / "trajectory.csv").write_text("t,usv,x,y,psi,u,v,r,tau_u,tau_r,psi_err\n0,2,0,0,0,0,0,0,1e5,0,0\n")
    args = add_export_arguments(argparse.ArgumentParser()).parse_args(
        [str(tmp_path), "--profile", "ardupilot-manual"])
    assert run_export_from_args(args) == EXIT_OK
    assert capsys.readouterr().out.strip() == str(tmp_path / "mavlink" / "usv2.tlog")


ZERO_FIELDS = {"ardupilot-guided": ("SET_ATTITUDE_TARGET", {"thrust": 0.0, "body_yaw_rate": 0.0}),
               "ardupilot-manual": ("MANUAL_CONTROL", {"y": 0, "z": 0}),
               "differential-thrust": ("RC_CHANNELS_OVERRIDE", {"chan1_raw": 1500, "chan3_raw": 1500})}


@pytest.mark.parametrize("profile", sorted(ZERO_FIELDS))
def test_node_sends_the_zero_setpoint_for_a_nan_tau(tmp_path, profile):
    """Issue 10: a NaN tau on the standalone node used to go out as full thrust and full turn rate."""
    port = free_tcp_port()
    events = []
    message_type, zero = ZERO_FIELDS[profile]
    twin_thrusters = {"SERVO1_FUNCTION": 73, "SERVO3_FUNCTION": 74}  # used by differential-thrust only
    with FakeAutopilot(heartbeat_period_s=0.1, params=twin_thrusters) as autopilot, \
            zenoh.open(zenoh_config(connect=[], listen=[f"tcp/127.0.0.1:{port}"], config_file=None)) as session:
        session.declare_subscriber(KEYS.event("bridge", "bridge"), lambda s: events.append(json.loads(s.payload.to_bytes())))
        alive = threading.Event()
        session.liveliness().declare_subscriber(KEYS.alive("bridge", "bridge"), lambda s: alive.set())
        config = parse_bridge_config({
            "profile": profile, "staleness_timeout_s": 5.0, "autopilot": {"thruster_spacing_m": 4.0,
                                                                          "thruster_max_force_n": 5e4},
            "links": [{"usv": 7, "url": autopilot.url, "target_system": 1}]}, "test.toml")
        with bridge_node(port, config, tmp_path) as failures:
            assert alive.wait(10.0), f"bridge never became alive: {failures}"
            deadline = time.monotonic() + 10.0
            while not any(e["event"] == "setpoint_refused" for e in events) and time.monotonic() < deadline:
                session.put(KEYS.tau, tau_payload(0, 7, float("nan"), 4.01e6))
                time.sleep(0.05)
            wait_until(lambda: len(autopilot.messages(message_type)) >= 3, 5.0, "setpoints")
    refused = [e for e in events if e["event"] == "setpoint_refused"]
    assert refused and refused[0]["usv"] == 7 and "not finite" in refused[0]["reason"]
    sent = [r.msg for r in autopilot.messages(message_type)]
    assert sent and all({k: getattr(m, k) for k in zero} == zero for m in sent)


def test_node_config_has_no_multicast_scouting_unless_a_file_asks(tmp_path):
    """Issue 10: with no endpoints the standalone bridge used to keep Zenoh's multicast scouting on."""
    conf = zenoh_config(connect=[], listen=[], config_file=None)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    asked = tmp_path / "z.json5"
    asked.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    assert json.loads(zenoh_config(connect=[], listen=[], config_file=str(asked)).get_json(
        "scouting/multicast/enabled")) is True
