"""Mapping profiles, telemetry and timers as pure functions: hand-computed values, no sockets."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.clock import PeriodicTimer
from bridge.hub import HeartbeatPump
from bridge.params import AT_REST, PAPER_HULL_13M, AutopilotParams, RcChannel, RoverMode, VesselState
from ardupilot_rc import manual_override_pwm, pwm_to_angle
from bridge.profiles import (GUIDED_TYPE_MASK, PROFILES, UnknownProfileError, ardupilot_guided,
                             ardupilot_manual, differential_thrust, get_profile, manual_control_axis, rc_pwm_us,
                             thruster_forces)
from bridge.telemetry import state_from_telemetry, telemetry_messages

HULL = PAPER_HULL_13M
TARGETS = dict(target_system=3, target_component=1, time_boot_ms=1234)
GUIDED = AutopilotParams(wp_speed_m_s=4.0)
TWIN = AutopilotParams(thruster_spacing_m=4.0, thruster_max_force_n=5e4)


def guided(tau_u, tau_r, state=AT_REST, autopilot=GUIDED):
    return ardupilot_guided(tau_u, tau_r, state, HULL, autopilot, **TARGETS)


def test_guided_at_rest_is_steady_state_speed_and_yaw_rate():
    # u = 43000 / 21500 = 2 m/s -> thrust 2 / 4; r = 4.01e6 / 8.02e6 = 0.5 rad/s
    msg = guided(43e3, 4.01e6)
    assert msg.type_mask == GUIDED_TYPE_MASK == 0b1000_0011
    assert (msg.target_system, msg.target_component, msg.time_boot_ms) == (3, 1, 1234)
    assert list(msg.q) == [1.0, 0.0, 0.0, 0.0]
    np.testing.assert_allclose([msg.thrust, msg.body_yaw_rate], [0.5, 0.5], rtol=1e-12)


def test_guided_keeps_the_coupling_terms_of_eq1():
    # u_sp = (43000 + 177.9e3 * 0.1 * 0.05) / 21500;  r_sp = (4.01e6 + (120e3 - 177.9e3) * 1.0 * 0.1) / 8.02e6
    msg = guided(43e3, 4.01e6, VesselState(u=1.0, v=0.1, r=0.05))
    np.testing.assert_allclose(msg.thrust, 43889.5 / 21500 / 4.0, rtol=1e-12)
    np.testing.assert_allclose(msg.body_yaw_rate, 4004210.0 / 8.02e6, rtol=1e-12)


def test_guided_with_the_autopilot_response_time_reproduces_the_commanded_acceleration():
    # u' = (43000 - 21500 * 1.0) / 120e3 held for 2 s on top of u = 1 m/s
    msg = guided(43e3, 0.0, VesselState(u=1.0), AutopilotParams(wp_speed_m_s=4.0, speed_response_s=2.0))
    np.testing.assert_allclose(msg.thrust, (1.0 + 2.0 * 21500 / 120e3) / 4.0, rtol=1e-12)


def test_guided_clips_to_wp_speed_and_turn_rate_limit():
    msg = guided(-1e6, 1e9)
    assert msg.thrust == -1.0
    np.testing.assert_allclose(msg.body_yaw_rate, math.radians(120.0), rtol=1e-12)
    assert guided(5e6, -5e9).thrust == 1.0  # beyond saturation too


def test_manual_is_tau_over_saturation_on_y_and_z():
    # RC 1100/1500/1900, deadzone 30. Throttle 0.25: 1530 + 0.25 * 370 = 1622.5 -> 1622 us, reached by
    # z = ceil(2000 (1622 - 1100) / 800) - 1000 = 305. Steering -0.3: 1470 - 0.3 * 370 = 1359 us,
    # y = ceil(2000 * 259 / 800) - 1000 = -352 (1100 + 800 * 648 / 2000 = 1359.2 -> 1359).
    msg = ardupilot_manual(2.5e5, -3e8, AT_REST, HULL, GUIDED, **TARGETS)
    assert (msg.target, msg.y, msg.z) == (3, -352, 305)
    assert msg.x == msg.r == 32767  # flagged unused
    clipped = ardupilot_manual(2e6, 2e9, AT_REST, HULL, GUIDED, **TARGETS)
    assert (clipped.y, clipped.z) == (1000, 1000)


def test_thruster_forces_follow_ned_sign_convention():
    # Positive tau_r turns the bow to starboard: the port (left) thruster pushes harder.
    left_n, right_n = thruster_forces(6e4, 4e4, TWIN)
    assert (left_n, right_n) == (4e4, 2e4)
    assert left_n + right_n == 6e4 and (left_n - right_n) * 4.0 / 2 == 4e4


def test_thruster_saturation_keeps_the_yaw_moment():
    left_n, right_n = thruster_forces(2e5, 1.2e5, TWIN)
    assert (left_n, right_n) == (5e4, -1e4)
    assert (left_n - right_n) * 4.0 / 2 == 1.2e5  # yaw kept, surge reduced from 2e5 to 4e4


@pytest.mark.parametrize("tau_u, tau_r, steering_pwm, throttle_pwm", [
    # Rover's RC 1100/1500/1900 with its deadzone of 30 us: 370 us beyond the deadzone on each side.
    (6e4, 4e4, 1604, 1752),     # n = 0.8 / 0.4: steering 0.2 -> 1530 + 74, throttle 0.6 -> 1530 + 222
    (2e5, 1.2e5, 1752, 1678),   # n = 1.0 / -0.2: steering 0.6, throttle 0.4 -> 1530 + 148
    (-4e4, 0.0, 1500, 1322),    # n = -0.4 each: reverse below the deadzone, 1470 - 148; no steering: trim
])
def test_differential_thrust_pwm(tau_u, tau_r, steering_pwm, throttle_pwm):
    msg = differential_thrust(tau_u, tau_r, AT_REST, HULL, TWIN, **TARGETS)
    assert (msg.target_system, msg.target_component) == (3, 1)
    assert (msg.chan1_raw, msg.chan3_raw) == (steering_pwm, throttle_pwm)
    others = [getattr(msg, f"chan{n}_raw") for n in range(1, 19) if n not in (1, 3)]
    assert others == [65535] * 16


def test_differential_thrust_channels_and_range_are_configurable():
    autopilot = AutopilotParams(thruster_spacing_m=4.0, thruster_max_force_n=5e4, rc_steering_channel=2,
                                rc_throttle_channel=4, rc_steering=RcChannel(1000, 1500, 2000, 0),
                                rc_throttle=RcChannel(1000, 1520, 2000, 20))
    msg = differential_thrust(6e4, 4e4, AT_REST, HULL, autopilot, **TARGETS)
    # steering 0.2: 1500 + 0.2 * 500; throttle 0.6: 1540 + 0.6 * 460
    assert (msg.chan1_raw, msg.chan2_raw, msg.chan3_raw, msg.chan4_raw) == (65535, 1600, 65535, 1816)


CHANNELS = [RcChannel(1000, 1500, 2000, 30), RcChannel(1100, 1500, 1900, 30), RcChannel(1100, 1520, 1900, 50),
            RcChannel(982, 1491, 2006, 0), RcChannel(800, 1500, 2200, 200)]


@pytest.mark.parametrize("rc", CHANNELS, ids=str)
def test_rc_pulses_read_back_as_the_command_through_the_deadzone(rc):
    """ArduPilot's reading (ardupilot_rc, its own formula) of each pulse is the command, to half a microsecond."""
    for command in np.linspace(-1.0, 1.0, 801):
        pwm = rc_pwm_us(command, rc)
        read = float(pwm_to_angle(pwm, rc.min_us, rc.trim_us, rc.max_us, rc.deadzone_us, 1))
        beyond_us = rc.max_us - rc.trim_us - rc.deadzone_us if command > 0 else rc.trim_us - rc.deadzone_us - rc.min_us
        assert abs(read - command) <= 0.5 / beyond_us + 1e-6, (command, pwm, read)
    assert rc_pwm_us(0.0, rc) == rc.trim_us
    assert (rc_pwm_us(1.0, rc), rc_pwm_us(-1.0, rc)) == (rc.max_us, rc.min_us)


@pytest.mark.parametrize("rc", CHANNELS, ids=str)
def test_manual_control_axis_gives_every_pulse_exactly(rc):
    """Through GCS_MAVLINK::manual_override (ardupilot_rc), the axis value lands on the pulse asked for."""
    for pwm in range(rc.min_us, rc.max_us + 1):
        axis = manual_control_axis(pwm, rc)
        assert -1000 <= axis <= 1000 and manual_override_pwm(axis, rc.min_us, rc.max_us) == pwm, (pwm, axis)


@pytest.mark.parametrize("name, fields", [
    ("ardupilot-guided", {"thrust": 0.0, "body_yaw_rate": 0.0}),
    ("ardupilot-manual", {"y": 0, "z": 0}),
    ("differential-thrust", {"chan1_raw": 1500, "chan3_raw": 1500}),
])
def test_zero_setpoints(name, fields):
    msg = PROFILES[name].zero_setpoint(HULL, TWIN, **TARGETS)
    assert msg.get_type() == PROFILES[name].message_type
    assert {key: getattr(msg, key) for key in fields} == fields


def test_registry_and_unknown_profile():
    assert get_profile("ardupilot-guided").vehicle_mode is RoverMode.GUIDED
    assert get_profile("differential-thrust").vehicle_mode is RoverMode.MANUAL
    with pytest.raises(UnknownProfileError, match="'px4-offboard'.*ardupilot-guided, ardupilot-manual, "
                                                  "differential-thrust"):
        get_profile("px4-offboard")


def test_messages_pack_and_decode():
    packer = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = mavlink2.MAVLink(None)
    for profile in PROFILES.values():
        msg = profile.setpoint(1e5, 2e6, AT_REST, HULL, TWIN, **TARGETS)
        decoded = parser.decode(bytearray(msg.pack(packer)))
        assert decoded.get_type() == profile.message_type
        for name in msg.get_fieldnames():  # floats travel as float32
            np.testing.assert_allclose(np.asarray(getattr(decoded, name), dtype=float),
                                       np.asarray(getattr(msg, name), dtype=float), rtol=1e-6)


def test_telemetry_round_trip_rotates_velocity_into_the_body_frame():
    state = VesselState(x=12.0, y=-3.0, psi=math.radians(60), u=2.0, v=-0.3, r=0.02)
    local_position, attitude = telemetry_messages(state, time_boot_ms=500)
    # heading 60 deg: 2 m/s surge is 1 north, 1.732 east; sway -0.3 (to port) adds 0.26 north, -0.15 east
    np.testing.assert_allclose([local_position.vx, local_position.vy],
                               [2.0 * 0.5 + 0.3 * math.sqrt(3) / 2, 2.0 * math.sqrt(3) / 2 - 0.3 * 0.5])
    back = state_from_telemetry(local_position, attitude)
    np.testing.assert_allclose([back.x, back.y, back.psi, back.u, back.v, back.r],
                               [12.0, -3.0, math.radians(60), 2.0, -0.3, 0.02], atol=1e-12)


def test_periodic_timer_counts_ticks_and_skips_missed_ones():
    timer = PeriodicTimer(0.1, start_s=5.0)
    assert [timer.poll(t) for t in (4.99, 5.0, 5.05, 5.1)] == [False, True, False, True]
    assert timer.poll(5.55) and timer.next_due_s == pytest.approx(5.6)
    assert not timer.poll(5.58)


def test_periodic_timer_never_fires_twice_for_one_tick():
    timer = PeriodicTimer(0.1, start_s=50.0)
    fired = [timer.poll(50.0 + tick * 0.1) for tick in range(40)]  # 50.3 - 50.0 = 0.2999...
    assert all(fired) and timer.next_due_s > 50.0 + 39 * 0.1


class _RecordingLink:
    lost = None

    def __init__(self):
        self.heartbeats = 0

    def send_heartbeat(self):
        self.heartbeats += 1


class _ManualClock:
    def __init__(self, now_s=0.0):
        self.now = now_s

    def now_s(self):
        return self.now


def test_heartbeat_pump_driven_by_an_injected_clock():
    links = [_RecordingLink(), _RecordingLink()]
    pump = HeartbeatPump(links, _ManualClock(100.0))
    due = [pump.pump(t) for t in (100.0, 100.5, 101.0, 104.7)]
    assert due == [101.0, 101.0, 102.0, 105.0]
    assert [link.heartbeats for link in links] == [3, 3]


NAN = float("nan")
INF = float("inf")


@pytest.mark.parametrize("name", sorted(PROFILES))
@pytest.mark.parametrize("tau_u, tau_r, state, why", [
    (NAN, 0.0, VesselState(), "not finite"),
    (0.0, NAN, VesselState(), "not finite"),
    (INF, 0.0, VesselState(), "not finite"),
    (0.0, -INF, VesselState(), "not finite"),
    (11 * HULL.tau_u_max_n, 0.0, VesselState(), "more than 10 x its saturation"),
    (0.0, -11 * HULL.tau_r_max_n_m, VesselState(), "more than 10 x its saturation"),
    (1e4, 1e5, VesselState(u=NAN), "vessel state has non-finite values"),
])
def test_no_bad_setpoint_reaches_a_vehicle(name, tau_u, tau_r, state, why):
    """A NaN tau used to be clipped to +limit: full thrust and full turn rate on a real boat."""
    profile = PROFILES[name]
    message, refusal = profile.checked_setpoint(tau_u, tau_r, state, HULL, TWIN, **TARGETS)
    assert refusal is not None and why in refusal
    assert message.pack(mavlink2.MAVLink(None)) == profile.zero_setpoint(HULL, TWIN, **TARGETS).pack(
        mavlink2.MAVLink(None))


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_a_saturated_tau_is_still_sent_clipped(name):
    profile = PROFILES[name]
    message, refusal = profile.checked_setpoint(2 * HULL.tau_u_max_n, -2 * HULL.tau_r_max_n_m, VesselState(),
                                                HULL, TWIN, **TARGETS)
    assert refusal is None
    expected = profile.setpoint(HULL.tau_u_max_n, -HULL.tau_r_max_n_m, VesselState(), HULL, TWIN, **TARGETS)
    assert message.pack(mavlink2.MAVLink(None)) == expected.pack(mavlink2.MAVLink(None))
