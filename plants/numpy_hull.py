"""Eq. 1 in numpy: the reference hull plant, for tests without an FMU and for benchmarks."""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from plants.base import Plant, PlantError
from plants.hull import HULL_PARAMETER_ROLES


def hull_derivatives(state: np.ndarray, tau: np.ndarray, hull: Mapping[str, np.ndarray]) -> np.ndarray:
    """Eq. 1 for a batch: d/dt (x, y, psi, u, v, r) of (k, 6) states under tau (k, 3) = (tau_u, tau_v, tau_r)."""
    psi, u, v, r = state[:, 2], state[:, 3], state[:, 4], state[:, 5]
    m11, m22, m33 = hull["m11"], hull["m22"], hull["m33"]
    c, s = np.cos(psi), np.sin(psi)
    out = np.empty_like(state)
    out[:, 0] = u * c - v * s
    out[:, 1] = u * s + v * c
    out[:, 2] = r
    out[:, 3] = (m22 * v * r - hull["du"] * u + tau[:, 0]) / m11
    out[:, 4] = (-m11 * u * r - hull["dv"] * v + tau[:, 1]) / m22
    out[:, 5] = ((m11 - m22) * u * v - hull["dr"] * r + tau[:, 2]) / m33
    return out


class NumpyHullPlant(Plant):
    """Vehicles following Eq. 1, integrated by the same fixed-step RK4 scheme as the FMU.

    Sub-steps: ceil(dt / h_max) equal RK4 steps per communication step.
    """

    def __init__(self, vehicle_ids, hull: Mapping[str, float], h_max_s: float = 0.01):
        self.vehicle_ids = tuple(int(i) for i in vehicle_ids)
        k = len(self.vehicle_ids)
        self._hull = {role: np.broadcast_to(np.asarray(hull[role], dtype=float), (k,)).copy()
                      for role in HULL_PARAMETER_ROLES}
        for role, value in self._hull.items():
            if not np.all(value > 0):
                raise ValueError(f"hull parameter {role} must be positive, got {value}")
        if not h_max_s > 0:
            raise ValueError(f"h_max_s must be positive, got {h_max_s}")
        self._h_max_s = float(h_max_s)
        self._state = None
        self._origin_s = 0.0
        self._count = 0
        self._dt_s = None

    def setup(self, initial_state, start_time_s=0.0):
        initial_state = np.asarray(initial_state, dtype=float)
        if initial_state.shape != (len(self.vehicle_ids), 6) or not np.all(np.isfinite(initial_state)):
            raise ValueError(f"initial_state must be finite with shape ({len(self.vehicle_ids)}, 6)")
        self._state = initial_state.copy()
        self._origin_s, self._count, self._dt_s = float(start_time_s), 0, None

    def step(self, tau, dt_s):
        if self._state is None:
            raise PlantError("step() before setup()")
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"step size must be positive and finite, got dt_s = {dt_s!r}")
        tau = np.asarray(tau, dtype=float)
        if not np.all(np.isfinite(tau)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(tau), axis=1))[0])
            raise PlantError(f"non-finite tau {tau[bad]}", vehicle_id=self.vehicle_ids[bad], time_s=self.time_s)
        if dt_s != self._dt_s:
            self._origin_s, self._count, self._dt_s = self.time_s, 0, float(dt_s)
        tau3 = np.column_stack([tau[:, 0], np.zeros(len(tau)), tau[:, 1]])
        n_sub = max(1, math.ceil(dt_s / self._h_max_s - 1e-9))
        h = dt_s / n_sub
        x = self._state
        for _ in range(n_sub):
            k1 = hull_derivatives(x, tau3, self._hull)
            k2 = hull_derivatives(x + 0.5 * h * k1, tau3, self._hull)
            k3 = hull_derivatives(x + 0.5 * h * k2, tau3, self._hull)
            k4 = hull_derivatives(x + h * k3, tau3, self._hull)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        self._state = x
        self._count += 1

    def state(self):
        return self._state.copy()

    @property
    def time_s(self):
        return self._origin_s if self._dt_s is None else self._origin_s + self._count * self._dt_s

    def hull_parameters(self):
        return {role: value.copy() for role, value in self._hull.items()}

    def close(self):
        self._state = None
