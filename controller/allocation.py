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
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.linalg

from .params import HullModel, SigmaNormalisation, YawSwitching
from .teleop import apply_task_jacobian_transpose

__all__ = [
    "allocated_body_force",
    "earth_velocity",
    "force_angle",
    "heading_filter_acceleration",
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


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angle wrapped to (-pi, pi] [rad] (Fossen's ssa, with pi itself kept as +pi)."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def earth_velocity(psi: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """Earth-frame velocity eta_dot = J(psi) nu, shape (n, 3) (Eq. 1)."""
    c, s = np.cos(psi), np.sin(psi)
    u, v = nu[:, 0], nu[:, 1]
    return np.stack((c * u - s * v, s * u + c * v, nu[:, 2]), axis=1)


def virtual_control(
    p: np.ndarray,
    e_h: np.ndarray,
    phi: np.ndarray,
    k4: float,
    *,
    normalisation: SigmaNormalisation = SigmaNormalisation.PRINTED,
) -> np.ndarray:
    """Virtual velocity eta_dot^a = -k4 (J_s^T e_h - phi), shape (n, 3) (Eq. 19).

    The feed-forward variant adds ``apply_task_jacobian_pinv(p, X_h_dot)``; the psi
    column is zero because neither J_s nor phi depends on headings. ``normalisation`` is
    that of sigma in e_h (see :func:`controller.teleop.sigma_divisor`).
    """
    out = apply_task_jacobian_transpose(p, e_h, normalisation=normalisation)
    out[:, :2] -= phi
    out *= -k4
    return out


def task_speed_limit_correction(
    p: np.ndarray,
    e_h: np.ndarray,
    phi_dispersion: np.ndarray,
    k4: float,
    limit_mps: float,
    *,
    normalisation: SigmaNormalisation = SigmaNormalisation.PRINTED,
) -> np.ndarray:
    """Change to eta_dot^a, shape (n, 2), capping each task velocity at limit_mps (Eq. 19 addition).

    The task velocity of USV i is -k4 (J_s^T e_h - k3 phi_d)_i; where its norm exceeds the
    limit it is scaled down to it, keeping its direction. Each USV's pull is scaled by a
    factor in (0, 1], so the obstacle and inner-USV barriers keep their full strength.
    """
    task = -k4 * (apply_task_jacobian_transpose(p, e_h, normalisation=normalisation)[:, :2] - phi_dispersion)
    speed = np.hypot(task[:, 0], task[:, 1])
    scale = np.minimum(1.0, limit_mps / np.maximum(speed, np.finfo(float).tiny))
    return task * (scale - 1.0)[:, None]


def velocity_error(psi: np.ndarray, nu: np.ndarray, eta_dot_a: np.ndarray) -> np.ndarray:
    """Velocity error xi = J(psi) nu - eta_dot^a, shape (n, 3) (after Eq. 19)."""
    return earth_velocity(psi, nu) - eta_dot_a


def preliminary_input(
    psi: np.ndarray, nu: np.ndarray, xi: np.ndarray, hull: HullModel, k5: float
) -> np.ndarray:
    """Surge and sway rows (tau'_u, tau'_v) of the preliminary input, shape (n, 2) (Eq. 24).

    tau' = M (-k5 J^T xi - r (-v, u, 0)) + C(nu) nu + D nu, per USV.
    """
    c, s = np.cos(psi), np.sin(psi)
    u, v, r = nu[:, 0], nu[:, 1], nu[:, 2]
    xi_u = c * xi[:, 0] + s * xi[:, 1]
    xi_v = -s * xi[:, 0] + c * xi[:, 1]
    tau_u = hull.m11 * (-k5 * xi_u + r * v) - hull.m22 * v * r + hull.du * u
    tau_v = hull.m22 * (-k5 * xi_v - r * u) + hull.m11 * u * r + hull.dv * v
    return np.stack((tau_u, tau_v), axis=1)


def force_angle(tau_prime: np.ndarray) -> np.ndarray:
    """Body-frame angle theta = atan2(tau'_v, tau'_u) of the desired force [rad] (Eq. 25)."""
    return np.arctan2(tau_prime[:, 1], tau_prime[:, 0])


def heading_filter_acceleration(
    psi_a: np.ndarray, psi_a_dot: np.ndarray, psi_ref: np.ndarray, zeta: float, omega: float
) -> np.ndarray:
    """Filter output psi^a'' = -zeta psi^a' - omega wrap(psi^a - psi_ref) [rad/s^2] (Eq. 31).

    psi_ref = psi + theta is the raw desired heading.
    """
    return -zeta * psi_a_dot - omega * wrap_angle(psi_a - psi_ref)


@functools.lru_cache(maxsize=16)
def _filter_transition(dt: float, zeta: float, omega: float) -> tuple[float, float, float, float]:
    """Entries of expm(A dt), A = [[0, 1], [-omega, -zeta]], as an immutable tuple."""
    a = scipy.linalg.expm(np.array([[0.0, 1.0], [-omega, -zeta]]) * dt)
    return float(a[0, 0]), float(a[0, 1]), float(a[1, 0]), float(a[1, 1])


def heading_filter_step(
    psi_a: np.ndarray,
    psi_a_dot: np.ndarray,
    psi_ref: np.ndarray,
    zeta: float,
    omega: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Heading filter advanced by dt with psi_ref held, exact zero-order hold (Eq. 31).

    In error coordinates e = wrap(psi^a - psi_ref) the filter is the autonomous linear
    system (e, psi^a')' = A (e, psi^a') while psi_ref is held, so one step is the 2 x 2
    matrix exponential: exact for any dt, with the reference taken the short way
    round. The transition matrix is cached per (dt, zeta, omega); zeta and omega are
    one value for the fleet or one per USV.

    Returns
    -------
    psi_a : ndarray, shape (n,)
        Filtered desired heading, wrapped to (-pi, pi] [rad].
    psi_a_dot : ndarray, shape (n,)
        Its rate [rad/s].
    """
    e = wrap_angle(psi_a - psi_ref)
    if np.ndim(zeta) == 0 and np.ndim(omega) == 0:
        a00, a01, a10, a11 = _filter_transition(float(dt), float(zeta), float(omega))
    else:
        # Per-USV gains (GainRule.FROM_HULL): one transition per USV, cached per distinct hull.
        rows = [_filter_transition(float(dt), float(z), float(w))
                for z, w in zip(np.broadcast_to(zeta, e.shape), np.broadcast_to(omega, e.shape))]
        a00, a01, a10, a11 = np.array(rows).reshape(-1, 4).T
    e_next = a00 * e + a01 * psi_a_dot
    rate_next = a10 * e + a11 * psi_a_dot
    return wrap_angle(psi_a + (e_next - e)), rate_next


def sliding_surface(
    psi: np.ndarray, r: np.ndarray, psi_a: np.ndarray, psi_a_dot: np.ndarray, lam: float
) -> np.ndarray:
    """Sliding variable S = (r - psi^a') + lam wrap(psi - psi^a) [rad/s] (Eq. 26, corrected)."""
    return (r - psi_a_dot) + lam * wrap_angle(psi - psi_a)


def switching_term(S: np.ndarray, mode: YawSwitching, boundary_layer_width: float) -> np.ndarray:
    """Switching term sgn(S), or sat(S / boundary_layer_width) in a boundary layer (Eq. 28)."""
    if mode is YawSwitching.BOUNDARY_LAYER:
        return np.clip(S / boundary_layer_width, -1.0, 1.0)
    return np.sign(S)


def yaw_moment(
    nu: np.ndarray,
    psi_a_dot: np.ndarray,
    psi_a_ddot: np.ndarray,
    switching: np.ndarray,
    hull: HullModel,
    lam: float,
    k6: float,
) -> np.ndarray:
    """Yaw moment tau_r [N m], unsaturated (Eq. 30, corrected).

    tau_r = m33 (lam psi^a' + psi^a'' - lam r - k6 switching) + dr r - (m11 - m22) u v,
    which makes the nominal yaw row of Eq. 1 give r' of Eq. 28.
    """
    u, v, r = nu[:, 0], nu[:, 1], nu[:, 2]
    r_dot = lam * psi_a_dot + psi_a_ddot - lam * r - k6 * switching
    return hull.m33 * r_dot + hull.dr * r - (hull.m11 - hull.m22) * u * v


def saturate(value: np.ndarray, limit: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Clip to [-limit, limit]; also return where the limit was reached."""
    clipped = np.clip(value, -limit, limit)
    return clipped, np.abs(value) >= limit


def allocated_body_force(
    tau_prime: np.ndarray, tau_r: np.ndarray, tau_u_max_n: np.ndarray | float, tau_r_max_nm: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    tau[:, 0], saturated_u = saturate(tau_prime[:, 0], tau_u_max_n)
    tau[:, 2], saturated_r = saturate(tau_r, tau_r_max_nm)
    return tau, saturated_u, saturated_r
