"""Preliminary input and control allocation (Eqs. 17-31), vectorized over the swarm.

Per USV, with eta = (x, y, psi), nu = (u, v, r) and Eq. 1 in components
(tau = (tau_u, 0, tau_r)):

    m11 u' = m22 v r - du u + tau_u
    m22 v' = -m11 u r - dv v
    m33 r' = (m11 - m22) u v - dr r + tau_r

Corrections to the print, derived from the paper's own definitions:

- Eq. 24 uses J^T J' nu = r (-v, u, 0), so tau' = M (-k5 J^T xi - r (-v, u, 0)) + C nu + D nu.
  Only its surge and sway rows are used: the yaw row is replaced by Eq. 30.
- Eq. 26 prints r' where the sliding variable needs r: S = (r - psi^a') + lam wrap(psi - psi^a).
- Eq. 30 follows from Eq. 28 and the yaw row of Eq. 1:
  tau_r = m33 (lam psi^a' + psi^a'' - lam r - k6 sgn(S)) + dr r - (m11 - m22) u v.

Angles are wrapped to (-pi, pi] wherever a difference of headings is taken.

Compiled (controller._jit), except the heading filter's transition matrix (scipy's expm, cached).
The gains lam, k6, zeta, omega and the boundary layer are floats or arrays of shape (n,) (or (1,)).
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.linalg

from ._jit import jit, numpy_arctan2
from .params import SigmaNormalisation
from .teleop import apply_task_jacobian_transpose, task_pull

__all__ = [
    "allocated_body_force",
    "earth_velocity",
    "force_angle",
    "filter_transition",
    "heading_filter_acceleration",
    "heading_filter_advance",
    "heading_filter_step",
    "preliminary_input",
    "saturate",
    "sliding_surface",
    "switching_term",
    "task_speed_limit_correction",
    "velocity_error",
    "virtual_control",
    "wrap_angle",
    "yaw_moment",
]


_TINY = np.finfo(np.float64).tiny


@jit
def wrap_angle(angle):
    """Angle wrapped to (-pi, pi] [rad] (Fossen's ssa, with pi itself kept as +pi)."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


@jit
def earth_velocity(psi: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """Earth-frame velocity eta_dot = J(psi) nu, shape (n, 3) (Eq. 1)."""
    c, s = np.cos(psi), np.sin(psi)
    u, v = nu[:, 0], nu[:, 1]
    out = np.empty((psi.shape[0], 3))
    out[:, 0] = c * u - s * v
    out[:, 1] = s * u + c * v
    out[:, 2] = nu[:, 2]
    return out


@jit
def virtual_control(p, e_h, phi, k4, normalisation=SigmaNormalisation.PRINTED, centre_pinv=False):
    """Virtual velocity eta_dot^a = -k4 (J_s^T e_h - phi), shape (n, 3) (Eq. 19).

    The feed-forward variant adds ``apply_task_jacobian_pinv(p, X_h_dot)``; the psi
    column is zero because neither J_s nor phi depends on headings. ``normalisation`` is
    that of sigma in e_h (see :func:`controller.teleop.sigma_divisor`); with ``centre_pinv``
    the centre rows of J_s^T are those of J_s^+ (:func:`controller.teleop.task_pull`).
    """
    out = task_pull(p, e_h, centre_pinv, normalisation)
    out[:, :2] -= phi
    out *= -k4
    return out


@jit
def _capped_change(task, limit_mps):
    """What scaling each row of `task` down to norm limit_mps adds to it."""
    speed = np.hypot(task[:, 0], task[:, 1])
    scale = np.minimum(1.0, limit_mps / np.maximum(speed, _TINY))
    return task * (scale - 1.0)[:, None]


@jit
def task_speed_limit_correction(p, e_h, phi_dispersion, k4, limit_mps, normalisation=SigmaNormalisation.PRINTED,
                                centre_pinv=False):
    """Change to eta_dot^a, shape (n, 2), capping each task velocity at limit_mps (Eq. 19 addition).

    The task velocity of USV i is -k4 (J_s^T e_h - k3 phi_d)_i; where its norm exceeds the
    limit it is scaled down to it, keeping its direction. Each USV's pull is scaled by a
    factor in (0, 1], so the obstacle and inner-USV barriers keep their full strength. With
    ``centre_pinv`` the centre pull -k4 e_c and the spread pull (the rest) are capped each on
    its own: the spread row is in m^2, and a 1 % error in R^2 of a 45 m swarm asks tens of m/s.
    """
    if not centre_pinv:
        return _capped_change(-k4 * (apply_task_jacobian_transpose(p, e_h, normalisation)[:, :2] - phi_dispersion),
                              limit_mps)
    centre = np.empty((p.shape[0], 2))
    centre[:, 0] = -k4 * e_h[0]
    centre[:, 1] = -k4 * e_h[1]
    spread_error = e_h.copy()
    spread_error[0], spread_error[1] = 0.0, 0.0
    spread = -k4 * (apply_task_jacobian_transpose(p, spread_error, normalisation)[:, :2] - phi_dispersion)
    return _capped_change(centre, limit_mps) + _capped_change(spread, limit_mps)


@jit
def velocity_error(psi: np.ndarray, nu: np.ndarray, eta_dot_a: np.ndarray) -> np.ndarray:
    """Velocity error xi = J(psi) nu - eta_dot^a, shape (n, 3) (after Eq. 19)."""
    return earth_velocity(psi, nu) - eta_dot_a


@jit
def preliminary_input(psi, nu, xi, m11, m22, du, dv, k5):
    """Surge and sway rows (tau'_u, tau'_v) of the preliminary input, shape (n, 2) (Eq. 24).

    tau' = M (-k5 J^T xi - r (-v, u, 0)) + C(nu) nu + D nu, per USV, with the hull's m11, m22
    [kg] and du, dv [kg/s] (HullModel's arrays).
    """
    c, s = np.cos(psi), np.sin(psi)
    u, v, r = nu[:, 0], nu[:, 1], nu[:, 2]
    xi_u = c * xi[:, 0] + s * xi[:, 1]
    xi_v = -s * xi[:, 0] + c * xi[:, 1]
    out = np.empty((psi.shape[0], 2))
    out[:, 0] = m11 * (-k5 * xi_u + r * v) - m22 * v * r + du * u
    out[:, 1] = m22 * (-k5 * xi_v - r * u) + m11 * u * r + dv * v
    return out


@jit
def force_angle(tau_prime: np.ndarray) -> np.ndarray:
    """Body-frame angle theta = atan2(tau'_v, tau'_u) of the desired force [rad] (Eq. 25)."""
    return numpy_arctan2(tau_prime[:, 1], tau_prime[:, 0])


@jit
def heading_filter_acceleration(psi_a, psi_a_dot, psi_ref, zeta, omega):
    """Filter output psi^a'' = -zeta psi^a' - omega wrap(psi^a - psi_ref) [rad/s^2] (Eq. 31).

    psi_ref = psi + theta is the raw desired heading.
    """
    return -zeta * psi_a_dot - omega * wrap_angle(psi_a - psi_ref)


@functools.lru_cache(maxsize=16)
def _transition(dt: float, zeta: float, omega: float) -> tuple[float, float, float, float]:
    """Entries of expm(A dt), A = [[0, 1], [-omega, -zeta]], as an immutable tuple."""
    a = scipy.linalg.expm(np.array([[0.0, 1.0], [-omega, -zeta]]) * dt)
    return float(a[0, 0]), float(a[0, 1]), float(a[1, 0]), float(a[1, 1])


def filter_transition(zeta, omega, dt: float) -> np.ndarray:
    """Rows a00, a01, a10, a11 of expm(A dt), A = [[0, 1], [-omega, -zeta]], shape (4, k) (Eq. 31).

    k = 1 for one zeta and omega (floats), else one column per USV. Each matrix is cached per
    (dt, zeta, omega), so a fleet of a few hulls costs a few matrix exponentials.
    """
    if np.ndim(zeta) == 0 and np.ndim(omega) == 0:
        return np.array(_transition(float(dt), float(zeta), float(omega)))[:, None]
    # Per-USV gains (GainRule.FROM_HULL): one transition per USV, cached per distinct hull.
    rows = [_transition(float(dt), float(z), float(w))
            for z, w in np.broadcast(np.asarray(zeta, float), np.asarray(omega, float))]
    return np.array(rows).T.copy()


@jit
def heading_filter_advance(psi_a, psi_a_dot, psi_ref, transition):
    """Heading filter advanced by one step of `filter_transition` with psi_ref held (Eq. 31).

    In error coordinates e = wrap(psi^a - psi_ref) the filter is the autonomous linear
    system (e, psi^a')' = A (e, psi^a') while psi_ref is held, so one step is the 2 x 2
    matrix exponential: exact for any dt, with the reference taken the short way round.
    Returns psi^a wrapped to (-pi, pi] [rad] and psi^a' [rad/s].
    """
    e = wrap_angle(psi_a - psi_ref)
    e_next = transition[0] * e + transition[1] * psi_a_dot
    rate_next = transition[2] * e + transition[3] * psi_a_dot
    return wrap_angle(psi_a + (e_next - e)), rate_next


def heading_filter_step(
    psi_a: np.ndarray,
    psi_a_dot: np.ndarray,
    psi_ref: np.ndarray,
    zeta,
    omega,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Heading filter advanced by dt with psi_ref held, exact zero-order hold (Eq. 31).

    :func:`heading_filter_advance` with :func:`filter_transition`; zeta and omega are one
    value for the fleet or one per USV.

    Returns
    -------
    psi_a : ndarray, shape (n,)
        Filtered desired heading, wrapped to (-pi, pi] [rad].
    psi_a_dot : ndarray, shape (n,)
        Its rate [rad/s].
    """
    return heading_filter_advance(np.asarray(psi_a, float), np.asarray(psi_a_dot, float),
                                  np.asarray(psi_ref, float), filter_transition(zeta, omega, dt))


@jit
def sliding_surface(psi, r, psi_a, psi_a_dot, lam):
    """Sliding variable S = (r - psi^a') + lam wrap(psi - psi^a) [rad/s] (Eq. 26, corrected)."""
    return (r - psi_a_dot) + lam * wrap_angle(psi - psi_a)


@jit
def switching_term(S, boundary_layer, boundary_layer_width):
    """Switching term sgn(S), or sat(S / boundary_layer_width) in a boundary layer (Eq. 28).

    boundary_layer: True for YawSwitching.BOUNDARY_LAYER, False for SIGN.
    """
    if boundary_layer:
        return np.clip(S / boundary_layer_width, -1.0, 1.0)
    return np.sign(S)


@jit
def yaw_moment(nu, psi_a_dot, psi_a_ddot, switching, m11, m22, m33, dr, lam, k6):
    """Yaw moment tau_r [N m], unsaturated (Eq. 30, corrected).

    tau_r = m33 (lam psi^a' + psi^a'' - lam r - k6 switching) + dr r - (m11 - m22) u v,
    which makes the nominal yaw row of Eq. 1 give r' of Eq. 28 (HullModel's arrays).
    """
    u, v, r = nu[:, 0], nu[:, 1], nu[:, 2]
    r_dot = lam * psi_a_dot + psi_a_ddot - lam * r - k6 * switching
    return m33 * r_dot + dr * r - (m11 - m22) * u * v


@jit
def saturate(value, limit):
    """Clip to [-limit, limit]; also return where the limit was reached."""
    return np.clip(value, -limit, limit), np.abs(value) >= limit


@jit
def allocated_body_force(tau_prime, tau_r, tau_u_max_n, tau_r_max_nm):
    """Allocated, saturated body force (tau_u, 0, tau_r), shape (n, 3) (after Eq. 25).

    The surge force keeps tau'_u and the sway force is dropped (the hull has no sway
    actuator); the heading loop turns the hull towards the dropped component instead.
    The limits are one per USV (shape (n,)) or one for all.

    Returns
    -------
    tau : ndarray, shape (n, 3)
        (tau_u [N], 0, tau_r [N m]).
    saturated_u, saturated_r : ndarray of bool, shape (n,)
        Where |tau'_u| >= tau_u_max_n and |tau_r| >= tau_r_max_nm.
    """
    tau = np.zeros((tau_r.shape[0], 3))
    surge, saturated_u = saturate(tau_prime[:, 0], tau_u_max_n)
    yaw, saturated_r = saturate(tau_r, tau_r_max_nm)
    tau[:, 0] = surge
    tau[:, 2] = yaw
    return tau, saturated_u, saturated_r
