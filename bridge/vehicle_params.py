"""The vehicle's own parameters, read at start, and the scenario's picture of the boat checked against them.

ArduPilot answers PARAM_REQUEST_READ (by name, param_index -1) with a PARAM_VALUE, and
says nothing for a name it does not have. It sends every value as the parameter cast
to float (AP_Param::cast_to_float), integers included: the float is the value, not the
integer's bytes reinterpreted as PX4 sends them.

Policy (docs/mavlink.md): a value the scenario sets (`AutopilotParams.explicit`) must
equal the vehicle's, else the link does not start, since the scenario's picture of
the boat is wrong; a value it leaves unset is taken from the vehicle. A profile reads
only what its mapping depends on (`Profile.reads`).
"""

from __future__ import annotations

import logging
import math
import queue
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.connection import LinkError
from bridge.params import AutopilotParams, RcChannel
from bridge.profiles import Profile

if TYPE_CHECKING:
    from bridge.link import MavlinkLink

logger = logging.getLogger(__name__)

#: ArduPilot queues 20 PARAM_REQUEST_READs for all its links together and drops the rest,
#: so a link keeps at most this many unanswered.
REQUESTS_IN_FLIGHT = 5
#: SERVOn_FUNCTION of the skid-steering mixer's left and right outputs.
THROTTLE_LEFT, THROTTLE_RIGHT = 73, 74
#: SERVO1..SERVO16_FUNCTION: the outputs every ArduPilot build has.
SERVO_OUTPUTS = 16
#: PILOT_STEER_TYPE values the differential-thrust profile can drive: does Rover then turn the
#: steering's sign over while the throttle it reads is negative (Rover/mode.cpp get_pilot_input)?
PILOT_STEER_TYPES = {0: True, 2: True, 3: False}
MIXER_PARAMETERS = ("MOT_STR_THR_MIX", "MOT_THST_EXPO", "MOT_THR_MIN", "MOT_THR_MAX", "MOT_SLEWRATE")
_INTEGER_TYPES = {mavlink2.MAV_PARAM_TYPE_UINT8, mavlink2.MAV_PARAM_TYPE_INT8, mavlink2.MAV_PARAM_TYPE_UINT16,
                  mavlink2.MAV_PARAM_TYPE_INT16, mavlink2.MAV_PARAM_TYPE_UINT32, mavlink2.MAV_PARAM_TYPE_INT32}
_RC_SUFFIXES = {"min_us": "MIN", "trim_us": "TRIM", "max_us": "MAX", "deadzone_us": "DZ"}
#: The `[bridge.autopilot]` key of a field, where it is not the field's own name.
_KEYS = {"max_yaw_rate_rad_s": "max_yaw_rate_deg_s"}


class VehicleParamsError(LinkError):
    """The vehicle's parameters do not fit the profile or the scenario; the message names them."""


class ParameterTimeout(VehicleParamsError, TimeoutError):
    """The vehicle did not answer for some parameters after every attempt."""


class ParameterMismatch(VehicleParamsError):
    """Values the scenario sets differ from the vehicle's."""


def decode_param_value(msg: mavlink2.MAVLink_param_value_message) -> float:
    """The value of an ArduPilot PARAM_VALUE: its float, exact for every integer type ArduPilot has."""
    value = float(msg.param_value)
    return float(round(value)) if msg.param_type in _INTEGER_TYPES else value


def read_parameters(link: MavlinkLink, names: Sequence[str], *, ack_timeout_s: float,
                    attempts: int) -> dict[str, float]:
    """Each of `names` from the vehicle, asked again every `ack_timeout_s`, at most `attempts` times.

    Raises `ParameterTimeout` naming every parameter the vehicle never answered for.
    A round trip is waited for in real time, like a COMMAND_ACK.
    """
    values: dict[str, float] = {}
    waiting = list(names)
    in_flight: dict[str, tuple[float, int]] = {}  # name -> (deadline, requests sent)
    missing: list[str] = []

    def request(name: str, sent: int) -> None:
        link.send(mavlink2.MAVLink_param_request_read_message(
            link.config.target_system, link.config.target_component, name.encode(), -1))
        in_flight[name] = (time.monotonic() + ack_timeout_s, sent + 1)

    while waiting or in_flight:
        while waiting and len(in_flight) < REQUESTS_IN_FLIGHT:
            request(waiting.pop(0), 0)
        first_deadline = min(deadline for deadline, _ in in_flight.values())
        try:
            msg = link.param_values.get(timeout=max(0.0, first_deadline - time.monotonic()))
        except queue.Empty:
            msg = None
        if msg is not None and msg.param_id in in_flight:
            values[msg.param_id] = decode_param_value(msg)
            del in_flight[msg.param_id]
        now_s = time.monotonic()
        for name, (deadline, sent) in list(in_flight.items()):
            if deadline > now_s:
                continue
            if sent < attempts:
                logger.info("USV %d: no PARAM_VALUE for %s (attempt %d of %d)", link.usv, name, sent, attempts)
                request(name, sent)
            else:
                del in_flight[name]
                missing.append(name)
    if missing:
        raise ParameterTimeout(
            f"{link.url}: vehicle {link.config.target_system} did not answer PARAM_REQUEST_READ for "
            f"{', '.join(missing)} after {attempts} attempts {ack_timeout_s:g} s apart (an autopilot that is "
            "not ArduPilot: set [bridge] read_vehicle_params = false and give [bridge.autopilot])")
    return values


def mixer_warnings(values: dict[str, float]) -> list[str]:
    """What each MOT_* setting of a skid-steering vehicle does to the thrust the bridge asks for.

    None of them is undone by the bridge: they shape the thruster outputs after the
    mixer (AP_MotorsUGV), where a setpoint no longer reaches.
    """
    warnings = []
    expo = values["MOT_THST_EXPO"]
    if expo != 0 and -1 <= expo <= 1:
        warnings.append(
            f"MOT_THST_EXPO = {expo:g}: each thruster output x is the solution of (1 - e) x + e x^2 = n "
            "for the command n, so the outputs are not proportional to the commanded thrust; the thrust "
            "is n x thruster_max_force_n only if the thrusters follow that curve (set 0 for thrusters "
            "linear in their command)")
    thr_min = values["MOT_THR_MIN"]
    if thr_min > 0:
        warnings.append(
            f"MOT_THR_MIN = {thr_min:g} %: every non-zero thruster command n comes out as "
            f"{thr_min:g} + n (100 - {thr_min:g}) %, so small thrusts come out too large")
    thr_max = values["MOT_THR_MAX"]
    if thr_max < 100:
        warnings.append(
            f"MOT_THR_MAX = {thr_max:g} %: the common part of the two thrusters (the throttle channel) "
            f"is cut at +-{thr_max:g} %, so surge beyond that is lost")
    slew = values["MOT_SLEWRATE"]
    if slew > 0:
        warnings.append(
            f"MOT_SLEWRATE = {slew:g} %/s: the throttle follows a step of the common part at most "
            f"{slew:g} %/s (full reverse to full ahead in {200 / slew:.2g} s); 0 turns the limit off")
    return warnings


def _find_skid_steering(link: MavlinkLink, read) -> dict[str, float]:
    """The SERVOn_FUNCTION parameters up to the outputs of both thrusters; `VehicleParamsError` if one is missing."""
    functions: dict[str, float] = {}
    for first in range(1, SERVO_OUTPUTS + 1, REQUESTS_IN_FLIGHT):
        last = min(first + REQUESTS_IN_FLIGHT, SERVO_OUTPUTS + 1)
        functions.update(read([f"SERVO{n}_FUNCTION" for n in range(first, last)]))
        if {THROTTLE_LEFT, THROTTLE_RIGHT} <= set(functions.values()):
            return functions
    lacking = [f"{code} ({name})" for code, name in ((THROTTLE_LEFT, "throttle left"),
                                                     (THROTTLE_RIGHT, "throttle right"))
               if code not in functions.values()]
    raise VehicleParamsError(
        f"{link.url}: vehicle {link.config.target_system} has no output with SERVOn_FUNCTION = "
        f"{' or '.join(lacking)} among SERVO1..SERVO{SERVO_OUTPUTS}: the differential-thrust profile "
        "needs ArduPilot's skid-steering mixer")


def _rc_channel(link: MavlinkLink, values: dict[str, float], channel: int, role: str) -> RcChannel:
    rc = RcChannel(**{key: int(values[f"RC{channel}_{suffix}"]) for key, suffix in _RC_SUFFIXES.items()})
    problem = rc.problem()
    if problem is None and not 800 <= rc.min_us < rc.max_us <= 2200:
        problem = f"min {rc.min_us} and max {rc.max_us} us must be within 800..2200"
    if problem is not None:
        raise VehicleParamsError(f"{link.url}: vehicle {link.config.target_system}'s {role} channel RC{channel} "
                                 f"{problem}")
    return rc


def vehicle_autopilot(link: MavlinkLink, profile: Profile, *, ack_timeout_s: float,
                      attempts: int) -> AutopilotParams:
    """`link.autopilot` with every value `profile` depends on taken from the vehicle.

    Raises `ParameterTimeout` (no answer), `ParameterMismatch` (the scenario sets a
    value the vehicle does not have) or `VehicleParamsError` (values the mapping cannot
    work with). Logs the values taken at info, what the mixer does to them as warnings.
    """
    heartbeat = link.heartbeat
    if heartbeat is not None and heartbeat.autopilot != mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
        entry = mavlink2.enums["MAV_AUTOPILOT"].get(heartbeat.autopilot)
        raise VehicleParamsError(
            f"{link.url}: vehicle {link.config.target_system} runs "
            f"{entry.name if entry else heartbeat.autopilot}, not ArduPilot, whose parameters the bridge "
            "reads; set [bridge] read_vehicle_params = false and give [bridge.autopilot]")

    def read(names: Sequence[str]) -> dict[str, float]:
        return read_parameters(link, names, ack_timeout_s=ack_timeout_s, attempts=attempts)

    configured = link.autopilot
    observed: list[tuple[str, str, float, object]] = []  # field, parameter, vehicle's value, as the field
    changes: dict[str, object] = {}
    if "guided" in profile.reads:
        values = read(["WP_SPEED", "ATC_STR_RAT_MAX"])
        if values["WP_SPEED"] <= 0:
            raise VehicleParamsError(f"{link.url}: vehicle {link.config.target_system} has WP_SPEED = "
                                     f"{values['WP_SPEED']:g}: GUIDED thrust would ask for no speed at all")
        rate_deg_s = values["ATC_STR_RAT_MAX"]
        # ArduPilot limits the turn rate only when ATC_STR_RAT_MAX is positive.
        observed += [("wp_speed_m_s", "WP_SPEED", values["WP_SPEED"], values["WP_SPEED"]),
                     ("max_yaw_rate_rad_s", "ATC_STR_RAT_MAX", rate_deg_s,
                      math.radians(rate_deg_s) if rate_deg_s > 0 else math.inf)]
    if "rc" in profile.reads:
        values = read(["RCMAP_ROLL", "RCMAP_THROTTLE"])
        steering, throttle = int(values["RCMAP_ROLL"]), int(values["RCMAP_THROTTLE"])
        if steering == throttle or not (1 <= steering <= 16 and 1 <= throttle <= 16):
            raise VehicleParamsError(f"{link.url}: vehicle {link.config.target_system} has RCMAP_ROLL = "
                                     f"{steering} and RCMAP_THROTTLE = {throttle}: needs two channels in 1..16")
        values.update(read([f"RC{n}_{suffix}" for n in (steering, throttle) for suffix in _RC_SUFFIXES.values()]))
        observed += [("rc_steering_channel", "RCMAP_ROLL", steering, steering),
                     ("rc_throttle_channel", "RCMAP_THROTTLE", throttle, throttle)]
        for role, channel in (("steering", steering), ("throttle", throttle)):
            rc = _rc_channel(link, values, channel, role)
            observed += [(f"rc_{role}.{key}", f"RC{channel}_{suffix}", getattr(rc, key), getattr(rc, key))
                         for key, suffix in _RC_SUFFIXES.items()]
            changes[f"rc_{role}"] = rc
    if "skid_steering" in profile.reads:
        _find_skid_steering(link, read)
        steer_type = int(read(["PILOT_STEER_TYPE"])["PILOT_STEER_TYPE"])
        if steer_type not in PILOT_STEER_TYPES:
            raise VehicleParamsError(
                f"{link.url}: vehicle {link.config.target_system} has PILOT_STEER_TYPE = {steer_type}"
                + (" (two paddles: it reads the steering and throttle channels as the left and right thrusters)"
                   if steer_type == 1 else "")
                + ": the differential-thrust profile needs 0, 2 (steering reversed when reversing) or 3 (unchanged)")
        observed.append(("steering_flips_in_reverse", "PILOT_STEER_TYPE", steer_type, PILOT_STEER_TYPES[steer_type]))
        mixer = read(MIXER_PARAMETERS)
        logger.info("USV %d: MOT_STR_THR_MIX = %g acts only when steering and throttle together exceed full "
                    "output, which the bridge never asks for", link.usv, mixer["MOT_STR_THR_MIX"])
        for warning in mixer_warnings(mixer):
            logger.warning("USV %d: %s", link.usv, warning)

    mismatches, taken = [], []
    for name, parameter, vehicle_value, as_field in observed:
        if "." not in name:
            changes[name] = as_field
        shown = f"{parameter} = {vehicle_value:g}"
        if name not in configured.explicit:
            taken.append(shown)
            continue
        mine = configured.value(name)
        if not math.isclose(mine, as_field, rel_tol=1e-6, abs_tol=1e-9):
            mine_shown = math.degrees(mine) if name == "max_yaw_rate_rad_s" else mine
            mismatches.append(f"{shown} on the vehicle, {_KEYS.get(name, name)} = {mine_shown:g} in the scenario")
    if mismatches:
        raise ParameterMismatch(
            f"{link.url}: vehicle {link.config.target_system} is not the boat the scenario describes: "
            + "; ".join(mismatches) + " (correct [bridge.autopilot], or leave the value out to take the vehicle's)")
    if taken:
        logger.info("USV %d: from the vehicle: %s", link.usv, ", ".join(taken))
    return replace(configured, **changes)
