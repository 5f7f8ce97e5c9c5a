"""The plant side of the co-simulation: hull models stepped in time.

A *plant* hosts one or more vehicles and offers one call order:
``setup`` (again to reset) -> any number of ``step`` / ``state`` -> ``close``.
`FmuPlant` implements it on FMI 2.0 co-simulation FMUs through fmpy.
"""

from plants.base import Plant, PlantError, STATE_FIELDS
from plants.hull import HULL_PARAMETER_ROLES, HullInterface, USV3DOF_INTERFACE
from plants.fmu import FmuPlant
from plants.conformance import check_plant_conformance

__all__ = [
    "Plant",
    "PlantError",
    "STATE_FIELDS",
    "HULL_PARAMETER_ROLES",
    "HullInterface",
    "USV3DOF_INTERFACE",
    "FmuPlant",
    "check_plant_conformance",
]
