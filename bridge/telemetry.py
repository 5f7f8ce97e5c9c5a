"""What a vehicle reports, as pure functions: its telemetry to a STATE and back, its HEARTBEAT.

Position and velocity come from GLOBAL_POSITION_INT when the scenario is geo-referenced
(`[geo] origin`): WGS-84 latitude and longitude, projected into the scenario's frame
(`runtime.geo`), and the ground velocity (vx north, vy east) in the vehicle's local NED,
rotated into that frame. Every boat is then in one frame, whatever its own EKF origin.
Without an origin they come from LOCAL_POSITION_NED, which is relative to each autopilot's
EKF origin (where it got its first GPS fix): boats booted at different places disagree.
ATTITUDE gives yaw and the body rates. The body-frame velocities of the STATE are the
NED velocity rotated by -psi:

    u =  vx cos psi + vy sin psi,    v = -vx sin psi + vy cos psi,    r = yawspeed.
"""

from __future__ import annotations

import math

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.params import VesselState
from runtime.geo import GeoOrigin

#: GLOBAL_POSITION_INT units: degrees x 1e7, millimetres, centimetres per second, centidegrees.
DEG_E7 = 1e7
#: GLOBAL_POSITION_INT.hdg when the heading is not known.
HEADING_UNKNOWN = 65535


def _body_state(north_m: float, east_m: float, velocity_north_m_s: float, velocity_east_m_s: float,
                attitude: mavlink2.MAVLink_attitude_message) -> VesselState:
    psi = attitude.yaw
    cos_psi, sin_psi = math.cos(psi), math.sin(psi)
    return VesselState(x=north_m, y=east_m, psi=psi,
                       u=velocity_north_m_s * cos_psi + velocity_east_m_s * sin_psi,
                       v=-velocity_north_m_s * sin_psi + velocity_east_m_s * cos_psi,
                       r=attitude.yawspeed)


def state_from_global_position(global_position: mavlink2.MAVLink_global_position_int_message,
                               attitude: mavlink2.MAVLink_attitude_message, origin: GeoOrigin) -> VesselState:
    """The STATE in `origin`'s frame of a vehicle from its latest GLOBAL_POSITION_INT and ATTITUDE."""
    lat_deg, lon_deg = global_position.lat / DEG_E7, global_position.lon / DEG_E7
    north_m, east_m = (float(c) for c in origin.north_east(lat_deg, lon_deg))
    velocity = origin.velocity_ned(lat_deg, lon_deg, (global_position.vx / 100.0, global_position.vy / 100.0,
                                                      global_position.vz / 100.0))
    return _body_state(north_m, east_m, float(velocity[0]), float(velocity[1]), attitude)


def state_from_telemetry(local_position: mavlink2.MAVLink_local_position_ned_message,
                         attitude: mavlink2.MAVLink_attitude_message) -> VesselState:
    """The STATE (x, y, psi, u, v, r) in the autopilot's EKF frame from its LOCAL_POSITION_NED and ATTITUDE."""
    return _body_state(local_position.x, local_position.y, local_position.vx, local_position.vy, attitude)


def _centi(value_m_s: float) -> int:
    """A velocity in GLOBAL_POSITION_INT's cm/s, within its int16 field."""
    return max(-32768, min(32767, round(value_m_s * 100.0)))


def telemetry_messages(state: VesselState, time_boot_ms: int, origin: GeoOrigin | None = None,
                       ekf_origin_m: tuple[float, float] = (0.0, 0.0)) -> list[mavlink2.MAVLink_message]:
    """What a level boat in `state` reports: LOCAL_POSITION_NED and ATTITUDE, and with an `origin`
    GLOBAL_POSITION_INT (the inverses of `state_from_telemetry` and `state_from_global_position`).

    LOCAL_POSITION_NED is relative to `ekf_origin_m`, the (x, y) in the scenario's frame where
    the autopilot's EKF set its origin (a real one: where it got its first GPS fix).
    """
    cos_psi, sin_psi = math.cos(state.psi), math.sin(state.psi)
    velocity_north_m_s = state.u * cos_psi - state.v * sin_psi
    velocity_east_m_s = state.u * sin_psi + state.v * cos_psi
    messages = [
        mavlink2.MAVLink_local_position_ned_message(
            time_boot_ms=time_boot_ms, x=state.x - ekf_origin_m[0], y=state.y - ekf_origin_m[1], z=0.0,
            vx=velocity_north_m_s, vy=velocity_east_m_s, vz=0.0),
        mavlink2.MAVLink_attitude_message(
            time_boot_ms=time_boot_ms, roll=0.0, pitch=0.0, yaw=math.remainder(state.psi, math.tau),
            rollspeed=0.0, pitchspeed=0.0, yawspeed=state.r)]
    if origin is not None:
        lat_deg, lon_deg = (float(c) for c in origin.geodetic_from_north_east(state.x, state.y))
        # Reported in the boat's own local NED, which is the origin's turned by the normals' angle.
        local = origin.velocity_local_ned(lat_deg, lon_deg, (velocity_north_m_s, velocity_east_m_s, 0.0))
        messages.append(mavlink2.MAVLink_global_position_int_message(
            time_boot_ms=time_boot_ms, lat=round(lat_deg * DEG_E7), lon=round(lon_deg * DEG_E7), alt=0,
            relative_alt=0, vx=_centi(local[0]), vy=_centi(local[1]), vz=_centi(local[2]),
            hdg=round(math.degrees(state.psi) % 360.0 * 100) % 36000))
    return messages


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
