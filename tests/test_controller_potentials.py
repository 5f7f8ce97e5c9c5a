"""Autonomous task layer (Eqs. 9-16, Remark 1): every field against its potential.

Finite differences are central with step H on each coordinate; the tolerance covers
the O(H^2) truncation and rounding of barriers that reach ~1e5 near r.
"""

import itertools

import numpy as np
import pytest

from controller import (
    ControllerParams,
    InsideSafeRadius,
    NeighbourSearch,
    barrier_gradient_factor,
    barrier_potential,
    combined_auxiliary_field,
    combined_potential,
    dispersion_field,
    dispersion_potential,
    obstacle_field,
    obstacle_pairs_within,
    obstacle_potential,
    usv_field,
    usv_pairs_within,
    usv_potential,
)

H = 1e-6
# VANISH is the clamp at r itself: the printed barrier and its gradient are 0 there.
VANISH = dict(clamp_margin_m=0.0)
CLAMP = dict(clamp_margin_m=0.5)
BOTH = pytest.mark.parametrize("rule", [VANISH, CLAMP], ids=["vanish", "clamp"])


def numeric_gradient(potential, p):
    grad = np.empty_like(p)
    for idx in np.ndindex(p.shape):
        step = np.zeros_like(p)
        step[idx] = H
        grad[idx] = (potential(p + step) - potential(p - step)) / (2 * H)
    return grad


def barrier_gradient_1d(d, r, R, rule):
    """d/dd of the barrier, from the factor c: grad = c (p - q), so df/dd = c d."""
    return barrier_gradient_factor(d, r, R, **rule) * d


# Distances straddling both radii, including d = r + small and d = R - small.
R_SAFE, R_AVOID = 10.0, 20.0
DISTANCES = np.array([10.001, 10.05, 10.3, 10.6, 12.0, 15.0, 18.0, 19.9, 19.999])


@BOTH
def test_barrier_derivative_matches_finite_differences(rule):
    f = lambda d: barrier_potential(d, R_SAFE, R_AVOID, **rule)  # noqa: E731
    h = 1e-7
    numeric = (f(DISTANCES + h) - f(DISTANCES - h)) / (2 * h)
    np.testing.assert_allclose(barrier_gradient_1d(DISTANCES, R_SAFE, R_AVOID, rule), numeric, rtol=1e-5)


def test_barrier_matches_printed_formula_between_radii():
    d = DISTANCES
    printed = ((d**2 - R_AVOID**2) / (d**2 - R_SAFE**2)) ** 2
    np.testing.assert_allclose(barrier_potential(d, R_SAFE, R_AVOID, **VANISH), printed, rtol=1e-14)
    eq10 = 4 * (R_AVOID**2 - R_SAFE**2) * (d**2 - R_AVOID**2) / (d**2 - R_SAFE**2) ** 3
    np.testing.assert_allclose(barrier_gradient_factor(d, R_SAFE, R_AVOID, **VANISH), eq10, rtol=1e-14)
    assert np.all(eq10 < 0), "Eq. 10 factor must be negative so that phi = -gradient repels"


@BOTH
def test_barrier_and_gradient_vanish_at_and_beyond_avoid_radius(rule):
    d = np.array([20.0, 20.0001, 25.0, 1e4])
    np.testing.assert_array_equal(barrier_potential(d, R_SAFE, R_AVOID, **rule), 0.0)
    np.testing.assert_array_equal(barrier_gradient_factor(d, R_SAFE, R_AVOID, **rule), 0.0)


def test_vanish_gives_nothing_inside_safe_radius():
    d = np.array([0.0, 1.0, 9.99, 10.0])
    np.testing.assert_array_equal(barrier_potential(d, R_SAFE, R_AVOID, **VANISH), 0.0)
    np.testing.assert_array_equal(barrier_gradient_factor(d, R_SAFE, R_AVOID, **VANISH), 0.0)


def test_clamp_keeps_the_frozen_gradient_inside_safe_radius():
    d_c = R_SAFE + CLAMP["clamp_margin_m"]
    frozen = barrier_gradient_factor(d_c, R_SAFE, R_AVOID, **VANISH) * d_c
    d = np.array([0.01, 1.0, 5.0, 9.99, 10.0, 10.2, d_c])
    np.testing.assert_allclose(barrier_gradient_1d(d, R_SAFE, R_AVOID, CLAMP), frozen, rtol=1e-12)
    assert frozen < -1e3, "the frozen gradient must still repel strongly"
    # Continuous at d_c and above it the printed barrier is untouched.
    above = np.array([d_c + 1e-9, 11.0, 15.0])
    np.testing.assert_allclose(
        barrier_gradient_factor(above, R_SAFE, R_AVOID, **CLAMP),
        barrier_gradient_factor(above, R_SAFE, R_AVOID, **VANISH),
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        barrier_potential(above, R_SAFE, R_AVOID, **CLAMP),
        barrier_potential(above, R_SAFE, R_AVOID, **VANISH),
        rtol=1e-6,
    )
    # The tangent continuation grows as d shrinks: the potential stays a barrier.
    inside = barrier_potential(np.array([10.4, 10.0, 5.0, 0.0]), R_SAFE, R_AVOID, **CLAMP)
    assert np.all(np.diff(inside) > 0)
    assert barrier_gradient_factor(0.0, R_SAFE, R_AVOID, **CLAMP) == 0.0


def scene(seed, n=9, m=3, side=45.0):
    """USVs and obstacles with several pairs in (r, R) and none within 1e-3 m of r or R."""
    rng = np.random.default_rng(seed)
    r_o = rng.uniform(5.0, 8.0, m)
    R_o = r_o + rng.uniform(8.0, 15.0, m)
    while True:
        p = rng.uniform(0.0, side, (n, 2))
        obstacles = rng.uniform(0.0, side, (m, 2))
        d_uu = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))[np.triu_indices(n, 1)]
        d_uo = np.hypot(*(p[:, None] - obstacles[None]).transpose(2, 0, 1))
        near_edge = (
            np.min(np.abs(d_uu - R_SAFE)) < 1e-3
            or np.min(np.abs(d_uu - R_AVOID)) < 1e-3
            or np.min(np.abs(d_uo - r_o)) < 1e-3
            or np.min(np.abs(d_uo - R_o)) < 1e-3
        )
        band_uu = np.count_nonzero((d_uu > R_SAFE) & (d_uu < R_AVOID))
        band_uo = np.count_nonzero((d_uo > r_o) & (d_uo < R_o))
        if not near_edge and band_uu >= 3 and band_uo >= 3:
            return p, obstacles, r_o, R_o


@BOTH
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_obstacle_field_is_minus_gradient_of_obstacle_potential(rule, seed):
    p, obstacles, r_o, R_o = scene(seed)
    numeric = numeric_gradient(lambda q: obstacle_potential(q, obstacles, r_o, R_o, **rule), p)
    field = obstacle_field(p, obstacles, r_o, R_o, **rule)
    np.testing.assert_allclose(field, -numeric, rtol=1e-5, atol=1e-6 * np.abs(field).max())
    assert np.abs(field).max() > 0.0


@BOTH
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_usv_field_is_minus_gradient_of_usv_potential(rule, seed):
    p, *_ = scene(seed)
    numeric = numeric_gradient(lambda q: usv_potential(q, R_SAFE, R_AVOID, **rule), p)
    field = usv_field(p, R_SAFE, R_AVOID, **rule)
    np.testing.assert_allclose(field, -numeric, rtol=1e-5, atol=1e-6 * np.abs(field).max())
    np.testing.assert_allclose(field.sum(axis=0), 0.0, atol=1e-9 * np.abs(field).max())


def test_each_usv_pair_is_counted_once():
    p = np.array([[0.0, 0.0], [15.0, 0.0], [500.0, 0.0]])
    one_pair = barrier_potential(15.0, R_SAFE, R_AVOID, **VANISH)
    assert usv_potential(p, R_SAFE, R_AVOID, **VANISH) == pytest.approx(one_pair, rel=1e-14)
    field = usv_field(p, R_SAFE, R_AVOID, **VANISH)
    push = -barrier_gradient_factor(15.0, R_SAFE, R_AVOID, **VANISH) * 15.0
    np.testing.assert_allclose(field, [[-push, 0.0], [push, 0.0], [0.0, 0.0]], rtol=1e-14)
    assert push > 0


def test_field_points_away_from_the_obstacle():
    p = np.array([[30.0, 40.0]])
    field = obstacle_field(p, np.zeros((1, 2)), np.array([25.0]), np.array([60.0]), **VANISH)
    unit = field[0] / np.linalg.norm(field[0])
    np.testing.assert_allclose(unit, [0.6, 0.8], rtol=1e-12)


@pytest.mark.parametrize("seed", [4, 5])
def test_dispersion_field_is_minus_gradient_of_half_dispersion_potential(seed):
    p = np.random.default_rng(seed).uniform(-50, 50, (7, 2))
    numeric = numeric_gradient(dispersion_potential, p)
    # Eq. 16 as printed drops the factor 2 of the exact gradient of Eq. 15.
    np.testing.assert_allclose(dispersion_field(p), -numeric / 2, rtol=1e-6)
    pair_sum = -sum(np.sum((p[i] - p[j]) ** 2) for i, j in itertools.combinations(range(7), 2))
    assert dispersion_potential(p) == pytest.approx(pair_sum, rel=1e-12)
    printed = np.array([sum(p[i] - p[j] for j in range(7)) for i in range(7)])
    np.testing.assert_allclose(dispersion_field(p), printed, rtol=1e-12)


@pytest.mark.parametrize("inside", list(InsideSafeRadius))
@pytest.mark.parametrize("seed", [6, 7])
def test_combined_field_weights_and_matches_combined_potential(inside, seed):
    p, obstacles, r_o, R_o = scene(seed)
    params = ControllerParams(k1=3.0, k2=7.0, k3=0.4, inside_safe_radius=inside)
    rule = dict(clamp_margin_m=params.barrier_clamp_margin_m)
    aux = combined_auxiliary_field(p, obstacles, r_o, R_o, params)
    weighted = (
        3.0 * obstacle_field(p, obstacles, r_o, R_o, **rule)
        + 7.0 * usv_field(p, R_SAFE, R_AVOID, **rule)
        + 0.4 * dispersion_field(p)
    )
    np.testing.assert_allclose(aux.phi, weighted, rtol=1e-14, atol=1e-12)
    numeric = numeric_gradient(lambda q: combined_potential(q, obstacles, r_o, R_o, params), p)
    np.testing.assert_allclose(aux.phi, -numeric, rtol=1e-5, atol=1e-6 * np.abs(aux.phi).max())


def test_combined_field_reports_closest_pairs_and_violations():
    params = ControllerParams()
    p = np.array([[0.0, 0.0], [8.0, 0.0], [30.0, 0.0], [100.0, 100.0]])
    obstacles = np.array([[30.0, 20.0], [500.0, 500.0]])
    aux = combined_auxiliary_field(p, obstacles, np.array([25.0, 25.0]), np.array([50.0, 50.0]), params)
    assert aux.min_usv_distance_m == pytest.approx(8.0)
    assert aux.usv_pairs_inside_safe == 1
    assert aux.min_obstacle_distance_m == pytest.approx(20.0)
    assert aux.obstacle_pairs_inside_safe == 1  # only USV 2 is within 25 m of obstacle 0
    far = combined_auxiliary_field(p[2:], obstacles[1:], np.array([25.0]), np.array([50.0]), params)
    assert far.min_usv_distance_m == np.inf and far.min_obstacle_distance_m == np.inf
    assert far.usv_pairs_inside_safe == 0 and far.obstacle_pairs_inside_safe == 0


def test_no_obstacles_gives_no_obstacle_field():
    p = np.random.default_rng(0).uniform(0, 50, (5, 2))
    empty = np.zeros((0, 2))
    field = obstacle_field(p, empty, np.zeros(0), np.zeros(0), **CLAMP)
    np.testing.assert_array_equal(field, np.zeros((5, 2)))
    assert obstacle_potential(p, empty, np.zeros(0), np.zeros(0), **CLAMP) == 0.0


def brute_force_usv_pairs(p, radius):
    return {(i, j) for i, j in itertools.combinations(range(len(p)), 2) if np.hypot(*(p[i] - p[j])) <= radius}


@pytest.mark.parametrize("n", [2, 6, 50, 400])
def test_usv_pair_tree_matches_brute_force(n):
    p = np.random.default_rng(n).uniform(0, np.sqrt(n * 420.0), (n, 2))
    pairs = usv_pairs_within(p, 20.0)
    assert np.all(pairs[:, 0] < pairs[:, 1])
    assert set(map(tuple, pairs.tolist())) == brute_force_usv_pairs(p, 20.0)


@pytest.mark.parametrize(("n", "fast", "seed"), [(2, 1, 0), (40, 0, 1), (300, 3, 2), (600, 30, 3), (500, 500, 4)])
def test_usv_pairs_within_their_own_reach_match_brute_force(n, fast, seed):
    """Pairs with d <= f (offset + reach_i + reach_j), each reach its own: a few USVs reach far (the fast
    ones of the safety layer's cutoff S8), some reaches tie; the same pairs in the same order as every
    pair tested, in a swarm gathered or spread out."""
    from controller.neighbours import usv_pairs_within_reach

    rng = np.random.default_rng(seed)
    p = rng.uniform(0, np.sqrt(n * 150.0), (n, 2))
    reach = rng.choice([5.0, 20.0, rng.uniform(2.0, 60.0)], n)
    reach[rng.choice(n, fast, replace=False)] = rng.uniform(100.0, 400.0, fast)
    offset, factor = 10.5, 1.01
    i, j = np.triu_indices(n, k=1)
    radius = factor * (offset + reach[i] + reach[j])
    within = ((p[i] - p[j]) ** 2).sum(axis=1) <= radius * radius
    expected = np.column_stack([i[within], j[within]])
    pairs = usv_pairs_within_reach(p, offset, reach, factor)
    assert len(expected) > 0
    np.testing.assert_array_equal(pairs, expected)


@pytest.mark.parametrize(("n", "m"), [(6, 3), (100, 20), (300, 90)])
def test_obstacle_dense_and_tree_searches_agree(n, m):
    rng = np.random.default_rng(n + m)
    side = np.sqrt(n * 420.0)
    p, obstacles = rng.uniform(0, side, (n, 2)), rng.uniform(0, side, (m, 2))
    r_o = rng.uniform(5, 20, m)
    R_o = r_o + rng.uniform(5, 40, m)
    found = {
        s: set(zip(*(a.tolist() for a in obstacle_pairs_within(p, obstacles, R_o, s))))
        for s in NeighbourSearch
    }
    assert found[NeighbourSearch.DENSE] == found[NeighbourSearch.GRID] == found[NeighbourSearch.AUTO]
    assert len(found[NeighbourSearch.DENSE]) > 0
    fields = [obstacle_field(p, obstacles, r_o, R_o, search=s, **CLAMP) for s in NeighbourSearch]
    for f in fields[1:]:
        np.testing.assert_allclose(f, fields[0], rtol=1e-12, atol=1e-12)


def test_circulation_is_the_repulsion_turned_towards_the_target_side():
    """C1 by hand: each pair's repulsion turned 90 deg, its sense by the target's side of the obstacle."""
    from controller.potentials import obstacle_circulation_field
    obstacle, r_o, R_o = np.zeros((1, 2)), np.array([25.0]), np.array([50.0])
    # A USV south of the obstacle (x north), the target due north behind it: on the line, +1 (counter-
    # clockwise): (p - q) = (-30, 0) turned is (0, -30), west. A USV a little east of the line goes east.
    p = np.array([[-30.0, 0.0], [-30.0, 1.0], [-30.0, -1.0]])
    goal = np.array([100.0, 0.0])
    field = obstacle_circulation_field(p, obstacle, r_o, R_o, 0.5, goal, np.array([True]), 2.0)
    repulsion = obstacle_field(p, obstacle, r_o, R_o, **CLAMP)
    np.testing.assert_allclose(np.linalg.norm(field, axis=1), 2.0 * np.linalg.norm(repulsion, axis=1), rtol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", field, repulsion), 0.0, atol=1e-9)
    assert field[0, 1] < 0.0 and field[2, 1] < 0.0  # on the line, and west of it: round the west side
    assert field[1, 1] > 0.0  # east of the line: round the east side
    # Beyond R_o, and for a moving obstacle (ships are evaded instead), nothing.
    assert not obstacle_circulation_field(np.array([[-60.0, 0.0]]), obstacle, r_o, R_o, 0.5, goal,
                                          np.array([True]), 2.0).any()
    assert not obstacle_circulation_field(p, obstacle, r_o, R_o, 0.5, goal, np.array([False]), 2.0).any()


@pytest.mark.parametrize("runaway", [np.inf, np.nan])
def test_a_runaway_reach_widens_the_search_and_leaves_the_other_pairs_alone(runaway):
    """A runaway state's reach (inf, or NaN) must not break the search: an infinite one pairs that USV
    with every other, and either way the other pairs are those every pair tested gives."""
    from controller.neighbours import usv_pairs_within_reach

    rng = np.random.default_rng(11)
    n = 300
    p = rng.uniform(0, 2000.0, (n, 2))
    reach = np.full(n, 5.0)
    reach[17] = runaway
    pairs = usv_pairs_within_reach(p, 10.5, reach, 1.01)
    with_17 = (pairs == 17).any(axis=1)
    partners = set(pairs[with_17].ravel().tolist()) - {17}
    assert partners == (set(range(n)) - {17} if np.isinf(runaway) else set())
    i, j = np.triu_indices(n, k=1)
    radius = 1.01 * (10.5 + reach[i] + reach[j])
    others = (i != 17) & (j != 17) & (((p[i] - p[j]) ** 2).sum(axis=1) <= radius * radius)
    np.testing.assert_array_equal(pairs[~with_17], np.column_stack([i[others], j[others]]))
