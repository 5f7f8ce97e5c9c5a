"""Preliminary input, heading filter and allocation (Eqs. 19-31) against hand computations."""

import numpy as np
import pytest

from controller import (
    HullModel,
    allocated_body_force,
    earth_velocity,
    force_angle,
    heading_filter_acceleration,
    heading_filter_step,
    preliminary_input,
    saturate,
    sliding_surface,
    switching_term,
    velocity_error,
    virtual_control,
    wrap_angle,
)

PAPER_HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
ZETA, OMEGA = 10.0, 20.0


def test_wrap_angle_range_and_values():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 2 * np.pi, -0.5, 7.0, -7.0])
    w = wrap_angle(a)
    expected = [0.0, np.pi, np.pi, np.pi, 0.0, -0.5, 7.0 - 2 * np.pi, -7.0 + 2 * np.pi]
    np.testing.assert_allclose(w, expected, atol=1e-12)
    big = np.random.default_rng(0).uniform(-50, 50, 1000)
    w = wrap_angle(big)
    assert np.all((w > -np.pi) & (w <= np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(big), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(big), atol=1e-12)


def test_earth_velocity_is_rotation_of_body_velocity():
    psi = np.array([0.0, np.pi / 2, np.pi])
    nu = np.array([[2.0, 1.0, 0.1], [2.0, 1.0, 0.2], [2.0, 1.0, 0.3]])
    # North-east-down: psi = pi/2 heads east, so surge becomes +y and sway (starboard) -x.
    np.testing.assert_allclose(
        earth_velocity(psi, nu), [[2.0, 1.0, 0.1], [-1.0, 2.0, 0.2], [-2.0, -1.0, 0.3]], atol=1e-12
    )


def test_preliminary_input_by_hand_for_one_usv():
    hull = HullModel.uniform(1, **PAPER_HULL)
    psi = np.array([np.pi / 2])
    nu = np.array([[2.0, 1.0, 0.1]])
    xi = np.array([[1.0, -2.0, 0.3]])
    # J^T xi at psi = pi/2 is (xi_y, -xi_x) = (-2, -1). With k5 = 0.5:
    # tau'_u = m11 (-k5 (-2) + r v) - m22 v r + du u = 120e3 * 1.1 - 17790 + 43000
    # tau'_v = m22 (-k5 (-1) - r u) + m11 u r + dv v = 177.9e3 * 0.3 + 24000 + 147000
    np.testing.assert_allclose(
        preliminary_input(psi, nu, xi, hull.m11, hull.m22, hull.du, hull.dv, 0.5), [[157210.0, 224370.0]], rtol=1e-12
    )


def test_preliminary_input_equals_matrix_form_of_eq24():
    rng = np.random.default_rng(1)
    n = 4
    hull = HullModel(**{k: v * rng.uniform(0.5, 2.0, n) for k, v in PAPER_HULL.items()})
    psi = rng.uniform(-np.pi, np.pi, n)
    nu = rng.normal(0, 2, (n, 3))
    xi = rng.normal(0, 3, (n, 3))
    k5 = 0.7
    got = preliminary_input(psi, nu, xi, hull.m11, hull.m22, hull.du, hull.dv, k5)
    for i in range(n):
        c, s = np.cos(psi[i]), np.sin(psi[i])
        J = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        dJ_dpsi = np.array([[-s, -c, 0], [c, -s, 0], [0, 0, 0]])
        u, v, r = nu[i]
        M = np.diag([hull.m11[i], hull.m22[i], hull.m33[i]])
        m11, m22 = hull.m11[i], hull.m22[i]
        C = np.array([[0, 0, -m22 * v], [0, 0, m11 * u], [m22 * v, -m11 * u, 0]])
        D = np.diag([hull.du[i], hull.dv[i], hull.dr[i]])
        tau = -k5 * M @ J.T @ xi[i] - M @ J.T @ (r * dJ_dpsi) @ nu[i] + C @ nu[i] + D @ nu[i]
        np.testing.assert_allclose(got[i], tau[:2], rtol=1e-12)


def test_virtual_control_and_velocity_error():
    p = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 20.0]])
    e_h = np.array([3.0, -6.0, 9.0])
    phi = np.array([[1.0, 2.0], [0.0, 0.0], [-1.0, 0.5]])
    pbar = p.mean(axis=0)
    expected = -0.5 * (e_h[:2] / 3 + 2 / 9 * (p - pbar) * e_h[2] - phi)
    eta_dot_a = virtual_control(p, e_h, phi, 0.5)
    np.testing.assert_allclose(eta_dot_a[:, :2], expected, rtol=1e-14)
    np.testing.assert_array_equal(eta_dot_a[:, 2], 0.0)
    psi, nu = np.array([0.3, -1.0, 2.0]), np.array([[1.0, 0.2, 0.05]] * 3)
    np.testing.assert_allclose(velocity_error(psi, nu, eta_dot_a), earth_velocity(psi, nu) - eta_dot_a)


def test_force_angle_is_body_direction_of_desired_force():
    tau = np.array([[1.0, 0.0], [0.0, 2.0], [-3.0, 0.0], [1.0, -1.0]])
    np.testing.assert_allclose(force_angle(tau), [0.0, np.pi / 2, np.pi, -np.pi / 4], rtol=1e-15)


def test_allocated_force_has_no_sway_and_saturates():
    tau_prime = np.array([[2e6, 5e5], [-3e5, -7e5], [-4e6, 1.0]])
    tau_r = np.array([1e8, -2e9, 9.99e8])
    tau, sat_u, sat_r = allocated_body_force(tau_prime, tau_r, 1e6, 1e9)
    np.testing.assert_array_equal(tau[:, 1], 0.0)
    np.testing.assert_array_equal(tau[:, 0], [1e6, -3e5, -1e6])
    np.testing.assert_array_equal(tau[:, 2], [1e8, -1e9, 9.99e8])
    np.testing.assert_array_equal(sat_u, [True, False, True])
    np.testing.assert_array_equal(sat_r, [False, True, False])
    clipped, hit = saturate(np.array([-5.0, 0.5, 5.0]), 1.0)
    np.testing.assert_array_equal(clipped, [-1.0, 0.5, 1.0])
    np.testing.assert_array_equal(hit, [True, False, True])


def test_sliding_surface_uses_rate_and_wrapped_heading_error():
    S = sliding_surface(np.array([3.1]), np.array([0.4]), np.array([-3.1]), np.array([0.1]), 0.2)
    np.testing.assert_allclose(S, [0.3 + 0.2 * (6.2 - 2 * np.pi)], rtol=1e-12)


def test_switching_term_sign_and_boundary_layer():
    S = np.array([-1.0, -0.05, 0.0, 0.02, 0.3])
    np.testing.assert_array_equal(switching_term(S, False, 0.1), [-1.0, -1.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(
        switching_term(S, True, 0.1), [-1.0, -0.5, 0.0, 0.2, 1.0], rtol=1e-14
    )


def analytic_step_response(t, step):
    """psi^a(t), psi^a'(t) of psi'' + zeta psi' + omega psi = omega step from rest (overdamped)."""
    s1, s2 = np.roots([1.0, ZETA, OMEGA])
    x = step * (1 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2))
    xd = step * s1 * s2 * (np.exp(s1 * t) - np.exp(s2 * t)) / (s1 - s2)
    return x, xd


@pytest.mark.parametrize("dt", [0.01, 0.037, 0.25])
def test_filter_step_response_is_exact(dt):
    steps = int(round(3.0 / dt))
    ref = np.array([0.8, -1.2])
    psi_a, rate = np.zeros(2), np.zeros(2)
    got = []
    for _ in range(steps):
        psi_a, rate = heading_filter_step(psi_a, rate, ref, ZETA, OMEGA, dt)
        got.append((psi_a, rate))
    t = dt * np.arange(1, steps + 1)
    for k, step in enumerate(ref):
        x, xd = analytic_step_response(t, step)
        np.testing.assert_allclose([g[0][k] for g in got], x, rtol=0, atol=1e-12)
        np.testing.assert_allclose([g[1][k] for g in got], xd, rtol=0, atol=1e-11)


def test_filter_acceleration_matches_the_step_response():
    t = np.linspace(0.0, 2.0, 9)
    x, xd = analytic_step_response(t, 1.0)
    s1, s2 = np.roots([1.0, ZETA, OMEGA])
    xdd = s1 * s2 * (s1 * np.exp(s1 * t) - s2 * np.exp(s2 * t)) / (s1 - s2)
    acc = heading_filter_acceleration(x, xd, np.ones_like(t), ZETA, OMEGA)
    np.testing.assert_allclose(acc, xdd, atol=1e-12)


def test_filter_takes_the_short_way_across_pi():
    # Reference at -3.1 rad seen from 3.1 rad is 0.083 rad ahead, not 6.2 rad behind.
    psi_a, rate, ref = np.array([3.1]), np.array([0.0]), np.array([-3.1])
    gap = 2 * np.pi - 6.2
    acc = heading_filter_acceleration(psi_a, rate, ref, ZETA, OMEGA)
    np.testing.assert_allclose(acc, [OMEGA * gap], rtol=1e-12)
    travelled = 0.0
    for _ in range(300):
        new, rate = heading_filter_step(psi_a, rate, ref, ZETA, OMEGA, 0.01)
        move = wrap_angle(new - psi_a)[0]
        assert move >= -1e-12, "the filter must move towards +pi and across it"
        travelled += move
        psi_a = new
        assert -np.pi < psi_a[0] <= np.pi
    # Same path as a plain step of size gap, without any 2 pi swing.
    np.testing.assert_allclose(travelled, analytic_step_response(3.0, gap)[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(psi_a, ref, atol=1e-4)
