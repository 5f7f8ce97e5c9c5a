"""One step of the three-layer swarm controller, with its state passed in and out.

Call order: build :class:`~controller.params.HullModel` and
:class:`~controller.params.ControllerParams` once, start the filter with
:func:`initial_filter_state` from the first measured poses, then every communication
step call :func:`control_step` with the measured eta and nu and the filter state it
returned last time. Nothing is cached between calls except the filter's transition
matrix per dt.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .allocation import (
    allocated_body_force,
    earth_velocity,
    force_angle,
    heading_filter_acceleration,
    heading_filter_step,
    preliminary_input,
    sliding_surface,
    switching_term,
    task_speed_limit_correction,
    velocity_error,
    virtual_control,
    wrap_angle,
    yaw_moment,
)
from .evasion import escape_input, ship_evasion
from .gains import yaw_gains
from .params import ControllerParams, HullModel, InsideSafeRadius, SafetyFilter, VirtualControl
from .potentials import combined_auxiliary_field
from .safety import safety_filter
from .teleop import apply_task_jacobian_pinv, swarm_task_state, task_error

__all__ = ["ControlOutput", "FilterState", "TaskCommand", "control_step", "initial_filter_state"]


@dataclasses.dataclass(frozen=True)
class FilterState:
    """State of the Eq. 31 heading filters, one per USV.

    Attributes
    ----------
    psi_a : ndarray, shape (n,)
        Filtered desired heading psi^a, in (-pi, pi] [rad].
    psi_a_dot : ndarray, shape (n,)
        Its rate psi^a' [rad/s].
    """

    psi_a: np.ndarray
    psi_a_dot: np.ndarray


def initial_filter_state(eta: np.ndarray) -> FilterState:
    """Filter at rest on the current headings: psi^a = psi, psi^a' = 0."""
    psi = wrap_angle(np.array(eta, dtype=float)[:, 2])
    return FilterState(psi_a=psi, psi_a_dot=np.zeros_like(psi))


@dataclasses.dataclass(frozen=True)
class TaskCommand:
    """Operator's command X_h = (xbar_d [m], ybar_d [m], sigma_d [m^2]) and its rate (Eq. 3).

    sigma_d is in the normalisation of ``ControllerParams.sigma_normalisation``: R^2 / n
    (printed) or R^2 (mean_square) for an RMS radius R.

    X_h_dot is used by VirtualControl.FEEDFORWARD only; the printed law assumes it is 0.
    """

    X_h: np.ndarray
    X_h_dot: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        for name in ("X_h", "X_h_dot"):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"TaskCommand.{name} must be 3 finite numbers, got {arr.tolist()}")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)


@dataclasses.dataclass(frozen=True)
class ControlOutput:
    """Commands and diagnostics of one control step.

    Attributes
    ----------
    tau_u : ndarray, shape (n,)
        Saturated surge force [N].
    tau_r : ndarray, shape (n,)
        Saturated yaw moment [N m].
    psi_err : ndarray, shape (n,)
        Desired-heading error wrap(psi - psi^a) [rad] (the paper's Figs. 6, 11).
    e_h : ndarray, shape (3,)
        Task error X_s - X_h [m, m, m^2] (Eq. 6).
    X_s : ndarray, shape (3,)
        Swarm task state (xbar, ybar, sigma) [m, m, m^2] (Eq. 4).
    saturated_u, saturated_r : ndarray of bool, shape (n,)
        Where the surge force or yaw moment hit its limit.
    theta : ndarray, shape (n,)
        Body angle of the desired force (Eq. 25) [rad].
    sliding_surface : ndarray, shape (n,)
        S of Eq. 26 [rad/s].
    min_usv_distance_m, min_obstacle_distance_m : float
        Closest pair seen within the avoidance radius, inf if none [m].
    usv_pairs_inside_safe, obstacle_pairs_inside_safe : int
        Pairs at or inside their safe radius (violations).
    safety_active, safety_braking : ndarray of bool, shape (n,)
        Where the safety layer changed tau_u / commands full reverse thrust (all False when off).
    safety_unavoidable_usv, safety_unavoidable_obstacle : ndarray of bool, shape (n,)
        USVs whose barrier with another USV / an obstacle fails even at full braking (S6).
    min_safety_barrier_m : float
        Smallest barrier h (S4) of the step, inf without pairs or with the layer off [m].
    safety_evading, safety_evasion_late : ndarray of bool, shape (n,)
        USVs the layer steers out of a moving ship's way (S9-S16), and those of them whose
        escape passes within r_o + margin of the ship's centre (S15) (all False when off).
    """

    tau_u: np.ndarray
    tau_r: np.ndarray
    psi_err: np.ndarray
    e_h: np.ndarray
    X_s: np.ndarray
    saturated_u: np.ndarray
    saturated_r: np.ndarray
    theta: np.ndarray
    sliding_surface: np.ndarray
    min_usv_distance_m: float
    min_obstacle_distance_m: float
    usv_pairs_inside_safe: int
    obstacle_pairs_inside_safe: int
    safety_active: np.ndarray | None = None
    safety_braking: np.ndarray | None = None
    safety_unavoidable_usv: np.ndarray | None = None
    safety_unavoidable_obstacle: np.ndarray | None = None
    min_safety_barrier_m: float = math.inf
    safety_evading: np.ndarray | None = None
    safety_evasion_late: np.ndarray | None = None


def _check_inputs(eta, nu, command, obstacle_positions, r_o, R_o, hull, params, filter_state, dt,
                  obstacle_velocities):
    # Ten positional parameters: a swapped argument must fail here, not deep in the law.
    for name, value, kind in (
        ("command", command, TaskCommand),
        ("hull", hull, HullModel),
        ("params", params, ControllerParams),
        ("filter_state", filter_state, FilterState),
    ):
        if not isinstance(value, kind):
            raise TypeError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
    n = eta.shape[0] if eta.ndim == 2 else -1
    if eta.shape != (n, 3) or n < 2:
        raise ValueError(f"eta must have shape (n, 3) with n >= 2, got {eta.shape}")
    if nu.shape != (n, 3):
        raise ValueError(f"nu must have shape ({n}, 3) like eta, got {nu.shape}")
    if hull.n != n:
        raise ValueError(f"hull describes {hull.n} USVs, eta has {n}")
    if filter_state.psi_a.shape != (n,) or filter_state.psi_a_dot.shape != (n,):
        raise ValueError(
            f"filter_state must hold ({n},) arrays, got {filter_state.psi_a.shape} and "
            f"{filter_state.psi_a_dot.shape}"
        )
    m = obstacle_positions.shape[0] if obstacle_positions.ndim == 2 else -1
    if obstacle_positions.shape != (m, 2) or r_o.shape != (m,) or R_o.shape != (m,):
        raise ValueError(
            "obstacle_positions must have shape (m, 2) and both radii shape (m,), got "
            f"{obstacle_positions.shape}, {r_o.shape}, {R_o.shape}"
        )
    # CLAMP freezes the barrier at r + margin, which must lie inside the barrier's support.
    margin = params.clamp_margin_m if params.inside_safe_radius is InsideSafeRadius.CLAMP else 0.0
    if m and not np.all((r_o > 0.0) & (r_o + margin < R_o)):
        raise ValueError(
            f"each obstacle needs 0 < safe radius < avoid radius - {margin} m, "
            f"got safe {r_o.tolist()}, avoid {R_o.tolist()}"
        )
    if obstacle_velocities.shape != (m, 2) or not np.all(np.isfinite(obstacle_velocities)):
        raise ValueError(f"obstacle_velocities must be finite with shape ({m}, 2), got {obstacle_velocities.shape}")
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")


def control_step(
    eta: np.ndarray,
    nu: np.ndarray,
    command: TaskCommand,
    obstacle_positions: np.ndarray,
    obstacle_safe_radius_m: np.ndarray,
    obstacle_avoid_radius_m: np.ndarray,
    hull: HullModel,
    params: ControllerParams,
    filter_state: FilterState,
    dt: float,
    *,
    obstacle_velocities: np.ndarray | None = None,
) -> tuple[ControlOutput, FilterState]:
    """Swarm control law of Eqs. 3-31 for one step; returns the output and the next filter state.

    The output is computed from the measured state and the current filter state; the
    filter is then advanced by dt with the raw desired heading psi + theta held.

    Parameters
    ----------
    eta : ndarray, shape (n, 3)
        Poses (x [m], y [m], psi [rad]), NED, n >= 2.
    nu : ndarray, shape (n, 3)
        Body velocities (u [m/s], v [m/s], r [rad/s]).
    command : TaskCommand
        X_h and dX_h/dt.
    obstacle_positions : ndarray, shape (m, 2)
        Obstacle positions [m]; m may be 0.
    obstacle_safe_radius_m, obstacle_avoid_radius_m : ndarray, shape (m,)
        r_o and R_o of each obstacle [m].
    hull : HullModel
        Inertia and damping of the n USVs, from the plant's hull parameters, and each
        one's actuator limits where its hull gives them (else those of `params`).
    params : ControllerParams
        Gains, inner-USV radii, limits and options.
    filter_state : FilterState
        Heading filter state at this step.
    dt : float
        Time until the next call [s].
    obstacle_velocities : ndarray, shape (m, 2), optional
        NED velocities of the obstacles [m/s], used by the safety layer to predict moving
        ships; None means every obstacle is at rest.

    Returns
    -------
    ControlOutput
        Forces and diagnostics for this step.
    FilterState
        Filter state for the next call.
    """
    eta = np.asarray(eta, dtype=float)
    nu = np.asarray(nu, dtype=float)
    obstacles = np.asarray(obstacle_positions, dtype=float).reshape(-1, 2)
    r_o = np.asarray(obstacle_safe_radius_m, dtype=float).reshape(-1)
    R_o = np.asarray(obstacle_avoid_radius_m, dtype=float).reshape(-1)
    obs_vel = (np.zeros_like(obstacles) if obstacle_velocities is None
               else np.asarray(obstacle_velocities, dtype=float).reshape(-1, 2))
    _check_inputs(eta, nu, command, obstacles, r_o, R_o, hull, params, filter_state, dt, obs_vel)

    p, psi, r = eta[:, :2], eta[:, 2], nu[:, 2]
    spread = params.sigma_normalisation
    X_s = swarm_task_state(p, normalisation=spread)
    e_h = task_error(X_s, command.X_h)
    aux = combined_auxiliary_field(p, obstacles, r_o, R_o, params)

    eta_dot_a = virtual_control(p, e_h, aux.phi, params.k4, normalisation=spread)
    if params.task_speed_limit_mps is not None:
        eta_dot_a[:, :2] += task_speed_limit_correction(
            p, e_h, aux.phi_dispersion, params.k4, params.task_speed_limit_mps, normalisation=spread
        )
    if params.virtual_control is VirtualControl.FEEDFORWARD:
        eta_dot_a += apply_task_jacobian_pinv(p, command.X_h_dot, normalisation=spread)
    safety_on = params.safety_filter is SafetyFilter.BRAKING_BARRIER
    evasion = None
    if safety_on and obstacles.shape[0]:
        w = earth_velocity(psi, nu)[:, :2]
        evasion = ship_evasion(p, w, obstacles, obs_vel, r_o, hull.surge_limit(params) / hull.m11, params)
    xi = velocity_error(psi, nu, eta_dot_a)
    tau_prime = preliminary_input(psi, nu, xi, hull, params.k5_value)
    theta = force_angle(tau_prime)
    if evasion is not None and evasion.active.any():
        # A ship closing on a USV is escaped by steering: the escape replaces the task's input.
        on = evasion.active
        tau_prime[on], theta[on] = escape_input(psi[on], w[on], evasion.velocity[on], hull.m11[on], hull.du[on],
                                                params.k5_value)
    psi_ref = psi + theta
    psi_a, psi_a_dot = filter_state.psi_a, filter_state.psi_a_dot
    gains = yaw_gains(hull, params, dt)
    psi_a_ddot = heading_filter_acceleration(psi_a, psi_a_dot, psi_ref, gains.zeta, gains.omega)
    S = sliding_surface(psi, r, psi_a, psi_a_dot, gains.lam)
    switching = switching_term(S, params.yaw_switching, gains.boundary_layer_width)
    tau_r = yaw_moment(nu, psi_a_dot, psi_a_ddot, switching, hull, gains.lam, gains.k6)
    tau, saturated_u, saturated_r = allocated_body_force(
        tau_prime, tau_r, hull.surge_limit(params), hull.yaw_limit(params)
    )
    no = np.zeros(eta.shape[0], dtype=bool)
    safety = None
    if safety_on:
        # Between the task layer and the hull: every USV's surge force is capped, evading or not.
        safety = safety_filter(eta, nu, tau[:, 0], obstacles, obs_vel, r_o, hull, params,
                               evaded=None if evasion is None else evasion.ship)
        tau[:, 0] = safety.tau_u
        saturated_u = np.where(safety.active, np.abs(safety.tau_u) >= hull.surge_limit(params), saturated_u)

    next_psi_a, next_psi_a_dot = heading_filter_step(
        psi_a, psi_a_dot, psi_ref, gains.zeta, gains.omega, dt
    )
    output = ControlOutput(
        tau_u=tau[:, 0],
        tau_r=tau[:, 2],
        psi_err=wrap_angle(psi - psi_a),
        e_h=e_h,
        X_s=X_s,
        saturated_u=saturated_u,
        saturated_r=saturated_r,
        theta=theta,
        sliding_surface=S,
        min_usv_distance_m=aux.min_usv_distance_m,
        min_obstacle_distance_m=aux.min_obstacle_distance_m,
        usv_pairs_inside_safe=aux.usv_pairs_inside_safe,
        obstacle_pairs_inside_safe=aux.obstacle_pairs_inside_safe,
        safety_active=no if safety is None else safety.active,
        safety_braking=no if safety is None else safety.braking,
        safety_unavoidable_usv=no if safety is None else safety.unavoidable_usv,
        safety_unavoidable_obstacle=no if safety is None else safety.unavoidable_obstacle,
        min_safety_barrier_m=math.inf if safety is None else safety.min_barrier_m,
        safety_evading=no if evasion is None else evasion.active,
        safety_evasion_late=no if evasion is None else evasion.late,
    )
    return output, FilterState(psi_a=next_psi_a, psi_a_dot=next_psi_a_dot)
