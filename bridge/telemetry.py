"""What a vehicle reports, as pure functions: its telemetry to a STATE and back, its HEARTBEAT.

LOCAL_POSITION_NED gives the NED position and the NED velocity (vx north, vy east);
ATTITUDE gives yaw and the body rates. The body-frame velocities of the STATE are the
NED velocity rotated by -psi:

    u =  vx cos psi + vy sin psi,    v = -vx sin psi + vy cos psi,    r = yawspeed.
"""

from __future__ import annotations

import math

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.params import VesselState


def state_from_telemetry(local_position: mavlink2.MAVLink_local_position_ned_message,
                         attitude: mavlink2.MAVLink_attitude_message) -> VesselState:
    """The STATE (x, y, psi, u, v, r) of a vehicle from its latest LOCAL_POSITION_NED and ATTITUDE."""
    psi = attitude.yaw
    cos_psi, sin_psi = math.cos(psi), math.sin(psi)
    return VesselState(x=local_position.x, y=local_position.y, psi=psi,
                       u=local_position.vx * cos_psi + local_position.vy * sin_psi,
                       v=-local_position.vx * sin_psi + local_position.vy * cos_psi,
                       r=attitude.yawspeed)


def telemetry_messages(state: VesselState, time_boot_ms: int) -> tuple[
        mavlink2.MAVLink_local_position_ned_message, mavlink2.MAVLink_attitude_message]:
    """The LOCAL_POSITION_NED and ATTITUDE a level boat in `state` reports (inverse of `state_from_telemetry`)."""
    cos_psi, sin_psi = math.cos(state.psi), math.sin(state.psi)
    local_position = mavlink2.MAVLink_local_position_ned_message(
        time_boot_ms=time_boot_ms, x=state.x, y=state.y, z=0.0,
        vx=state.u * cos_psi - state.v * sin_psi, vy=state.u * sin_psi + state.v * cos_psi, vz=0.0)
    attitude = mavlink2.MAVLink_attitude_message(
        time_boot_ms=time_boot_ms, roll=0.0, pitch=0.0, yaw=math.remainder(state.psi, math.tau),
        rollspeed=0.0, pitchspeed=0.0, yawspeed=state.r)
    return local_position, attitude


def vehicle_heartbeat(mode: int, armed: bool, *, autopilot: int = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
                      ) -> mavlink2.MAVLink_heartbeat_message:
    """The HEARTBEAT an ArduPilot boat in Rover mode `mode` sends (`autopilot`: as another firmware would)."""
    base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink2.MAVLink_heartbeat_message(
        type=mavlink2.MAV_TYPE_SURFACE_BOAT, autopilot=autopilot,
        base_mode=base_mode, custom_mode=int(mode),
        system_status=mavlink2.MAV_STATE_ACTIVE if armed else mavlink2.MAV_STATE_STANDBY, mavlink_version=3)


def mode_name(mode: int) -> str:
    """A Rover custom_mode by name (HOLD, GUIDED, ...)."""
    return mavutil.mode_mapping_rover.get(mode, f"mode {mode}")
