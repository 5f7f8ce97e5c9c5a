"""The vehicle's parameters read at start, on loopback sockets against a fake Rover, and what they do to the mapping.

The SITL figures: ArduPilot SITL (RCn_MIN/MAX 1000/2000, RC1_DZ = RC3_DZ = 30 us) turned
the differential mapping's 0.6 / 0.2 into 0.51 / 0.21 and a 10 % MANUAL stick into
4.2 % while the bridge scaled pulses from trim alone; `ardupilot_rc` reproduces both,
and shows what the deadzone-aware mapping gives back.
"""

import math
from contextlib import contextmanager

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from ardupilot_rc import (STEERING_HIGH, THROTTLE_HIGH, control_in, manual_override_pwm, pwm_to_angle,
                          skid_steer)
from bridge.clock import MonotonicClock
from bridge.config import parse_bridge_config
from bridge.hub import HeartbeatPump
from bridge.link import MavlinkLink
from bridge.params import AT_REST, PAPER_HULL_13M, RcChannel, RoverMode
from bridge.profiles import get_profile
from bridge.sim_autopilot import FakeAutopilot, param_type
from bridge.stream import BridgeStartError, start_links
from bridge.vehicle_params import ParameterMismatch, ParameterTimeout, VehicleParamsError, decode_param_value

CLOCK = MonotonicClock()
SITL_RC = {"RC1_MIN": 1000, "RC1_MAX": 2000, "RC3_MIN": 1000, "RC3_MAX": 2000}
TWIN_THRUSTERS = {"SERVO1_FUNCTION": 73, "SERVO3_FUNCTION": 74}
TWIN = {"thruster_spacing_m": 4.0, "thruster_max_force_n": 5e4}


@contextmanager
def boat(profile, *, autopilot=None, fake=None, **bridge):
    """A fake Rover and an open link to it (USV 3) with its heartbeats running; the test starts it."""
    table = {"profile": profile, "command_ack_timeout_s": 0.1, "command_attempts": 2, "confirm_timeout_s": 1.0,
             "heartbeat_timeout_s": 2.0, "autopilot": {**TWIN, **(autopilot or {})}, **bridge}
    with FakeAutopilot(heartbeat_period_s=0.05, **(fake or {})) as vehicle:
        table["links"] = [{"usv": 3, "url": vehicle.url, "target_system": 1}]
        config = parse_bridge_config(table, "boat.toml")
        link = MavlinkLink.open(config.links[0], clock=CLOCK)
        pump = HeartbeatPump([link], CLOCK).start()
        try:
            yield vehicle, link, config
        finally:
            pump.stop()
            link.close()


def setpoint_for(profile, link, tau_u, tau_r):
    """The profile's setpoint for tau at rest, mapped with the link's autopilot parameters in force."""
    return get_profile(profile).setpoint(tau_u, tau_r, AT_REST, PAPER_HULL_13M, link.autopilot, target_system=1,
                                         target_component=1, time_boot_ms=0)


def requested(vehicle):
    return [r.msg.param_id for r in vehicle.messages("PARAM_REQUEST_READ")]


def start_error(link, config):
    with pytest.raises(BridgeStartError) as info:
        start_links([link], config)
    return info.value


def test_values_the_scenario_leaves_out_are_the_vehicles(caplog):
    with boat("ardupilot-guided", fake={"params": {"WP_SPEED": 3.5, "ATC_STR_RAT_MAX": 60.0}}) as (vehicle, link, config):
        with caplog.at_level("INFO", logger="bridge.vehicle_params"):
            start_links([link], config)
        assert link.autopilot.wp_speed_m_s == 3.5
        assert math.isclose(link.autopilot.max_yaw_rate_rad_s, math.radians(60.0))
        assert config.links[0].autopilot.wp_speed_m_s == 2.0  # the configuration itself is left as parsed
        assert "USV 3: from the vehicle: WP_SPEED = 3.5, ATC_STR_RAT_MAX = 60" in caplog.text
        # By name, index -1, to the vehicle; GUIDED's mapping needs no RC channel.
        reads = [r.msg for r in vehicle.messages("PARAM_REQUEST_READ")]
        assert {(m.param_index, m.target_system, m.target_component) for m in reads} == {(-1, 1, 1)}
        assert requested(vehicle) == ["WP_SPEED", "ATC_STR_RAT_MAX"]
        # Read before the mode change: GUIDED came after.
        first_command = vehicle.messages("COMMAND_LONG")[0]
        assert max(r.received_s for r in vehicle.messages("PARAM_REQUEST_READ")) < first_command.received_s
        message = setpoint_for("ardupilot-guided", link, 43e3 * 1.75, 0.0)  # u_sp = 3.5 m/s
        assert math.isclose(message.thrust, 1.0, rel_tol=1e-9)


def test_values_the_scenario_sets_must_be_the_vehicles():
    autopilot = {"wp_speed_m_s": 0.3, "rc_deadzone_us": 0, "rc_throttle": {"max_us": 1900}}
    with boat("differential-thrust", autopilot=autopilot, fake={"params": TWIN_THRUSTERS}) as (vehicle, link, config):
        error = start_error(link, config)
        (only,) = error.errors.values()
        assert isinstance(only, ParameterMismatch) and error.misconfigured
        assert (f"USV 3: {vehicle.url}: vehicle 1 is not the boat the scenario describes: "
                "RC1_DZ = 30 on the vehicle, rc_steering.deadzone_us = 0 in the scenario; "
                "RC3_DZ = 30 on the vehicle, rc_throttle.deadzone_us = 0 in the scenario (correct "
                "[bridge.autopilot], or leave the value out to take the vehicle's)") in str(error)
        assert vehicle.messages("COMMAND_LONG") == []  # the boat's mode is left as it was
        assert vehicle.mode == RoverMode.MANUAL


def test_a_matching_float_is_no_mismatch():
    # WP_SPEED travels as float32 0.30000001192...: the scenario's 0.3 is the same value.
    with boat("ardupilot-guided", autopilot={"wp_speed_m_s": 0.3, "max_yaw_rate_deg_s": 120},
              fake={"params": {"WP_SPEED": 0.3}}) as (_, link, config):
        start_links([link], config)
        assert math.isclose(link.autopilot.wp_speed_m_s, 0.3, rel_tol=1e-7)


def test_a_parameter_the_vehicle_never_answers_for_is_named():
    with boat("ardupilot-manual", fake={"param_ignore": {"RC3_DZ"}}) as (vehicle, link, config):
        error = start_error(link, config)
        assert isinstance(error.errors[3], ParameterTimeout) and not error.misconfigured
        assert (f"USV 3: {vehicle.url}: vehicle 1 did not answer PARAM_REQUEST_READ for RC3_DZ after 2 attempts "
                "0.1 s apart") in str(error)
        assert requested(vehicle).count("RC3_DZ") == 2
        assert vehicle.messages("COMMAND_LONG") == []


def test_unanswered_requests_are_sent_again():
    with boat("ardupilot-manual", fake={"drop_param_requests": 2}) as (vehicle, link, config):
        start_links([link], config)
        names = requested(vehicle)
        assert names[:4] == ["RCMAP_ROLL", "RCMAP_THROTTLE"] * 2  # both dropped, both asked again
        assert sorted(set(names)) == sorted(["RCMAP_ROLL", "RCMAP_THROTTLE"] + [
            f"RC{n}_{suffix}" for n in (1, 3) for suffix in ("MIN", "TRIM", "MAX", "DZ")])
        assert link.autopilot.rc_steering == link.autopilot.rc_throttle == RcChannel(1100, 1500, 1900, 30)


def test_the_mapped_channels_are_the_vehicles():
    params = {"RCMAP_ROLL": 2, "RCMAP_THROTTLE": 4, "RC2_DZ": 40, "RC4_MIN": 1000, "RC4_TRIM": 1520, "RC4_DZ": 20}
    with boat("ardupilot-manual", fake={"params": params}) as (_, link, config):
        start_links([link], config)
        assert (link.autopilot.rc_steering_channel, link.autopilot.rc_throttle_channel) == (2, 4)
        assert link.autopilot.rc_steering == RcChannel(1100, 1500, 1900, 40)
        assert link.autopilot.rc_throttle == RcChannel(1000, 1520, 1900, 20)


def test_a_channel_arduPilot_cannot_read_both_ways_is_refused():
    with boat("ardupilot-manual", fake={"params": {"RC3_DZ": 400}}) as (_, link, config):
        error = start_error(link, config)
        assert error.misconfigured
        assert ("vehicle 1's throttle channel RC3 needs min < trim - deadzone and trim + deadzone < max, got "
                "min 1100, trim 1500, max 1900, deadzone 400 us") in str(error)


def test_differential_thrust_needs_the_skid_steering_mixer():
    with boat("differential-thrust") as (_, link, config):  # Rover's defaults: steering servo and throttle
        error = start_error(link, config)
        assert isinstance(error.errors[3], VehicleParamsError) and error.misconfigured
        assert ("has no output with SERVOn_FUNCTION = 73 (throttle left) or 74 (throttle right) among "
                "SERVO1..SERVO16: the differential-thrust profile needs ArduPilot's skid-steering mixer") in str(error)


def test_outputs_are_looked_for_only_until_both_thrusters_are_found(caplog):
    with boat("differential-thrust", fake={"params": {"SERVO2_FUNCTION": 74, "SERVO7_FUNCTION": 73}}) as (
            vehicle, link, config):
        with caplog.at_level("INFO", logger="bridge.vehicle_params"):
            start_links([link], config)
        servos = [name for name in requested(vehicle) if name.startswith("SERVO")]
        assert servos == [f"SERVO{n}_FUNCTION" for n in range(1, 11)]  # two rounds of five
    # Rover's default MOT_SLEWRATE = 100 %/s limits how fast the throttle follows.
    assert "USV 3: MOT_SLEWRATE = 100 %/s: the throttle follows a step of the common part at most 100 %/s" \
        in caplog.text
    assert "MOT_THST_EXPO" not in caplog.text and "MOT_STR_THR_MIX = 0.5 acts only when" in caplog.text


def test_mixer_settings_that_make_the_thrust_inexact_are_warned(caplog):
    params = {**TWIN_THRUSTERS, "MOT_THST_EXPO": 0.4, "MOT_THR_MIN": 5, "MOT_THR_MAX": 80, "MOT_SLEWRATE": 0}
    with boat("differential-thrust", fake={"params": params}) as (_, link, config):
        with caplog.at_level("WARNING", logger="bridge.vehicle_params"):
            start_links([link], config)
    warnings = [r.getMessage() for r in caplog.records if r.name == "bridge.vehicle_params"]
    assert len(warnings) == 3
    assert warnings[0].startswith("USV 3: MOT_THST_EXPO = 0.4: each thruster output x is the solution of "
                                  "(1 - e) x + e x^2 = n")
    assert "MOT_THR_MIN = 5 %: every non-zero thruster command n comes out as 5 + n (100 - 5) %" in warnings[1]
    assert "MOT_THR_MAX = 80 %: the common part of the two thrusters (the throttle channel) is cut at +-80 %" \
        in warnings[2]


def test_an_autopilot_that_is_not_arduPilot_is_not_read():
    px4 = {"firmware": mavlink2.MAV_AUTOPILOT_PX4}
    with boat("ardupilot-guided", fake=px4) as (vehicle, link, config):
        error = start_error(link, config)
        assert "vehicle 1 runs MAV_AUTOPILOT_PX4, not ArduPilot, whose parameters the bridge reads; set [bridge] " \
               "read_vehicle_params = false" in str(error)
        assert requested(vehicle) == []
    with boat("ardupilot-guided", fake=px4, read_vehicle_params=False,
              autopilot={"wp_speed_m_s": 4.0}) as (vehicle, link, config):
        start_links([link], config)  # the configured values, as they are
        assert link.autopilot.wp_speed_m_s == 4.0 and requested(vehicle) == []
        assert vehicle.mode == RoverMode.GUIDED


@pytest.mark.parametrize("name, sent, expected", [
    ("RC1_MIN", 1100.0, 1100.0),           # INT16, as ArduPilot casts it to float
    ("RCMAP_ROLL", 3.0, 3.0),              # INT8
    ("WP_SPEED", 0.3, 0.30000001192092896),  # REAL32: the float32 itself
])
def test_param_values_decode_as_arduPilot_sends_them(name, sent, expected):
    packer, parser = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1), mavlink2.MAVLink(None)
    frame = mavlink2.MAVLink_param_value_message(name.encode(), sent, param_type(name), 900, 7).pack(packer)
    decoded = parser.decode(bytearray(frame))
    assert decoded.param_id == name and decode_param_value(decoded) == expected


# -- the SITL figures ---------------------------------------------------------------------------


def read_on_the_vehicle(message, rc):
    """What the vehicle's RC channels (RCn_MIN/TRIM/MAX/DZ of `rc`) read from an RC override: control_in each."""
    steering = control_in(message.chan1_raw, rc["RC1_MIN"], 1500, rc["RC1_MAX"], rc["RC1_DZ"], STEERING_HIGH)
    throttle = control_in(message.chan3_raw, rc["RC3_MIN"], 1500, rc["RC3_MAX"], rc["RC3_DZ"], THROTTLE_HIGH)
    return steering, throttle


SITL = {**SITL_RC, "RC1_DZ": 30, "RC3_DZ": 30}
#: What the bridge assumed before it knew of deadzones: the SITL's ranges, no deadzone.
WITHOUT_DEADZONE = {"rc_pwm_min_us": 1000, "rc_pwm_max_us": 2000, "rc_deadzone_us": 0}


def streamed(vehicle, link, profile, tau_u, tau_r):
    """Send the profile's setpoint for tau on the link; return it as the vehicle decoded it."""
    kind = get_profile(profile).message_type
    link.send(setpoint_for(profile, link, tau_u, tau_r))
    return vehicle.wait_for(lambda m: m.get_type() == kind, 2.0, kind).msg


def test_sitl_differential_thrust_without_and_with_the_deadzones():
    # tau = (40 kN, 40 kN.m) on B = 4 m, T_max = 50 kN: T_L = 30 kN, T_R = 10 kN, n = 0.6 / 0.2
    # (steering 0.2, throttle 0.4).
    with boat("differential-thrust", autopilot=WITHOUT_DEADZONE, read_vehicle_params=False,
              fake={"params": {**SITL, **TWIN_THRUSTERS}}) as (vehicle, link, config):
        start_links([link], config)
        old = streamed(vehicle, link, "differential-thrust", 4e4, 4e4)
        # 1600 and 1700 us, scaled from trim: ArduPilot reads (1600 - 1530) / 470 and (1700 - 1530) / 470.
        assert (old.chan1_raw, old.chan3_raw) == (1600, 1700)
        steering, throttle = read_on_the_vehicle(old, SITL)
        assert (steering, throttle) == (670, 36)
        left, right = skid_steer(steering, throttle)
        assert (round(left, 2), round(right, 2)) == (0.51, 0.21)  # as measured on SITL
    with boat("differential-thrust", fake={"params": {**SITL, **TWIN_THRUSTERS}}) as (vehicle, link, config):
        start_links([link], config)  # the deadzones (and ranges) come from the vehicle
        new = streamed(vehicle, link, "differential-thrust", 4e4, 4e4)
        assert (new.chan1_raw, new.chan3_raw) == (1624, 1718)  # 1530 + 0.2 * 470, 1530 + 0.4 * 470
        assert read_on_the_vehicle(new, SITL) == (900, 40)
        assert skid_steer(*read_on_the_vehicle(new, SITL)) == pytest.approx((0.6, 0.2), abs=1e-12)


def test_sitl_manual_stick_without_and_with_the_deadzones():
    hull = PAPER_HULL_13M  # 10 % of its saturation on both axes
    tau = (0.1 * hull.tau_u_max_n, 0.1 * hull.tau_r_max_n_m)

    def reads(message):
        pulses = [manual_override_pwm(axis, 1000, 2000) for axis in (message.y, message.z)]
        return pulses, [pwm_to_angle(pulses[0], 1000, 1500, 2000, 30, STEERING_HIGH) / STEERING_HIGH,
                        pwm_to_angle(pulses[1], 1000, 1500, 2000, 30, THROTTLE_HIGH) / THROTTLE_HIGH]

    with boat("ardupilot-manual", autopilot=WITHOUT_DEADZONE, read_vehicle_params=False,
              fake={"params": SITL}) as (vehicle, link, config):
        start_links([link], config)
        old = streamed(vehicle, link, "ardupilot-manual", *tau)
        assert (old.y, old.z) == (100, 100)  # 10 % of full stick, as before
        pulses, fractions = reads(old)
        assert pulses == [1550, 1550] and fractions == pytest.approx([20 / 470] * 2, rel=1e-6)
        assert control_in(1550, 1000, 1500, 2000, 30, STEERING_HIGH) == 191  # 4.2 %, as measured on SITL
        assert control_in(1550, 1000, 1500, 2000, 30, THROTTLE_HIGH) == 4  # Rover's throttle in whole per cent
    with boat("ardupilot-manual", fake={"params": SITL}) as (vehicle, link, config):
        start_links([link], config)
        new = streamed(vehicle, link, "ardupilot-manual", *tau)
        assert (new.y, new.z) == (154, 154)  # 1000 + 1000 * 1154 / 2000 = 1577 us = 1530 + 0.1 * 470
        pulses, fractions = reads(new)
        assert pulses == [1577, 1577] and fractions == pytest.approx([0.1, 0.1], rel=1e-6)
        assert control_in(1577, 1000, 1500, 2000, 30, STEERING_HIGH) == 450
        assert control_in(1577, 1000, 1500, 2000, 30, THROTTLE_HIGH) == 10


def pilot_input(steering_control_in, throttle_control_in, steer_type):
    """Rover's Mode::get_pilot_input for PILOT_STEER_TYPE 0, 2 (steering turned over in reverse) or 3."""
    flip = steer_type in (0, 2) and throttle_control_in < 0
    return (-steering_control_in if flip else steering_control_in), throttle_control_in


@pytest.mark.parametrize("steer_type", [0, 2, 3])
@pytest.mark.parametrize("left, right", [(-0.6, -0.2), (-0.2, -0.6), (0.6, 0.2), (0.5, -0.51), (-0.5, 0.5),
                                         (0.3, -0.32)])
def test_differential_thrust_keeps_each_thruster_its_share_astern(steer_type, left, right):
    """Rover turns the steering over while its throttle reads negative: without a flip in the mapping
    the two thrusters swapped their shares whenever both pushed astern on average."""
    with boat("differential-thrust", fake={"params": {**SITL, **TWIN_THRUSTERS, "PILOT_STEER_TYPE": steer_type}}
              ) as (vehicle, link, config):
        start_links([link], config)
        assert link.autopilot.steering_flips_in_reverse is (steer_type != 3)
        spacing_m, max_n = TWIN["thruster_spacing_m"], TWIN["thruster_max_force_n"]
        tau_u, tau_r = (left + right) * max_n, (left - right) * max_n * spacing_m / 2
        message = streamed(vehicle, link, "differential-thrust", tau_u, tau_r)
        got = skid_steer(*pilot_input(*read_on_the_vehicle(message, SITL), steer_type))
    # Rover reads throttle in whole per cent and steering in centidegrees.
    assert got == pytest.approx((left, right), abs=0.011)


def test_two_paddle_steering_is_refused_for_differential_thrust():
    with boat("differential-thrust", fake={"params": {**SITL, **TWIN_THRUSTERS, "PILOT_STEER_TYPE": 1}}
              ) as (_, link, config):
        error = start_error(link, config)
    assert "PILOT_STEER_TYPE = 1 (two paddles" in str(error)
