"""Autonomous task layer (Eqs. 9-16, Remark 1): barrier and dispersion potentials.

Conventions
-----------
- A "field" is phi = -dPhi/dp, shape (n, 2); the psi components of phi are zero and
  are not stored.
- Barrier of one pair at distance d, avoidance radius R and safe radius r (Eqs. 9, 12):
  f(d) = min(0, (d^2 - R^2)/(d^2 - r^2))^2, non-zero only for r < d < R. Its gradient
  with respect to p_i is c(d) (p_i - q) with the factor of Eq. 10,
  c(d) = 4 (R^2 - r^2)(d^2 - R^2)/(d^2 - r^2)^3 (negative: phi pushes p_i away from q).
- Inner-USV potential Phi_r = sum over unordered pairs i < j of f(d_ij): each pair is
  counted once. The printed double sum over i and j counts each pair twice, i.e. the
  printed Phi_r is twice this one; the factor 2 is taken as absorbed into k2, and the
  field of one pair (Eq. 13) is unchanged: phi_r,i = -sum_j c(d_ij) (p_i - p_j).
- Dispersion: Phi_d = -sum_{i<j} d_ij^2 (Eq. 15) = -n sum_i |p_i - pbar|^2. Its exact
  negative gradient is 2 n (p_i - pbar); Eq. 16 prints n (p_i - pbar) (the factor 2 of
  d/dp d^2 is dropped). :func:`dispersion_field` follows the print, so it is the exact
  field of Phi_d / 2, and :func:`combined_potential` uses k3 Phi_d / 2 so that
  combined_auxiliary_field = -d(combined_potential)/dp holds exactly.

Inside the safe radius (the print makes the barrier vanish there), see
:class:`~controller.params.InsideSafeRadius`. With CLAMP the barrier is continued
below d_c = r + margin by its tangent line, f(d_c) + f'(d_c)(d - d_c): a C^1 potential
whose gradient is the printed one frozen at d_c, so the potential stays the exact
integral of the field the controller applies. The functions take the margin only: VANISH
is the margin 0, since the printed barrier and its gradient are already 0 at d_c = r
(`ControllerParams.barrier_clamp_margin_m` gives the margin of either option).

Pair search: controller.neighbours (every pair for a small swarm, a grid beyond). The
fields sum each USV's pair terms in the order of the pairs, as numpy's bincount did.
Compiled (controller._jit); d, r and R of the barrier functions may be scalars or arrays.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._jit import einsum_sum_of_squares, jit
from .neighbours import NeighbourSearch, obstacle_pairs_within, usv_pairs_within
from .params import ControllerParams
from .teleop import _deviations

__all__ = [
    "AuxiliaryField",
    "NeighbourSearch",
    "auxiliary_field",
    "barrier_gradient_factor",
    "barrier_potential",
    "combined_auxiliary_field",
    "combined_potential",
    "dispersion_field",
    "dispersion_potential",
    "obstacle_circulation_field",
    "obstacle_field",
    "obstacle_pairs_within",
    "obstacle_potential",
    "usv_field",
    "usv_pairs_within",
    "usv_potential",
]


@jit
def _printed_barrier(d, r, R):
    s, r2, R2 = d * d, r * r, R * R
    active = (d > r) & (d < R)
    ratio = (s - R2) / np.where(active, s - r2, 1.0)
    return np.where(active, ratio * ratio, 0.0)


@jit
def _printed_factor(d, r, R):
    s, r2, R2 = d * d, r * r, R * R
    active = (d > r) & (d < R)
    den = np.where(active, s - r2, 1.0)
    return np.where(active, 4.0 * (R2 - r2) * (s - R2) / (den * den * den), 0.0)


@jit
def barrier_potential(d, r, R, clamp_margin_m):
    """Barrier term min(0, (d^2 - R^2)/(d^2 - r^2))^2 of one pair (Eqs. 9, 12).

    Parameters
    ----------
    d : float or ndarray
        Distances [m], d >= 0.
    r, R : float or ndarray
        Safe and avoidance radii [m], broadcast against d, r < R.
    clamp_margin_m : float
        Below d_c = r + clamp_margin_m the barrier is continued by its tangent at d_c
        (CLAMP); 0 gives the print (VANISH: 0 for d <= r) [m].

    Returns
    -------
    float or ndarray
        Dimensionless potential, broadcast shape of the inputs.
    """
    de = np.maximum(d, r + clamp_margin_m)
    return _printed_barrier(de, r, R) + _printed_factor(de, r, R) * de * (d - de)


@jit
def barrier_gradient_factor(d, r, R, clamp_margin_m):
    """Factor c of the barrier gradient c (p_i - q) with respect to p_i (Eqs. 10, 13).

    c = 4 (R^2 - r^2)(d^2 - R^2)/(d^2 - r^2)^3 for r < d < R and 0 for d >= R. For
    d < d_c = r + clamp_margin_m it is c(d_c) d_c / d, i.e. the gradient at d_c along the
    same direction (0 at d = 0, where the direction is undefined); with the margin 0 that
    is 0 for d <= r, the print. Parameters as :func:`barrier_potential`.
    """
    de = np.maximum(d, r + clamp_margin_m)
    return _printed_factor(de, r, R) * np.where(d > 0.0, de / d, 0.0)


@jit
def _sum_rows(index, rows, n):
    """Scatter-add rows (k, 2) into an (n, 2) array at index (k,), in the order of the rows."""
    out = np.zeros((n, 2))
    for k in range(index.shape[0]):
        out[index[k], 0] += rows[k, 0]
        out[index[k], 1] += rows[k, 1]
    return out


@jit
def _obstacle_pairs(p, obstacles, R_o, search):
    i, j = obstacle_pairs_within(p, obstacles, R_o, search)
    diff = p[i] - obstacles[j]
    return i, j, diff, np.hypot(diff[:, 0], diff[:, 1])


@jit
def _usv_pairs(p, R_r):
    pairs = usv_pairs_within(p, R_r)
    i, j = pairs[:, 0].copy(), pairs[:, 1].copy()
    diff = p[i] - p[j]
    return i, j, diff, np.hypot(diff[:, 0], diff[:, 1])


@jit
def obstacle_potential(p, obstacles, r_o, R_o, clamp_margin_m, search=NeighbourSearch.AUTO):
    """Obstacle potential sum_j Phi_oj over all m obstacles (Eq. 9).

    Parameters
    ----------
    p : ndarray, shape (n, 2)
        USV positions [m].
    obstacles : ndarray, shape (m, 2)
        Obstacle positions [m].
    r_o, R_o : ndarray, shape (m,)
        Safe and avoidance radius of each obstacle [m].
    clamp_margin_m, search
        See :func:`barrier_potential` and :class:`NeighbourSearch`.
    """
    i, j, _, d = _obstacle_pairs(p, obstacles, R_o, search)
    return barrier_potential(d, r_o[j], R_o[j], clamp_margin_m).sum()


@jit
def _obstacle_terms(p, obstacles, r_o, R_o, clamp_margin_m, search):
    """phi_o (Eqs. 10-11), the distances of its pairs, and how many of them are at or inside r_o."""
    i, j, diff, d = _obstacle_pairs(p, obstacles, R_o, search)
    c = barrier_gradient_factor(d, r_o[j], R_o[j], clamp_margin_m)
    return _sum_rows(i, -c[:, None] * diff, p.shape[0]), d, np.count_nonzero(d <= r_o[j])


@jit
def obstacle_field(p, obstacles, r_o, R_o, clamp_margin_m, search=NeighbourSearch.AUTO):
    """Obstacle field phi_o = -sum_j dPhi_oj/dp, shape (n, 2) (Eqs. 10-11)."""
    return _obstacle_terms(p, obstacles, r_o, R_o, clamp_margin_m, search)[0]


@jit
def obstacle_circulation_field(p, obstacles, r_o, R_o, clamp_margin_m, goal, static, gain):
    """Circulation round the static obstacles, shape (n, 2) (C1): gain |c| s_ij rot(p_i - q_j), not a gradient.

    Each pair's repulsion (Eqs. 10-11) turned by 90 deg, scaled by `gain`, towards the side on
    which `goal` (the target's position) lies seen from the obstacle: s_ij = sgn((p_i - q_j) x
    (goal - q_j)), +1 (counter-clockwise) on the line itself. A gradient field has a rest
    point where an obstacle stands between the swarm and its target; this one slides the USVs
    round it. Only obstacles flagged `static`: ships are evaded (S9-S17).
    """
    i, j, diff, d = _obstacle_pairs(p, obstacles, R_o, NeighbourSearch.AUTO)
    keep = static[j]
    i, j, diff, d = i[keep], j[keep], diff[keep], d[keep]
    c = np.abs(barrier_gradient_factor(d, r_o[j], R_o[j], clamp_margin_m))
    to_goal = goal[None, :] - obstacles[j]
    side = np.where(diff[:, 0] * to_goal[:, 1] - diff[:, 1] * to_goal[:, 0] >= 0.0, 1.0, -1.0)
    turned = np.empty_like(diff)
    turned[:, 0], turned[:, 1] = -diff[:, 1], diff[:, 0]
    return _sum_rows(i, (gain * c * side)[:, None] * turned, p.shape[0])


@jit
def usv_potential(p, r_r, R_r, clamp_margin_m):
    """Inner-USV potential Phi_r, each unordered pair counted once (Eq. 12)."""
    _, _, _, d = _usv_pairs(p, R_r)
    return barrier_potential(d, r_r, R_r, clamp_margin_m).sum()


@jit
def _usv_terms(p, r_r, R_r, clamp_margin_m):
    """phi_r (Eqs. 13-14), the distances of its pairs, and how many of them are at or inside r_r."""
    i, j, diff, d = _usv_pairs(p, R_r)
    push = -barrier_gradient_factor(d, r_r, R_r, clamp_margin_m)[:, None] * diff
    field = _sum_rows(np.concatenate((i, j)), np.concatenate((push, -push)), p.shape[0])
    return field, d, np.count_nonzero(d <= r_r)


@jit
def usv_field(p, r_r, R_r, clamp_margin_m):
    """Inner-USV field phi_r = -dPhi_r/dp, shape (n, 2) (Eqs. 13-14)."""
    return _usv_terms(p, r_r, R_r, clamp_margin_m)[0]


@jit
def dispersion_potential(p):
    """Dispersion potential Phi_d = -sum_{i<j} d_ij^2 = -n sum_i |p_i - pbar|^2 (Eq. 15)."""
    return -p.shape[0] * einsum_sum_of_squares(_deviations(p))


@jit
def dispersion_field(p):
    """Dispersion field as printed, sum_j (p_i - p_j) = n (p_i - pbar) (Eq. 16).

    This is -d(Phi_d / 2)/dp: the print drops the factor 2 of the exact gradient.
    """
    return p.shape[0] * _deviations(p)


@dataclasses.dataclass(frozen=True)
class AuxiliaryField:
    """Combined field of Remark 1 and what the pair search saw on the way.

    Attributes
    ----------
    phi : ndarray, shape (n, 2)
        k1 phi_o + k2 phi_r + k3 phi_d [m].
    phi_dispersion : ndarray, shape (n, 2)
        Its dispersion part k3 phi_d [m].
    min_usv_distance_m, min_obstacle_distance_m : float
        Smallest USV-USV and USV-obstacle-centre distance among the pairs within the
        avoidance radius; inf when no pair is that close.
    usv_pairs_inside_safe, obstacle_pairs_inside_safe : int
        Pairs at or inside their safe radius r (violations).
    """

    phi: np.ndarray
    phi_dispersion: np.ndarray
    min_usv_distance_m: float
    min_obstacle_distance_m: float
    usv_pairs_inside_safe: int
    obstacle_pairs_inside_safe: int


@jit
def _closest(d):
    return d.min() if d.size else np.inf


@jit
def auxiliary_field(p, obstacles, r_o, R_o, k1, k2, k3, r_r, R_r, clamp_margin_m,
                    obstacle_search=NeighbourSearch.AUTO):
    """k1 phi_o + k2 phi_r + k3 phi_d (Remark 1) and the other fields of AuxiliaryField, in its order."""
    phi_o, d_o, inside_o = _obstacle_terms(p, obstacles, r_o, R_o, clamp_margin_m, obstacle_search)
    phi_r, d_u, inside_u = _usv_terms(p, r_r, R_r, clamp_margin_m)
    phi_dispersion = k3 * dispersion_field(p)
    phi = k1 * phi_o + k2 * phi_r + phi_dispersion
    return phi, phi_dispersion, _closest(d_u), _closest(d_o), inside_u, inside_o


def combined_auxiliary_field(
    p: np.ndarray,
    obstacles: np.ndarray,
    r_o: np.ndarray,
    R_o: np.ndarray,
    params: ControllerParams,
    obstacle_search: NeighbourSearch = NeighbourSearch.AUTO,
) -> AuxiliaryField:
    """Total auxiliary field phi = k1 phi_o + k2 phi_r + k3 phi_d (Remark 1), by :func:`auxiliary_field`.

    Obstacle radii are per obstacle (shape (m,)); the inner-USV radii, gains and the
    d <= r treatment come from ``params``.
    """
    return AuxiliaryField(*auxiliary_field(
        p, obstacles, r_o, R_o, params.k1, params.k2, params.k3, params.usv_safe_radius_m,
        params.usv_avoid_radius_m, params.barrier_clamp_margin_m, obstacle_search))


def combined_potential(
    p: np.ndarray,
    obstacles: np.ndarray,
    r_o: np.ndarray,
    R_o: np.ndarray,
    params: ControllerParams,
    obstacle_search: NeighbourSearch = NeighbourSearch.AUTO,
) -> float:
    """Combined potential Phi = k1 Phi_o + k2 Phi_r + k3 Phi_d / 2 (Remark 1, Eq. 17).

    The 1/2 on Phi_d matches the printed dispersion field (Eq. 16), so that
    combined_auxiliary_field(...).phi is exactly -dPhi/dp and V1 = |e_h|^2/2 + Phi is
    the Lyapunov function of the printed law.
    """
    margin = params.barrier_clamp_margin_m
    phi_o = obstacle_potential(p, obstacles, r_o, R_o, clamp_margin_m=margin, search=obstacle_search)
    phi_r = usv_potential(p, params.usv_safe_radius_m, params.usv_avoid_radius_m, clamp_margin_m=margin)
    return params.k1 * phi_o + params.k2 * phi_r + params.k3 * 0.5 * dispersion_potential(p)
