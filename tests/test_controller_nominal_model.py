"""The controller on the nominal model of Eq. 1, integrated here (no FMU).

Eq. 1 in components, tau = (tau_u, 0, tau_r):
    m11 u' = m22 v r - du u + tau_u
    m22 v' = -m11 u r - dv v
    m33 r' = (m11 - m22) u v - dr r + tau_r
    x' = u cos psi - v sin psi,  y' = u sin psi + v cos psi,  psi' = r
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controller import (
    ControllerParams,
    HullModel,
    TaskCommand,
    YawSwitching,
    apply_task_jacobian_transpose,
    combined_auxiliary_field,
    combined_potential,
    control_step,
    heading_filter_acceleration,
    initial_filter_state,
    sliding_surface,
    swarm_task_state,
    switching_term,
    virtual_control,
    yaw_moment,
)

PAPER_HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
NO_OBSTACLES = (np.zeros((0, 2)), np.zeros(0), np.zeros(0))


def HULL_YAW(hull):
    """The hull arrays yaw_moment takes."""
    return hull.m11, hull.m22, hull.m33, hull.dr


def hull_dynamics(x, tau, hull):
    """Right-hand side of Eq. 1 for states x = (x, y, psi, u, v, r), shape (n, 6)."""
    psi, u, v, r = x[:, 2], x[:, 3], x[:, 4], x[:, 5]
    dx = np.empty_like(x)
    dx[:, 0] = u * np.cos(psi) - v * np.sin(psi)
    dx[:, 1] = u * np.sin(psi) + v * np.cos(psi)
    dx[:, 2] = r
    dx[:, 3] = (hull.m22 * v * r - hull.du * u + tau[:, 0]) / hull.m11
    dx[:, 4] = (-hull.m11 * u * r - hull.dv * v) / hull.m22
    dx[:, 5] = ((hull.m11 - hull.m22) * u * v - hull.dr * r + tau[:, 2]) / hull.m33
    return dx


def random_yaw_case(seed, n=50):
    rng = np.random.default_rng(seed)
    hull = HullModel(**{k: v * rng.uniform(0.5, 2.0, n) for k, v in PAPER_HULL.items()})
    nu = np.column_stack((rng.normal(0, 3, n), rng.normal(0, 1, n), rng.normal(0, 0.2, n)))
    psi = rng.uniform(-np.pi, np.pi, n)
    psi_a = rng.uniform(-np.pi, np.pi, n)
    psi_a_dot = rng.normal(0, 0.3, n)
    psi_ref = rng.uniform(-np.pi, np.pi, n)
    return hull, nu, psi, psi_a, psi_a_dot, psi_ref


@pytest.mark.parametrize("mode", list(YawSwitching))
def test_yaw_moment_gives_eq28_on_the_yaw_row(mode):
    params = ControllerParams()
    hull, nu, psi, psi_a, psi_a_dot, psi_ref = random_yaw_case(1)
    psi_a_ddot = heading_filter_acceleration(psi_a, psi_a_dot, psi_ref, params.zeta, params.omega)
    S = sliding_surface(psi, nu[:, 2], psi_a, psi_a_dot, params.lam)
    sw = switching_term(S, mode is YawSwitching.BOUNDARY_LAYER, 0.5)
    tau_r = yaw_moment(nu, psi_a_dot, psi_a_ddot, sw, *HULL_YAW(hull), params.lam, params.k6)
    u, v, r = nu.T
    r_dot = ((hull.m11 - hull.m22) * u * v - hull.dr * r + tau_r) / hull.m33
    eq28 = -params.lam * r + params.lam * psi_a_dot + psi_a_ddot - params.k6 * sw
    np.testing.assert_allclose(r_dot, eq28, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(("mode", "width"), [(YawSwitching.SIGN, 0.1), (YawSwitching.BOUNDARY_LAYER, 5.0)])
def test_sliding_variable_decays_at_the_switching_rate(mode, width):
    """S' = -k6 sgn(S) (or -k6 S / width inside the layer) by central differences of S
    along the nominal hull and filter dynamics, with tau and psi_ref held."""
    params = ControllerParams()
    n = 8
    hull, nu, psi, psi_a, psi_a_dot, psi_ref = random_yaw_case(2, n)
    psi_a_ddot = heading_filter_acceleration(psi_a, psi_a_dot, psi_ref, params.zeta, params.omega)
    # Keep S away from 0 so that it cannot change sign within the difference step.
    nu[:, 2] += 0.2 * np.sign(sliding_surface(psi, nu[:, 2], psi_a, psi_a_dot, params.lam))
    S0 = sliding_surface(psi, nu[:, 2], psi_a, psi_a_dot, params.lam)
    assert np.all(np.abs(S0) > 0.2) and np.all(np.abs(S0) < width) != (mode is YawSwitching.SIGN)
    sw = switching_term(S0, mode is YawSwitching.BOUNDARY_LAYER, width)
    tau_r = yaw_moment(nu, psi_a_dot, psi_a_ddot, sw, *HULL_YAW(hull), params.lam, params.k6)
    tau = np.column_stack((np.full(n, 3e5), np.zeros(n), tau_r))

    def rhs(_, y):
        y = y.reshape(n, 8)
        dy = np.empty_like(y)
        dy[:, :6] = hull_dynamics(y[:, :6], tau, hull)
        dy[:, 6] = y[:, 7]
        dy[:, 7] = heading_filter_acceleration(y[:, 6], y[:, 7], psi_ref, params.zeta, params.omega)
        return dy.ravel()

    y0 = np.column_stack((np.zeros((n, 2)), psi, nu, psi_a, psi_a_dot)).ravel()
    # The filter's higher derivatives reach ~1e4 rad/s^4: the O(h^2) error needs h ~ 1e-5.
    h = 1e-5
    ends = [
        solve_ivp(rhs, (0.0, t), y0, method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1].reshape(n, 8)
        for t in (h, -h)
    ]
    S_plus, S_minus = (sliding_surface(y[:, 2], y[:, 5], y[:, 6], y[:, 7], params.lam) for y in ends)
    np.testing.assert_allclose((S_plus - S_minus) / (2 * h), -params.k6 * sw, rtol=0, atol=1e-6)


def lyapunov_v1(p, X_h, obstacles, params, centre_weight=1.0):
    """V1 = |e_h|^2 / 2 + Phi (Eq. 17), with the Phi whose gradient is the printed field.

    The kinematic loops here take the print's J_s^T. With the centre rows of J_s^+
    (CentreFeedback.PSEUDO_INVERSE) the pull is the gradient of (n |e_c|^2 + e_sigma^2) / 2 + Phi
    instead: `centre_weight` n."""
    e_h = swarm_task_state(p) - X_h
    return 0.5 * (centre_weight * e_h[:2] @ e_h[:2] + e_h[2] ** 2) + combined_potential(p, *obstacles, params)


def kinematic_rhs(X_h, obstacles, params, n):
    def rhs(_, y):
        p = y.reshape(n, 2)
        e_h = swarm_task_state(p) - X_h
        phi = combined_auxiliary_field(p, *obstacles, params).phi
        return virtual_control(p, e_h, phi, params.k4)[:, :2].ravel()

    return rhs


def hexagon(radius, seed, jitter):
    rng = np.random.default_rng(seed)
    ang = np.arange(6) * np.pi / 3
    return np.column_stack((radius * np.cos(ang), radius * np.sin(ang))) + rng.normal(0, jitter, (6, 2))


def test_kinematic_loop_without_contacts_matches_the_closed_form():
    """eta_dot = eta_dot^a (Eq. 19) with no pair inside R_r: the shape is kept, the centre
    decays with rate k4/n and sigma follows the logistic law
    sigma' = (4 k4/n^2) sigma (sigma* - sigma), sigma* = sigma_d + k3 n^3/2; V1 decreases
    as V1' = -k4 |J_s^T e_h - phi|^2 (exact for a fixed target)."""
    params = ControllerParams()
    n, k4, k3 = 6, params.k4, params.k3
    X_h = np.array([8.0, -5.0, 80.0])
    p0 = hexagon(35.0, 0, 2.0)
    rhs = kinematic_rhs(X_h, NO_OBSTACLES, params, n)
    t = np.linspace(0.0, 200.0, 2001)
    sol = solve_ivp(rhs, (0.0, t[-1]), p0.ravel(), t_eval=t, rtol=1e-11, atol=1e-10, dense_output=True)
    traj = sol.y.T.reshape(-1, n, 2)

    sigma_star = X_h[2] + k3 * n**3 / 2
    assert sigma_star - X_h[2] == pytest.approx(10.8)
    X_s0 = swarm_task_state(p0)
    sigma = sigma_star / (1 + (sigma_star / X_s0[2] - 1) * np.exp(-4 * k4 * sigma_star * t / n**2))
    centre = X_h[:2] + (X_s0[:2] - X_h[:2]) * np.exp(-k4 * t / n)[:, None]
    X_s = np.array([swarm_task_state(p) for p in traj])
    np.testing.assert_allclose(X_s[:, 2], sigma, rtol=1e-8)
    np.testing.assert_allclose(X_s[:, :2], centre, rtol=0, atol=1e-7)

    p_star = X_h[:2] + np.sqrt(sigma_star / X_s0[2]) * (p0 - X_s0[:2])
    np.testing.assert_allclose(traj[-1], p_star, rtol=0, atol=1e-5)
    d_star = np.hypot(*(p_star[:, None] - p_star[None]).transpose(2, 0, 1))[np.triu_indices(n, 1)]
    assert d_star.min() > params.usv_avoid_radius_m, "repulsion must stay off for the closed form"

    V = np.array([lyapunov_v1(p, X_h, NO_OBSTACLES, params) for p in traj])
    assert np.diff(V).max() <= 1e-7
    for tk in (0.5, 3.0, 30.0):
        h = 1e-4
        dV = (lyapunov_v1(sol.sol(tk + h).reshape(n, 2), X_h, NO_OBSTACLES, params)
              - lyapunov_v1(sol.sol(tk - h).reshape(n, 2), X_h, NO_OBSTACLES, params)) / (2 * h)  # fmt: skip
        p = sol.sol(tk).reshape(n, 2)
        g = apply_task_jacobian_transpose(p, swarm_task_state(p) - X_h)[:, :2] - combined_auxiliary_field(
            p, *NO_OBSTACLES, params
        ).phi
        assert dV == pytest.approx(-k4 * np.sum(g * g), rel=1e-6)


@pytest.mark.parametrize("inside", ["vanish", "clamp"])
def test_kinematic_loop_with_obstacle_and_contacts_decreases_v1(inside):
    """With an obstacle and pairs inside R_r the printed law still gives V1' <= 0 exactly."""
    params = ControllerParams(inside_safe_radius=inside)
    n = 6
    X_h = np.array([0.0, 0.0, 80.0])
    obstacles = (np.array([[0.0, 30.0]]), np.array([25.0]), np.array([50.0]))
    p0 = hexagon(14.0, 1, 1.0) + np.array([0.0, -40.0])
    rhs = kinematic_rhs(X_h, obstacles, params, n)
    t = np.linspace(0.0, 60.0, 1201)
    sol = solve_ivp(rhs, (0.0, t[-1]), p0.ravel(), t_eval=t, method="LSODA", rtol=1e-10, atol=1e-9)
    assert sol.success
    traj = sol.y.T.reshape(-1, n, 2)
    aux0 = combined_auxiliary_field(p0, *obstacles, params)
    assert aux0.min_usv_distance_m < params.usv_avoid_radius_m
    touched = [combined_auxiliary_field(p, *obstacles, params).min_obstacle_distance_m for p in traj]
    assert min(touched) < 50.0, "the obstacle field must come into play"
    V = np.array([lyapunov_v1(p, X_h, obstacles, params) for p in traj])
    assert np.diff(V).max() <= 1e-6 * np.abs(V).max()
    assert V[-1] < V[0] - 100.0


def run_nominal_loop(eta0, X_h, duration_s, params, dt=0.01):
    """Controller at a zero-order hold of dt, hull integrated by RK4 over each step."""
    n = eta0.shape[0]
    hull = HullModel.uniform(n, **PAPER_HULL)
    x = np.zeros((n, 6))
    x[:, :3] = eta0
    state = initial_filter_state(eta0)
    command = TaskCommand(X_h=X_h)
    V, e_h, min_sep = [], [], []
    centre_weight = n if params.centre_feedback == "pseudo_inverse" else 1.0
    for _ in range(int(round(duration_s / dt))):
        out, state = control_step(x[:, :3], x[:, 3:], command, *NO_OBSTACLES, hull, params, state, dt)
        V.append(lyapunov_v1(x[:, :2], X_h, NO_OBSTACLES, params, centre_weight))
        e_h.append(out.e_h)
        min_sep.append(out.min_usv_distance_m)
        tau = np.column_stack((out.tau_u, np.zeros(n), out.tau_r))
        k1 = hull_dynamics(x, tau, hull)
        k2 = hull_dynamics(x + dt / 2 * k1, tau, hull)
        k3 = hull_dynamics(x + dt / 2 * k2, tau, hull)
        k4 = hull_dynamics(x + dt * k3, tau, hull)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.array(V), np.array(e_h), np.array(min_sep), x


def pentagon_and_centre(radius, seed, jitter):
    """Start whose homothetic shrink to sigma* keeps every pair beyond R_r (min 25.6 m)."""
    ang = np.arange(5) * 2 * np.pi / 5
    p = np.vstack(([0.0, 0.0], np.column_stack((radius * np.cos(ang), radius * np.sin(ang)))))
    return p + np.random.default_rng(seed).normal(0, jitter, (6, 2))


@pytest.mark.parametrize("centre", ["transpose", "pseudo_inverse"])
@pytest.mark.parametrize("switching", list(YawSwitching))
def test_full_loop_settles_with_the_dispersion_offset(switching, centre):
    """Full loop on the nominal hull, fixed target, no obstacles, 6 USVs from rest.

    V1 is the Lyapunov function of the kinematic loop only: with the hulls it obeys
    V1' = -(1/k4) eta_dot^a . eta_dot, which is positive while a hull still turns
    towards its virtual velocity or drifts sideways (in this run V1 still rises at
    14-15 s). So V1 is checked to be non-increasing from 30 s, once the yaw transient is
    over, and to have dropped overall; e_h must settle at (0, 0, k3 n^3/2), which holds
    when no pair rests within R_r.
    """
    params = ControllerParams(yaw_switching=switching, centre_feedback=centre)
    rng = np.random.default_rng(4)
    eta0 = np.column_stack((pentagon_and_centre(32.0, 4, 2.0), rng.uniform(-np.pi, np.pi, 6)))
    X_h = np.array([5.0, -4.0, 80.0])
    V, e_h, min_sep, x = run_nominal_loop(eta0, X_h, 80.0, params)

    if centre == "transpose":
        assert np.diff(V[3000:]).max() <= 1e-9 * np.abs(V).max()
    else:
        # J_s^+'s centre loop (rate k4 = 0.5/s) is faster than the hulls' surge (du/m11 = 0.18/s):
        # it overshoots (1.1 m after 5.9 m at 10 s) and V1 rises a little while the hulls lag, so
        # the check is that the swing dies out.
        swing = np.hypot(*e_h[:, :2].T)
        assert swing[4000:].max() < 0.05 * swing[500:2000].max()
    assert V[-1] < V[0] - 1000.0
    assert min_sep.min() > params.usv_safe_radius_m
    assert min_sep[-1] == np.inf, "no pair within R_r at rest, so the closed-form offset applies"
    # The kinematic centre decays with time constant n/k4 = 12 s from 7.6 m (J_s^T's rows; 2 s with
    # J_s^+'s): 10 mm at 80 s.
    np.testing.assert_allclose(e_h[-1, :2], 0.0, rtol=0, atol=0.02)
    np.testing.assert_allclose(e_h[-1, 2], params.k3 * 6**3 / 2, rtol=0, atol=1e-3)
    # At rest: u and v. With J_s^+'s rows the hulls spin in place (|r| up to 2.1 rad/s), the near-rest
    # spin of docs/paper-reproduction.md's known limits (tau' tiny, theta set by the damping terms).
    np.testing.assert_allclose(x[:, 3:] if centre == "transpose" else x[:, 3:5], 0.0, atol=0.05)
