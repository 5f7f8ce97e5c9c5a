"""The link on loopback sockets against a fake ArduPilot Rover: what goes over the wire, and when."""

import socket
import subprocess
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.clock import MonotonicClock
from bridge.config import BridgeConfig, LinkConfig
from bridge.hub import HeartbeatPump
from bridge.connection import LinkOpenError
from bridge.link import CommandRefused, CommandTimeout, HeartbeatTimeout, MavlinkLink, NotConfirmed
from bridge.params import AT_REST, PAPER_HULL_13M, AutopilotParams, RoverMode
from bridge.profiles import PROFILES
from bridge.sim_autopilot import FakeAutopilot
from bridge.stream import Bridge, BridgeStartError, Phase, start_links
from bridge.tlog import TlogWriter, read_tlog
from runtime.wire import TAU_DTYPE, Message, MsgType, TauFlag

CLOCK = MonotonicClock()
AUTOPILOT = AutopilotParams(wp_speed_m_s=4.0, thruster_spacing_m=4.0, thruster_max_force_n=5e4)
COMMANDS = dict(ack_timeout_s=0.2, attempts=5, confirm_timeout_s=1.0)
FAST_COMMANDS = dict(command_ack_timeout_s=0.2, confirm_timeout_s=1.0)


class ManualClock:
    def __init__(self, now_s=0.0):
        self.now = now_s

    def now_s(self):
        return self.now


def wait_until(predicate, timeout_s, what):
    """Poll `predicate` until it holds; fail naming `what` after `timeout_s`."""
    deadline_s = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline_s:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


def free_port(kind=socket.SOCK_DGRAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def link_config(url, **overrides):
    return LinkConfig(usv=overrides.pop("usv", 4), url=url, target_system=1, autopilot=AUTOPILOT, **overrides)


def tau_message(usv, tau_u, tau_r, flags=0):
    records = np.array([(usv, tau_u, tau_r, 0.0, flags)], dtype=TAU_DTYPE)
    return Message(MsgType.TAU, epoch_ns=0, step=0, t_s=0.0, wall_ns=0, records=records)


@pytest.fixture
def fake():
    with FakeAutopilot(heartbeat_period_s=0.1) as autopilot:
        yield autopilot


@pytest.fixture
def open_link():
    opened = []

    def open_(url, *, clock=CLOCK, **kwargs):
        link = MavlinkLink.open(link_config(url, **kwargs.pop("config", {})), clock=clock, **kwargs)
        opened.append(link)
        return link

    yield open_
    for link in opened:
        link.close()


def test_waits_for_the_vehicle_heartbeat(fake, open_link):
    link = open_link(fake.url)
    link.send_heartbeat()  # a udpin autopilot learns where we are from our first frame
    heartbeat = link.wait_heartbeat(2.0)
    assert (heartbeat.custom_mode, heartbeat.armed, heartbeat.count) == (RoverMode.MANUAL, False, 1)
    received = fake.wait_for(lambda m: m.get_type() == "HEARTBEAT", 1.0, "bridge HEARTBEAT").msg
    assert (received.get_srcSystem(), received.get_srcComponent()) == (255, 190)
    assert (received.type, received.autopilot) == (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID)


def test_silent_autopilot_gives_a_named_timeout(open_link):
    with FakeAutopilot(send_heartbeats=False) as silent:
        link = open_link(silent.url)
        link.send_heartbeat()
        started_s = time.monotonic()
        with pytest.raises(HeartbeatTimeout, match=rf"udpout:127\.0\.0\.1:{silent.port}: no HEARTBEAT from "
                                                    r"system 1 component 1 within 0\.3 s$"):
            link.wait_heartbeat(0.3)
        assert 0.3 <= time.monotonic() - started_s < 3.0  # not before its time; a loaded host may add some


def test_start_links_collects_every_failure(open_link):
    with FakeAutopilot(send_heartbeats=False) as silent, FakeAutopilot(
            heartbeat_period_s=0.1, command_results={mavlink2.MAV_CMD_DO_SET_MODE: mavlink2.MAV_RESULT_DENIED}) as denying:
        links = [open_link(silent.url, config={"usv": 0}), open_link(denying.url, config={"usv": 1})]
        pump = HeartbeatPump(links, CLOCK).start()
        config = BridgeConfig(profile="ardupilot-guided", links=tuple(link.config for link in links),
                              heartbeat_timeout_s=0.5, command_ack_timeout_s=0.2)
        with pytest.raises(BridgeStartError, match=r"(?s)2 of 2 MAVLink links failed to start:.*USV 0: .*no "
                                                   r"HEARTBEAT.*USV 1: .*refused MAV_CMD_DO_SET_MODE: DENIED") as info:
            start_links(links, config)
        pump.stop()
        assert info.value.no_heartbeat and not info.value.open_failed


def test_mode_change_retries_until_acknowledged_then_confirms_from_heartbeat(open_link):
    with FakeAutopilot(heartbeat_period_s=0.1, ignore_commands=2) as autopilot:
        link = open_link(autopilot.url)
        link.send_heartbeat()
        link.wait_heartbeat(2.0)
        heartbeat = link.set_mode(RoverMode.GUIDED, **COMMANDS)
        assert heartbeat.custom_mode == RoverMode.GUIDED == autopilot.mode
        commands = [r.msg for r in autopilot.messages("COMMAND_LONG")]
        assert [c.confirmation for c in commands] == [0, 1, 2]
        assert {(c.command, c.param1, c.param2, c.target_system, c.target_component) for c in commands} == {
            (mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15.0, 1, 1)}


def test_arming_is_confirmed_from_heartbeat(fake, open_link):
    link = open_link(fake.url)
    link.send_heartbeat()
    link.wait_heartbeat(2.0)
    assert link.arm(**COMMANDS).armed
    (command,) = [r.msg for r in fake.messages("COMMAND_LONG")]
    assert (command.command, command.param1) == (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)


def test_no_ack_at_all_is_a_command_timeout(open_link):
    with FakeAutopilot(heartbeat_period_s=0.1, ignore_commands=99) as deaf:
        link = open_link(deaf.url)
        link.send_heartbeat()
        link.wait_heartbeat(2.0)
        with pytest.raises(CommandTimeout, match=r"no COMMAND_ACK for MAV_CMD_DO_SET_MODE from vehicle 1 "
                                                 r"after 3 attempts 0\.1 s apart"):
            link.set_mode(RoverMode.HOLD, ack_timeout_s=0.1, attempts=3, confirm_timeout_s=1.0)
        assert [r.msg.confirmation for r in deaf.messages("COMMAND_LONG")] == [0, 1, 2]


@pytest.mark.parametrize("result", ["DENIED", "FAILED", "UNSUPPORTED", "TEMPORARILY_REJECTED"])
def test_refusals_are_reported_by_name(open_link, result):
    code = getattr(mavlink2, f"MAV_RESULT_{result}")
    with FakeAutopilot(heartbeat_period_s=0.1, command_results={mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: code}) as ap:
        link = open_link(ap.url)
        link.send_heartbeat()
        link.wait_heartbeat(2.0)
        with pytest.raises(CommandRefused, match=rf"vehicle 1 refused MAV_CMD_COMPONENT_ARM_DISARM: {result}$") as info:
            link.arm(**COMMANDS)
        assert (info.value.result, info.value.result_name) == (code, result)
        assert len(ap.messages("COMMAND_LONG")) == 1  # a refusal is an answer: no retry


def test_accepted_but_not_applied_is_not_confirmed(open_link):
    with FakeAutopilot(heartbeat_period_s=0.1, apply_commands=False) as liar:
        link = open_link(liar.url)
        link.send_heartbeat()
        link.wait_heartbeat(2.0)
        with pytest.raises(NotConfirmed, match=r"accepted GUIDED but its HEARTBEAT shows MANUAL after 0\.5 s"):
            link.set_mode(RoverMode.GUIDED, ack_timeout_s=0.2, attempts=1, confirm_timeout_s=0.5)


def test_statustext_is_shown_and_recorded(fake, open_link, tmp_path, caplog):
    seen = []
    tlog = TlogWriter(tmp_path / "usv4.tlog")
    link = open_link(fake.url, tlog=tlog, on_statustext=lambda usv, status: seen.append((usv, status.text)))
    link.send_heartbeat()
    link.wait_heartbeat(2.0)
    fake.statustext("PreArm: Throttle below failsafe", mavlink2.MAV_SEVERITY_CRITICAL)
    wait_until(lambda: seen, 2.0, "STATUSTEXT callback")
    assert seen == [(4, "PreArm: Throttle below failsafe")]
    assert [(s.severity, s.text) for s in link.statustexts] == [(2, "PreArm: Throttle below failsafe")]
    assert "USV 4 says: PreArm: Throttle below failsafe" in caplog.text
    link.close()
    tlog.close()
    texts = [m.text for _, m in read_tlog(tmp_path / "usv4.tlog") if m.get_type() == "STATUSTEXT"]
    assert texts == ["PreArm: Throttle below failsafe"]


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_peer_decodes_each_profile_with_the_mapped_fields(fake, open_link, name):
    profile = PROFILES[name]
    link = open_link(fake.url)
    link.send_heartbeat()
    link.wait_heartbeat(2.0)
    sent = profile.setpoint(6e4, 4e4, AT_REST, PAPER_HULL_13M, AUTOPILOT, target_system=1,
                            target_component=1, time_boot_ms=link.time_boot_ms())
    link.send(sent)
    got = fake.wait_for(lambda m: m.get_type() == profile.message_type, 2.0, profile.message_type).msg
    expected = {
        # 6e4 / 21500 = 2.7907 m/s over WP_SPEED 4; 4e4 / 8.02e6 rad/s
        "ardupilot-guided": {"thrust": 6e4 / 21500 / 4.0, "body_yaw_rate": 4e4 / 8.02e6, "type_mask": 131},
        # throttle 6e4 / 1e6: 1530 + 0.06 * 370 = 1552 us, z = ceil(2000 (1552 - 1100) / 800) - 1000;
        # steering 4e4 / 1e9: the deadzone's edge, 1530 us, y = ceil(2000 * 430 / 800) - 1000
        "ardupilot-manual": {"z": 130, "y": 75, "target": 1},
        # T_L = 4e4, T_R = 2e4 of 5e4: steering 0.2, throttle 0.6 beyond the 30 us deadzone, 370 us span
        "differential-thrust": {"chan1_raw": 1604, "chan3_raw": 1752, "chan2_raw": 65535},
    }[name]
    np.testing.assert_allclose([getattr(got, key) for key in expected], list(expected.values()), rtol=1e-6)
    assert (got.get_srcSystem(), got.get_srcComponent()) == (255, 190)
    assert fake.bad_frames == 0


def test_udpin_and_tcp_transports(open_link):
    port = free_port()
    link = open_link(f"udpin:127.0.0.1:{port}")
    with FakeAutopilot(f"udpout:127.0.0.1:{port}", heartbeat_period_s=0.1):
        assert link.wait_heartbeat(2.0).count >= 1
        assert link.set_mode(RoverMode.HOLD, **COMMANDS).custom_mode == RoverMode.HOLD
    with FakeAutopilot("tcpin:127.0.0.1:0", heartbeat_period_s=0.1) as listening:
        link = open_link(listening.url)
        link.send_heartbeat()
        assert link.set_mode(RoverMode.GUIDED, **COMMANDS).custom_mode == listening.mode == RoverMode.GUIDED
    wait_until(lambda: link.lost is not None, 2.0, "the closed TCP connection to be noticed")
    assert "connection closed by the vehicle" in link.lost


def test_bad_connections_are_named():
    port = free_port(socket.SOCK_STREAM)
    with pytest.raises(LinkOpenError, match=rf"cannot open tcp:127\.0\.0\.1:{port}: .*[Rr]efused"):
        MavlinkLink.open(link_config(f"tcp:127.0.0.1:{port}"), clock=CLOCK)
    with pytest.raises(LinkOpenError, match=r"cannot open serial:/dev/ttyUSB9,57600: "):
        MavlinkLink.open(link_config("serial:/dev/ttyUSB9,57600"), clock=CLOCK)


def test_stale_tau_gives_zero_setpoints_then_hold(fake, open_link):
    clock = ManualClock(50.0)
    link = open_link(fake.url, clock=clock)
    link.send_heartbeat()
    link.wait_heartbeat(2.0)
    config = BridgeConfig(profile="ardupilot-guided", links=(link.config,), staleness_timeout_s=0.25,
                          **FAST_COMMANDS)
    bridge = Bridge(config, [link], start_s=50.0)
    streamer = bridge.streamers[4]
    for tick in range(4):  # fresh tau at 10 Hz
        clock.now = 50.0 + tick * 0.1
        bridge.receive_tau(tau_message(4, 43e3, 4.01e6), received_s=clock.now)
        assert bridge.step(clock.now) == pytest.approx(clock.now + 0.1)
    assert streamer.phase is Phase.STREAMING
    for tick in range(4, 7):  # tau stops at 50.3 s: 0.1 and 0.2 s old are fresh, 0.3 s old is stale
        clock.now = 50.0 + tick * 0.1
        bridge.step(clock.now)
    assert streamer.phase is Phase.HOLDING
    hold = fake.wait_for(lambda m: m.get_type() == "COMMAND_LONG", 2.0, "the HOLD request")
    streamer.hold.result(timeout=2.0)
    assert streamer.held and link.heartbeat.custom_mode == RoverMode.HOLD
    setpoints = fake.messages("SET_ATTITUDE_TARGET")
    assert [(round(r.msg.thrust, 6), round(r.msg.body_yaw_rate, 6)) for r in setpoints] == \
        [(0.5, 0.5)] * 6 + [(0.0, 0.0)]
    assert setpoints[-1].received_s <= hold.received_s
    assert (hold.msg.command, hold.msg.param2) == (mavlink2.MAV_CMD_DO_SET_MODE, RoverMode.HOLD)
    clock.now = 50.7  # still held, still zero, no second HOLD request
    bridge.step(clock.now)
    fake.wait_for(lambda m: m.get_type() == "SET_ATTITUDE_TARGET" and m.thrust == 0.0, 2.0, "zero setpoint",
                  start=fake.received.index(setpoints[-1]) + 1)
    assert len(fake.messages("COMMAND_LONG")) == 1


def test_safe_stop_flag_holds_at_once(fake, open_link):
    link = open_link(fake.url)
    link.send_heartbeat()
    link.wait_heartbeat(2.0)
    config = BridgeConfig(profile="ardupilot-manual", links=(link.config,), **FAST_COMMANDS)
    bridge = Bridge(config, [link], start_s=0.0)
    bridge.receive_tau(tau_message(4, 5e5, 0.0), received_s=0.0)
    bridge.step(0.0)
    bridge.receive_tau(tau_message(4, 5e5, 0.0, flags=TauFlag.SAFE_STOP), received_s=0.1)
    bridge.step(0.1)
    bridge.streamers[4].hold.result(timeout=2.0)
    # throttle 0.5: 1530 + 185 = 1715 us, z = ceil(2000 * 615 / 800) - 1000 = 538
    assert [r.msg.z for r in fake.messages("MANUAL_CONTROL")] == [538, 0]
    assert bridge.shutdown() == {}  # already held: zero setpoint and disarming, no second HOLD request
    assert [(r.msg.command, r.msg.param1) for r in fake.messages("COMMAND_LONG")] == [
        (mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
        (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)]


def test_heartbeat_holds_at_1_hz_while_setpoints_stream_at_10_hz_and_a_command_blocks(open_link):
    with FakeAutopilot(heartbeat_period_s=0.1, ignore_commands=99) as deaf:
        link = open_link(deaf.url)
        pump = HeartbeatPump([link], CLOCK).start()
        link.wait_heartbeat(2.0)
        bridge = Bridge(BridgeConfig(profile="ardupilot-guided", links=(link.config,)), [link], CLOCK.now_s())
        stop = threading.Event()

        def stream():
            while not stop.is_set():
                now_s = CLOCK.now_s()
                bridge.receive_tau(tau_message(4, 43e3, 0.0), received_s=now_s)
                stop.wait(max(0.0, bridge.step(now_s) - CLOCK.now_s()))

        streamer = threading.Thread(target=stream)
        streamer.start()
        # The link's command thread is stuck waiting for acks that never come, for 3.2 s.
        blocked = link.submit(link.command_long, mavlink2.MAV_CMD_DO_SET_MODE, (1.0, 15.0), ack_timeout_s=0.8,
                              attempts=4)
        with pytest.raises(CommandTimeout):
            blocked.result(timeout=10.0)
        stop.set()
        streamer.join()
        pump.stop()
    heartbeats = [r.received_s for r in deaf.messages("HEARTBEAT", src_system=255)]
    setpoints = [r.received_s for r in deaf.messages("SET_ATTITUDE_TARGET")]
    # Over >= 3 s: a heartbeat or a setpoint held up by the command would leave a gap of 3.2 s.
    # The bounds leave room for a loaded host's scheduling (hundreds of ms at load 7-10), and
    # the median shows each keeps its own period.
    assert len(heartbeats) >= 3 and len(setpoints) >= 20
    assert np.max(np.diff(heartbeats)) < 1.8 and np.median(np.diff(heartbeats)) == pytest.approx(1.0, abs=0.05)
    assert np.max(np.diff(setpoints)) < 0.8 and np.median(np.diff(setpoints)) == pytest.approx(0.1, abs=0.02)
    np.testing.assert_allclose(np.mean(np.diff(setpoints)), 0.1, atol=0.005)


def test_tlog_of_a_run_decodes_per_system_id(fake, open_link, tmp_path):
    path = tmp_path / "mavlink" / "usv4.tlog"
    tlog = TlogWriter(path)
    started_us = time.time_ns() // 1000
    link = open_link(fake.url, tlog=tlog)
    link.send_heartbeat()
    link.wait_heartbeat(2.0)
    link.set_mode(RoverMode.GUIDED, **COMMANDS)
    profile = PROFILES["ardupilot-guided"]
    for _ in range(5):
        link.send(profile.setpoint(43e3, 4.01e6, AT_REST, PAPER_HULL_13M, AUTOPILOT, target_system=1,
                                   target_component=1, time_boot_ms=link.time_boot_ms()))
    fake.wait_for(lambda m: m.get_type() == "SET_ATTITUDE_TARGET", 2.0, "setpoints")
    link.close()
    tlog.close()
    finished_us = time.time_ns() // 1000
    messages = read_tlog(path)
    by_system = {}
    for _, msg in messages:
        by_system.setdefault(msg.get_srcSystem(), set()).add(msg.get_type())
    assert by_system[255] == {"HEARTBEAT", "COMMAND_LONG", "SET_ATTITUDE_TARGET"}
    assert {"HEARTBEAT", "COMMAND_ACK"} <= by_system[1]
    thrusts = [msg.thrust for _, msg in messages if msg.get_type() == "SET_ATTITUDE_TARGET"]
    assert thrusts == [0.5] * 5
    stamps = [stamp for stamp, _ in messages]
    assert stamps == sorted(stamps) and started_us - 4 <= stamps[0] and stamps[-1] <= finished_us
    dump = subprocess.run(["mavlogdump.py", "--types", "SET_ATTITUDE_TARGET", str(path)], capture_output=True,
                          text=True, timeout=30)
    assert dump.returncode == 0 and dump.stdout.count("SET_ATTITUDE_TARGET {") == 5


def shut_down(vehicle, open_link, **config):
    """Stream one tau to `vehicle` (armed), then shut the bridge down; the failures and the events."""
    events = []
    link = open_link(vehicle.url)
    link.send_heartbeat()
    link.wait_heartbeat(2.0)
    vehicle.armed = True
    bridge = Bridge(BridgeConfig(profile="ardupilot-guided", links=(link.config,), **FAST_COMMANDS, **config),
                    [link], start_s=0.0, on_event=events.append)
    bridge.receive_tau(tau_message(4, 43e3, 0.0), received_s=0.0)
    bridge.step(0.0)
    return bridge.shutdown(), events


def commands(vehicle):
    """The COMMAND_LONGs the vehicle got, a retry (its confirmation counter up) counted once: on a loaded
    machine an ACK can come after the retry timer, and the link then sends the command again."""
    sent = []
    for r in vehicle.messages("COMMAND_LONG"):
        command = (r.msg.command, r.msg.param1 if r.msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
                   else r.msg.param2)
        if not (sent and sent[-1] == command and r.msg.confirmation > 0):
            sent.append(command)
    return sent


HOLD = (mavlink2.MAV_CMD_DO_SET_MODE, RoverMode.HOLD)
DISARM = (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)


def test_shutdown_disarms_once_hold_is_confirmed(fake, open_link):
    errors, events = shut_down(fake, open_link)
    assert errors == {} and not fake.armed and fake.mode == RoverMode.HOLD
    assert commands(fake) == [HOLD, DISARM]
    # The events come from the command thread and the caller's: their order between the two is not fixed,
    # and a future's callbacks run just after its waiters wake.
    wait_until(lambda: {"event": "disarm", "usv": 4, "result": "confirmed"} in events, 2.0, "the disarm event")
    assert sorted((e["event"], e["result"]) for e in events if e["event"] in ("hold", "disarm")) == [
        ("disarm", "confirmed"), ("disarm", "requested"), ("hold", "confirmed"), ("hold", "requested")]


def test_a_refused_disarm_is_reported_like_a_refused_hold(open_link):
    with FakeAutopilot(heartbeat_period_s=0.1, command_results={
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: mavlink2.MAV_RESULT_DENIED}) as vehicle:
        errors, events = shut_down(vehicle, open_link)
    assert list(errors) == [4] and isinstance(errors[4], CommandRefused)
    assert str(errors[4]).endswith("vehicle 1 refused MAV_CMD_COMPONENT_ARM_DISARM: DENIED")
    assert vehicle.armed
    wait_until(lambda: {"event": "disarm", "usv": 4, "result": "failed", "error": str(errors[4])} in events, 2.0,
               "the failed disarm event")


def test_no_disarm_without_hold_or_when_not_asked(open_link):
    with FakeAutopilot(heartbeat_period_s=0.1, command_results={
            mavlink2.MAV_CMD_DO_SET_MODE: mavlink2.MAV_RESULT_FAILED}) as vehicle:
        errors, _ = shut_down(vehicle, open_link)
    assert "refused MAV_CMD_DO_SET_MODE: FAILED" in str(errors[4])
    assert commands(vehicle) == [HOLD] and vehicle.armed  # a vehicle not in HOLD is not disarmed
    with FakeAutopilot(heartbeat_period_s=0.1) as vehicle:
        errors, _ = shut_down(vehicle, open_link, disarm_at_end=False)
    assert errors == {} and commands(vehicle) == [HOLD] and vehicle.armed
