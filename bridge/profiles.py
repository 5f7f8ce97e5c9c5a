"""Mapping profiles: pure functions from tau to the MAVLink message an autopilot accepts.

No autopilot takes forces over MAVLink, so each profile turns (tau_u [N], tau_r [N.m])
into the setpoints one kind of autopilot does take, through the hull model where the
setpoint is a motion (speed, turn rate) rather than an effort. Every profile has the
signature of `SetpointFunction`; none touches a socket, a clock or a global. The
formulas are in docs/mavlink.md.

Sign convention (NED, body z down): positive tau_r and positive yaw rate turn the bow
to starboard, clockwise seen from above; MAVLink's body_yaw_rate and ArduPilot's
positive steering use the same sense, so no sign flips are needed.
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.params import AT_REST, AutopilotParams, HullParams, RcChannel, RoverMode, VesselState

#: SET_ATTITUDE_TARGET: use body yaw rate and thrust only (Rover ignores the rest anyway).
GUIDED_TYPE_MASK = (mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                    | mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
#: MANUAL_CONTROL full scale.
STICK_FULL_SCALE = 1000
#: MANUAL_CONTROL: "this axis is invalid".
STICK_UNUSED = 32767
#: RC_CHANNELS_OVERRIDE: "leave this channel as it is".
RC_CHANNEL_UNUSED = 65535
_IDENTITY_QUATERNION = (1.0, 0.0, 0.0, 0.0)
#: A tau beyond this many times the hull's saturation is refused, not clipped: the controller
#: saturates at the hull's limits, so such a value is a unit error or a corrupt message, and
#: clipping it would send full effort in a direction nobody chose.
IMPLAUSIBLE_TAU_FACTOR = 10.0


class SetpointFunction(Protocol):
    def __call__(self, tau_u_n: float, tau_r_n_m: float, state: VesselState, hull: HullParams,
                 autopilot: AutopilotParams, *, target_system: int, target_component: int,
                 time_boot_ms: int) -> mavlink2.MAVLink_message: ...


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def guided_speed_and_yaw_rate(tau_u_n: float, tau_r_n_m: float, state: VesselState,
                              hull: HullParams, autopilot: AutopilotParams) -> tuple[float, float]:
    """Surge speed [m/s] and yaw rate [rad/s] setpoints the autopilot should track for this tau.

    The accelerations Eq. 1 predicts for tau at the current state, held for the
    autopilot's response time T (a first-order servo reaching u + T u' after T):

        u_sp = u + T_u (tau_u + m22 v r - du u) / m11
        r_sp = r + T_r (tau_r + (m11 - m22) u v - dr r) / m33

    With the default T_u = m11/du, T_r = m33/dr this is the steady state of Eq. 1 with
    the coupling frozen at the current state, (tau_u + m22 v r)/du and
    (tau_r + (m11 - m22) u v)/dr, i.e. tau_u/du and tau_r/dr at rest; with T set to
    the autopilot's real response time the boat gets the acceleration the controller
    asked for instead of the hull's. Not clipped here.
    """
    tau_u_n = _clip(tau_u_n, hull.tau_u_max_n)
    tau_r_n_m = _clip(tau_r_n_m, hull.tau_r_max_n_m)
    speed_response_s = autopilot.speed_response_s or hull.m11 / hull.du
    yaw_rate_response_s = autopilot.yaw_rate_response_s or hull.m33 / hull.dr
    u_dot = (tau_u_n + hull.m22 * state.v * state.r - hull.du * state.u) / hull.m11  # Eq. 1, surge
    r_dot = (tau_r_n_m + (hull.m11 - hull.m22) * state.u * state.v - hull.dr * state.r) / hull.m33  # Eq. 1, yaw
    return state.u + speed_response_s * u_dot, state.r + yaw_rate_response_s * r_dot


def ardupilot_guided(tau_u_n: float, tau_r_n_m: float, state: VesselState, hull: HullParams,
                     autopilot: AutopilotParams, *, target_system: int, target_component: int,
                     time_boot_ms: int) -> mavlink2.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET for Rover GUIDED: body yaw rate and thrust = speed / WP_SPEED.

    Rover takes thrust in [-1, 1] as a target speed of thrust x WP_SPEED, so the speed
    setpoint is clipped to +-WP_SPEED by the thrust clip, and the yaw rate to ATC_STR_RAT_MAX.
    """
    speed_m_s, yaw_rate_rad_s = guided_speed_and_yaw_rate(tau_u_n, tau_r_n_m, state, hull, autopilot)
    return mavlink2.MAVLink_set_attitude_target_message(
        time_boot_ms=time_boot_ms, target_system=target_system, target_component=target_component,
        type_mask=GUIDED_TYPE_MASK, q=_IDENTITY_QUATERNION, body_roll_rate=0.0, body_pitch_rate=0.0,
        body_yaw_rate=_clip(yaw_rate_rad_s, autopilot.max_yaw_rate_rad_s),
        thrust=_clip(speed_m_s / autopilot.wp_speed_m_s, 1.0))


def rc_pwm_us(command: float, channel: RcChannel) -> int:
    """The pulse [us] that ArduPilot reads as `command` in [-1, 1] on `channel`, to the nearest microsecond.

    The inverse of RC_Channel::pwm_to_angle_dz_trim, which reads a pulse within trim +-
    deadzone as 0 and is linear from the deadzone's edge to RCn_MAX (or RCn_MIN):
    a pulse scaled from trim alone would lose the deadzone's share of every command.
    """
    if command > 0:
        edge_us = channel.trim_us + channel.deadzone_us
        return round(edge_us + command * (channel.max_us - edge_us))
    if command < 0:
        edge_us = channel.trim_us - channel.deadzone_us
        return round(edge_us + command * (edge_us - channel.min_us))
    return channel.trim_us


def rc_reads_negative(pwm_us: int, channel: RcChannel) -> bool:
    """Whether ArduPilot reads `pwm_us` on a throttle channel as a negative whole per cent.

    RC_Channel::pwm_to_angle_dz_trim scaled to +-100 and stored in an int16 truncates towards
    zero: a pulse just below the deadzone reads 0, not negative.
    """
    edge_us = channel.trim_us - channel.deadzone_us
    return 100 * (max(pwm_us, channel.min_us) - edge_us) <= -(edge_us - channel.min_us)


def manual_control_axis(pwm_us: int, channel: RcChannel) -> int:
    """The MANUAL_CONTROL axis value in [-1000, 1000] that ArduPilot turns into `pwm_us` on `channel`.

    GCS_MAVLINK::manual_override overrides the channel with
    trunc(RCn_MIN + (RCn_MAX - RCn_MIN) (value + 1000) / 2000). The smallest value that
    reaches `pwm_us` gives exactly `pwm_us`: one step of value moves the pulse by
    (RCn_MAX - RCn_MIN) / 2000, under 1 us for any range within 800..2200 us.
    """
    span_us = channel.max_us - channel.min_us
    steps = -(-2 * STICK_FULL_SCALE * (pwm_us - channel.min_us) // span_us)  # a ceiling, in integers
    return max(-STICK_FULL_SCALE, min(STICK_FULL_SCALE, steps - STICK_FULL_SCALE))


def ardupilot_manual(tau_u_n: float, tau_r_n_m: float, state: VesselState, hull: HullParams,
                     autopilot: AutopilotParams, *, target_system: int, target_component: int,
                     time_boot_ms: int) -> mavlink2.MAVLink_manual_control_message:
    """MANUAL_CONTROL for Rover MANUAL: y = steering, z = throttle, tau over its saturation.

    Rover turns y and z into an RC override of its steering and throttle channels, then
    reads those through their deadzones; each axis is the value whose pulse reads back
    as the fraction asked for (`rc_pwm_us`, `manual_control_axis`). x and r are flagged unused.
    """
    steering = _clip(tau_r_n_m / hull.tau_r_max_n_m, 1.0)
    throttle = _clip(tau_u_n / hull.tau_u_max_n, 1.0)
    return mavlink2.MAVLink_manual_control_message(
        target=target_system, x=STICK_UNUSED,
        y=manual_control_axis(rc_pwm_us(steering, autopilot.rc_steering), autopilot.rc_steering),
        z=manual_control_axis(rc_pwm_us(throttle, autopilot.rc_throttle), autopilot.rc_throttle),
        r=STICK_UNUSED, buttons=0)


def thruster_forces(tau_u_n: float, tau_r_n_m: float, autopilot: AutopilotParams) -> tuple[float, float]:
    """Port (left) and starboard (right) thrust [N] giving tau_u and tau_r, within each thruster's limit.

    NED: a forward push on the port thruster (body y = -B/2) turns the bow to starboard,
    so tau_u = T_L + T_R and tau_r = (T_L - T_R) B/2. When the thrusters cannot give
    both, the yaw moment is kept and the surge force reduced, as ArduPilot's own
    skid-steer mixer prioritises steering: heading is what keeps the swarm apart.
    """
    limit_n = autopilot.thruster_max_force_n
    differential_n = _clip(tau_r_n_m / autopilot.thruster_spacing_m, limit_n)
    common_n = _clip(tau_u_n / 2.0, limit_n - abs(differential_n))
    return common_n + differential_n, common_n - differential_n


def differential_thrust(tau_u_n: float, tau_r_n_m: float, state: VesselState, hull: HullParams,
                        autopilot: AutopilotParams, *, target_system: int, target_component: int,
                        time_boot_ms: int) -> mavlink2.MAVLink_rc_channels_override_message:
    """RC_CHANNELS_OVERRIDE for a twin-thruster boat (SERVOn_FUNCTION 73/74) in MANUAL.

    The per-thruster commands n = T / T_max are sent as the steering and throttle that
    ArduPilot's skid-steer mixer (left = throttle + steering, right = throttle - steering)
    turns back into n_L and n_R: steering = (n_L - n_R)/2, throttle = (n_L + n_R)/2, each
    sent as the pulse the vehicle reads back as that value (`rc_pwm_us`). Going through
    the mixer rather than driving the thruster outputs directly keeps the autopilot's
    arming checks and failsafes in force.
    """
    left_n, right_n = thruster_forces(tau_u_n, tau_r_n_m, autopilot)
    left = left_n / autopilot.thruster_max_force_n
    right = right_n / autopilot.thruster_max_force_n
    throttle_us = rc_pwm_us((left + right) / 2.0, autopilot.rc_throttle)
    steering = (left - right) / 2.0
    if autopilot.steering_flips_in_reverse and rc_reads_negative(throttle_us, autopilot.rc_throttle):
        # Rover will turn this sign over (PILOT_STEER_TYPE): without the flip here, the
        # thrusters would swap their shares whenever both push astern on average.
        steering = -steering
    channels = [RC_CHANNEL_UNUSED] * 18
    channels[autopilot.rc_steering_channel - 1] = rc_pwm_us(steering, autopilot.rc_steering)
    channels[autopilot.rc_throttle_channel - 1] = throttle_us
    return mavlink2.MAVLink_rc_channels_override_message(target_system, target_component, *channels)


@dataclass(frozen=True)
class Profile:
    """A registered mapping: its function, the Rover mode it needs, the parameters it needs set."""

    name: str
    setpoint: SetpointFunction
    vehicle_mode: RoverMode
    message_type: str
    #: AutopilotParams fields that have no default this profile can use.
    requires: tuple[str, ...] = ()
    #: What the mapping depends on, read from the vehicle at start (`bridge.vehicle_params`): "guided"
    #: (GUIDED's speed and turn-rate scale), "rc" (the steering and throttle channels), "skid_steering".
    reads: tuple[str, ...] = ()

    def zero_setpoint(self, hull: HullParams, autopilot: AutopilotParams, *, target_system: int,
                      target_component: int, time_boot_ms: int) -> mavlink2.MAVLink_message:
        """The "stop" setpoint: zero tau at rest, i.e. zero speed and turn rate, neutral sticks."""
        return self.setpoint(0.0, 0.0, AT_REST, hull, autopilot, target_system=target_system,
                             target_component=target_component, time_boot_ms=time_boot_ms)

    def checked_setpoint(self, tau_u_n: float, tau_r_n_m: float, state: VesselState, hull: HullParams,
                         autopilot: AutopilotParams, **targets) -> tuple[mavlink2.MAVLink_message, str | None]:
        """The setpoint for this tau, or the zero setpoint and why, when no vehicle may get it.

        Every path into a vehicle (the live streams, HIL, the tlog export) goes through here:
        a non-finite or implausible tau, a non-finite vessel state, or a setpoint that would
        carry a non-finite field never leaves the bridge.
        """
        reason = implausible_tau(tau_u_n, tau_r_n_m, hull)
        if reason is None and not all(math.isfinite(v) for v in astuple(state)):
            reason = f"vessel state has non-finite values {state}"
        if reason is None:
            message = self.setpoint(tau_u_n, tau_r_n_m, state, hull, autopilot, **targets)
            bad = [name for name in message.get_fieldnames()
                   if isinstance(getattr(message, name), float) and not math.isfinite(getattr(message, name))]
            if not bad:
                return message, None
            reason = f"{self.message_type} field(s) {', '.join(bad)} would not be finite"
        return self.zero_setpoint(hull, autopilot, **targets), reason


def implausible_tau(tau_u_n: float, tau_r_n_m: float, hull: HullParams) -> str | None:
    """Why no vehicle may be given this tau (non-finite, or beyond `IMPLAUSIBLE_TAU_FACTOR` x saturation), or None."""
    if not (math.isfinite(tau_u_n) and math.isfinite(tau_r_n_m)):
        return f"tau ({tau_u_n}, {tau_r_n_m}) is not finite"
    for name, value, limit in (("tau_u", tau_u_n, hull.tau_u_max_n), ("tau_r", tau_r_n_m, hull.tau_r_max_n_m)):
        if abs(value) > IMPLAUSIBLE_TAU_FACTOR * limit:
            return (f"{name} = {value:g} is more than {IMPLAUSIBLE_TAU_FACTOR:g} x its saturation {limit:g} "
                    "(a unit error or a corrupt message)")
    return None


PROFILES: dict[str, Profile] = {profile.name: profile for profile in (
    Profile("ardupilot-guided", ardupilot_guided, RoverMode.GUIDED, "SET_ATTITUDE_TARGET",
            reads=("guided",)),
    Profile("ardupilot-manual", ardupilot_manual, RoverMode.MANUAL, "MANUAL_CONTROL", reads=("rc",)),
    Profile("differential-thrust", differential_thrust, RoverMode.MANUAL, "RC_CHANNELS_OVERRIDE",
            requires=("thruster_spacing_m", "thruster_max_force_n"), reads=("rc", "skid_steering")),
)}


class UnknownProfileError(ValueError):
    """A profile name that is not in `PROFILES`."""


def get_profile(name: str) -> Profile:
    """The registered profile `name`; `UnknownProfileError` listing the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise UnknownProfileError(f"unknown mapping profile {name!r}; known profiles: "
                                  f"{', '.join(sorted(PROFILES))}") from None

