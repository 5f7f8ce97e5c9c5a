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
integral of the field the controller applies.

Pair search: inner-USV pairs within R_r through ``cKDTree.query_pairs`` (n log n; it
beat a dense n^2 scan at every size measured, from n = 4 up). USV-obstacle pairs by a
dense n x m scan when that is small, otherwise through a tree over the obstacles
queried with a tree over the USVs.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np
from scipy.spatial import cKDTree

from .params import ControllerParams, InsideSafeRadius

__all__ = [
    "AuxiliaryField",
    "NeighbourSearch",
    "barrier_gradient_factor",
    "barrier_potential",
    "combined_auxiliary_field",
    "combined_potential",
    "dispersion_field",
    "dispersion_potential",
    "obstacle_field",
    "obstacle_pairs_within",
    "obstacle_potential",
    "usv_field",
    "usv_pairs_within",
    "usv_potential",
]

# Dense USV-obstacle scan while it is faster than building two trees, measured with
# `python bench/bench_controller.py --pairs`: at n x m = 1000 x 5 dense took 71 us, the
# trees 99 us; at 100 x 64, 89 us against 42 us.
_DENSE_MAX_OBSTACLES = 8
_DENSE_MAX_PAIRS = 2000


class NeighbourSearch(enum.Enum):
    """How USV-obstacle pairs within a radius are found; AUTO picks by size."""

    AUTO = enum.auto()
    DENSE = enum.auto()
    TREE = enum.auto()


def barrier_potential(
    d: np.ndarray, r: np.ndarray, R: np.ndarray, *, inside: InsideSafeRadius, clamp_margin_m: float
) -> np.ndarray:
    """Barrier term min(0, (d^2 - R^2)/(d^2 - r^2))^2 of one pair (Eqs. 9, 12).

    Parameters
    ----------
    d : array_like
        Distances [m], d >= 0.
    r, R : array_like
        Safe and avoidance radii [m], broadcast against d, r < R.
    inside : InsideSafeRadius
        VANISH gives 0 for d <= r as printed; CLAMP continues the barrier by its
        tangent at d_c = r + clamp_margin_m for d < d_c.
    clamp_margin_m : float
        Used by CLAMP only [m].

    Returns
    -------
    ndarray
        Dimensionless potential, broadcast shape of the inputs.
    """
    d = np.asarray(d, dtype=float)
    if inside is InsideSafeRadius.CLAMP:
        de = np.maximum(d, np.asarray(r) + clamp_margin_m)
        return _printed_barrier(de, r, R) + _printed_factor(de, r, R) * de * (d - de)
    return _printed_barrier(d, r, R)


def barrier_gradient_factor(
    d: np.ndarray, r: np.ndarray, R: np.ndarray, *, inside: InsideSafeRadius, clamp_margin_m: float
) -> np.ndarray:
    """Factor c of the barrier gradient c (p_i - q) with respect to p_i (Eqs. 10, 13).

    c = 4 (R^2 - r^2)(d^2 - R^2)/(d^2 - r^2)^3 for r < d < R and 0 for d >= R. For
    d <= r it is 0 with VANISH; with CLAMP, for d < d_c = r + clamp_margin_m it is
    c(d_c) d_c / d, i.e. the gradient at d_c along the same direction (0 at d = 0,
    where the direction is undefined). Parameters as :func:`barrier_potential`.
    """
    d = np.asarray(d, dtype=float)
    if inside is InsideSafeRadius.CLAMP:
        de = np.maximum(d, np.asarray(r) + clamp_margin_m)
        scale = np.divide(de, d, out=np.zeros_like(de), where=d > 0.0)
        return _printed_factor(de, r, R) * scale
    return _printed_factor(d, r, R)


def _printed_barrier(d, r, R):
    s, r2, R2 = d * d, r * r, R * R
    active = (d > r) & (d < R)
    ratio = (s - R2) / np.where(active, s - r2, 1.0)
    return np.where(active, ratio * ratio, 0.0)


def _printed_factor(d, r, R):
    s, r2, R2 = d * d, r * r, R * R
    active = (d > r) & (d < R)
    den = np.where(active, s - r2, 1.0)
    return np.where(active, 4.0 * (R2 - r2) * (s - R2) / (den * den * den), 0.0)


def usv_pairs_within(p: np.ndarray, radius_m: float) -> np.ndarray:
    """Unordered USV pairs (i < j) at distance <= radius_m, shape (k, 2), any order."""
    return cKDTree(p).query_pairs(radius_m, output_type="ndarray").astype(np.intp, copy=False)


def obstacle_pairs_within(
    p: np.ndarray,
    obstacles: np.ndarray,
    radius_m: np.ndarray,
    search: NeighbourSearch = NeighbourSearch.AUTO,
) -> tuple[np.ndarray, np.ndarray]:
    """(USV index, obstacle index) of pairs with |p_i - o_j| <= radius_m[j], any order."""
    m = obstacles.shape[0]
    if m == 0:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    use_dense = search is NeighbourSearch.DENSE or (
        search is NeighbourSearch.AUTO
        and (m <= _DENSE_MAX_OBSTACLES or p.shape[0] * m <= _DENSE_MAX_PAIRS)
    )
    if use_dense:
        diff = p[:, None, :] - obstacles[None, :, :]
        d2 = np.einsum("ijk,ijk->ij", diff, diff)
        i, j = np.nonzero(d2 <= radius_m[None, :] ** 2)
        return i, j
    rec = cKDTree(obstacles).sparse_distance_matrix(
        cKDTree(p), float(np.max(radius_m)), output_type="ndarray"
    )
    keep = rec["v"] <= radius_m[rec["i"]]
    return rec["j"][keep].astype(np.intp), rec["i"][keep].astype(np.intp)


def _sum_rows(index: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """Scatter-add rows (k, 2) into an (n, 2) array at index (k,)."""
    out = np.empty((n, 2))
    out[:, 0] = np.bincount(index, weights=rows[:, 0], minlength=n)
    out[:, 1] = np.bincount(index, weights=rows[:, 1], minlength=n)
    return out


@dataclasses.dataclass(frozen=True)
class _PairTerms:
    field: np.ndarray
    potential_terms: np.ndarray | None
    min_distance_m: float
    inside_safe: int


def _obstacle_terms(p, obstacles, r_o, R_o, inside, clamp_margin_m, search, want_potential):
    n = p.shape[0]
    i, j = obstacle_pairs_within(p, obstacles, R_o, search)
    diff = p[i] - obstacles[j]
    d = np.hypot(diff[:, 0], diff[:, 1])
    c = barrier_gradient_factor(d, r_o[j], R_o[j], inside=inside, clamp_margin_m=clamp_margin_m)
    return _PairTerms(
        field=_sum_rows(i, -c[:, None] * diff, n),
        potential_terms=(
            barrier_potential(d, r_o[j], R_o[j], inside=inside, clamp_margin_m=clamp_margin_m)
            if want_potential
            else None
        ),
        min_distance_m=float(d.min()) if d.size else np.inf,
        inside_safe=int(np.count_nonzero(d <= r_o[j])),
    )


def _usv_terms(p, r_r, R_r, inside, clamp_margin_m, want_potential):
    n = p.shape[0]
    pairs = usv_pairs_within(p, R_r)
    i, j = pairs[:, 0], pairs[:, 1]
    diff = p[i] - p[j]
    d = np.hypot(diff[:, 0], diff[:, 1])
    c = barrier_gradient_factor(d, r_r, R_r, inside=inside, clamp_margin_m=clamp_margin_m)
    push = -c[:, None] * diff
    return _PairTerms(
        field=_sum_rows(np.concatenate((i, j)), np.concatenate((push, -push)), n),
        potential_terms=(
            barrier_potential(d, r_r, R_r, inside=inside, clamp_margin_m=clamp_margin_m)
            if want_potential
            else None
        ),
        min_distance_m=float(d.min()) if d.size else np.inf,
        inside_safe=int(np.count_nonzero(d <= r_r)),
    )


def obstacle_potential(
    p: np.ndarray,
    obstacles: np.ndarray,
    r_o: np.ndarray,
    R_o: np.ndarray,
    *,
    inside: InsideSafeRadius,
    clamp_margin_m: float,
    search: NeighbourSearch = NeighbourSearch.AUTO,
) -> float:
    """Obstacle potential sum_j Phi_oj over all m obstacles (Eq. 9).

    Parameters
    ----------
    p : ndarray, shape (n, 2)
        USV positions [m].
    obstacles : ndarray, shape (m, 2)
        Obstacle positions [m].
    r_o, R_o : ndarray, shape (m,)
        Safe and avoidance radius of each obstacle [m].
    inside, clamp_margin_m, search
        See :func:`barrier_potential` and :class:`NeighbourSearch`.
    """
    terms = _obstacle_terms(p, obstacles, r_o, R_o, inside, clamp_margin_m, search, True)
    return float(terms.potential_terms.sum())


def obstacle_field(
    p: np.ndarray,
    obstacles: np.ndarray,
    r_o: np.ndarray,
    R_o: np.ndarray,
    *,
    inside: InsideSafeRadius,
    clamp_margin_m: float,
    search: NeighbourSearch = NeighbourSearch.AUTO,
) -> np.ndarray:
    """Obstacle field phi_o = -sum_j dPhi_oj/dp, shape (n, 2) (Eqs. 10-11)."""
    return _obstacle_terms(p, obstacles, r_o, R_o, inside, clamp_margin_m, search, False).field


def usv_potential(
    p: np.ndarray,
    r_r: float,
    R_r: float,
    *,
    inside: InsideSafeRadius,
    clamp_margin_m: float,
) -> float:
    """Inner-USV potential Phi_r, each unordered pair counted once (Eq. 12)."""
    return float(_usv_terms(p, r_r, R_r, inside, clamp_margin_m, True).potential_terms.sum())


def usv_field(
    p: np.ndarray,
    r_r: float,
    R_r: float,
    *,
    inside: InsideSafeRadius,
    clamp_margin_m: float,
) -> np.ndarray:
    """Inner-USV field phi_r = -dPhi_r/dp, shape (n, 2) (Eqs. 13-14)."""
    return _usv_terms(p, r_r, R_r, inside, clamp_margin_m, False).field


def dispersion_potential(p: np.ndarray) -> float:
    """Dispersion potential Phi_d = -sum_{i<j} d_ij^2 = -n sum_i |p_i - pbar|^2 (Eq. 15)."""
    n = p.shape[0]
    dev = p - p.sum(axis=0) / n
    return -n * float(np.einsum("ij,ij->", dev, dev))


def dispersion_field(p: np.ndarray) -> np.ndarray:
    """Dispersion field as printed, sum_j (p_i - p_j) = n (p_i - pbar) (Eq. 16).

    This is -d(Phi_d / 2)/dp: the print drops the factor 2 of the exact gradient.
    """
    n = p.shape[0]
    return n * (p - p.sum(axis=0) / n)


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


def combined_auxiliary_field(
    p: np.ndarray,
    obstacles: np.ndarray,
    r_o: np.ndarray,
    R_o: np.ndarray,
    params: ControllerParams,
    obstacle_search: NeighbourSearch = NeighbourSearch.AUTO,
) -> AuxiliaryField:
    """Total auxiliary field phi = k1 phi_o + k2 phi_r + k3 phi_d (Remark 1).

    Obstacle radii are per obstacle (shape (m,)); the inner-USV radii, gains and the
    d <= r treatment come from ``params``.
    """
    inside, margin = params.inside_safe_radius, params.clamp_margin_m
    obs = _obstacle_terms(p, obstacles, r_o, R_o, inside, margin, obstacle_search, False)
    usv = _usv_terms(p, params.usv_safe_radius_m, params.usv_avoid_radius_m, inside, margin, False)
    phi_dispersion = params.k3 * dispersion_field(p)
    phi = params.k1 * obs.field + params.k2 * usv.field + phi_dispersion
    return AuxiliaryField(
        phi=phi,
        phi_dispersion=phi_dispersion,
        min_usv_distance_m=usv.min_distance_m,
        min_obstacle_distance_m=obs.min_distance_m,
        usv_pairs_inside_safe=usv.inside_safe,
        obstacle_pairs_inside_safe=obs.inside_safe,
    )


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
    kw = dict(inside=params.inside_safe_radius, clamp_margin_m=params.clamp_margin_m)
    phi_o = obstacle_potential(p, obstacles, r_o, R_o, search=obstacle_search, **kw)
    phi_r = usv_potential(p, params.usv_safe_radius_m, params.usv_avoid_radius_m, **kw)
    return params.k1 * phi_o + params.k2 * phi_r + params.k3 * 0.5 * dispersion_potential(p)
