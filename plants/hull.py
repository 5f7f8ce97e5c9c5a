"""Which variable of a hull model plays which role, and how its conventions differ from ours.

The project's conventions (`plants.base.STATE_FIELDS`): NED earth frame (x north,
y east, heading psi from north towards east), body frame x forward, y to
starboard, z down (so r and tau_r are positive clockwise seen from above),
radians and SI units. A hull FMU may use others; `HullInterface` converts:

project value -> frame -> angle unit -> scale -> FMU value, and back in reverse.

- ``frame = "ENU"``: the FMU's x is east, y north, psi from east counter-clockwise,
  and its body y axis points to port (z up), so v, r, tau_v and tau_r change sign:
  x_fmu = y, y_fmu = x, psi_fmu = pi/2 - psi, v_fmu = -v, r_fmu = -r,
  tau_r_fmu = -tau_r (u and tau_u are unchanged; tau_v, held at zero, would flip too).
- ``angle_unit = "deg"``: psi in degrees and r in degrees per second (tau_r stays in N.m).
- ``scale[role]``: FMU value = scale x value, for an FMU in other units (kN: 1e-3).

The initial-state parameters (x0 .. r0) are converted like their states; the hull
parameters (m11 .. dr) only by their scale, as diagonal M and D do not change
under the frame change, and the FMU must state them per radian.

An interface converts exactly as it says; the scenario loader fills `angle_unit` and
`scale` from the units the FMU declares, and refuses those that contradict them
(`plants.fmu_units`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

#: The hull parameters of Eq. 1: inertia with added mass (m11, m22 [kg], m33 [kg.m2])
#: and linear damping (du, dv [kg/s], dr [kg.m2/s]).
HULL_PARAMETER_ROLES = ("m11", "m22", "m33", "du", "dv", "dr")
#: The outputs, in `plants.base.STATE_FIELDS` order, and the parameters they start from.
STATE_ROLES = ("x", "y", "psi", "u", "v", "r")
INITIAL_STATE_ROLES = ("x0", "y0", "psi0", "u0", "v0", "r0")
#: Roles that take a scale factor; an initial-state parameter takes its state's, and
#: tau_v needs none, as it is held at zero.
SCALED_ROLES = ("tau_u", "tau_r", *STATE_ROLES, *HULL_PARAMETER_ROLES)
FRAMES = ("NED", "ENU")
ANGLE_UNITS = ("rad", "deg")


@dataclass(frozen=True)
class HullInterface:
    """Names of a hull FMU's variables for each role the co-simulation needs, and its conventions.

    Inputs are the body-frame surge force and yaw moment (and an optional sway
    force, held at zero: the hulls are underactuated); outputs are the pose and
    body velocities; `parameters` and `initial_state` name the variables that set
    the hull model and the start state before initialisation. `parameters` may
    name fewer than all of `HULL_PARAMETER_ROLES`: the controller then needs the
    others from elsewhere (the scenario's ``model`` table).
    """

    tau_u: str
    tau_r: str
    tau_v: str | None
    state: tuple[str, str, str, str, str, str]
    initial_state: tuple[str, str, str, str, str, str]
    parameters: Mapping[str, str] = field(default_factory=dict)
    frame: str = "NED"
    angle_unit: str = "rad"
    scale: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self):
        unknown = set(self.parameters) - set(HULL_PARAMETER_ROLES)
        if unknown:
            raise ValueError(f"hull interface: unknown parameter roles {sorted(unknown)}; "
                             f"known roles are {HULL_PARAMETER_ROLES}")
        if self.frame not in FRAMES:
            raise ValueError(f"hull interface: frame must be one of {FRAMES}, got {self.frame!r}")
        if self.angle_unit not in ANGLE_UNITS:
            raise ValueError(f"hull interface: angle_unit must be one of {ANGLE_UNITS}, got {self.angle_unit!r}")
        unknown = set(self.scale) - set(SCALED_ROLES)
        if unknown:
            raise ValueError(f"hull interface: unknown scale roles {sorted(unknown)}; known roles are {SCALED_ROLES}")
        for role, factor in self.scale.items():
            if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor != 0):
                raise ValueError(f"hull interface: scale of {role} must be a finite non-zero number, got {factor!r}")
        object.__setattr__(self, "parameters", MappingProxyType(dict(self.parameters)))
        object.__setattr__(self, "scale", MappingProxyType({r: float(f) for r, f in self.scale.items()}))

    def names(self) -> dict[str, str]:
        """Every mapped role -> the FMU variable's name."""
        names = {"tau_u": self.tau_u, "tau_r": self.tau_r}
        if self.tau_v is not None:
            names["tau_v"] = self.tau_v
        names.update(zip(STATE_ROLES, self.state))
        names.update(zip(INITIAL_STATE_ROLES, self.initial_state))
        names.update(self.parameters)
        return names

    @property
    def is_identity(self) -> bool:
        """True when the FMU's conventions are the project's: no conversion at all."""
        return self.frame == "NED" and self.angle_unit == "rad" and all(f == 1.0 for f in self.scale.values())

    def _state_scale(self) -> np.ndarray:
        return np.array([self.scale.get(role, 1.0) for role in STATE_ROLES])

    def state_to_fmu(self, state: np.ndarray) -> np.ndarray:
        """States (k, 6) in STATE_FIELDS order -> the FMU's values of the state roles, (k, 6)."""
        out = np.array(state, dtype=float)
        if self.frame == "ENU":
            out[:, [0, 1]] = out[:, [1, 0]]
            out[:, 2] = 0.5 * math.pi - out[:, 2]
            out[:, [4, 5]] = -out[:, [4, 5]]
        if self.angle_unit == "deg":
            out[:, [2, 5]] = np.degrees(out[:, [2, 5]])
        if self.scale:
            out *= self._state_scale()
        return out

    def state_from_fmu(self, values: np.ndarray) -> np.ndarray:
        """The FMU's values of the state roles (k, 6) -> states in STATE_FIELDS order, a new array."""
        out = np.array(values, dtype=float)
        if self.scale:
            out /= self._state_scale()
        if self.angle_unit == "deg":
            out[:, [2, 5]] = np.radians(out[:, [2, 5]])
        if self.frame == "ENU":
            out[:, [0, 1]] = out[:, [1, 0]]
            out[:, 2] = 0.5 * math.pi - out[:, 2]
            out[:, [4, 5]] = -out[:, [4, 5]]
        return out

    def tau_to_fmu(self, tau: np.ndarray) -> np.ndarray:
        """Body forces (k, 2) = (tau_u [N], tau_r [N.m]) -> the FMU's values of tau_u and tau_r."""
        if self.is_identity:
            return tau
        out = np.array(tau, dtype=float)
        if self.frame == "ENU":
            out[:, 1] = -out[:, 1]
        return out * np.array([self.scale.get("tau_u", 1.0), self.scale.get("tau_r", 1.0)])

    def parameter_from_fmu(self, role: str, value):
        """A hull parameter (m11 .. dr) read from the FMU -> SI."""
        return value / self.scale.get(role, 1.0)

    def parameter_to_fmu(self, role: str, value):
        """A hull parameter (m11 .. dr) in SI -> the FMU's value."""
        return value * self.scale.get(role, 1.0)


#: The project's own hull FMU, `fmu_build/usv3dof`.
USV3DOF_INTERFACE = HullInterface(
    tau_u="tau_u",
    tau_r="tau_r",
    tau_v="tau_v",
    state=STATE_ROLES,
    initial_state=INITIAL_STATE_ROLES,
    parameters={role: role for role in HULL_PARAMETER_ROLES},
)
