"""Tele-operated task layer (Eqs. 3-8): swarm centre and spread, their Jacobian.

Positions ``p`` have shape (n, 2) with columns (x north, y east) in metres. The task
state is X_s = (xbar, ybar, sigma) with sigma = (1/n^2) sum |p_i - pbar|^2 [m^2], the
1/n^2 of the print (so sqrt(n sigma) is the RMS distance from the centre).

J_s is 3 x 3n with columns ordered (x1, y1, psi1, x2, ...); its psi columns are zero.
Rows of J_s are orthogonal, J_s J_s^T = diag(1/n, 1/n, 4 sigma / n^2), which gives the
closed-form pseudo-inverse J_s^+ = J_s^T diag(n, n, n^2 / (4 sigma)). The control law
uses the ``apply_*`` helpers, which never form the 3 x 3n matrix.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "SwarmCollapsedError",
    "apply_task_jacobian_pinv",
    "apply_task_jacobian_transpose",
    "swarm_task_state",
    "task_error",
    "task_jacobian",
    "task_jacobian_pinv",
]


class SwarmCollapsedError(ValueError):
    """sigma = 0 (all USVs at one point): J_s loses rank and J_s^+ does not exist."""


def swarm_task_state(p: np.ndarray) -> np.ndarray:
    """Swarm task state X_s = (xbar, ybar, sigma) (Eqs. 4-5).

    Parameters
    ----------
    p : ndarray, shape (n, 2)
        USV positions [m].

    Returns
    -------
    ndarray, shape (3,)
        Centre [m, m] and sigma = (1/n^2) sum_i |p_i - pbar|^2 [m^2].
    """
    n = p.shape[0]
    pbar = p.sum(axis=0) / n
    dev = p - pbar
    sigma = np.einsum("ij,ij->", dev, dev) / n**2
    return np.array([pbar[0], pbar[1], sigma])


def task_error(X_s: np.ndarray, X_h: np.ndarray) -> np.ndarray:
    """Tele-operated task error e_h = X_s - X_h (Eq. 6)."""
    return np.asarray(X_s, dtype=float) - np.asarray(X_h, dtype=float)


def task_jacobian(p: np.ndarray) -> np.ndarray:
    """Task Jacobian J_s = dX_s/deta, shape (3, 3n) (Eq. 8).

    For reference and tests; the control law uses :func:`apply_task_jacobian_transpose`.
    """
    n = p.shape[0]
    dev = p - p.sum(axis=0) / n
    J = np.zeros((3, n, 3))
    J[0, :, 0] = 1.0 / n
    J[1, :, 1] = 1.0 / n
    J[2, :, :2] = 2.0 / n**2 * dev
    return J.reshape(3, 3 * n)


def _sigma_or_raise(dev: np.ndarray) -> float:
    n = dev.shape[0]
    sigma = float(np.einsum("ij,ij->", dev, dev)) / n**2
    if not sigma > 0.0:
        raise SwarmCollapsedError(
            f"swarm spread sigma = {sigma:g} m^2: all USVs at one point, J_s^+ is undefined"
        )
    return sigma


def task_jacobian_pinv(p: np.ndarray) -> np.ndarray:
    """Pseudo-inverse J_s^+ = J_s^T (J_s J_s^T)^-1, shape (3n, 3), in closed form (Eq. 8).

    Raises
    ------
    SwarmCollapsedError
        If sigma = 0.
    """
    n = p.shape[0]
    sigma = _sigma_or_raise(p - p.sum(axis=0) / n)
    return task_jacobian(p).T * np.array([n, n, n**2 / (4.0 * sigma)])


def apply_task_jacobian_transpose(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """J_s^T w for a 3-vector w, as per-USV rows (x, y, psi), shape (n, 3) (Eq. 8)."""
    n = p.shape[0]
    dev = p - p.sum(axis=0) / n
    out = np.zeros((n, 3))
    out[:, :2] = w[:2] / n + (2.0 * w[2] / n**2) * dev
    return out


def apply_task_jacobian_pinv(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """J_s^+ w for a 3-vector w, as per-USV rows (x, y, psi), shape (n, 3) (Eq. 8).

    Row i is (w1, w2, 0) + (p_i - pbar) w3 / (2 sigma): every USV moves with the
    commanded centre velocity, and spreads radially to follow the commanded sigma rate.

    Raises
    ------
    SwarmCollapsedError
        If sigma = 0.
    """
    n = p.shape[0]
    dev = p - p.sum(axis=0) / n
    sigma = _sigma_or_raise(dev)
    out = np.zeros((n, 3))
    out[:, :2] = w[:2] + (w[2] / (2.0 * sigma)) * dev
    return out
