"""The safety layer's equations (S1-S7), each against a hand or finite-difference check."""

import math

import numpy as np
import pytest

from controller import (ControllerParams, HullModel, barrier_rate, braking_distance, braking_distance_slope,
                        braking_reach, braking_reach_rate, heading_components, safety_barrier, safety_constraints,
                        safety_filter, surge_correction)

# The paper's 13 m hull.
M11, M22, M33, DU, DV, DR = 120e3, 177.9e3, 636e5, 215e2, 147e3, 802e4
T = 1.0e6


def hull(n):
    return HullModel.uniform(n, m11=M11, m22=M22, m33=M33, du=DU, dv=DV, dr=DR)


def reach(psi, nu, n):
    """(S3) along n of USVs of the paper's hull heading psi, with their braking distance (S1)."""
    one = np.ones(len(psi))
    D = braking_distance(nu[:, 0], M11 * one, DU * one, T)
    return braking_reach(*heading_components(np.cos(psi), np.sin(psi), n[:, 0], n[:, 1]), nu[:, 0], nu[:, 1], D,
                         M22 * one, DV * one)


def test_braking_distance_is_the_integral_of_the_surge_braking():
    # m11 u du/dx = -(du u + T): x = integral_0^u m11 s / (du s + T) ds, by the trapezoid rule.
    for u0 in (0.3, 5.0, 11.4, 40.0):
        s = np.linspace(0.0, u0, 200001)
        f = M11 * s / (DU * s + T)
        x = float(np.sum((f[1:] + f[:-1]) / 2 * np.diff(s)))
        assert braking_distance(np.array([u0]), M11, DU, T)[0] == pytest.approx(x, rel=1e-8)
        assert braking_distance(np.array([-u0]), M11, DU, T)[0] == pytest.approx(x, rel=1e-8)
    # Small speeds: D = m11 u^2 / (2 T), no damping needed.
    assert braking_distance(np.array([1e-3]), M11, DU, T)[0] == pytest.approx(M11 * 1e-6 / (2 * T), rel=1e-4)


def test_braking_distance_slope_is_its_derivative():
    u = np.array([-7.0, 0.5, 3.0, 12.0])
    eps = 1e-6
    fd = (braking_distance(u + eps, M11, DU, T) - braking_distance(u - eps, M11, DU, T)) / (2 * eps)
    assert np.allclose(braking_distance_slope(u, M11, DU, T) * np.sign(u), fd, rtol=1e-6)


def test_braking_reach_by_hand():
    D10 = braking_distance(np.array([10.0]), M11, DU, T)[0]
    north, east = np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])
    # Heading north at 10 m/s: all of D ahead, nothing abeam, nothing astern.
    nu = np.array([[10.0, 0.0, 0.0]])
    assert reach(np.zeros(1), nu, north)[0] == pytest.approx(D10)
    assert reach(np.zeros(1), nu, east)[0] == 0.0
    assert reach(np.zeros(1), nu, -north)[0] == 0.0
    # 60 deg off the bow: D cos 60.
    n60 = np.array([[0.5, math.sqrt(3) / 2]])
    assert reach(np.zeros(1), nu, n60)[0] == pytest.approx(D10 / 2)
    # Sway 2 m/s to starboard (east when heading north): m22/dv * 2 towards east.
    nu = np.array([[0.0, 2.0, 0.0]])
    assert reach(np.zeros(1), nu, east)[0] == pytest.approx(M22 / DV * 2.0)
    # Going astern at 10 m/s heading north: the reach is towards the south.
    nu = np.array([[-10.0, 0.0, 0.0]])
    assert reach(np.zeros(1), nu, -north)[0] == pytest.approx(D10)


def test_braking_reach_holds_for_the_braking_manoeuvre():
    """Integrating Eq. 1 at full reverse thrust, heading held: the advance along n never exceeds b(n)."""
    psi, nu0 = 0.4, np.array([9.0, 1.5, 0.0])
    n = np.array([[math.cos(0.9), math.sin(0.9)]])
    b = reach(np.array([psi]), nu0[None], n)[0]
    u, v, pos, dt, advance = nu0[0], nu0[1], np.zeros(2), 1e-4, 0.0
    while u > 0 or abs(v) > 1e-6:
        tau = -T if u > 0 else 0.0
        u = max(0.0, u + dt * (-DU * u + tau) / M11)
        v += dt * (-DV * v) / M22
        pos += dt * np.array([u * math.cos(psi) - v * math.sin(psi), u * math.sin(psi) + v * math.cos(psi)])
        advance = max(advance, float(pos @ n[0]))
    assert advance <= b * (1 + 1e-3) and advance > 0.9 * b


def _eq1(eta, nu, tau_u, tau_r):
    """Time derivative of (eta, nu) by Eq. 1 (NOTES.md components)."""
    x, y, psi = eta.T
    u, v, r = nu.T
    deta = np.column_stack([u * np.cos(psi) - v * np.sin(psi), u * np.sin(psi) + v * np.cos(psi), r])
    dnu = np.column_stack([(M22 * v * r - DU * u + tau_u) / M11, (-M11 * u * r - DV * v) / M22,
                           ((M11 - M22) * u * v - DR * r + tau_r) / M33])
    return deta, dnu


def test_reach_rate_and_barrier_rate_match_finite_differences():
    rng = np.random.default_rng(3)
    params = ControllerParams()
    for _ in range(20):
        eta = np.column_stack([rng.uniform(-30, 30, 2), rng.uniform(-30, 30, 2), rng.uniform(-3, 3, 2)])
        nu = np.column_stack([rng.uniform(-3, 12, 2), rng.uniform(-2, 2, 2), rng.uniform(-0.5, 0.5, 2)])
        obstacles, ob_vel = rng.uniform(-40, 40, (1, 2)), rng.uniform(-8, 8, (1, 2))
        r_o = np.array([25.0])
        tau_u, tau_r = rng.uniform(-T, T, 2), rng.uniform(-1e8, 1e8, 2)
        c0 = safety_constraints(eta, nu, obstacles, ob_vel, r_o, hull(2), params)
        eps = 1e-7
        deta, dnu = _eq1(eta, nu, tau_u, tau_r)
        c1 = safety_constraints(eta + eps * deta, nu + eps * dnu, obstacles + eps * ob_vel, ob_vel, r_o, hull(2),
                                params)
        fd = (c1.h - c0.h) / eps
        tau_j = np.where(c0.j >= 0, tau_u[np.maximum(c0.j, 0)], 0.0)
        analytic = c0.drift + c0.A_i * tau_u[c0.i] + c0.A_j * tau_j
        assert np.allclose(analytic, fd, rtol=1e-4, atol=1e-4), (analytic, fd)


def test_reach_rate_gain_is_the_slope_over_m11():
    nu = np.array([[8.0, 0.0, 0.0]])
    n, n_dot = np.array([[1.0, 0.0]]), np.zeros((1, 2))
    one = np.ones(1)
    D, Dp = braking_distance(nu[:, 0], M11, DU, T), braking_distance_slope(nu[:, 0], M11, DU, T)
    cos, sin = np.ones(1), np.zeros(1)
    drift, gain = braking_reach_rate(*heading_components(cos, sin, n[:, 0], n[:, 1]),
                                     *heading_components(cos, sin, n_dot[:, 0], n_dot[:, 1]), nu[:, 0], nu[:, 1],
                                     nu[:, 2], D, Dp, M11 * one, M22 * one, DU * one, DV * one)
    Dp = Dp[0]
    assert gain[0] == pytest.approx(Dp / M11)
    assert drift[0] == pytest.approx(Dp * (-DU * 8.0) / M11)


def test_safety_barrier_and_barrier_rate_by_hand():
    assert safety_barrier(np.array([30.0]), np.array([10.5]), np.array([6.0]), np.array([4.0]))[0] == 9.5
    n = np.array([[1.0, 0.0]])
    w_rel = np.array([[-3.0, 2.0]])
    drift, A_i, A_j = barrier_rate(n[:, 0], n[:, 1], w_rel[:, 0], w_rel[:, 1], (np.array([0.5]), np.array([1e-6])),
                                   (np.array([0.25]), np.array([0.0])))
    assert (drift[0], A_i[0], A_j[0]) == (-3.75, -1e-6, -0.0)


def test_surge_correction_is_the_least_change_that_meets_the_condition():
    residual = np.array([-2.0, 1.0, -1.0])
    A_i = np.array([-1e-6, -1e-6, -2e-6])
    A_j = np.array([-3e-6, -1e-6, 0.0])
    d_i, d_j = np.array([surge_correction(*constraint) for constraint in zip(residual, A_i, A_j)]).T
    assert np.allclose(A_i * d_i + A_j * d_j + residual, [0.0, 1.0, 0.0])
    # Minimum norm: proportional to the gains (Lagrange), so i takes 1/10 of the deficit's force share ^2.
    assert d_i[0] / d_j[0] == pytest.approx(1.0 / 3.0)
    assert (d_i[1], d_j[1]) == (0.0, 0.0)
    assert d_j[2] == 0.0 and d_i[2] == pytest.approx(-1.0 / 2e-6)


def test_filter_leaves_far_apart_usvs_alone_and_brakes_head_on():
    params = ControllerParams()
    eta = np.array([[0.0, 0.0, 0.0], [500.0, 0.0, math.pi]])
    nu = np.array([[5.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    empty = np.zeros((0, 2))
    res = safety_filter(eta, nu, np.array([3e5, 3e5]), empty, empty, np.zeros(0), hull(2), params)
    assert not res.active.any() and np.array_equal(res.tau_u, [3e5, 3e5])
    # Head on at 10 m/s each, 25 m apart: h = 25 - 10.5 - 2 D(10) < 0 and closing: both brake,
    # each by the same force (equal gains), and the condition (S6) holds after.
    eta[1, 0] = 25.0
    nu[:, 0] = 10.0
    res = safety_filter(eta, nu, np.array([3e5, 3e5]), empty, empty, np.zeros(0), hull(2), params)
    assert res.active.all() and res.tau_u[0] == pytest.approx(res.tau_u[1]) and res.tau_u[0] < 3e5
    c = safety_constraints(eta, nu, empty, empty, np.zeros(0), hull(2), params)
    rate = c.drift + c.A_i * res.tau_u[0] + c.A_j * res.tau_u[1]
    assert rate[0] >= -params.safety_alpha * c.h[0] - 1e-9 or res.braking.all()


def test_filter_reports_an_unavoidable_ship():
    """A ship at 8 m/s bearing down on a USV at rest: surge cannot help, the layer says so."""
    params = ControllerParams()
    eta = np.array([[0.0, 0.0, 0.0], [0.0, 200.0, 0.0]])
    nu = np.zeros((2, 3))
    ship, ship_v = np.array([[30.0, 0.0]]), np.array([[-8.0, 0.0]])
    res = safety_filter(eta, nu, np.zeros(2), ship, ship_v, np.array([25.0]), hull(2), params)
    assert res.unavoidable_obstacle.tolist() == [True, False] and not res.unavoidable_usv.any()
    # The same ship at rest: no closing, nothing to do.
    res = safety_filter(eta, nu, np.zeros(2), ship, np.zeros((1, 2)), np.array([25.0]), hull(2), params)
    assert not res.unavoidable_obstacle.any() and not res.active.any()


@pytest.mark.parametrize("n, spacing_m, seed, pruned", [(60, 6.0, 1, True), (200, 8.0, 2, True),
                                                        (400, 25.0, 3, True)])
def test_pairs_beyond_the_cutoff_never_change_the_filter(n, spacing_m, seed, pruned):
    """(S8) Over every pair or only those within the cutoff, the layer gives the same forces and flags.

    Dense, fast swarms with random headings, speeds and turn rates, where many pairs are active,
    and a sparse one, where most pairs are left out.
    """
    from controller import candidate_pairs, pair_cutoff_m

    rng = np.random.default_rng(seed)
    params = ControllerParams()
    side = int(math.ceil(math.sqrt(n)))
    grid = np.array([(k % side, k // side) for k in range(n)], dtype=float) * spacing_m
    eta = np.column_stack([grid + rng.uniform(-1.0, 1.0, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    nu = np.column_stack([rng.uniform(-2.0, 8.0, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-0.3, 0.3, n)])
    tau = rng.uniform(-T, T, n)
    ships = np.array([[grid[:, 0].mean(), -40.0], [-30.0, grid[:, 1].mean()]])
    ship_v = np.array([[0.0, 9.0], [7.0, 0.0]])
    r_o = np.array([25.0, 25.0])
    every = np.triu_indices(n, k=1)
    near = candidate_pairs(eta, nu, hull(n), params)
    assert (near[0].size < every[0].size) is pruned
    assert np.all(np.hypot(*(eta[near[1], :2] - eta[near[0], :2]).T) <= 1.01 * pair_cutoff_m(
        eta, nu, hull(n), params)[near])
    full = safety_filter(eta, nu, tau, ships, ship_v, r_o, hull(n), params, pairs=every)
    fast = safety_filter(eta, nu, tau, ships, ship_v, r_o, hull(n), params)
    assert full.active.any()  # the case is one where the layer works
    for field in ("tau_u", "active", "braking", "unavoidable_usv", "unavoidable_obstacle"):
        assert np.array_equal(getattr(full, field), getattr(fast, field)), field


def test_no_pair_beyond_its_own_cutoff_can_fail():
    """(S8) Beyond R_ij the residual of (S6) is positive at its least over tau_i, tau_j in [-T, T].

    A fast USV among slow ones, the case the per-pair cutoff is for: its pairs reach far, the slow
    ones' pairs do not; the least residual over the forces (it is affine in them) is checked for
    every pair, with random speeds, sways and turn rates.
    """
    from controller import pair_cutoff_m

    rng = np.random.default_rng(7)
    params = ControllerParams()
    n = 300
    eta = np.column_stack([rng.uniform(-400.0, 400.0, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    nu = np.column_stack([rng.uniform(-2.0, 6.0, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-0.5, 0.5, n)])
    nu[0] = [15.0, 1.0, 0.4]
    every = np.triu_indices(n, k=1)
    empty = np.zeros((0, 2))
    c = safety_constraints(eta, nu, empty, empty, np.zeros(0), hull(n), params, pairs=every)
    least = c.drift - np.abs(c.A_i) * T - np.abs(c.A_j) * T + params.safety_alpha * c.h
    cutoff = pair_cutoff_m(eta, nu, hull(n), params)[every]
    d = np.hypot(*(eta[every[1], :2] - eta[every[0], :2]).T)
    beyond = d > cutoff
    assert beyond.sum() > 0.9 * d.size
    assert np.all(least[beyond] > 0.0)
    # The bound is not idle: within it some pairs can fail, and the fast USV reaches farther.
    assert np.any(least[~beyond] < 0.0)
    # The layer's pairs (each also tested at its own distance): every pair left out cannot fail either,
    # and they are fewer than those within the cutoff.
    from controller import candidate_pairs
    taken = np.zeros((n, n), dtype=bool)
    taken[candidate_pairs(eta, nu, hull(n), params)] = True
    left_out = ~taken[every]
    assert np.all(least[left_out] > 0.0)
    assert taken[every].sum() < (~beyond).sum()
    assert cutoff[every[0] == 0].min() > 2.0 * np.median(cutoff[every[0] != 0])
