"""Ship evasion (S9-S12): the safety layer's steering lever against moving obstacles.

Surge alone cannot take a USV out of a ship's way: a ship bearing down on a USV at rest
closes whatever the USV's thrust (docs/safety.md, assumption 4). Evasion is a backup
manoeuvre with a switch-in test from the hull's reach: each ship sails a straight track at
its current velocity (predicted, not treated as static); a USV in the ship's corridor ahead
of it, whose time to run out of that corridor sideways is not comfortably shorter than the
ship's time to arrive, is given the virtual velocity of that escape, square to the ship's
track, away from it, at the evasion speed. The allocation (Eqs. 24-31) then steers and
drives it there like any other virtual velocity, and the braking barrier (S1-S8) still caps
its surge against the other USVs and the static obstacles.

Conventions: ship o at q_o with velocity w_o != 0, track direction a_o = w_o/|w_o|, its left
normal c_o = (-a_y, a_x). For USV i at p_i: along-track s = (p_i - q_o).a_o (> 0 ahead of the
ship), cross-track y = (p_i - q_o).c_o. The corridor half-width is
rho_o = r_o + safety_margin_m + safety_ship_buffer_m.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .params import ControllerParams

__all__ = ["Evasion", "corridor_offset", "cross_track_stop", "escape_time", "evasion_direction", "ship_arrival_time", "ship_evasion", "ship_track_frame"]

#: Below this speed an obstacle is static: the braking barrier alone keeps clear of it [m/s].
MOVING_MPS = 0.1
#: Time before a USV's cross-track braking takes hold (S12): the turn of the thrust onto the new
#: heading, of the order of the heading filter's response (Eq. 31) [s].
REACTION_S = 1.0


def ship_track_frame(p: np.ndarray, ships: np.ndarray, ship_velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S9) Along-track s and cross-track y of each USV from each ship, shapes (n, m) [m]."""
    speed = np.hypot(ship_velocities[:, 0], ship_velocities[:, 1])
    a = ship_velocities / np.maximum(speed, MOVING_MPS)[:, None]
    rel = p[:, None, :] - ships[None, :, :]
    s = rel[..., 0] * a[:, 0] + rel[..., 1] * a[:, 1]
    y = -rel[..., 0] * a[:, 1] + rel[..., 1] * a[:, 0]
    return s, y


def ship_arrival_time(s: np.ndarray, closing_mps: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """(S10) t_arr = max(0, s - rho) / closing speed: when the ship's corridor front reaches the USV [s].

    inf for a USV the ship has passed (s <= -rho) or does not close on (closing speed <= 0).
    """
    ahead = (s > -rho) & (closing_mps > 0.0)
    return np.where(ahead, np.maximum(0.0, s - rho) / np.where(ahead, closing_mps, 1.0), np.inf)


def escape_time(y: np.ndarray, rho: np.ndarray, speed_mps: float, lead_s: float) -> np.ndarray:
    """(S11) t_esc = (rho - |y|) / v_e + lead: time to run sideways out of the corridor, with the turn's lead [s]."""
    return np.maximum(0.0, rho - np.abs(y)) / speed_mps + lead_s


def cross_track_stop(y: np.ndarray, cross_mps: np.ndarray, accel_mps2: np.ndarray) -> np.ndarray:
    """(S12) y_stop = y + v_c (t_react + |v_c| / 2a): where the USV's cross-track run ends if it reacts and brakes [m]."""
    return y + cross_mps * (REACTION_S + np.abs(cross_mps) / (2.0 * accel_mps2[:, None]))


def evasion_direction(y_stop: np.ndarray, ship_velocities: np.ndarray) -> np.ndarray:
    """(S13) Unit escape direction sgn(y_stop) c_o, square to the track, away from it; ties go to +c_o. Shape (n, m, 2)."""
    speed = np.hypot(ship_velocities[:, 0], ship_velocities[:, 1])
    a = ship_velocities / np.maximum(speed, MOVING_MPS)[:, None]
    side = np.where(y_stop < 0.0, -1.0, 1.0)
    return side[..., None] * np.stack((-a[:, 1], a[:, 0]), axis=1)[None, :, :]


def corridor_offset(y: np.ndarray, y_stop: np.ndarray) -> np.ndarray:
    """(S14) Least |cross-track offset| on the run from y to y_stop: 0 where it crosses the track [m]."""
    return np.where(np.sign(y) * np.sign(y_stop) <= 0.0, 0.0, np.minimum(np.abs(y), np.abs(y_stop)))


@dataclasses.dataclass(frozen=True)
class Evasion:
    """Which USVs evade and how.

    Attributes
    ----------
    active : ndarray of bool, shape (n,)
        USVs given an escape velocity this step.
    velocity : ndarray, shape (n, 2)
        Their escape velocity in NED [m/s] (zero rows where not active).
    ship : ndarray of int, shape (n,)
        The ship each evades (the one arriving first), -1 where not active.
    late : ndarray of bool, shape (n,)
        Active USVs whose run out of the corridor, without the lead, takes longer than the
        ship needs to arrive: the hull's reach does not promise clearance.
    """

    active: np.ndarray
    velocity: np.ndarray
    ship: np.ndarray
    late: np.ndarray


def ship_evasion(p: np.ndarray, w: np.ndarray, obstacles: np.ndarray, obstacle_velocities: np.ndarray,
                 r_o: np.ndarray, accel_mps2: np.ndarray, params: ControllerParams) -> Evasion:
    """The evasion of every USV from every moving obstacle (S9-S14).

    `w` are the USVs' NED velocities [m/s], `accel_mps2` each one's full-thrust acceleration T/m11.
    A USV evades ship o when its cross-track run (S14) reaches into the corridor, |y| < rho_o, and
    the ship arrives (S10) before the USV could be out of it with the lead (S11); it evades the
    ship that arrives first, towards the side where its cross-track run ends (S12, S13).
    """
    n = p.shape[0]
    moving = np.hypot(obstacle_velocities[:, 0], obstacle_velocities[:, 1]) >= MOVING_MPS
    none = Evasion(active=np.zeros(n, dtype=bool), velocity=np.zeros((n, 2)), ship=np.full(n, -1),
                   late=np.zeros(n, dtype=bool))
    if not moving.any():
        return none
    index = np.flatnonzero(moving)
    ships, ship_v = obstacles[index], obstacle_velocities[index]
    rho = (r_o[index] + params.safety_margin_m + params.safety_ship_buffer_m)[None, :]
    s, y = ship_track_frame(p, ships, ship_v)
    speed = np.hypot(ship_v[:, 0], ship_v[:, 1])
    a = ship_v / speed[:, None]
    along_mps = w @ a.T
    cross_mps = -w[:, 0:1] * a[:, 1] + w[:, 1:2] * a[:, 0]
    y_stop = cross_track_stop(y, cross_mps, accel_mps2)
    y_near = corridor_offset(y, y_stop)
    t_arr = ship_arrival_time(s, speed[None, :] - along_mps, rho)
    lead, v_e = params.safety_ship_lead_s, params.safety_evasion_speed_mps
    threat = (y_near < rho) & (t_arr <= escape_time(y_near, rho, v_e, lead))
    if not threat.any():
        return none
    first = np.argmin(np.where(threat, t_arr, np.inf), axis=1)
    active = threat.any(axis=1)
    rows = np.arange(n)
    direction = evasion_direction(y_stop, ship_v)[rows, first]
    late = active & (t_arr[rows, first] < escape_time(y_near, rho, v_e, 0.0)[rows, first])
    return Evasion(active=active, velocity=np.where(active[:, None], v_e * direction, 0.0),
                   ship=np.where(active, index[first], -1), late=late)
