"""One step of the three-layer swarm controller, with its state passed in and out.

Call order: build :class:`~controller.params.HullModel` and
:class:`~controller.params.ControllerParams` once, start the filter with
:func:`initial_filter_state` from the first measured poses, then every communication
step call :func:`control_step` with the measured eta and nu and the filter state it
returned last time. Nothing is cached between calls but what follows from the parameters
alone (controller.law.arguments).

The law itself is one compiled function, :func:`controller.law.control_law`; :func:`control_step`
checks its inputs, computes ship evasion (numpy, only where an obstacle moves), hands both to
the law and packs what it returns. One call into compiled code per step: the step's cost was
the fixed overhead of some eighty small numpy calls (docs/performance.md).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ._jit import jit
from .allocation import earth_velocity, wrap_angle
from .evasion import escape_input, ship_evasion
from .law import arguments, control_law
from .params import ControllerParams, HullModel, SafetyFilter, SigmaNormalisation
from .teleop import sigma_divisor, swarm_task_state, task_error

__all__ = ["ControlOutput", "ControlStep", "FilterState", "TaskCommand", "control_step", "initial_filter_state",
           "warm_up"]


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
            # math.isfinite over three floats: np.isfinite(arr).all() is most of a command's cost, 3 us.
            if arr.shape != (3,) or not all(map(math.isfinite, arr.tolist())):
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


@jit
def _obstacles_valid(r_o, R_o, margin_m, obstacle_velocities):
    """(every 0 < r_o < R_o - margin, every velocity finite, any velocity not 0)"""
    radii = bool(np.all((r_o > 0.0) & (r_o + margin_m < R_o)))
    return radii, bool(np.all(np.isfinite(obstacle_velocities))), bool(np.any(obstacle_velocities != 0.0))


def _check_fleet(hull, params, dt) -> None:
    for name, value, kind in (("hull", hull, HullModel), ("params", params, ControllerParams)):
        if not isinstance(value, kind):
            raise TypeError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")


class NonFiniteState(ValueError):
    """Some USVs' eta or nu is not finite: a fault of those USVs (`rows`, in the swarm's order), for which
    the law gives no tau; the caller stops the run safely as for any failed plant, never sends a NaN tau."""

    def __init__(self, rows: list[int], eta: np.ndarray, nu: np.ndarray):
        self.rows = rows
        super().__init__(f"the state of the USVs in rows {rows} is not finite (first: eta = {eta[rows[0]].tolist()}, "
                         f"nu = {nu[rows[0]].tolist()}): no tau is computed from it")


def _check_step(eta, nu, command, obstacle_positions, r_o, R_o, n, margin, filter_state, obstacle_velocities) -> bool:
    """Raise for inputs the law cannot take; return whether any obstacle moves."""
    # Positional parameters: a swapped argument must fail here, not deep in the law.
    for name, value, kind in (("command", command, TaskCommand), ("filter_state", filter_state, FilterState)):
        if not isinstance(value, kind):
            raise TypeError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
    if eta.ndim != 2 or eta.shape[1] != 3 or eta.shape[0] < 2:
        raise ValueError(f"eta must have shape (n, 3) with n >= 2, got {eta.shape}")
    if eta.shape[0] != n:
        raise ValueError(f"hull describes {n} USVs, eta has {eta.shape[0]}")
    if nu.shape != (n, 3):
        raise ValueError(f"nu must have shape ({n}, 3) like eta, got {nu.shape}")
    if not (np.isfinite(eta).all() and np.isfinite(nu).all()):
        rows = np.flatnonzero(~(np.isfinite(eta).all(axis=1) & np.isfinite(nu).all(axis=1))).tolist()
        raise NonFiniteState(rows, eta, nu)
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
    if obstacle_velocities.shape != (m, 2):
        raise ValueError(f"obstacle_velocities must be finite with shape ({m}, 2), got {obstacle_velocities.shape}")
    if not m:
        return False
    # CLAMP freezes the barrier at r + margin, which must lie inside the barrier's support.
    radii_ok, velocities_ok, moving = _obstacles_valid(r_o, R_o, margin, obstacle_velocities)
    if not radii_ok:
        raise ValueError(
            f"each obstacle needs 0 < safe radius < avoid radius - {margin} m, "
            f"got safe {r_o.tolist()}, avoid {R_o.tolist()}"
        )
    if not velocities_ok:
        raise ValueError(f"obstacle_velocities must be finite with shape ({m}, 2), got {obstacle_velocities.shape}")
    return moving


def _no_escape(n: int) -> tuple:
    """The law's escape arguments where no obstacle moves (`_escape`'s first four). Writable arrays: read-only
    ones are another type to numba, and the law would compile a second time mid-run when a ship starts to move."""
    return np.zeros(n, dtype=np.bool_), np.zeros((n, 2)), np.zeros(n), np.full(n, -1, dtype=np.intp)


def _escape(eta, nu, obstacles, obstacle_velocities, r_o, hull: HullModel, params: ControllerParams) -> tuple:
    """Ship evasion (S9-S16) for control_law: escaping (n,), escape tau' (n, 2), escape angle (n,), the
    obstacle evaded (n,), and the late flags (n,). Numpy, outside the compiled law: it runs only where an
    obstacle moves."""
    n = eta.shape[0]
    tau, theta = np.zeros((n, 2)), np.zeros(n)
    psi = eta[:, 2]
    w = earth_velocity(psi, nu)[:, :2]
    thrust = hull.surge_limit(params)
    ev = ship_evasion(eta[:, :2], w, obstacles, obstacle_velocities, r_o, thrust / hull.m11, thrust / hull.du, params)
    on = ev.active
    if on.any():
        tau[on], theta[on] = escape_input(psi[on], w[on], ev.velocity[on], hull.m11[on], hull.du[on], thrust[on])
    return np.ascontiguousarray(on), tau, theta, np.asarray(ev.ship, dtype=np.intp), ev.late


class ControlStep:
    """:func:`control_step` for one fleet, one ControllerParams and one dt, checked and packed once.

    A run calls the law with the same hull, parameters and step every time: this is what the
    in-process loop and the controller node call. Checking and packing those every step, into the
    49 arguments the law took then, made a 6-USV step 88 us against 47 now (docs/performance.md).

    Parameters
    ----------
    hull : HullModel
        Inertia, damping and limits of the n USVs.
    params : ControllerParams
        Gains, radii, limits and options.
    dt : float
        Time from one call to the next [s].
    """

    def __init__(self, hull: HullModel, params: ControllerParams, dt: float):
        _check_fleet(hull, params, dt)
        self.hull, self.params, self.dt = hull, params, float(dt)
        self._fleet, self._settings = arguments(hull, params, self.dt)
        self._evasion = params.safety_filter is SafetyFilter.BRAKING_BARRIER
        # The law's inputs where no ship moves, which it only reads, and the outputs' flags then (read-only).
        self._still = _no_escape(hull.n)
        self._not_evading = np.zeros(hull.n, dtype=np.bool_)
        self._not_evading.flags.writeable = False

    def __call__(
        self,
        eta: np.ndarray,
        nu: np.ndarray,
        command: TaskCommand,
        obstacle_positions: np.ndarray,
        obstacle_safe_radius_m: np.ndarray,
        obstacle_avoid_radius_m: np.ndarray,
        filter_state: FilterState,
        *,
        obstacle_velocities: np.ndarray | None = None,
    ) -> tuple[ControlOutput, FilterState]:
        """The output and the next filter state; arguments as those of :func:`control_step`."""
        # C-contiguous float arrays: the compiled law then has one specialisation whoever calls it.
        eta = np.ascontiguousarray(eta, dtype=float)
        nu = np.ascontiguousarray(nu, dtype=float)
        obstacles = np.ascontiguousarray(obstacle_positions, dtype=float).reshape(-1, 2)
        r_o = np.ascontiguousarray(obstacle_safe_radius_m, dtype=float).reshape(-1)
        R_o = np.ascontiguousarray(obstacle_avoid_radius_m, dtype=float).reshape(-1)
        obs_vel = (np.zeros_like(obstacles) if obstacle_velocities is None
                   else np.ascontiguousarray(obstacle_velocities, dtype=float).reshape(-1, 2))
        n = self.hull.n
        moving = _check_step(eta, nu, command, obstacles, r_o, R_o, n, self.params.barrier_clamp_margin_m,
                             filter_state, obs_vel)
        if self._evasion and moving:
            escape = _escape(eta, nu, obstacles, obs_vel, r_o, self.hull, self.params)
            evading, late = escape[0], escape[4]
        else:
            escape = self._still
            evading = late = self._not_evading
        out = control_law(
            eta, nu, command.X_h, command.X_h_dot, obstacles, obs_vel, r_o, R_o, *escape[:4],
            np.ascontiguousarray(filter_state.psi_a, dtype=float), np.ascontiguousarray(filter_state.psi_a_dot, dtype=float),
            self._fleet, self._settings,
        )  # fmt: skip
        per_usv, flags, task, min_usv, min_obstacle, inside_usv, inside_obstacle, min_barrier = out
        # Not ControlOutput(...): a frozen dataclass's __init__ sets its twenty fields one by one through
        # object.__setattr__, about 5 us a step; the instance is the same.
        output = object.__new__(ControlOutput)
        output.__dict__.update(
            tau_u=per_usv[0], tau_r=per_usv[1], psi_err=per_usv[2], e_h=task[0], X_s=task[1], saturated_u=flags[0],
            saturated_r=flags[1], theta=per_usv[3], sliding_surface=per_usv[4], min_usv_distance_m=min_usv,
            min_obstacle_distance_m=min_obstacle, usv_pairs_inside_safe=inside_usv,
            obstacle_pairs_inside_safe=inside_obstacle, safety_active=flags[2], safety_braking=flags[3],
            safety_unavoidable_usv=flags[4], safety_unavoidable_obstacle=flags[5], min_safety_barrier_m=min_barrier,
            safety_evading=evading, safety_evasion_late=late,
        )  # fmt: skip
        return output, FilterState(psi_a=per_usv[5], psi_a_dot=per_usv[6])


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
    filter is then advanced by dt with the raw desired heading psi + theta held. A loop
    that calls it with the same hull, params and dt every step calls :class:`ControlStep`.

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
    return ControlStep(hull, params, dt)(eta, nu, command, obstacle_positions, obstacle_safe_radius_m,
                                         obstacle_avoid_radius_m, filter_state, obstacle_velocities=obstacle_velocities)


def warm_up() -> float:
    """Compile what a control step and a recorder run, or load it from numba's cache; the seconds it took.

    A process whose cache is empty or stale (a fresh clone, an edited controller/*.py) compiles for
    about a minute on its first step (docs/performance.md): a node that must answer within a
    timeout calls this before it declares itself alive, and the launcher before it starts them.
    """
    started = time.perf_counter()
    eta = np.array([[0.0, 0.0, 0.0], [30.0, 0.0, 1.0]])
    hull = HullModel.uniform(2, m11=1.0, m22=1.0, m33=1.0, du=1.0, dv=1.0, dr=1.0)
    control_step(eta, np.zeros((2, 3)), TaskCommand(X_h=np.array([15.0, 0.0, 80.0])), np.array([[100.0, 0.0]]),
                 np.array([25.0]), np.array([50.0]), hull, ControllerParams(), initial_filter_state(eta), 0.01)
    states = np.zeros((2, 6))  # the recorder's call: a view into its states
    task_error(swarm_task_state(states[:, :2], normalisation=SigmaNormalisation.PRINTED), np.zeros(3))
    sigma_divisor(2, SigmaNormalisation.PRINTED)  # the scenario loader's
    return time.perf_counter() - started
