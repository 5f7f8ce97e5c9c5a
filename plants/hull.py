"""Which variable of a hull model plays which role."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

#: The hull parameters of Eq. 1: inertia with added mass (m11, m22 [kg], m33 [kg.m2])
#: and linear damping (du, dv [kg/s], dr [kg.m2/s]).
HULL_PARAMETER_ROLES = ("m11", "m22", "m33", "du", "dv", "dr")


@dataclass(frozen=True)
class HullInterface:
    """Names of a hull FMU's variables for each role the co-simulation needs.

    Inputs are the body-frame surge force and yaw moment (and an optional sway
    force, held at zero: the hulls are underactuated); outputs are the NED
    pose and body velocities; `parameters` and `initial_state` name the
    variables that set the hull model and the start state before initialisation.
    """

    tau_u: str
    tau_r: str
    tau_v: str | None
    state: tuple[str, str, str, str, str, str]
    initial_state: tuple[str, str, str, str, str, str]
    parameters: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self):
        unknown = set(self.parameters) - set(HULL_PARAMETER_ROLES)
        if unknown:
            raise ValueError(f"hull interface: unknown parameter roles {sorted(unknown)}; "
                             f"known roles are {HULL_PARAMETER_ROLES}")
        object.__setattr__(self, "parameters", MappingProxyType(dict(self.parameters)))


#: The project's own hull FMU, `fmu_build/usv3dof`.
USV3DOF_INTERFACE = HullInterface(
    tau_u="tau_u",
    tau_r="tau_r",
    tau_v="tau_v",
    state=("x", "y", "psi", "u", "v", "r"),
    initial_state=("x0", "y0", "psi0", "u0", "v0", "r0"),
    parameters={role: role for role in HULL_PARAMETER_ROLES},
)
