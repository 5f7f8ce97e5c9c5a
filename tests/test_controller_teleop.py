"""Tele-operated task layer (Eqs. 3-8) against independent computations."""

import numpy as np
import pytest

from controller import (
    SwarmCollapsedError,
    apply_task_jacobian_pinv,
    apply_task_jacobian_transpose,
    swarm_task_state,
    task_error,
    task_jacobian,
    task_jacobian_pinv,
    task_pull,
)


@pytest.fixture(params=[2, 6, 17])
def positions(request):
    rng = np.random.default_rng(request.param)
    return rng.uniform(-60.0, 60.0, (request.param, 2))


def test_task_state_by_hand():
    # Square of side 2 centred on (1, 3): each corner is sqrt(2) from the centre.
    p = np.array([[0.0, 2.0], [2.0, 2.0], [2.0, 4.0], [0.0, 4.0]])
    np.testing.assert_allclose(swarm_task_state(p), [1.0, 3.0, 4 * 2.0 / 4**2], rtol=1e-15)


def test_task_error_is_state_minus_command():
    np.testing.assert_array_equal(task_error(np.array([1.0, 2.0, 90.0]), np.array([4.0, -1.0, 80.0])),
                                  [-3.0, 3.0, 10.0])


def test_jacobian_matches_central_differences(positions):
    n = positions.shape[0]
    eta = np.column_stack((positions, np.linspace(-3, 3, n))).ravel()
    h = 1e-4
    numeric = np.empty((3, 3 * n))
    for k in range(3 * n):
        step = np.zeros(3 * n)
        step[k] = h
        plus = swarm_task_state((eta + step).reshape(n, 3)[:, :2])
        minus = swarm_task_state((eta - step).reshape(n, 3)[:, :2])
        numeric[:, k] = (plus - minus) / (2 * h)
    # sigma is quadratic, so central differences are exact up to rounding.
    np.testing.assert_allclose(task_jacobian(positions), numeric, rtol=0, atol=1e-9)


def test_jacobian_times_pinv_is_identity(positions):
    np.testing.assert_allclose(
        task_jacobian(positions) @ task_jacobian_pinv(positions), np.eye(3), rtol=0, atol=1e-12
    )


def test_pinv_closed_form_equals_numpy_pinv(positions):
    J_pinv = task_jacobian_pinv(positions)
    np.testing.assert_allclose(J_pinv, np.linalg.pinv(task_jacobian(positions)), rtol=1e-10, atol=1e-14)


def test_apply_helpers_equal_matrix_forms(positions):
    n = positions.shape[0]
    w = np.array([0.7, -1.3, 2.9])
    np.testing.assert_allclose(
        apply_task_jacobian_transpose(positions, w).ravel(),
        task_jacobian(positions).T @ w,
        rtol=1e-13,
        atol=1e-15,
    )
    np.testing.assert_allclose(
        apply_task_jacobian_pinv(positions, w).ravel(),
        task_jacobian_pinv(positions) @ w,
        rtol=1e-13,
        atol=1e-15,
    )
    assert apply_task_jacobian_pinv(positions, w).shape == (n, 3)


def test_pinv_feedforward_moves_centre_and_spread_as_commanded(positions):
    # J_s J_s^+ w = w: the feed-forward velocity produces exactly the commanded X_s rate.
    w = np.array([3.0, -4.0, 1.5])
    eta_dot = apply_task_jacobian_pinv(positions, w)
    np.testing.assert_allclose(task_jacobian(positions) @ eta_dot.ravel(), w, rtol=1e-12)


def test_collapsed_swarm_has_no_pinv():
    p = np.full((4, 2), 7.0)
    with pytest.raises(SwarmCollapsedError, match="sigma = 0"):
        task_jacobian_pinv(p)
    with pytest.raises(SwarmCollapsedError, match="sigma = 0"):
        apply_task_jacobian_pinv(p, np.array([1.0, 0.0, 0.0]))


@pytest.mark.parametrize("normalisation", ["printed", "mean_square"])
def test_task_pull_takes_the_centre_rows_of_the_pinv_and_the_spread_row_of_the_transpose(positions, normalisation):
    e_h = np.array([12.0, -7.0, 35.0])
    J = task_jacobian(positions, normalisation=normalisation)
    J_pinv = task_jacobian_pinv(positions, normalisation=normalisation)
    expected = J_pinv[:, :2] @ e_h[:2] + J.T[:, 2] * e_h[2]
    np.testing.assert_allclose(task_pull(positions, e_h, True, normalisation).ravel(), expected, rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_array_equal(task_pull(positions, e_h, False, normalisation),
                                  apply_task_jacobian_transpose(positions, e_h, normalisation=normalisation))


def test_pinv_centre_pull_moves_the_centre_at_k4_whatever_n(positions):
    # Tracked exactly, eta_dot = -k4 pull gives the centre rate J_s eta_dot: -k4 e_c with the
    # centre rows of J_s^+, -k4 e_c / n with those of J_s^T (the spread row adds nothing to it).
    k4, n, e_h = 0.5, positions.shape[0], np.array([12.0, -7.0, 35.0])
    centre_rows = task_jacobian(positions)[:2]
    np.testing.assert_allclose(centre_rows @ (-k4 * task_pull(positions, e_h, True)).ravel(), -k4 * e_h[:2],
                               rtol=1e-12)
    np.testing.assert_allclose(centre_rows @ (-k4 * task_pull(positions, e_h, False)).ravel(), -k4 * e_h[:2] / n,
                               rtol=1e-12)
