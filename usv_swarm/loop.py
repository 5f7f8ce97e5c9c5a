"""The swarm controller as a stateful object: the pure `controller.control_step` plus its filter state.

The same object runs in the in-process loop and in the controller node, so both
compute bit-identical tau from the same inputs.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from controller import ControlOutput, ControllerParams, ControlStep, HullModel, TaskCommand, initial_filter_state


class SwarmController:
    """Holds the Eq. 31 filter state between steps, and the law's arguments that follow from the fleet and dt."""

    def __init__(self, params: ControllerParams, hull_parameters: Mapping[str, np.ndarray], dt_s: float,
                 limits: tuple[np.ndarray, np.ndarray] | None = None):
        """`limits`: each USV's (tau_u_max, tau_r_max) (`Scenario.actuator_limits`); None, the fleet's in `params`."""
        self.params = params
        tau_u_max, tau_r_max = (None, None) if limits is None else limits
        self.hull = HullModel(**{role: np.asarray(v, dtype=float) for role, v in hull_parameters.items()},
                              tau_u_max_n=tau_u_max, tau_r_max_nm=tau_r_max)
        self.dt_s = float(dt_s)
        self._control_step = ControlStep(self.hull, params, self.dt_s)
        self._filter = None

    def reset(self):
        self._filter = None

    def step(self, states: np.ndarray, X_h: np.ndarray, X_h_dot: np.ndarray,
             obstacle_positions: np.ndarray, obstacle_velocities: np.ndarray,
             obstacle_safe_radius_m: np.ndarray, obstacle_avoid_radius_m: np.ndarray) -> ControlOutput:
        """tau for the states (n, 6) in STATE_FIELDS order; advances the filter by one step.

        The obstacle arrays are those of `Scenario.obstacle_arrays` (positions, velocities,
        radii), as the operator sends them.
        """
        eta, nu = states[:, :3], states[:, 3:]
        if self._filter is None:
            self._filter = initial_filter_state(eta)
        out, self._filter = self._control_step(
            eta, nu, TaskCommand(X_h=X_h, X_h_dot=X_h_dot), obstacle_positions, obstacle_safe_radius_m,
            obstacle_avoid_radius_m, self._filter, obstacle_velocities=obstacle_velocities)
        return out
