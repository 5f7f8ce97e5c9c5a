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

Compiled (controller._jit). Each USV's D and dD/d|u| (S1, S2) are computed once per step and taken
by (S3) and (S5) for every constraint of that USV. The functions taking a HullModel and
ControllerParams (`pair_cutoff_m`, `candidate_pairs`, `safety_constraints`, `safety_filter`) unpack
them for the compiled ones below them, which the control step calls directly.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._jit import jit, numpy_log1p
from .neighbours import usv_pairs_within, usv_pairs_within_reach
from .params import ControllerParams, HullModel

__all__ = [
    "SafetyResult",
    "barrier_rate",
    "braking_distance",
    "braking_distance_slope",
    "braking_reach",
    "braking_reach_rate",
    "candidate_pairs",
    "candidate_usv_pairs",
    "heading_components",
    "pair_cutoff_m",
    "pair_reach_m",
    "safety_barrier",
    "safety_constraints",
    "safety_filter",
    "safety_layer",
    "surge_correction",
    "usv_reach_terms",
]

#: A constraint counts as met when its residual (S6) is above -_TOL [m/s].
_TOL = 1e-9
#: Up to this many USVs every pair is a constraint; beyond, only the pairs within `pair_cutoff_m`.
ALL_PAIRS_UP_TO = 32


@jit
def braking_distance(u, m11, du, tau_u_max):
    """(S1) Distance D(|u|) = m11 T/du^2 (x - ln(1 + x)), x = du |u|/T, run to rest at full reverse thrust T."""
    x = du * np.abs(u) / tau_u_max
    return m11 * tau_u_max / (du * du) * (x - numpy_log1p(x))


@jit
def braking_distance_slope(u, m11, du, tau_u_max):
    """(S2) dD/d|u| = m11 |u| / (T + du |u|), the slope of (S1)."""
    a = np.abs(u)
    return m11 * a / (tau_u_max + du * a)


@jit
def heading_components(cos_psi, sin_psi, n_x, n_y):
    """(c, s) = (e_psi . n, e_perp . n), e_psi = (cos, sin) psi, e_perp = (-sin, cos) psi: n in the body frame."""
    return cos_psi * n_x + sin_psi * n_y, -sin_psi * n_x + cos_psi * n_y


@jit
def braking_reach(c, s, u, v, D, m22, dv):
    """(S3) b(n) = D(|u|) max(0, sgn(u) c) + (m22/dv) max(0, v s): advance along n while braking,
    with (c, s) the `heading_components` of n."""
    return D * np.maximum(0.0, np.sign(u) * c) + m22 / dv * np.maximum(0.0, v * s)


@jit
def braking_reach_rate(c, s, c_n_dot, s_n_dot, u, v, r, D, Dp, m11, m22, du, dv):
    """(S5) db/dt of (S3) along Eq. 1 as drift + gain tau_u; returns (drift [m/s], gain [m/s/N]).

    (c, s) and (c_n_dot, s_n_dot) are the `heading_components` of n and of its rate n'.
    """
    c_dot, s_dot = r * s + c_n_dot, -r * c + s_n_dot
    surge = 1.0 * (u * c > 0.0)
    sway = 1.0 * (v * s > 0.0)
    u_dot_drift = (m22 * v * r - du * u) / m11
    v_dot = (-m11 * u * r - dv * v) / m22
    drift = surge * (Dp * c * u_dot_drift + D * np.sign(u) * c_dot) + sway * m22 / dv * (v_dot * s + v * s_dot)
    gain = surge * Dp * c / m11
    return drift, gain


@jit
def safety_barrier(d, r_m, reach_i, reach_j):
    """(S4) h = d - r - b_i(n) - b_j(-n) [m], r including the margin; b_j = 0 for an obstacle."""
    return d - r_m - reach_i - reach_j


@jit
def barrier_rate(n_x, n_y, w_rel_x, w_rel_y, rate_i, rate_j):
    """(S6) dh/dt = n.w_rel - db_i/dt - db_j/dt = drift + A_i tau_i + A_j tau_j; returns (drift, A_i, A_j)."""
    d_dot = n_x * w_rel_x + n_y * w_rel_y
    return d_dot - rate_i[0] - rate_j[0], -rate_i[1], -rate_j[1]


@jit
def usv_reach_terms(nu, D, Dp, m11, m22, du, dv, T):
    """(S8) Each USV's bmax_i = D + (m22/dv)|v| (S3 with |c|, |s| <= 1), speed |w_i|, and B0_i, its braking
    reach's rate bound (S5) for any tau_u in [-T, T] with the direction n fixed: B_i = B0_i + bmax_i |n'|."""
    u, v, r = nu[:, 0], nu[:, 1], nu[:, 2]
    sway_run = m22 / dv
    b_max = D + sway_run * np.abs(v)
    rate_fixed_n = (Dp * (np.abs(m22 * v * r) + du * np.abs(u) + T) / m11
                    + sway_run * np.abs((m11 * u * r + dv * v) / m22) + b_max * np.abs(r))
    return b_max, np.hypot(u, v), rate_fixed_n


@jit
def pair_reach_m(b_max, speed, rate_fixed_n, near_m, alpha):
    """(S8) Each USV's share rho_i = bmax_i + (|w_i| + B_i) / alpha of the pair cutoff R_ij = r + rho_i + rho_j [m],
    |n'| <= 2 W / r in B_i (`usv_reach_terms`), W the swarm's largest speed."""
    turn_of_n = 2.0 * max(0.0, speed.max()) / near_m
    return b_max + (speed + rate_fixed_n + b_max * turn_of_n) / alpha


def _hull_arrays(hull: HullModel, params: ControllerParams):
    return hull.m11, hull.m22, hull.du, hull.dv, hull.surge_limit(params)


def pair_cutoff_m(eta: np.ndarray, nu: np.ndarray, hull: HullModel, params: ControllerParams) -> np.ndarray:
    """(S8) R_ij, shape (n, n): beyond it USV pair (i, j)'s condition (S6) cannot fail, whatever the surge forces.

    For a pair at distance d: h >= d - r - bmax_i - bmax_j with bmax = D + (m22/dv)|v| and r
    = r_r + margin (S3 with |c|, |s| <= 1), |n.w_rel| <= |w_i| + |w_j|, and |db_i/dt| <= B_i
    for any tau_u in [-T, T] (S5 with |c|, |s| <= 1, |c'|, |s'| <= |r_i| + |n'|, |n'| <=
    2 W / r, W the swarm's largest speed, d at least r). The residual (S6) is then positive
    when d > r + rho_i + rho_j, rho_i = bmax_i + (|w_i| + B_i) / alpha: each pair's own reach,
    not the fastest USV's.
    """
    m11, m22, du, dv, T = _hull_arrays(hull, params)
    u = nu[:, 0]
    near_m = params.usv_safe_radius_m + params.safety_margin_m
    terms = usv_reach_terms(nu, braking_distance(u, m11, du, T), braking_distance_slope(u, m11, du, T), m11, m22,
                            du, dv, T)
    rho = pair_reach_m(*terms, near_m, params.safety_alpha)
    return near_m + rho[:, None] + rho[None, :]


@jit
def _may_fail_at_their_distance(p, pairs, b_max, speed, rate_fixed_n, near_m, alpha):
    """(S8) The rows (i, j) of `pairs` whose residual (S6) may be negative at their own distance d.

    The cutoff R_ij bounds |n'| by 2 W / r for every pair; at distance d it is at most
    (|w_i| + |w_j|) / d. With B_i = B0_i + bmax_i |n'| (`usv_reach_terms`) a pair cannot fail when
    alpha (d - r - bmax_i - bmax_j) > |w_i| + |w_j| + B0_i + B0_j + (bmax_i + bmax_j)(|w_i| + |w_j|) / max(d, r),
    tested at d / 1.01 as R_ij is at 1.01 R_ij.
    """
    keep = np.empty(pairs.shape[0], dtype=np.bool_)
    for k in range(pairs.shape[0]):
        i, j = pairs[k, 0], pairs[k, 1]
        d = np.hypot(p[i, 0] - p[j, 0], p[i, 1] - p[j, 1]) / 1.01
        closing = speed[i] + speed[j]
        turning = (b_max[i] + b_max[j]) * closing / max(d, near_m)
        keep[k] = (alpha * (d - near_m - b_max[i] - b_max[j])
                   <= closing + rate_fixed_n[i] + rate_fixed_n[j] + turning)
    return pairs[keep]


@jit
def candidate_usv_pairs(eta, nu, D, Dp, m11, m22, du, dv, T, near_m, alpha):
    """The USV pairs (i, j), i < j, the layer must consider: all for a small swarm, else those that may
    fail (S8): the grid's pairs within each one's R_ij, then each tested at its own distance."""
    if eta.shape[0] <= ALL_PAIRS_UP_TO:
        pairs = usv_pairs_within(eta[:, :2], np.inf)
    else:
        # 1 % beyond the bound: the bound is exact arithmetic, the distances are floats.
        terms = usv_reach_terms(nu, D, Dp, m11, m22, du, dv, T)
        within = usv_pairs_within_reach(eta[:, :2], near_m, pair_reach_m(*terms, near_m, alpha), 1.01)
        pairs = _may_fail_at_their_distance(eta[:, :2], within, *terms, near_m, alpha)
    return pairs[:, 0].copy(), pairs[:, 1].copy()


def candidate_pairs(eta: np.ndarray, nu: np.ndarray, hull: HullModel,
                    params: ControllerParams) -> tuple[np.ndarray, np.ndarray]:
    """The USV pairs i < j the layer must consider (:func:`candidate_usv_pairs`)."""
    m11, m22, du, dv, T = _hull_arrays(hull, params)
    u = nu[:, 0]
    return candidate_usv_pairs(eta, nu, braking_distance(u, m11, du, T),
                               braking_distance_slope(u, m11, du, T), m11, m22, du, dv, T,
                               params.usv_safe_radius_m + params.safety_margin_m, params.safety_alpha)


@jit
def _velocity_earth(cos, sin, nu):
    w = np.empty((cos.shape[0], 2))
    w[:, 0] = nu[:, 0] * cos - nu[:, 1] * sin
    w[:, 1] = nu[:, 0] * sin + nu[:, 1] * cos
    return w


@jit
def _constraints(eta, nu, obstacles, obstacle_velocities, r_o, D, Dp, m11, m22, du, dv, usv_r_m, margin_m, iu, ju,
                 evaded):
    """Rows i, j (-1 for an obstacle), obstacle index (-1 for a USV pair), (S4) h and (S6) drift, A_i, A_j
    of the USV pairs (iu, ju) and then of every USV-obstacle pair, USV by USV, but USV i with the
    obstacle evaded[i] it is evading (S9-S17; -1 for none).

    One pass over the constraints, each equation on scalars: over arrays of every constraint (30,000 for
    a gathered 1000-USV swarm) the gathers and temporaries cost 5 ms a step, four fifths of it.
    """
    n_usv, m, k_pair = eta.shape[0], obstacles.shape[0], iu.shape[0]
    cos, sin = np.cos(eta[:, 2]), np.sin(eta[:, 2])
    w = _velocity_earth(cos, sin, nu)
    # Braking in a ship's path cannot keep clear of it; the escape square to its track does.
    k = k_pair
    for a in range(n_usv):
        for b in range(m):
            if b != evaded[a]:
                k += 1
    i, j, obstacle = np.empty(k, dtype=np.intp), np.empty(k, dtype=np.intp), np.empty(k, dtype=np.intp)
    i[:k_pair] = iu
    j[:k_pair] = ju
    obstacle[:k_pair] = -1
    c = k_pair
    for a in range(n_usv):
        for b in range(m):
            if b != evaded[a]:
                i[c], j[c], obstacle[c] = a, -1, b
                c += 1
    h, drift, A_i, A_j = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    for c in range(k):
        a, b, ob = i[c], j[c], obstacle[c]
        if b >= 0:
            q_x, q_y, w_q_x, w_q_y, r_m = eta[b, 0], eta[b, 1], w[b, 0], w[b, 1], usv_r_m + margin_m
        else:
            q_x, q_y = obstacles[ob, 0], obstacles[ob, 1]
            w_q_x, w_q_y, r_m = obstacle_velocities[ob, 0], obstacle_velocities[ob, 1], r_o[ob] + margin_m
        rel_x, rel_y = q_x - eta[a, 0], q_y - eta[a, 1]
        d = np.hypot(rel_x, rel_y)
        d_safe = np.maximum(d, 1e-9)
        n_x, n_y = rel_x / d_safe, rel_y / d_safe
        w_rel_x, w_rel_y = w_q_x - w[a, 0], w_q_y - w[a, 1]
        along = n_x * w_rel_x + n_y * w_rel_y
        n_dot_x, n_dot_y = (w_rel_x - n_x * along) / d_safe, (w_rel_y - n_y * along) / d_safe
        # USV i looks along n, USV j along -n.
        c_i, s_i = heading_components(cos[a], sin[a], n_x, n_y)
        c_dot_i, s_dot_i = heading_components(cos[a], sin[a], n_dot_x, n_dot_y)
        reach_i = braking_reach(c_i, s_i, nu[a, 0], nu[a, 1], D[a], m22[a], dv[a])
        rate_i = braking_reach_rate(c_i, s_i, c_dot_i, s_dot_i, nu[a, 0], nu[a, 1], nu[a, 2], D[a], Dp[a], m11[a],
                                    m22[a], du[a], dv[a])
        reach_j, rate_j = 0.0, (0.0, 0.0)
        if b >= 0:
            c_j, s_j = heading_components(cos[b], sin[b], -n_x, -n_y)
            c_dot_j, s_dot_j = heading_components(cos[b], sin[b], -n_dot_x, -n_dot_y)
            reach_j = braking_reach(c_j, s_j, nu[b, 0], nu[b, 1], D[b], m22[b], dv[b])
            rate_j = braking_reach_rate(c_j, s_j, c_dot_j, s_dot_j, nu[b, 0], nu[b, 1], nu[b, 2], D[b], Dp[b],
                                        m11[b], m22[b], du[b], dv[b])
        h[c] = safety_barrier(d, r_m, reach_i, reach_j)
        drift[c], A_i[c], A_j[c] = barrier_rate(n_x, n_y, w_rel_x, w_rel_y, rate_i, rate_j)
    return i, j, obstacle, h, drift, A_i, A_j


def _evaded(evaded: np.ndarray | None, n: int) -> np.ndarray:
    return np.full(n, -1, dtype=np.intp) if evaded is None else np.asarray(evaded, dtype=np.intp)


@dataclasses.dataclass(frozen=True)
class _Constraints:
    i: np.ndarray        # (k,) USV row
    j: np.ndarray        # (k,) USV row or -1 for an obstacle
    obstacle: np.ndarray  # (k,) obstacle index or -1 for a USV pair
    h: np.ndarray        # (k,) barrier (S4) [m]
    drift: np.ndarray    # (k,) dh/dt without the surge forces [m/s]
    A_i: np.ndarray      # (k,) dh/dt per N of tau_u of USV i
    A_j: np.ndarray      # (k,) the same for USV j (0 for an obstacle)


def safety_constraints(eta: np.ndarray, nu: np.ndarray, obstacles: np.ndarray, obstacle_velocities: np.ndarray,
                       r_o: np.ndarray, hull: HullModel, params: ControllerParams,
                       pairs: tuple[np.ndarray, np.ndarray] | None = None,
                       evaded: np.ndarray | None = None) -> _Constraints:
    """Barrier (S4) and its rate (S6) of the USV pairs i < j (`candidate_pairs` by default) and every
    USV-obstacle pair, vectorised, but USV i with the obstacle evaded[i] it is evading (S9-S16)."""
    m11, m22, du, dv, T = _hull_arrays(hull, params)
    u = nu[:, 0]
    D, Dp = braking_distance(u, m11, du, T), braking_distance_slope(u, m11, du, T)
    iu, ju = candidate_pairs(eta, nu, hull, params) if pairs is None else pairs
    return _Constraints(*_constraints(eta, nu, obstacles, obstacle_velocities, r_o, D, Dp, m11, m22, du, dv,
                                      params.usv_safe_radius_m, params.safety_margin_m,
                                      np.asarray(iu, dtype=np.intp), np.asarray(ju, dtype=np.intp),
                                      _evaded(evaded, eta.shape[0])))


@jit
def _residual(k, i, j, drift, A_i, A_j, h, tau, alpha):
    """(S6) dh/dt + alpha h of constraint k under the surge forces tau; >= 0 where it holds."""
    tau_j = tau[j[k]] if j[k] >= 0 else 0.0
    return drift[k] + A_i[k] * tau[i[k]] + A_j[k] * tau_j + alpha * h[k]


@jit
def surge_correction(residual, A_i, A_j):
    """(S7) Least change (delta_i, delta_j) of the surge forces with A_i delta_i + A_j delta_j = -residual where residual < 0."""
    denom = A_i * A_i + A_j * A_j
    scale = -residual / denom if residual < 0.0 and denom > 0.0 else 0.0
    return scale * A_i, scale * A_j


@jit
def _filter(u, tau_u_nominal, T, alpha, i, j, h, drift, A_i, A_j):
    """(S7) on the constraints of `_constraints`: the fields of SafetyResult, in order. A pass over the
    constraints per stage, each needing the whole swarm's forces of the stage before."""
    n_usv, k_all = u.shape[0], i.shape[0]
    tau0 = np.clip(tau_u_nominal, -T, T)
    # Every gain of USV i has the sign -sgn(u_i) (S5): a correction of i always points that way.
    brake_dir = -np.sign(u)
    mag = np.zeros(n_usv)
    for k in range(k_all):
        d_i, d_j = surge_correction(_residual(k, i, j, drift, A_i, A_j, h, tau0, alpha), A_i[k], A_j[k])
        mag[i[k]] = np.maximum(mag[i[k]], np.abs(d_i))
        if j[k] >= 0:
            mag[j[k]] = np.maximum(mag[j[k]], np.abs(d_j))
    tau1 = np.clip(tau0 + brake_dir * mag, -T, T)

    brake = np.zeros(n_usv, dtype=np.bool_)
    for k in range(k_all):
        if _residual(k, i, j, drift, A_i, A_j, h, tau1, alpha) < -_TOL:
            if A_i[k] != 0.0:
                brake[i[k]] = True
            if j[k] >= 0 and A_j[k] != 0.0:
                brake[j[k]] = True
    tau2 = np.where(brake, brake_dir * T, tau1)

    unavoidable_usv = np.zeros(n_usv, dtype=np.bool_)
    unavoidable_obstacle = np.zeros(n_usv, dtype=np.bool_)
    for k in range(k_all):
        if _residual(k, i, j, drift, A_i, A_j, h, tau2, alpha) < -_TOL:
            if j[k] >= 0:
                unavoidable_usv[i[k]] = True
                unavoidable_usv[j[k]] = True
            else:
                unavoidable_obstacle[i[k]] = True
    return tau2, tau2 != tau0, brake, unavoidable_usv, unavoidable_obstacle, h.min() if h.size else np.inf


@jit
def _layer_over(eta, nu, tau_u_nominal, obstacles, obstacle_velocities, r_o, D, Dp, m11, m22, du, dv, T, usv_r_m,
                margin_m, alpha, iu, ju, evaded):
    i, j, _, h, drift, A_i, A_j = _constraints(eta, nu, obstacles, obstacle_velocities, r_o, D, Dp, m11, m22, du,
                                               dv, usv_r_m, margin_m, iu, ju, evaded)
    return _filter(nu[:, 0], tau_u_nominal, T, alpha, i, j, h, drift, A_i, A_j)


@jit
def safety_layer(eta, nu, tau_u_nominal, obstacles, obstacle_velocities, r_o, m11, m22, du, dv, T, usv_r_m,
                 margin_m, alpha, evaded):
    """The safety layer (S1-S8) with the hull's arrays and T, r_r, margin, alpha, and the obstacle each USV
    evades (-1 none): the fields of SafetyResult."""
    u = nu[:, 0]
    D, Dp = braking_distance(u, m11, du, T), braking_distance_slope(u, m11, du, T)
    iu, ju = candidate_usv_pairs(eta, nu, D, Dp, m11, m22, du, dv, T, usv_r_m + margin_m, alpha)
    return _layer_over(eta, nu, tau_u_nominal, obstacles, obstacle_velocities, r_o, D, Dp, m11, m22, du, dv, T,
                       usv_r_m, margin_m, alpha, iu, ju, evaded)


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
    m11, m22, du, dv, T = _hull_arrays(hull, params)
    tau = np.asarray(tau_u_nominal, dtype=float)
    radii = (params.usv_safe_radius_m, params.safety_margin_m, params.safety_alpha)
    if pairs is None:
        out = safety_layer(eta, nu, tau, obstacles, obstacle_velocities, r_o, m11, m22, du, dv, T, *radii,
                           _evaded(evaded, eta.shape[0]))
    else:
        u = nu[:, 0]
        D, Dp = braking_distance(u, m11, du, T), braking_distance_slope(u, m11, du, T)
        iu, ju = (np.asarray(p, dtype=np.intp) for p in pairs)
        out = _layer_over(eta, nu, tau, obstacles, obstacle_velocities, r_o, D, Dp, m11, m22, du, dv, T, *radii,
                          iu, ju, _evaded(evaded, eta.shape[0]))
    tau_u, active, braking, usv, obstacle, h_min = out
    return SafetyResult(tau_u=tau_u, active=active, braking=braking, unavoidable_usv=usv,
                        unavoidable_obstacle=obstacle, min_barrier_m=float(h_min))
