"""The compiled control law: Eqs. 3-31 and the safety layer in one call, and its arguments.

:func:`control_law` calls the layers' compiled equations in the order of the paper; the
`*_arguments` helpers turn a :class:`~controller.params.HullModel` and
:class:`~controller.params.ControllerParams` into the arrays and flags it takes. For a fleet
without limits of its own under GainRule.GIVEN those follow from (params, n, dt) alone and are
computed once. :func:`controller.swarm.control_step` is the checked entry point.
"""

from __future__ import annotations

import functools

import numpy as np

from ._jit import jit
from .allocation import (
    allocated_body_force,
    filter_transition,
    force_angle,
    heading_filter_acceleration,
    heading_filter_advance,
    preliminary_input,
    sliding_surface,
    switching_term,
    task_speed_limit_correction,
    velocity_error,
    virtual_control,
    wrap_angle,
    yaw_moment,
)
from .evasion import MOVING_MPS
from .gains import yaw_gains
from .params import (CentreFeedback, ControllerParams, GainRule, HullModel, SafetyFilter, SigmaNormalisation,
                     VirtualControl, YawSwitching)
from .potentials import auxiliary_field, obstacle_circulation_field
from .safety import safety_layer
from .teleop import _MEAN_SQUARE_VALUE, _PRINTED_VALUE, apply_task_jacobian_pinv, swarm_task_state, task_error

__all__ = ["arguments", "control_law"]


@jit
def _add_circulation(eta_dot_a, p, obstacles, obstacle_velocities, r_o, R_o, clamp_margin_m, X_h, k1k4, circulation):
    # k1 times C1 joins phi in Eq. 19: -k4 (J_s^T e_h - phi - k1 phi_c).
    static = np.hypot(obstacle_velocities[:, 0], obstacle_velocities[:, 1]) < MOVING_MPS
    field = obstacle_circulation_field(p, obstacles, r_o, R_o, clamp_margin_m, X_h[:2], static, circulation)
    for k in range(p.shape[0]):
        eta_dot_a[k, 0] += k1k4 * field[k, 0]
        eta_dot_a[k, 1] += k1k4 * field[k, 1]


@jit
def control_law(eta, nu, X_h, X_h_dot, obstacles, obstacle_velocities, r_o, R_o, escaping, escape_tau, escape_theta,
                evaded, psi_a, psi_a_dot,
                m11, m22, m33, du, dv, dr, tau_u_max, tau_r_max, lam, k6, layer_width, zeta, omega, transition,
                k1, k2, k3, k4, k5, usv_safe_m, usv_avoid_m, clamp_margin_m, mean_square, speed_limit,
                speed_limit_mps, feedforward, boundary_layer, safety, safety_alpha, safety_margin_m, circulation,
                centre_pinv):
    """Eqs. 3-31 and the safety layer for one step, from control_step's arguments, the hull's arrays, the
    yaw gains (arrays of shape (n,) or (1,)), the filter's `filter_transition`, and ControllerParams' values
    with its options as flags. Rows where `escaping` take `escape_tau` and `escape_theta` for tau' and
    Eq. 25's angle (ship evasion, S16); `evaded` is the obstacle each USV evades, -1 for none.

    Returns rows (tau_u, tau_r, psi_err, theta, S, next psi^a, next psi^a') of shape (7, n); rows
    (saturated_u, saturated_r, safety active, braking, unavoidable USV, unavoidable obstacle) of shape
    (6, n); rows (e_h, X_s) of shape (2, 3); then min_usv_distance_m, min_obstacle_distance_m,
    usv_pairs_inside_safe, obstacle_pairs_inside_safe and min_safety_barrier_m.
    """
    # A flag rather than the option's string: a string argument costs more to pass in than the step's sums.
    normalisation = _MEAN_SQUARE_VALUE if mean_square else _PRINTED_VALUE
    p, psi, r = eta[:, :2], eta[:, 2], nu[:, 2]
    X_s = swarm_task_state(p, normalisation)
    e_h = task_error(X_s, X_h)
    phi, phi_dispersion, min_usv, min_obstacle, inside_usv, inside_obstacle = auxiliary_field(
        p, obstacles, r_o, R_o, k1, k2, k3, usv_safe_m, usv_avoid_m, clamp_margin_m)

    eta_dot_a = virtual_control(p, e_h, phi, k4, normalisation, centre_pinv)
    if circulation > 0.0 and obstacles.shape[0]:
        _add_circulation(eta_dot_a, p, obstacles, obstacle_velocities, r_o, R_o, clamp_margin_m, X_h, k1 * k4,
                         circulation)
    if speed_limit:
        eta_dot_a[:, :2] += task_speed_limit_correction(p, e_h, phi_dispersion, k4, speed_limit_mps, normalisation,
                                                             centre_pinv)
    if feedforward:
        eta_dot_a += apply_task_jacobian_pinv(p, X_h_dot, normalisation)
    xi = velocity_error(psi, nu, eta_dot_a)
    tau_prime = preliminary_input(psi, nu, xi, m11, m22, du, dv, k5)

    theta = force_angle(tau_prime)
    for k in range(eta.shape[0]):
        if escaping[k]:
            tau_prime[k] = escape_tau[k]
            theta[k] = escape_theta[k]
    psi_ref = psi + theta
    psi_a_ddot = heading_filter_acceleration(psi_a, psi_a_dot, psi_ref, zeta, omega)
    S = sliding_surface(psi, r, psi_a, psi_a_dot, lam)
    switching = switching_term(S, boundary_layer, layer_width)
    tau_r = yaw_moment(nu, psi_a_dot, psi_a_ddot, switching, m11, m22, m33, dr, lam, k6)
    tau, saturated_u, saturated_r = allocated_body_force(tau_prime, tau_r, tau_u_max, tau_r_max)
    tau_u = tau[:, 0].copy()
    active = np.zeros(eta.shape[0], dtype=np.bool_)
    braking, unavoidable_usv, unavoidable_obstacle, min_barrier = active, active, active, np.inf
    if safety:
        # Between the task layer and the hull: every USV's surge force is capped, evading or not.
        tau_u, active, braking, unavoidable_usv, unavoidable_obstacle, min_barrier = safety_layer(
            eta, nu, tau_u, obstacles, obstacle_velocities, r_o, m11, m22, du, dv, tau_u_max, usv_safe_m,
            safety_margin_m, safety_alpha, evaded)
        saturated_u = np.where(active, np.abs(tau_u) >= tau_u_max, saturated_u)

    next_psi_a, next_psi_a_dot = heading_filter_advance(psi_a, psi_a_dot, psi_ref, transition)
    # Three arrays rather than fifteen: handing each array back to Python costs about half a microsecond.
    per_usv = np.empty((7, eta.shape[0]))
    per_usv[0], per_usv[1], per_usv[2], per_usv[3] = tau_u, tau[:, 2], wrap_angle(psi - psi_a), theta
    per_usv[4], per_usv[5], per_usv[6] = S, next_psi_a, next_psi_a_dot
    flags = np.empty((6, eta.shape[0]), dtype=np.bool_)
    flags[0], flags[1], flags[2] = saturated_u, saturated_r, active
    flags[3], flags[4], flags[5] = braking, unavoidable_usv, unavoidable_obstacle
    task = np.empty((2, 3))
    task[0], task[1] = e_h, X_s
    return per_usv, flags, task, min_usv, min_obstacle, inside_usv, inside_obstacle, min_barrier


def _law_parameters(params: ControllerParams) -> tuple:
    """control_law's arguments from k1 on: ControllerParams' values, its options as flags."""
    limit = params.task_speed_limit_mps
    return (params.k1, params.k2, params.k3, params.k4, params.k5_value, params.usv_safe_radius_m,
            params.usv_avoid_radius_m, params.barrier_clamp_margin_m,
            params.sigma_normalisation is SigmaNormalisation.MEAN_SQUARE,
            limit is not None, 0.0 if limit is None else limit, params.virtual_control is VirtualControl.FEEDFORWARD,
            params.yaw_switching is YawSwitching.BOUNDARY_LAYER, params.safety_filter is SafetyFilter.BRAKING_BARRIER,
            params.safety_alpha, params.safety_margin_m, params.obstacle_circulation,
            params.centre_feedback is CentreFeedback.PSEUDO_INVERSE)


def _hull_arguments(hull: HullModel, params: ControllerParams, dt: float) -> tuple:
    """control_law's arguments from tau_u_max on: limits and yaw gains per USV, the filter's transition
    (shape (4, n), or (4, 1) for one zeta and omega), the parameters."""
    g = yaw_gains(hull, params, dt)
    gains = [np.atleast_1d(np.asarray(v, dtype=float)) for v in (g.lam, g.k6, g.boundary_layer_width, g.zeta, g.omega)]
    return (hull.surge_limit(params), hull.yaw_limit(params), *gains, filter_transition(g.zeta, g.omega, dt),
            *_law_parameters(params))


@functools.lru_cache(maxsize=16)
def _fleet_arguments(params: ControllerParams, n: int, dt: float) -> tuple:
    """`_hull_arguments` of n USVs without limits of their own under GainRule.GIVEN: params and dt alone
    give them, so they are computed once (hashing ControllerParams once a step, not thrice)."""
    hull = HullModel.uniform(n, m11=1.0, m22=1.0, m33=1.0, du=1.0, dv=1.0, dr=1.0)
    arguments = _hull_arguments(hull, params, dt)
    for a in arguments:
        if isinstance(a, np.ndarray):
            a.flags.writeable = False
    return arguments


def arguments(hull: HullModel, params: ControllerParams, dt: float) -> tuple:
    """control_law's arguments from tau_u_max on, for `hull` under `params` at step dt [s]."""
    if params.gains is GainRule.GIVEN and hull.tau_u_max_n is None and hull.tau_r_max_nm is None:
        return _fleet_arguments(params, hull.n, dt)
    return _hull_arguments(hull, params, dt)
