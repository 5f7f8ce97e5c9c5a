"""sigma normalised with 1/n (SigmaNormalisation.MEAN_SQUARE): its Jacobian, its closed loop and the RMS
radius it gives on simulation 1's course for n = 6 to 48 (docs/paper-reproduction.md, "sigma for any n")."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controller import (
    ControllerParams,
    ControllerParamsError,
    SigmaNormalisation,
    apply_task_jacobian_pinv,
    apply_task_jacobian_transpose,
    combined_auxiliary_field,
    sigma_divisor,
    swarm_task_state,
    task_jacobian,
    task_jacobian_pinv,
    virtual_control,
)
from usv_swarm.study.spread import paper_rms_radius_m, settled_rms_radius, sim1_course_with_n

MS = SigmaNormalisation.MEAN_SQUARE
NO_OBSTACLES = (np.empty((0, 2)), np.empty(0), np.empty(0))


@pytest.fixture(params=[2, 6, 17])
def positions(request):
    rng = np.random.default_rng(request.param)
    return rng.uniform(-60.0, 60.0, (request.param, 2))


def test_divisor_is_n_squared_as_printed_or_n():
    assert sigma_divisor(6) == 36 and sigma_divisor(6, "printed") == 36
    assert sigma_divisor(6, MS) == 6 and sigma_divisor(6, "mean_square") == 6


def test_mean_square_sigma_by_hand():
    # Square of side 2 centred on (1, 3): each corner is sqrt(2) from the centre, so the RMS radius is sqrt(2).
    p = np.array([[0.0, 2.0], [2.0, 2.0], [2.0, 4.0], [0.0, 4.0]])
    np.testing.assert_allclose(swarm_task_state(p, normalisation=MS), [1.0, 3.0, 2.0], rtol=1e-15)
    assert swarm_task_state(p)[2] * 4 == pytest.approx(swarm_task_state(p, normalisation=MS)[2], rel=1e-15)


def test_mean_square_jacobian_matches_central_differences(positions):
    n = positions.shape[0]
    eta = np.column_stack((positions, np.linspace(-3, 3, n))).ravel()
    h = 1e-4
    numeric = np.empty((3, 3 * n))
    for k in range(3 * n):
        step = np.zeros(3 * n)
        step[k] = h
        plus = swarm_task_state((eta + step).reshape(n, 3)[:, :2], normalisation=MS)
        minus = swarm_task_state((eta - step).reshape(n, 3)[:, :2], normalisation=MS)
        numeric[:, k] = (plus - minus) / (2 * h)
    # sigma is quadratic, so central differences are exact up to rounding.
    J = task_jacobian(positions, normalisation=MS)
    np.testing.assert_allclose(J, numeric, rtol=0, atol=1e-8)
    # By hand: the sigma row is (2/n) (p_i - pbar), n times the printed row.
    np.testing.assert_allclose(J[2], n * task_jacobian(positions)[2], rtol=1e-14, atol=1e-14)


def test_mean_square_pinv_and_apply_helpers(positions):
    n = positions.shape[0]
    J, J_pinv = task_jacobian(positions, normalisation=MS), task_jacobian_pinv(positions, normalisation=MS)
    np.testing.assert_allclose(J_pinv, np.linalg.pinv(J), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(J @ J_pinv, np.eye(3), rtol=0, atol=1e-12)
    w = np.array([0.7, -1.3, 2.9])
    np.testing.assert_allclose(apply_task_jacobian_transpose(positions, w, normalisation=MS).ravel(), J.T @ w,
                               rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(apply_task_jacobian_pinv(positions, w, normalisation=MS).ravel(), J_pinv @ w,
                               rtol=1e-13, atol=1e-15)
    assert apply_task_jacobian_pinv(positions, w, normalisation=MS).shape == (n, 3)


def test_option_is_validated_by_name():
    assert ControllerParams().sigma_normalisation is SigmaNormalisation.PRINTED
    assert ControllerParams(sigma_normalisation="mean_square").sigma_normalisation is MS
    with pytest.raises(ControllerParamsError,
                       match=r"ControllerParams\.sigma_normalisation must be one of 'printed', 'mean_square', "
                             r"got '1/n'"):
        ControllerParams(sigma_normalisation="1/n")


def test_mean_square_kinematic_loop_settles_k3_n2_over_2_above_sigma_d():
    """eta_dot = eta_dot^a with no pair inside R_r: sigma' = (4 k4/n) sigma (sigma* - sigma),
    sigma* = sigma_d + k3 n^2/2 (the printed form's offset is k3 n^3/2), the shape kept."""
    params = ControllerParams(sigma_normalisation=MS)
    n, k4, k3 = 6, params.k4, params.k3
    X_h = np.array([8.0, -5.0, 30.0**2])
    ang = np.arange(n) * 2 * np.pi / n
    p0 = 34.0 * np.column_stack((np.cos(ang), np.sin(ang))) + np.random.default_rng(0).normal(0, 2.0, (n, 2))

    def rhs(_, y):
        p = y.reshape(n, 2)
        e_h = swarm_task_state(p, normalisation=MS) - X_h
        phi = combined_auxiliary_field(p, *NO_OBSTACLES, params).phi
        return virtual_control(p, e_h, phi, k4, normalisation=MS)[:, :2].ravel()

    t = np.linspace(0.0, 0.1, 201)
    sol = solve_ivp(rhs, (0.0, t[-1]), p0.ravel(), t_eval=t, method="DOP853", rtol=1e-12, atol=1e-10)
    traj = sol.y.T.reshape(-1, n, 2)
    sigma_star = X_h[2] + k3 * n**2 / 2
    s0 = swarm_task_state(p0, normalisation=MS)[2]
    sigma = sigma_star / (1 + (sigma_star / s0 - 1) * np.exp(-4 * k4 * sigma_star * t / n))
    X_s = np.array([swarm_task_state(p, normalisation=MS) for p in traj])
    np.testing.assert_allclose(X_s[:, 2], sigma, rtol=1e-8)
    assert math.sqrt(X_s[-1, 2]) == pytest.approx(math.sqrt(sigma_star), rel=1e-6)
    d = np.hypot(*(traj[-1][:, None] - traj[-1][None]).transpose(2, 0, 1))[np.triu_indices(n, 1)]
    assert d.min() > params.usv_avoid_radius_m, "repulsion must stay off for the closed form"


#: Long enough to settle from the grid start (about 5 s for every n), short of obstacle 1 (t ~ 20 s).
DURATION_S = 16.0
SETTLED_FROM_S = 8.0


def achieved_rms_radius(n, rms_radius_m, normalisation):
    scenario = sim1_course_with_n(n, rms_radius_m, sigma_normalisation=normalisation, duration_s=DURATION_S)
    achieved, metrics = settled_rms_radius(scenario, SETTLED_FROM_S)
    assert metrics["complete"]
    return achieved


@pytest.mark.parametrize("n", [6, 12, 24, 48])
def test_rms_radius_command_holds_within_10_percent_for_any_n(usv3dof_fmu, n):
    commanded = paper_rms_radius_m(n)
    achieved = achieved_rms_radius(n, commanded, "mean_square")
    assert achieved == pytest.approx(commanded, rel=0.10), (n, commanded, achieved)


def test_printed_form_spreads_wider_than_asked_with_12(usv3dof_fmu):
    # The measurement: sigma_d = R^2 / n asks for 31.0 m, the dispersion offset k3 n^3 / 2 adds more.
    commanded = paper_rms_radius_m(12)
    achieved = achieved_rms_radius(12, commanded, "printed")
    assert achieved > 1.3 * commanded
    assert achieved == pytest.approx(math.sqrt(commanded**2 + 0.1 * 12**4 / 2), rel=0.05)
