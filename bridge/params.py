"""The inputs of the mapping profiles other than tau: hull model, autopilot settings, vessel state."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum


@dataclass(frozen=True)
class HullParams:
    """Eq. 1 of the paper, component form, with the actuator saturation of the controller.

    m11 u' = m22 v r - du u + tau_u;  m22 v' = -m11 u r - dv v;  m33 r' = (m11 - m22) u v - dr r + tau_r.
    """

    m11: float  #: surge inertia with added mass [kg]
    m22: float  #: sway inertia with added mass [kg]
    m33: float  #: yaw inertia with added mass [kg.m2]
    du: float  #: linear surge damping [kg/s]
    dv: float  #: linear sway damping [kg/s]
    dr: float  #: linear yaw damping [kg.m2/s]
    tau_u_max_n: float  #: surge force saturation |tau_u| <= tau_u_max_n [N]
    tau_r_max_n_m: float  #: yaw moment saturation |tau_r| <= tau_r_max_n_m [N.m]


#: The paper's 13 m hull.
PAPER_HULL_13M = HullParams(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4,
                            tau_u_max_n=1e6, tau_r_max_n_m=1e9)


@dataclass(frozen=True)
class RcChannel:
    """One RC input channel as the autopilot reads it: RCn_MIN, RCn_TRIM, RCn_MAX, RCn_DZ [us].

    ArduPilot reads a pulse inside trim +- deadzone as 0, and scales the rest linearly
    from the deadzone's edge to the end of its side (RC_Channel::pwm_to_angle_dz_trim).
    """

    min_us: int = 1100
    trim_us: int = 1500
    max_us: int = 1900
    #: Rover's own default for its steering and throttle channels (RC_Channel's is 0).
    deadzone_us: int = 30

    def problem(self) -> str | None:
        """Why ArduPilot could not read both directions on this channel, or None."""
        if self.min_us < self.trim_us - self.deadzone_us and self.trim_us + self.deadzone_us < self.max_us:
            return None
        return (f"needs min < trim - deadzone and trim + deadzone < max, got min {self.min_us}, trim "
                f"{self.trim_us}, max {self.max_us}, deadzone {self.deadzone_us} us")


@dataclass(frozen=True)
class AutopilotParams:
    """What the bridge must know of one boat's autopilot; defaults are ArduPilot Rover's own.

    The fields whose comment names a vehicle parameter mirror it (those of the RC
    channels named as ``rc_steering.min_us``). At start the bridge reads them from the
    vehicle (docs/mavlink.md): a field in `explicit` must then match the vehicle's
    value, the others take it.
    """

    #: WP_SPEED: the speed that SET_ATTITUDE_TARGET thrust = 1 stands for [m/s].
    wp_speed_m_s: float = 2.0
    #: ATC_STR_RAT_MAX: the turn rate the steering controller is limited to [rad/s] (inf: no limit).
    max_yaw_rate_rad_s: float = math.radians(120.0)
    #: Response time of the autopilot's speed loop [s]; None: the hull's own, m11/du.
    speed_response_s: float | None = None
    #: Response time of the autopilot's turn-rate loop [s]; None: the hull's own, m33/dr.
    yaw_rate_response_s: float | None = None
    #: Lateral distance between the two thrusters of a twin-thruster boat [m].
    thruster_spacing_m: float | None = None
    #: Largest forward (and reverse) force of one thruster [N].
    thruster_max_force_n: float | None = None
    #: RCMAP_ROLL: the RC channel carrying steering.
    rc_steering_channel: int = 1
    #: RCMAP_THROTTLE: the RC channel carrying throttle.
    rc_throttle_channel: int = 3
    #: RCn_MIN, RCn_TRIM, RCn_MAX, RCn_DZ of the steering channel.
    rc_steering: RcChannel = RcChannel()
    #: The same of the throttle channel.
    rc_throttle: RcChannel = RcChannel()
    #: PILOT_STEER_TYPE 0 or 2 (Rover's default): Rover turns the steering input's sign over
    #: while the throttle input it reads is negative, as a car's steering reverses when backing up.
    steering_flips_in_reverse: bool = True
    #: The mirroring fields the scenario set itself (not left to the vehicle or the defaults).
    explicit: frozenset[str] = frozenset()

    def value(self, name: str):
        """A mirroring field's value by name (``rc_steering.min_us`` is a field of a channel)."""
        channel, _, field_name = name.rpartition(".")
        return getattr(getattr(self, channel) if channel else self, field_name)


class RoverMode(IntEnum):
    """ArduPilot Rover custom_mode numbers of the modes the bridge requests."""

    MANUAL = 0
    HOLD = 4
    GUIDED = 15


@dataclass(frozen=True)
class VesselState:
    """One vehicle's state as on the wire (STATE record): NED pose, body-frame velocities."""

    x: float = 0.0  #: north [m]
    y: float = 0.0  #: east [m]
    psi: float = 0.0  #: heading, from north towards east [rad]
    u: float = 0.0  #: surge [m/s]
    v: float = 0.0  #: sway [m/s]
    r: float = 0.0  #: yaw rate, positive turning the bow to starboard [rad/s]


AT_REST = VesselState()
