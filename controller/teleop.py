"""Tele-operated task layer (Eqs. 3-8): swarm centre and spread, their Jacobian.

Positions ``p`` have shape (n, 2) with columns (x north, y east) in metres. The task
state is X_s = (xbar, ybar, sigma) with sigma = (1/N_n) sum |p_i - pbar|^2 [m^2]. The print's
divisor is N_n = n^2 (so sqrt(n sigma) is the RMS distance from the centre);
SigmaNormalisation.MEAN_SQUARE uses N_n = n, so sqrt(sigma) is that RMS distance.

J_s is 3 x 3n with columns ordered (x1, y1, psi1, x2, ...); its psi columns are zero and
its sigma row is (2/N_n) (p_i - pbar). Rows of J_s are orthogonal,
J_s J_s^T = diag(1/n, 1/n, 4 sigma / N_n), which gives the closed-form pseudo-inverse
J_s^+ = J_s^T diag(n, n, N_n / (4 sigma)). The control law uses the ``apply_*`` helpers,
which never form the 3 x 3n matrix. Every function takes the normalisation as the keyword
``normalisation``, the print's by default: a SigmaNormalisation or its string value.

Compiled (controller._jit). An option reaches compiled code as its string value, so it is compared
with the plain strings below, never with ``SigmaNormalisation.X`` (numba finds a string and an
enum member reached through its class unequal, silently).
"""

from __future__ import annotations

import numpy as np

from ._jit import einsum_sum_of_squares, jit
from .params import SigmaNormalisation

__all__ = [
    "SwarmCollapsedError",
    "apply_task_jacobian_pinv",
    "apply_task_jacobian_transpose",
    "sigma_divisor",
    "swarm_task_state",
    "task_error",
    "task_jacobian",
    "task_jacobian_pinv",
    "task_pull",
]


class SwarmCollapsedError(ValueError):
    """sigma = 0 (all USVs at one point): J_s loses rank and J_s^+ does not exist."""


_PRINTED = SigmaNormalisation.PRINTED
_PRINTED_VALUE = SigmaNormalisation.PRINTED.value
_MEAN_SQUARE_VALUE = SigmaNormalisation.MEAN_SQUARE.value


@jit
def sigma_divisor(n: int, normalisation: SigmaNormalisation = _PRINTED) -> int:
    """N_n of sigma = (1/N_n) sum |p_i - pbar|^2: n^2 (Eq. 5) or n (Eq. 5, mean-square form)."""
    # A divisor, not a weight 1/N_n: the printed form keeps the print's operations bit for bit.
    if normalisation == _PRINTED_VALUE:
        return n * n
    if normalisation == _MEAN_SQUARE_VALUE:
        return n
    raise ValueError("sigma normalisation must be one of 'printed', 'mean_square'")


@jit
def _centre(p):
    """pbar (Eq. 4), summed row after row as numpy's p.sum(axis=0) does."""
    x, y = p[0, 0], p[0, 1]
    for i in range(1, p.shape[0]):
        x += p[i, 0]
        y += p[i, 1]
    return x / p.shape[0], y / p.shape[0]


@jit
def _deviations(p):
    """p_i - pbar, shape (n, 2)."""
    x, y = _centre(p)
    dev = np.empty((p.shape[0], 2))
    dev[:, 0] = p[:, 0] - x
    dev[:, 1] = p[:, 1] - y
    return dev


@jit
def swarm_task_state(p: np.ndarray, normalisation: SigmaNormalisation = _PRINTED) -> np.ndarray:
    """Swarm task state X_s = (xbar, ybar, sigma) (Eqs. 4-5).

    Parameters
    ----------
    p : ndarray, shape (n, 2)
        USV positions [m].
    normalisation : SigmaNormalisation
        The divisor N_n of sigma, see :func:`sigma_divisor`.

    Returns
    -------
    ndarray, shape (3,)
        Centre [m, m] and sigma = (1/N_n) sum_i |p_i - pbar|^2 [m^2].
    """
    x, y = _centre(p)
    sigma = einsum_sum_of_squares(_deviations(p)) / sigma_divisor(p.shape[0], normalisation)
    return np.array([x, y, sigma])


@jit
def task_error(X_s: np.ndarray, X_h: np.ndarray) -> np.ndarray:
    """Tele-operated task error e_h = X_s - X_h (Eq. 6)."""
    return np.asarray(X_s, dtype=np.float64) - np.asarray(X_h, dtype=np.float64)


@jit
def task_jacobian(p: np.ndarray, normalisation: SigmaNormalisation = _PRINTED) -> np.ndarray:
    """Task Jacobian J_s = dX_s/deta, shape (3, 3n), sigma row (2/N_n) (p_i - pbar) (Eq. 8).

    For reference and tests; the control law uses :func:`apply_task_jacobian_transpose`.
    """
    n = p.shape[0]
    dev = _deviations(p)
    J = np.zeros((3, n, 3))
    J[0, :, 0] = 1.0 / n
    J[1, :, 1] = 1.0 / n
    J[2, :, :2] = 2.0 / sigma_divisor(n, normalisation) * dev
    return J.reshape(3, 3 * n)


@jit
def _sigma_or_raise(dev, divisor):
    sigma = einsum_sum_of_squares(dev) / divisor
    if not sigma > 0.0:
        raise SwarmCollapsedError("swarm spread sigma = 0 m^2 (or NaN): all USVs at one point, "
                                  "J_s^+ is undefined")
    return sigma


@jit
def task_jacobian_pinv(p: np.ndarray, normalisation: SigmaNormalisation = _PRINTED) -> np.ndarray:
    """Pseudo-inverse J_s^+ = J_s^T (J_s J_s^T)^-1, shape (3n, 3), in closed form (Eq. 8).

    Raises
    ------
    SwarmCollapsedError
        If sigma = 0.
    """
    n = p.shape[0]
    divisor = sigma_divisor(n, normalisation)
    sigma = _sigma_or_raise(_deviations(p), divisor)
    return task_jacobian(p, normalisation).T * np.array([n, n, divisor / (4.0 * sigma)])


@jit
def apply_task_jacobian_transpose(p: np.ndarray, w: np.ndarray,
                                  normalisation: SigmaNormalisation = _PRINTED) -> np.ndarray:
    """J_s^T w for a 3-vector w, as per-USV rows (x, y, psi), shape (n, 3) (Eq. 8)."""
    n = p.shape[0]
    dev = _deviations(p)
    scale = 2.0 * w[2] / sigma_divisor(n, normalisation)
    out = np.zeros((n, 3))
    out[:, 0] = w[0] / n + scale * dev[:, 0]
    out[:, 1] = w[1] / n + scale * dev[:, 1]
    return out


@jit
def task_pull(p: np.ndarray, e_h: np.ndarray, centre_pinv: bool = False,
              normalisation: SigmaNormalisation = _PRINTED) -> np.ndarray:
    """Task pull of Eq. 19, J_s^T e_h, or with `centre_pinv` its centre rows J_s^+'s (e_c for each USV), shape (n, 3).

    The print's centre rows pull each USV by e_c / n, so that the centre error decays at k4 / n;
    those of J_s^+ = J_s^T diag(n, n, .) pull each by e_c, so that it decays at k4 for any n.
    The spread row is J_s^T's either way (ControllerParams.centre_feedback).
    """
    if not centre_pinv:
        return apply_task_jacobian_transpose(p, e_h, normalisation)
    dev = _deviations(p)
    scale = 2.0 * e_h[2] / sigma_divisor(p.shape[0], normalisation)
    out = np.zeros((p.shape[0], 3))
    out[:, 0] = e_h[0] + scale * dev[:, 0]
    out[:, 1] = e_h[1] + scale * dev[:, 1]
    return out


@jit
def apply_task_jacobian_pinv(p: np.ndarray, w: np.ndarray,
                             normalisation: SigmaNormalisation = _PRINTED) -> np.ndarray:
    """J_s^+ w for a 3-vector w, as per-USV rows (x, y, psi), shape (n, 3) (Eq. 8).

    Row i is (w1, w2, 0) + (p_i - pbar) w3 / (2 sigma): every USV moves with the
    commanded centre velocity, and spreads radially to follow the commanded sigma rate.

    Raises
    ------
    SwarmCollapsedError
        If sigma = 0.
    """
    dev = _deviations(p)
    sigma = _sigma_or_raise(dev, sigma_divisor(p.shape[0], normalisation))
    scale = w[2] / (2.0 * sigma)
    out = np.zeros((p.shape[0], 3))
    out[:, 0] = w[0] + scale * dev[:, 0]
    out[:, 1] = w[1] + scale * dev[:, 1]
    return out
