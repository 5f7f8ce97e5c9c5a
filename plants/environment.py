"""The sea and the air a hull floats in: current and wind, as a hull FMU's inputs take them.

Every hull of fmu_build has four environment inputs of these names and units (its README has
the equations, Fossen 2021, Ch. 10.1 and 10.3): `ENVIRONMENT_INPUTS`. A user's hull FMU takes
the environment when it has them too; one without them runs in still water and still air (the
scenario says which, `usv_swarm.scenario`). An `Environment` gives their values for every
vehicle at a time and a position; `FmuPlant` sets them before each step.
"""

from __future__ import annotations

import abc
import functools
import math
from dataclasses import dataclass

import numpy as np

#: The environment inputs of a hull FMU, in the order of `Environment.sample`'s columns: current
#: over ground north and east [m/s] (NED), true wind speed [m/s], the direction the wind comes
#: from [rad], from north towards east.
ENVIRONMENT_INPUTS = ("current_north", "current_east", "wind_speed", "wind_from")


class Environment(abc.ABC):
    """Current and wind over the water: one row of `ENVIRONMENT_INPUTS` per position."""

    @abc.abstractmethod
    def sample(self, t_s: float, positions_m: np.ndarray) -> np.ndarray:
        """The environment at time `t_s` [s] at `positions_m` (k, 2) north, east [m]: (k, 4)."""


@dataclass(frozen=True)
class UniformEnvironment(Environment):
    """The same steady current and wind everywhere and at every time."""

    current_north_mps: float = 0.0
    current_east_mps: float = 0.0
    wind_speed_mps: float = 0.0
    wind_from_rad: float = 0.0

    def __post_init__(self):
        values = (self.current_north_mps, self.current_east_mps, self.wind_speed_mps, self.wind_from_rad)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"UniformEnvironment: every value must be finite, got {values}")
        if self.wind_speed_mps < 0:
            raise ValueError(f"UniformEnvironment: wind_speed_mps must be >= 0, got {self.wind_speed_mps}")

    @property
    def is_calm(self) -> bool:
        """No current and no wind: a hull in it is Eq. 1 as printed."""
        return self.current_north_mps == 0.0 and self.current_east_mps == 0.0 and self.wind_speed_mps == 0.0

    def sample(self, t_s: float, positions_m: np.ndarray) -> np.ndarray:
        # A read-only view of one row, every step: nothing is allocated per vehicle.
        return np.broadcast_to(self._row, (len(positions_m), len(ENVIRONMENT_INPUTS)))

    @functools.cached_property
    def _row(self) -> np.ndarray:
        return np.array([self.current_north_mps, self.current_east_mps, self.wind_speed_mps, self.wind_from_rad])


def takes_environment(model_description) -> bool:
    """Whether an FMU (its fmpy model description) has every one of `ENVIRONMENT_INPUTS` as an input."""
    inputs = {v.name for v in model_description.modelVariables if v.causality == "input"}
    return set(ENVIRONMENT_INPUTS) <= inputs
