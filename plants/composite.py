"""Several plants presented as one: a fleet whose vehicles run on different hull models."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from plants.base import Plant, PlantError
from plants.hull import HULL_PARAMETER_ROLES


class CompositePlant(Plant):
    """The vehicles of `parts`, in the row order `vehicle_ids`, advanced together.

    Each call goes to every part with its rows; the parts keep their own call
    order, so the composite has the one of `Plant`. Errors of several parts in
    one call are collected and raised once as a `PlantError` naming each vehicle;
    an error of one part alone is raised as it is.

    Parameters
    ----------
    parts
        The plants; each vehicle id belongs to exactly one of them. The composite
        owns them: `close` closes every part.
    vehicle_ids
        The row order of the composite; default the parts' vehicles one after the other.
    """

    def __init__(self, parts: Sequence[Plant], vehicle_ids: Sequence[int] | None = None):
        self.parts = tuple(parts)
        owned = [vid for part in self.parts for vid in part.vehicle_ids]
        if not self.parts:
            raise ValueError("CompositePlant needs at least one part")
        if len(set(owned)) != len(owned):
            raise ValueError(f"CompositePlant: a vehicle id is in two parts: {owned}")
        self.vehicle_ids = tuple(int(v) for v in vehicle_ids) if vehicle_ids is not None else tuple(owned)
        if sorted(self.vehicle_ids) != sorted(owned):
            raise ValueError(f"CompositePlant: vehicle_ids {self.vehicle_ids} are not the parts' vehicles {owned}")
        row = {vid: i for i, vid in enumerate(self.vehicle_ids)}
        self._rows = [np.array([row[vid] for vid in part.vehicle_ids]) for part in self.parts]

    def _each(self, call) -> None:
        errors = []
        for part, rows in zip(self.parts, self._rows):
            try:
                call(part, rows)
            except PlantError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise errors[0]
        if errors:
            raise PlantError(f"{len(errors)} plants failed:\n" + "\n".join(f"- {e}" for e in errors))

    def setup(self, initial_state: np.ndarray, start_time_s: float = 0.0) -> None:
        initial_state = np.asarray(initial_state, dtype=float)
        if initial_state.shape != (len(self.vehicle_ids), 6):
            raise ValueError(f"initial_state must have shape ({len(self.vehicle_ids)}, 6), got {initial_state.shape}")
        self._each(lambda part, rows: part.setup(initial_state[rows], start_time_s))

    def step(self, tau: np.ndarray, dt_s: float) -> None:
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"step size must be positive and finite, got dt_s = {dt_s!r}")
        tau = np.asarray(tau, dtype=float)
        self._each(lambda part, rows: part.step(tau[rows], dt_s))

    def state(self) -> np.ndarray:
        out = np.empty((len(self.vehicle_ids), 6))
        for part, rows in zip(self.parts, self._rows):
            out[rows] = part.state()
        return out

    @property
    def time_s(self) -> float:
        return self.parts[0].time_s

    def hull_parameters(self) -> dict[str, np.ndarray]:
        out = {role: np.empty(len(self.vehicle_ids)) for role in HULL_PARAMETER_ROLES}
        for part, rows in zip(self.parts, self._rows):
            params = part.hull_parameters()
            for role in HULL_PARAMETER_ROLES:
                out[role][rows] = params[role]
        return out

    def close(self) -> None:
        failure = None
        for part in self.parts:
            try:
                part.close()
            except Exception as exc:  # every part must get its close; the first failure is reported
                failure = failure or exc
        if failure is not None:
            raise failure
