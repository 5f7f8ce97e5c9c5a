"""The compiled control law: Eqs. 3-31 and the safety layer in one call, and its arguments.

:func:`control_law` calls the layers' compiled equations in the order of the paper;
:func:`arguments` packs a :class:`~controller.params.HullModel` and
:class:`~controller.params.ControllerParams` into the two arrays it takes besides the step's
inputs. :func:`controller.swarm.control_step` is the checked entry point, and
:class:`controller.swarm.ControlStep` the same with the arguments packed once for a run.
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

__all__ = ["FLEET_ROWS", "SETTINGS", "arguments", "control_law"]


@jit
def _add_circulation(eta_dot_a, p, obstacles, obstacle_velocities, r_o, R_o, clamp_margin_m, X_h, k1k4, circulation):
    # k1 times C1 joins phi in Eq. 19: -k4 (J_s^T e_h - phi - k1 phi_c).
    static = np.hypot(obstacle_velocities[:, 0], obstacle_velocities[:, 1]) < MOVING_MPS
    field = obstacle_circulation_field(p, obstacles, r_o, R_o, clamp_margin_m, X_h[:2], static, circulation)
    for k in range(p.shape[0]):
        eta_dot_a[k, 0] += k1k4 * field[k, 0]
        eta_dot_a[k, 1] += k1k4 * field[k, 1]


#: Rows of control_law's `fleet` array, each of shape (n,): the hull's inertia and damping, its limits,
#: the yaw gains and the heading filter's transition (`filter_transition`).
FLEET_ROWS = ("m11", "m22", "m33", "du", "dv", "dr", "tau_u_max", "tau_r_max", "lam", "k6", "layer_width", "zeta",
              "omega", "a00", "a01", "a10", "a11")
#: Entries of control_law's `settings` array: ControllerParams' values, its options as 1.0 (on) or 0.0.
SETTINGS = ("k1", "k2", "k3", "k4", "k5", "usv_safe_m", "usv_avoid_m", "clamp_margin_m", "mean_square", "speed_limit",
            "speed_limit_mps", "feedforward", "boundary_layer", "safety", "safety_alpha", "safety_margin_m",
            "circulation", "centre_pinv")


@jit
def control_law(eta, nu, X_h, X_h_dot, obstacles, obstacle_velocities, r_o, R_o, escaping, escape_tau, escape_theta,
                evaded, psi_a, psi_a_dot, fleet, settings):
    """Eqs. 3-31 and the safety layer for one step, from control_step's arguments and those of `arguments`:
    `fleet` (rows FLEET_ROWS, shape (17, n)) and `settings` (SETTINGS). Rows where `escaping` take
    `escape_tau` and `escape_theta` for tau' and Eq. 25's angle (ship evasion, S16); `evaded` is the
    obstacle each USV evades, -1 for none.

    Returns rows (tau_u, tau_r, psi_err, theta, S, next psi^a, next psi^a') of shape (7, n); rows
    (saturated_u, saturated_r, safety active, braking, unavoidable USV, unavoidable obstacle) of shape
    (6, n); rows (e_h, X_s) of shape (2, 3); then min_usv_distance_m, min_obstacle_distance_m,
    usv_pairs_inside_safe, obstacle_pairs_inside_safe and min_safety_barrier_m.
    """
    # Two packed arrays rather than thirty-five arguments: numba checks and unboxes each argument of a call
    # from Python, about 0.1 us apiece.
    m11, m22, m33, du, dv, dr = fleet[0], fleet[1], fleet[2], fleet[3], fleet[4], fleet[5]
    tau_u_max, tau_r_max, lam, k6, layer_width = fleet[6], fleet[7], fleet[8], fleet[9], fleet[10]
    zeta, omega, transition = fleet[11], fleet[12], fleet[13:17]
    k1, k2, k3, k4, k5 = settings[0], settings[1], settings[2], settings[3], settings[4]
    usv_safe_m, usv_avoid_m, clamp_margin_m = settings[5], settings[6], settings[7]
    mean_square, speed_limit, speed_limit_mps = settings[8] > 0.0, settings[9] > 0.0, settings[10]
    feedforward, boundary_layer, safety = settings[11] > 0.0, settings[12] > 0.0, settings[13] > 0.0
    safety_alpha, safety_margin_m, circulation = settings[14], settings[15], settings[16]
    centre_pinv = settings[17] > 0.0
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


def _settings(params: ControllerParams) -> np.ndarray:
    """control_law's `settings` (SETTINGS): ControllerParams' values, its options as 1.0 or 0.0; read-only."""
    limit = params.task_speed_limit_mps
    values = (params.k1, params.k2, params.k3, params.k4, params.k5_value, params.usv_safe_radius_m,
              params.usv_avoid_radius_m, params.barrier_clamp_margin_m,
              params.sigma_normalisation is SigmaNormalisation.MEAN_SQUARE,
              limit is not None, 0.0 if limit is None else limit, params.virtual_control is VirtualControl.FEEDFORWARD,
              params.yaw_switching is YawSwitching.BOUNDARY_LAYER, params.safety_filter is SafetyFilter.BRAKING_BARRIER,
              params.safety_alpha, params.safety_margin_m, params.obstacle_circulation,
              params.centre_feedback is CentreFeedback.PSEUDO_INVERSE)
    settings = np.array(values, dtype=float)
    settings.flags.writeable = False
    return settings


def _gain_rows(hull: HullModel, params: ControllerParams, dt: float) -> np.ndarray:
    """FLEET_ROWS from tau_u_max on, shape (11, n): the limits, the yaw gains and the filter's transition."""
    g = yaw_gains(hull, params, dt)
    rows = [hull.surge_limit(params), hull.yaw_limit(params), g.lam, g.k6, g.boundary_layer_width, g.zeta, g.omega,
            *filter_transition(g.zeta, g.omega, dt)]
    return np.array(np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=float)) for v in rows)))


@functools.lru_cache(maxsize=16)
def _fleet_rows(params: ControllerParams, n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """`_gain_rows` and `_settings` of n USVs without limits of their own under GainRule.GIVEN: params and dt
    alone give them, so they are computed once per (params, n, dt)."""
    hull = HullModel.uniform(n, m11=1.0, m22=1.0, m33=1.0, du=1.0, dv=1.0, dr=1.0)
    return _gain_rows(hull, params, dt), _settings(params)


def arguments(hull: HullModel, params: ControllerParams, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """control_law's `fleet` and `settings` for `hull` under `params` at step dt [s], read-only."""
    if params.gains is GainRule.GIVEN and hull.tau_u_max_n is None and hull.tau_r_max_nm is None:
        gains, settings = _fleet_rows(params, hull.n, dt)
    else:
        gains, settings = _gain_rows(hull, params, dt), _settings(params)
    fleet = np.empty((len(FLEET_ROWS), hull.n))
    fleet[:6] = hull.m11, hull.m22, hull.m33, hull.du, hull.dv, hull.dr
    fleet[6:] = gains
    # Read-only always (`_settings` too): numba compiles one specialisation per writeability, and these are
    # never written.
    fleet.flags.writeable = False
    return fleet, settings
