"""The plant side of the co-simulation: hull models stepped in time.

A *plant* hosts one or more vehicles and offers one call order:
``setup`` (again to reset) -> any number of ``step`` / ``state`` -> ``close``.
`FmuPlant` implements it on FMI 2.0 and 3.0 co-simulation FMUs through fmpy,
`CompositePlant` joins plants of different hull models into one, `plants.process.ProcessPlant`
runs an `FmuPlant` in a child process (for FMUs that embed Python).
"""

from plants.base import Plant, PlantError, STATE_FIELDS
from plants.hull import (HULL_PARAMETER_ROLES, INITIAL_STATE_ROLES, STATE_ROLES, HullInterface,
                         USV3DOF_INTERFACE)
from plants.fmu import FmuPlant
from plants.fmu_check import HullFmuProblem, check_hull_fmu
from plants.fmu_exporters import HullFmuWarning
from plants.composite import CompositePlant
from plants.conformance import check_plant_conformance

__all__ = [
    "Plant",
    "PlantError",
    "STATE_FIELDS",
    "HULL_PARAMETER_ROLES",
    "STATE_ROLES",
    "INITIAL_STATE_ROLES",
    "HullInterface",
    "USV3DOF_INTERFACE",
    "FmuPlant",
    "HullFmuProblem",
    "check_hull_fmu",
    "HullFmuWarning",
    "CompositePlant",
    "check_plant_conformance",
]
