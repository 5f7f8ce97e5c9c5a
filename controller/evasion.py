"""Ship evasion (S9-S17): the safety layer's steering lever against moving obstacles.

Surge alone cannot take a USV out of a ship's way: a ship bearing down on a USV at rest
closes whatever the USV's thrust (docs/safety.md, assumption 4). Evasion is a backup
manoeuvre with a switch-in test from the hull's reach. Each ship is predicted on a straight
track at its current velocity. A USV in a ship's corridor ahead of it, whose time to run
out sideways is not comfortably shorter than the ship's time to arrive, either escapes (runs
out square to the track at the evasion speed, keeping pace with the ship where running
straight out would not clear its corridor), or, when its own course already clears the
ship's bow, stands on (holds that course and speed). Either way its preliminary input (Eq.
24) is replaced by a force along that velocity and the angle of Eq. 25 by the bow's or
(backing out) the stern's onto it (S16); the heading filter and yaw law (Eqs. 26-31) steer
to it as to any other, and the braking barrier (S1-S8) still caps its surge against the
other USVs and the static obstacles. The USVs in an escaping USV's lane run with it (S17):
otherwise the barrier held it behind them. (Through the virtual velocity
instead, the sway terms of Eq. 24 swung the force angle of a hull under way by up to 3 rad,
and it backed out of the corridor at 2 m/s.)

Conventions: ship o at q_o with velocity w_o != 0, track direction a_o = w_o/|w_o|, its left
normal c_o = (-a_y, a_x). For USV i at p_i: along-track s = (p_i - q_o).a_o (> 0 ahead of the
ship), cross-track y = (p_i - q_o).c_o. The corridor half-width is
rho_o = r_o + safety_margin_m + safety_ship_buffer_m.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .allocation import wrap_angle
from .params import ControllerParams

__all__ = ["Evasion", "corridor_offset", "cross_track_stop", "closest_approach", "escape_time",
           "escape_input", "escape_lane_leader", "escape_velocity", "evasion_direction", "ship_arrival_time",
           "ship_evasion", "ship_track_frame"]

#: Below this speed an obstacle is static: the braking barrier alone keeps clear of it [m/s].
MOVING_MPS = 0.1
#: Time before a USV's cross-track braking takes hold (S12): the turn of the thrust onto the new
#: heading, of the order of the heading filter's response (Eq. 31) [s].
REACTION_S = 1.0
#: Within this time of the escape speed at full thrust the escape force eases off (S16) [s].
ESCAPE_SETTLE_S = 0.25


def ship_track_frame(p: np.ndarray, ships: np.ndarray, ship_velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S9) Along-track s and cross-track y of each USV from each ship, shapes (n, m) [m]."""
    speed = np.hypot(ship_velocities[:, 0], ship_velocities[:, 1])
    a = ship_velocities / np.maximum(speed, MOVING_MPS)[:, None]
    rel = p[:, None, :] - ships[None, :, :]
    s = rel[..., 0] * a[:, 0] + rel[..., 1] * a[:, 1]
    y = -rel[..., 0] * a[:, 1] + rel[..., 1] * a[:, 0]
    return s, y


def ship_arrival_time(s: np.ndarray, closing_mps: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """(S10) t_arr = (s - rho) / closing speed ahead of the ship: when its corridor front reaches the USV [s].

    0 for a USV abeam of the ship (-rho < s <= rho), whatever the speeds: the front is there, and
    a USV keeping pace alongside a ship while it drifts into its side is in its way (ship-crossing
    seed 32, 21.9 m inside r_o when this waited for the ship to close along the track). inf for
    a USV the ship has passed (s <= -rho) or, ahead of it, does not close on (closing speed <= 0).
    """
    abeam = (s > -rho) & (s <= rho)
    ahead = (s > rho) & (closing_mps > 0.0)
    return np.where(abeam, 0.0, np.where(ahead, (s - rho) / np.where(ahead, closing_mps, 1.0), np.inf))


def escape_time(y: np.ndarray, rho: np.ndarray, speed_mps: float, lead_s: float) -> np.ndarray:
    """(S11) t_esc = (rho - |y|) / v_e + lead: time to run sideways out of the corridor, with the turn's lead [s]."""
    return np.maximum(0.0, rho - np.abs(y)) / speed_mps + lead_s


def cross_track_stop(y: np.ndarray, cross_mps: np.ndarray, accel_mps2: np.ndarray) -> np.ndarray:
    """(S12) y_stop = y + v_c (t_react + |v_c| / 2a): where a cross-track run ends if the USV reacts and brakes [m]."""
    return y + cross_mps * (REACTION_S + np.abs(cross_mps) / (2.0 * accel_mps2[:, None]))


def evasion_direction(y_stop: np.ndarray, ship_velocities: np.ndarray) -> np.ndarray:
    """(S13) Unit escape direction sgn(y_stop) c_o, square to the track, away from it (ties: +c_o), shape (n, m, 2)."""
    speed = np.hypot(ship_velocities[:, 0], ship_velocities[:, 1])
    a = ship_velocities / np.maximum(speed, MOVING_MPS)[:, None]
    side = np.where(y_stop < 0.0, -1.0, 1.0)
    return side[..., None] * np.stack((-a[:, 1], a[:, 0]), axis=1)[None, :, :]


def escape_velocity(direction: np.ndarray, keep_pace: np.ndarray, ship_velocities: np.ndarray, speed_mps: float,
                    top_speed_mps: np.ndarray) -> np.ndarray:
    """(S13) Escape velocity v_e e, plus a_o min(|w_o|, sqrt(V^2 - v_e^2)) where it keeps pace, shape (k, 2).

    `direction` e (k, 2), `keep_pace` (k,) and `top_speed_mps` V = T/du (k,) of each escaping
    USV, `ship_velocities` w_o (k, 2) of the ship it escapes. A USV ahead of the ship's centre
    whose run straight out at v_e would still pass within the corridor keeps pace with the
    ship as far as its top speed allows after the run out: in the ship's frame it then runs
    straight out sideways and the ship does not close on it. Square to the track at v_e alone,
    a USV just ahead of a ship's bow was run down while it escaped sideways at 5 m/s from a
    ship at 8 (ship-crossing seeds 91, 198). Keeping its own run ahead instead fed back on
    itself: the escape's speed-up raised the run it kept, and a USV ran out at 26 m/s (seed 32).
    Elsewhere the pace is not kept: it drags the USV along the ship's track, away from its task
    (sim 2's centre RMS after 20 s 13.2 m with it everywhere, 6.2 m without).
    """
    ship_speed = np.hypot(ship_velocities[:, 0], ship_velocities[:, 1])
    a = ship_velocities / np.maximum(ship_speed, MOVING_MPS)[:, None]
    pace = np.minimum(ship_speed, np.sqrt(np.maximum(0.0, top_speed_mps ** 2 - speed_mps ** 2)))
    return speed_mps * direction + np.where(keep_pace, pace, 0.0)[:, None] * a


def corridor_offset(y: np.ndarray, y_stop: np.ndarray) -> np.ndarray:
    """(S14) Least |cross-track offset| on the run from y to y_stop: 0 where it crosses the track [m]."""
    return np.where(np.sign(y) * np.sign(y_stop) <= 0.0, 0.0, np.minimum(np.abs(y), np.abs(y_stop)))


def closest_approach(rel: np.ndarray, velocity: np.ndarray, ship_velocity: np.ndarray) -> np.ndarray:
    """(S15) Closest distance of a USV to a ship's centre, both running straight at their velocities [m].

    rel = p_i - q_o (k, 2); the relative velocity is constant, so the distance is least at
    t* = max(0, -rel.w / |w|^2), w = velocity - ship velocity.
    """
    w = velocity - ship_velocity
    w2 = np.einsum("ij,ij->i", w, w)
    t = np.maximum(0.0, -np.einsum("ij,ij->i", rel, w) / np.maximum(w2, np.finfo(float).tiny))
    closest = rel + w * t[:, None]
    return np.hypot(closest[:, 0], closest[:, 1])


def escape_input(psi: np.ndarray, w: np.ndarray, escape_velocity: np.ndarray, m11: np.ndarray, du: np.ndarray,
                 thrust_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S16) Preliminary input (tau'_u, tau'_v) of the escape, shape (k, 2), and the body angle to steer to [rad].

    A force F = min(T, du max(v_e, w.e) + m11 max(0, v_e - w.e) / t_s) along the escape direction
    e: the drag at the escape speed, or at the speed it already runs out at (an escape never slows
    down), plus full thrust T until it is within t_s = ESCAPE_SETTLE_S of the escape speed. A
    backup manoeuvre spends the hull's reach: with a gentle speed-up (the velocity gain k5) a
    USV at rest in a column of escaping USVs held every follower to its own slow start behind
    it, and the ship ran the column down. The hull steers its bow onto e, or, where e lies more
    than 90 deg off the bow, its stern (it backs out: no U-turn in a ship's path), so the
    steering angle replaces Eq. 25's for these USVs.
    """
    v_e = np.hypot(escape_velocity[:, 0], escape_velocity[:, 1])
    e = escape_velocity / np.maximum(v_e, np.finfo(float).tiny)[:, None]
    along = np.einsum("ij,ij->i", w, e)
    force = np.minimum(thrust_n, du * np.maximum(v_e, along) + m11 * np.maximum(0.0, v_e - along) / ESCAPE_SETTLE_S)
    theta = wrap_angle(np.arctan2(e[:, 1], e[:, 0]) - psi)
    steer = np.where(np.abs(theta) > 0.5 * np.pi, wrap_angle(theta - np.pi), theta)
    return force[:, None] * np.stack((np.cos(theta), np.sin(theta)), axis=1), steer


def escape_lane_leader(p: np.ndarray, escapes: np.ndarray, active: np.ndarray, velocity: np.ndarray,
                       lane_length_m: float, lane_width_m: float) -> np.ndarray:
    """(S17) For each USV, the escaping USV whose escape it joins, -1 for none, shape (n,).

    The lane of an escaping USV i runs from p_i along its escape velocity for `lane_length_m`
    (R_a, where the barrier holds it back) and `lane_width_m` (r_r + margin) either side. A USV
    in it that is not evading itself would hold i to its own pace behind it (the braking barrier
    caps i's surge), so it escapes with i, at i's velocity; the USVs in its own lane join in
    turn. The nearest lane a USV is in wins; the index returned is the USV at the head of the
    chain, the one that escapes of its own accord.
    """
    n = p.shape[0]
    root = np.where(escapes, np.arange(n), -1)
    free = ~active
    heads = np.flatnonzero(escapes)
    while heads.size and free.any():
        v = velocity[root[heads]]
        e = v / np.maximum(np.hypot(v[:, 0], v[:, 1]), np.finfo(float).tiny)[:, None]
        rel = p[None, :, :] - p[heads][:, None, :]
        along = rel[..., 0] * e[:, 0:1] + rel[..., 1] * e[:, 1:2]
        lateral = np.abs(rel[..., 1] * e[:, 0:1] - rel[..., 0] * e[:, 1:2])
        blocks = free[None, :] & (along > 0.0) & (along < lane_length_m) & (lateral < lane_width_m)
        joins = np.flatnonzero(blocks.any(axis=0))
        root[joins] = root[heads[np.argmin(np.where(blocks[:, joins], along[:, joins], np.inf), axis=0)]]
        free[joins] = False
        heads = joins
    return np.where(escapes, -1, root)


@dataclasses.dataclass(frozen=True)
class Evasion:
    """Which USVs evade and how.

    Attributes
    ----------
    active : ndarray of bool, shape (n,)
        USVs given an escape velocity this step.
    velocity : ndarray, shape (n, 2)
        Their escape velocity in NED [m/s]: square to the ship's track, or, standing on, the
        USV's own velocity (zero rows where not active).
    ship : ndarray of int, shape (n,)
        The ship each evades (the one arriving first), -1 where not active; the braking barrier
        leaves out the USV's constraint with it.
    late : ndarray of bool, shape (n,)
        Active USVs whose escape, were it at full speed from now, would still pass within
        r_o + safety_margin_m of the ship's centre (S15): clearance is not promised.
    standing_on : ndarray of bool, shape (n,)
        Active USVs that hold their own course and speed across the ship's bow.
    """

    active: np.ndarray
    velocity: np.ndarray
    ship: np.ndarray
    late: np.ndarray
    standing_on: np.ndarray


def ship_evasion(p: np.ndarray, w: np.ndarray, obstacles: np.ndarray, obstacle_velocities: np.ndarray,
                 r_o: np.ndarray, accel_mps2: np.ndarray, top_speed_mps: np.ndarray,
                 params: ControllerParams) -> Evasion:
    """The evasion of every USV from every moving obstacle (S9-S17).

    `w` are the USVs' NED velocities [m/s], `accel_mps2` each one's full-thrust acceleration T/m11,
    `top_speed_mps` its top speed T/du.
    Ship o concerns USV i when i's cross-track run (S14) reaches into the corridor and the ship
    arrives (S10) before i could be out of it with the lead (S11). If, both keeping their
    velocities, they would pass within rho_o (S15), i escapes the first such ship towards the
    side where its run ends (S12, S13); else, ahead of the ship's bow (s > rho_o), i stands on:
    it holds its course and speed, which clear the bow, and is not braked for that ship.
    Abeam of the ship on a course that clears it, i does not evade: the braking barrier keeps
    its constraint with the ship. A USV in an escaper's lane escapes with it (S17).
    """
    n = p.shape[0]
    moving = np.hypot(obstacle_velocities[:, 0], obstacle_velocities[:, 1]) >= MOVING_MPS
    none = Evasion(active=np.zeros(n, dtype=bool), velocity=np.zeros((n, 2)), ship=np.full(n, -1),
                   late=np.zeros(n, dtype=bool), standing_on=np.zeros(n, dtype=bool))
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
    rel = p[:, None, :] - ships[None, :, :]
    on_course = closest_approach(rel.reshape(-1, 2), np.repeat(w, len(index), axis=0),
                                 np.tile(ship_v, (n, 1))).reshape(n, -1) < rho
    near = (y_near < rho) & (t_arr <= escape_time(y_near, rho, v_e, lead))
    threat = near & on_course
    # Across the ship's bow on a course that clears it: braking (S6) would stop it in the way.
    # Not abeam: standing on there held a USV alongside a ship for 48 s, and the swarm with it
    # (seed 32); the braking barrier keeps that one clear.
    stand_on = near & ~on_course & (s > rho)
    if not (threat | stand_on).any():
        return none
    rows = np.arange(n)
    escapes = threat.any(axis=1)
    first = np.where(escapes, np.argmin(np.where(threat, t_arr, np.inf), axis=1),
                     np.argmin(np.where(stand_on, t_arr, np.inf), axis=1))
    active = escapes | stand_on.any(axis=1)
    direction = evasion_direction(y_stop, ship_v)[rows, first]
    keep_pace = (s[rows, first] > 0.0) & (closest_approach(rel[rows, first], v_e * direction, ship_v[first])
                                           < rho[0, first])
    velocity = np.where(escapes[:, None], escape_velocity(direction, keep_pace, ship_v[first], v_e, top_speed_mps),
                        np.where(active[:, None], w, 0.0))
    leader = escape_lane_leader(p, escapes, active, velocity, params.usv_avoid_radius_m,
                                params.usv_safe_radius_m + params.safety_margin_m)
    joins = leader >= 0
    velocity[joins], first[joins] = velocity[leader[joins]], first[leader[joins]]
    escapes = escapes | joins
    active = active | joins
    closest = closest_approach(p - ships[first], velocity, ship_v[first])
    late = active & (closest < r_o[index][first] + params.safety_margin_m)
    return Evasion(active=active, velocity=velocity, ship=np.where(active, index[first], -1), late=late,
                   standing_on=active & ~escapes)
