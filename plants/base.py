"""The plant interface that every hull implementation offers."""

from __future__ import annotations

import abc

import numpy as np

#: Columns of a plant's state array, NED frame: x north [m], y east [m],
#: psi heading from north towards east [rad], u surge [m/s], v sway [m/s], r yaw rate [rad/s].
STATE_FIELDS = ("x", "y", "psi", "u", "v", "r")


class PlantError(RuntimeError):
    """A plant failed or refused a call; names the vehicle, the time and the model's log."""

    def __init__(self, message: str, *, vehicle_id: int | None = None,
                 time_s: float | None = None, log: str = ""):
        where = []
        if vehicle_id is not None:
            where.append(f"USV {vehicle_id}")
        if time_s is not None:
            where.append(f"t = {time_s:.6g} s")
        text = (", ".join(where) + ": " if where else "") + message
        if log:
            text += f"\nFMU log:\n{log}"
        super().__init__(text)
        self.vehicle_id = vehicle_id
        self.time_s = time_s
        self.log = log


class Plant(abc.ABC):
    """A batch of vehicles advanced together by a fixed communication step.

    Call order: `setup` (calling it again resets the plant), then any number of
    `step` and `state`, then `close`. Every failing call raises `PlantError`.
    """

    #: The vehicles this plant hosts, in the row order of `state` and `step`.
    vehicle_ids: tuple[int, ...]

    @abc.abstractmethod
    def setup(self, initial_state: np.ndarray, start_time_s: float = 0.0) -> None:
        """(Re)initialise every vehicle from `initial_state`, shape (k, 6) in `STATE_FIELDS` order."""

    @abc.abstractmethod
    def step(self, tau: np.ndarray, dt_s: float) -> None:
        """Hold `tau` (k, 2) = (tau_u [N], tau_r [N.m]) for `dt_s` seconds and advance."""

    @abc.abstractmethod
    def state(self) -> np.ndarray:
        """Current state, a new (k, 6) array in `STATE_FIELDS` order."""

    @property
    @abc.abstractmethod
    def time_s(self) -> float:
        """Simulation time of the current state [s]."""

    @abc.abstractmethod
    def hull_parameters(self) -> dict[str, np.ndarray]:
        """The model of each vehicle's hull the controller uses: role (m11 .. dr) -> (k,) array, SI.

        Eq. 1's diagonal M and linear D. An FMU plant reads each role from the FMU
        after `setup` where its interface maps one, else reports the value it was
        given (a hull with quadratic damping gets an equivalent linear D there).
        """

    @abc.abstractmethod
    def close(self) -> None:
        """Release the plant's resources; no call is valid afterwards."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
