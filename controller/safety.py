"""Safety layer (S1-S7): a braking-distance control barrier function on the surge force.

It sits between the autonomous task layer and the control allocation: the preliminary
input tau' (Eq. 24) gives the heading the allocation steers to (Eq. 25), and the layer
caps only its surge component, the one actuator of an underactuated hull that can always
reduce speed. The maths, its assumptions and where it fails: docs/safety.md.

Conventions: a constraint k joins USV row i to an "other" at q_k moving with w_k: another
USV j (member j >= 0, which obeys the same filter) or an obstacle (j = -1, which does not).
n_k = (q_k - p_i)/d_k points from i to the other; USV j looks along -n_k.

- (S1) braking distance D(|u|) of surge speed u under full reverse thrust T = tau_u_max
  with the hull's linear damping du, heading held: m11 u' = -du u - T until u = 0. T is
  each USV's own limit (`HullModel.surge_limit`): a constraint uses T_i for USV i, T_j for j.
- (S3) reach b(n): the largest advance along the unit vector n while braking with the
  heading held (sway decays freely: m22 v' = -dv v): D(|u|) max(0, sgn(u) e_psi.n)
  + (m22/dv) max(0, v e_perp.n).
- (S4) barrier h = d - (r + margin) - b_i(n) - b_j(-n): h >= 0 means both can still stop
  short of r (for an obstacle, b_j = 0).
- (S6) condition dh/dt >= -alpha h, linear in the surge forces: dh/dt = drift + A_i tau_i
  + A_j tau_j.
- (S7) filter: the least correction (min-norm per constraint, the largest per USV) of the
  saturated nominal tau_u; where that still fails, full reverse thrust for the members
  whose motion closes the gap; where even that fails, "unavoidable" (reported).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from .params import ControllerParams, HullModel

__all__ = [
    "SafetyResult",
    "barrier_rate",
    "braking_distance",
    "braking_distance_slope",
    "braking_reach",
    "braking_reach_rate",
    "candidate_pairs",
    "pair_cutoff_m",
    "safety_barrier",
    "safety_constraints",
    "safety_filter",
    "surge_correction",
]

#: A constraint counts as met when its residual (S6) is above -_TOL [m/s].
_TOL = 1e-9
#: Up to this many USVs every pair is a constraint; beyond, only the pairs within `pair_cutoff_m`.
ALL_PAIRS_UP_TO = 32


def braking_distance(u: np.ndarray, m11: np.ndarray, du: np.ndarray, tau_u_max: np.ndarray | float) -> np.ndarray:
    """(S1) Distance D(|u|) = m11 T/du^2 (x - ln(1 + x)), x = du |u|/T, run to rest at full reverse thrust T."""
    x = du * np.abs(u) / tau_u_max
    return m11 * tau_u_max / (du * du) * (x - np.log1p(x))


def braking_distance_slope(u: np.ndarray, m11: np.ndarray, du: np.ndarray, tau_u_max: np.ndarray | float) -> np.ndarray:
    """(S2) dD/d|u| = m11 |u| / (T + du |u|), the slope of (S1)."""
    a = np.abs(u)
    return m11 * a / (tau_u_max + du * a)


def _heading_components(psi: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """c = e_psi . n and s = e_perp . n with e_psi = (cos, sin) psi, e_perp = (-sin, cos) psi."""
    cos, sin = np.cos(psi), np.sin(psi)
    return cos * n[:, 0] + sin * n[:, 1], -sin * n[:, 0] + cos * n[:, 1]


def braking_reach(psi: np.ndarray, nu: np.ndarray, n: np.ndarray, m11: np.ndarray, m22: np.ndarray,
                  du: np.ndarray, dv: np.ndarray, tau_u_max: np.ndarray | float) -> np.ndarray:
    """(S3) b(n) = D(|u|) max(0, sgn(u) e_psi.n) + (m22/dv) max(0, v e_perp.n): advance along n while braking."""
    u, v = nu[:, 0], nu[:, 1]
    c, s = _heading_components(psi, n)
    return (braking_distance(u, m11, du, tau_u_max) * np.maximum(0.0, np.sign(u) * c)
            + m22 / dv * np.maximum(0.0, v * s))


def braking_reach_rate(psi: np.ndarray, nu: np.ndarray, n: np.ndarray, n_dot: np.ndarray, m11: np.ndarray,
                       m22: np.ndarray, du: np.ndarray, dv: np.ndarray,
                       tau_u_max: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """(S5) db/dt of (S3) along Eq. 1 as drift + gain tau_u; returns (drift [m/s], gain [m/s/N])."""
    u, v, r = nu[:, 0], nu[:, 1], nu[:, 2]
    c, s = _heading_components(psi, n)
    dc_n, ds_n = _heading_components(psi, n_dot)
    c_dot, s_dot = r * s + dc_n, -r * c + ds_n
    surge = (u * c > 0.0).astype(float)
    sway = (v * s > 0.0).astype(float)
    D = braking_distance(u, m11, du, tau_u_max)
    Dp = braking_distance_slope(u, m11, du, tau_u_max)
    u_dot_drift = (m22 * v * r - du * u) / m11
    v_dot = (-m11 * u * r - dv * v) / m22
    drift = surge * (Dp * c * u_dot_drift + D * np.sign(u) * c_dot) + sway * m22 / dv * (v_dot * s + v * s_dot)
    gain = surge * Dp * c / m11
    return drift, gain


def safety_barrier(d: np.ndarray, r_m: np.ndarray, reach_i: np.ndarray, reach_j: np.ndarray) -> np.ndarray:
    """(S4) h = d - r - b_i(n) - b_j(-n) [m], r including the margin; b_j = 0 for an obstacle."""
    return d - r_m - reach_i - reach_j


def barrier_rate(n: np.ndarray, w_rel: np.ndarray, rate_i: tuple[np.ndarray, np.ndarray],
                 rate_j: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S6) dh/dt = n.w_rel - db_i/dt - db_j/dt = drift + A_i tau_i + A_j tau_j; returns (drift, A_i, A_j)."""
    d_dot = np.einsum("ij,ij->i", n, w_rel)
    return d_dot - rate_i[0] - rate_j[0], -rate_i[1], -rate_j[1]


@dataclasses.dataclass(frozen=True)
class _Constraints:
    i: np.ndarray        # (k,) USV row
    j: np.ndarray        # (k,) USV row or -1 for an obstacle
    obstacle: np.ndarray  # (k,) obstacle index or -1 for a USV pair
    h: np.ndarray        # (k,) barrier (S4) [m]
    drift: np.ndarray    # (k,) dh/dt without the surge forces [m/s]
    A_i: np.ndarray      # (k,) dh/dt per N of tau_u of USV i
    A_j: np.ndarray      # (k,) the same for USV j (0 for an obstacle)


def pair_cutoff_m(eta: np.ndarray, nu: np.ndarray, obstacle_velocities: np.ndarray, hull: HullModel,
                  params: ControllerParams) -> float:
    """(S8) A distance beyond which no USV pair's condition (S6) can fail, whatever the surge forces.

    For a pair at distance d: h >= d - r - margin - bmax_i - bmax_j with bmax = D + (m22/dv)|v|
    (S3 with |c|, |s| <= 1), |n.w_rel| <= |w_i| + |w_j|, and |db/dt| <= B for any tau_u in
    [-T, T] (S5 with |c|, |s| <= 1, |c'|, |s'| <= |r| + |n'|, |n'| <= |w_i| + |w_j| over d,
    d at least r + margin). The residual (S6) is then positive when
    d > r + margin + 2 bmax + 2 (W + B) / alpha, with the swarm's largest bmax, speed W and B.
    """
    u, v, r = nu[:, 0], nu[:, 1], nu[:, 2]
    T = hull.surge_limit(params)
    speed = np.hypot(u, v)
    w_max = max(float(speed.max(initial=0.0)),
                float(np.hypot(obstacle_velocities[:, 0], obstacle_velocities[:, 1]).max(initial=0.0)))
    near_m = params.usv_safe_radius_m + params.safety_margin_m
    turn = np.abs(r) + 2.0 * w_max / near_m
    D = braking_distance(u, hull.m11, hull.du, T)
    Dp = braking_distance_slope(u, hull.m11, hull.du, T)
    sway_run = hull.m22 / hull.dv
    b_max = D + sway_run * np.abs(v)
    rate_max = (Dp * (np.abs(hull.m22 * v * r) + hull.du * np.abs(u) + T) / hull.m11 + D * turn
                + sway_run * (np.abs((hull.m11 * u * r + hull.dv * v) / hull.m22) + np.abs(v) * turn))
    return float(near_m + 2.0 * b_max.max() + 2.0 * (w_max + rate_max.max()) / params.safety_alpha)


def candidate_pairs(eta: np.ndarray, nu: np.ndarray, obstacle_velocities: np.ndarray, hull: HullModel,
                    params: ControllerParams) -> tuple[np.ndarray, np.ndarray]:
    """The USV pairs i < j the layer must consider: all for a small swarm, else those within (S8)."""
    n_usv = eta.shape[0]
    if n_usv <= ALL_PAIRS_UP_TO:
        return np.triu_indices(n_usv, k=1)
    # 1 % beyond the bound: the bound is exact arithmetic, the distances are floats.
    cutoff_m = 1.01 * pair_cutoff_m(eta, nu, obstacle_velocities, hull, params)
    pairs = cKDTree(eta[:, :2]).query_pairs(cutoff_m, output_type="ndarray")
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return pairs[:, 0], pairs[:, 1]


def _velocity_earth(psi: np.ndarray, nu: np.ndarray) -> np.ndarray:
    cos, sin = np.cos(psi), np.sin(psi)
    return np.column_stack([nu[:, 0] * cos - nu[:, 1] * sin, nu[:, 0] * sin + nu[:, 1] * cos])


def safety_constraints(eta: np.ndarray, nu: np.ndarray, obstacles: np.ndarray, obstacle_velocities: np.ndarray,
                       r_o: np.ndarray, hull: HullModel, params: ControllerParams,
                       pairs: tuple[np.ndarray, np.ndarray] | None = None,
                       evaded: np.ndarray | None = None) -> _Constraints:
    """Barrier (S4) and its rate (S6) of the USV pairs i < j (`candidate_pairs` by default) and every
    USV-obstacle pair, vectorised, but USV i with the ship evaded[i] it is evading (S9-S16)."""
    n_usv = eta.shape[0]
    psi = eta[:, 2]
    w = _velocity_earth(psi, nu)
    iu, ju = candidate_pairs(eta, nu, obstacle_velocities, hull, params) if pairs is None else pairs
    m = obstacles.shape[0]
    io = np.repeat(np.arange(n_usv), m)
    jo = np.tile(np.arange(m), n_usv)
    if evaded is not None:
        # Braking in a ship's path cannot keep clear of it; the escape square to its track does.
        keep = jo != evaded[io]
        io, jo = io[keep], jo[keep]
    i = np.concatenate([iu, io])
    j = np.concatenate([ju, np.full(io.shape, -1)])
    q = np.concatenate([eta[ju, :2], obstacles[jo]])
    w_q = np.concatenate([w[ju], obstacle_velocities[jo]])
    r_m = np.concatenate([np.full(iu.shape, params.usv_safe_radius_m), r_o[jo]]) + params.safety_margin_m

    rel = q - eta[i, :2]
    d = np.hypot(rel[:, 0], rel[:, 1])
    d_safe = np.maximum(d, 1e-9)
    n = rel / d_safe[:, None]
    w_rel = w_q - w[i]
    n_dot = (w_rel - n * np.einsum("ij,ij->i", n, w_rel)[:, None]) / d_safe[:, None]

    H = (hull.m11, hull.m22, hull.du, hull.dv, hull.surge_limit(params))
    reach_i = braking_reach(psi[i], nu[i], n, *(h[i] for h in H))
    rate_i = braking_reach_rate(psi[i], nu[i], n, n_dot, *(h[i] for h in H))
    k_pair = iu.shape[0]
    reach_j = np.zeros(i.shape)
    rate_j = (np.zeros(i.shape), np.zeros(i.shape))
    if k_pair:
        sl = slice(0, k_pair)
        reach_j[sl] = braking_reach(psi[ju], nu[ju], -n[sl], *(h[ju] for h in H))
        dj, gj = braking_reach_rate(psi[ju], nu[ju], -n[sl], -n_dot[sl], *(h[ju] for h in H))
        rate_j[0][sl], rate_j[1][sl] = dj, gj
    h = safety_barrier(d, r_m, reach_i, reach_j)
    drift, A_i, A_j = barrier_rate(n, w_rel, rate_i, rate_j)
    return _Constraints(i=i, j=j, obstacle=np.concatenate([np.full(iu.shape, -1), jo]), h=h, drift=drift,
                        A_i=A_i, A_j=A_j)


def _residual(c: _Constraints, tau: np.ndarray, alpha: float) -> np.ndarray:
    tau_j = np.where(c.j >= 0, tau[np.maximum(c.j, 0)], 0.0)
    return c.drift + c.A_i * tau[c.i] + c.A_j * tau_j + alpha * c.h


def surge_correction(residual: np.ndarray, A_i: np.ndarray, A_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S7) Least change (delta_i, delta_j) of the surge forces with A_i delta_i + A_j delta_j = -residual where residual < 0."""
    denom = A_i * A_i + A_j * A_j
    need = (residual < 0.0) & (denom > 0.0)
    scale = np.where(need, -residual / np.where(denom > 0.0, denom, 1.0), 0.0)
    return scale * A_i, scale * A_j


@dataclasses.dataclass(frozen=True)
class SafetyResult:
    """What the safety layer did in one step.

    Attributes
    ----------
    tau_u : ndarray, shape (n,)
        Surge force after the layer, within each USV's +-tau_u_max [N].
    active : ndarray of bool, shape (n,)
        Where the layer changed the (saturated) nominal surge force.
    braking : ndarray of bool, shape (n,)
        Where it commands full reverse thrust because the least correction was not enough.
    unavoidable_usv, unavoidable_obstacle : ndarray of bool, shape (n,)
        USVs in a USV pair / USV-obstacle pair whose condition (S6) fails even at full braking.
    min_barrier_m : float
        Smallest h (S4) over all pairs, inf without pairs [m].
    """

    tau_u: np.ndarray
    active: np.ndarray
    braking: np.ndarray
    unavoidable_usv: np.ndarray
    unavoidable_obstacle: np.ndarray
    min_barrier_m: float


def safety_filter(eta: np.ndarray, nu: np.ndarray, tau_u_nominal: np.ndarray, obstacles: np.ndarray,
                  obstacle_velocities: np.ndarray, r_o: np.ndarray, hull: HullModel,
                  params: ControllerParams, pairs: tuple[np.ndarray, np.ndarray] | None = None,
                  evaded: np.ndarray | None = None) -> SafetyResult:
    """The safety layer: caps the nominal surge forces so that every constraint meets (S6), else brakes.

    `pairs` (USV rows i < j) defaults to `candidate_pairs`; the pairs it leaves out cannot fail (S8),
    so the result is the same as over every pair, except `min_barrier_m`, taken over the pairs used.
    `evaded` (n,): the obstacle each USV is evading (S9-S16), whose constraint with it is left out; -1 none.
    """
    T = hull.surge_limit(params)
    alpha = params.safety_alpha
    n_usv = eta.shape[0]
    c = safety_constraints(eta, nu, obstacles, obstacle_velocities, r_o, hull, params, pairs, evaded)
    tau0 = np.clip(tau_u_nominal, -T, T)
    # Every gain of USV i has the sign -sgn(u_i) (S5): a correction of i always points that way.
    brake_dir = -np.sign(nu[:, 0])
    res0 = _residual(c, tau0, alpha)
    d_i, d_j = surge_correction(res0, c.A_i, c.A_j)
    mag = np.zeros(n_usv)
    np.maximum.at(mag, c.i, np.abs(d_i))
    pair = c.j >= 0
    np.maximum.at(mag, c.j[pair], np.abs(d_j[pair]))
    tau1 = np.clip(tau0 + brake_dir * mag, -T, T)

    res1 = _residual(c, tau1, alpha)
    failed = res1 < -_TOL
    brake = np.zeros(n_usv, dtype=bool)
    brake[c.i[failed & (c.A_i != 0.0)]] = True
    brake[c.j[failed & pair & (c.A_j != 0.0)]] = True
    tau2 = np.where(brake, brake_dir * T, tau1)

    res2 = _residual(c, tau2, alpha)
    still = res2 < -_TOL
    unavoidable_usv = np.zeros(n_usv, dtype=bool)
    unavoidable_usv[c.i[still & pair]] = True
    unavoidable_usv[c.j[still & pair]] = True
    unavoidable_obstacle = np.zeros(n_usv, dtype=bool)
    unavoidable_obstacle[c.i[still & ~pair]] = True
    return SafetyResult(tau_u=tau2, active=tau2 != tau0, braking=brake, unavoidable_usv=unavoidable_usv,
                        unavoidable_obstacle=unavoidable_obstacle,
                        min_barrier_m=float(c.h.min()) if c.h.size else float("inf"))
