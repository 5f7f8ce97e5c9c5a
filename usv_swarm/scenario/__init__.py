"""Scenario files: TOML in, typed immutable objects out, validated as a whole (docs/scenarios.md).

`usv_swarm.scenario.loader` reads a file (`load_scenario`, `parse_scenario`) and writes one back
(`scenario_to_dict`); `model` holds the types, `reader` the checks of single values, `hulls` the
hull sections and their FMUs, `preflight` the limits a run must keep. Every problem of a file is
collected and reported at once in one `ScenarioError`, naming the file, the key path and the value.

The names below load on first use: `usv-swarm --help` reads `preflight`'s limits, and importing this
package must not import the controller and the plants for that (seconds of scipy and numba).
"""

from __future__ import annotations

import importlib

__all__ = ['BUILTIN_FMU_PREFIX', 'DEFAULT_HULL', 'HullSpec', 'ObstacleSpec', 'OperatorSpec', 'PLANT_KINDS', 'RunSpec', 'Scenario', 'ScenarioError', 'Track', 'UsvSpec', 'load_geo_origin', 'load_scenario', 'parse_scenario', 'read_toml', 'scenario_to_dict']


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module("usv_swarm.scenario.loader"), name)
    raise AttributeError(f"module 'usv_swarm.scenario' has no attribute {name!r}")
