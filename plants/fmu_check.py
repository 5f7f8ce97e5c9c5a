"""Can an FMU serve as a hull? Answered from its files alone, without instantiating anything.

`check_hull_fmu` gives every reason at once (the scenario loader reports them);
`variable_problems` is the part `plants.fmu.FmuPlant` repeats on the FMU it opens.
"""

from __future__ import annotations

import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import fmpy
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from plants.fmu_exporters import HullFmuWarning, known_defect
from plants.hull import HULL_PARAMETER_ROLES, INITIAL_STATE_ROLES, STATE_ROLES, HullInterface

#: The Real type's name per FMI version.
_REAL_TYPES = {"2.0": "Real", "3.0": "Float64"}
#: The binaries/ sub-folder of this machine per FMI version.
_PLATFORMS = {"2.0": fmpy.platform, "3.0": fmpy.platform_tuple}


@dataclass(frozen=True)
class HullFmuProblem:
    """Why an FMU cannot serve as a hull.

    `key` is ``"fmu"`` (the file, its FMI version and kind, fmpy's validator),
    ``"variables.<role>"`` (the variable a role is mapped to) or
    ``"parameters.<name>"`` (a parameter value to set); `value` is what that key
    holds (the path, or the variable's name).
    """

    key: str
    value: str
    message: str


def _wanted_variables(interface: HullInterface) -> list[tuple[str, str, tuple[str, ...]]]:
    """(role, FMU name, allowed causalities) of every mapped role."""
    wanted = [("tau_u", interface.tau_u, ("input",)), ("tau_r", interface.tau_r, ("input",))]
    if interface.tau_v is not None:
        wanted.append(("tau_v", interface.tau_v, ("input",)))
    wanted += [(role, name, ("output",)) for role, name in zip(STATE_ROLES, interface.state)]
    wanted += [(role, name, ("parameter",)) for role, name in zip(INITIAL_STATE_ROLES, interface.initial_state)]
    # The controller only reads the hull parameters: one the FMU computes will do.
    wanted += [(role, name, ("parameter", "calculatedParameter")) for role, name in interface.parameters.items()]
    return wanted


def variable_problems(md, interface: HullInterface, parameter_values: Mapping[str, float], *,
                       check_values: bool) -> list[HullFmuProblem]:
    real = _REAL_TYPES.get(md.fmiVersion, "Real")
    variables = {v.name: v for v in md.modelVariables}
    problems = []

    def check(key, name, causalities):
        var = variables.get(name)
        if var is None:
            what = f"parameter {name!r} is not a variable of the FMU" if key.startswith("parameters.") \
                else f"variable {name!r} is missing"
            problems.append(HullFmuProblem(key, name, what))
        elif var.causality not in causalities:
            problems.append(HullFmuProblem(key, name, f"variable {name!r} has causality {var.causality!r}, "
                                                      f"expected {' or '.join(map(repr, causalities))}"))
        elif var.type != real:
            problems.append(HullFmuProblem(key, name, f"variable {name!r} is of type {var.type}, expected {real}"))
        elif getattr(var, "dimensions", None):
            problems.append(HullFmuProblem(key, name, f"variable {name!r} is an array, expected a scalar"))
        else:
            return var
        return None

    roles_of = {}
    for role, name, causalities in _wanted_variables(interface):
        roles_of.setdefault(name, []).append(role)
        var = check(f"variables.{role}", name, causalities)
        if check_values and var is not None and role in HULL_PARAMETER_ROLES:
            start = parameter_values.get(name, var.start)
            value = None if start is None else interface.parameter_from_fmu(role, float(start))
            if value is None or not value > 0:
                scaled = f" ({value!r} after its scale)" if role in interface.scale else ""
                problems.append(HullFmuProblem(f"variables.{role}", name, f"{name} = {start!r}{scaled}: "
                                                                          "hull masses and damping must be > 0"))
    for name, roles in roles_of.items():
        if len(roles) > 1:
            problems.append(HullFmuProblem(f"variables.{roles[1]}", name,
                                           f"{name!r} is mapped to several roles: {', '.join(roles)}"))
    initial = dict(zip(interface.initial_state, INITIAL_STATE_ROLES))
    for name in parameter_values:
        if name in initial:
            problems.append(HullFmuProblem(f"parameters.{name}", name,
                                           f"{name!r} holds the initial state ({initial[name]}), which comes "
                                           "from each [[usv]] entry"))
        else:
            check(f"parameters.{name}", name, ("parameter",))
    return problems


def check_hull_fmu(fmu_path: str | Path, interface: HullInterface,
                   parameter_values: Mapping[str, float] | None = None) -> list[HullFmuProblem]:
    """Every reason `fmu_path` cannot serve as a hull with `interface`; empty when it can.

    Checked without loading the binary: the FMI version (2.0 or 3.0) and kind
    (co-simulation), a binary for this platform, fmpy's validator (a finding that is a
    known defect of the FMU's exporter, `plants.fmu_exporters`, is a `HullFmuWarning`
    instead), every mapped variable (present, scalar, Real or Float64, causality:
    inputs for tau, outputs for the state, parameters for the initial state and the
    values to set), each variable mapped to one role only, and hull parameters > 0
    after their scale. The declared units are `plants.fmu_units`' question.
    """
    parameter_values = parameter_values or {}
    path = str(fmu_path)
    try:
        # Not validated here: the validator's findings are reported one by one below.
        md = read_model_description(path, validate=False)
    except Exception as exc:  # fmpy raises bare Exceptions for unreadable files
        return [HullFmuProblem("fmu", path, f"cannot read the FMU's modelDescription.xml: {exc}")]
    problems = []
    if md.fmiVersion not in _REAL_TYPES:
        return [HullFmuProblem("fmu", path, f"FMI version {md.fmiVersion}: hulls must be FMI 2.0 or 3.0")]
    if md.coSimulation is None:
        kinds = [k for k, v in (("model exchange", md.modelExchange),
                                ("scheduled execution", getattr(md, "scheduledExecution", None))) if v]
        problems.append(HullFmuProblem("fmu", path, "not a co-simulation FMU (it offers "
                                       f"{' and '.join(kinds) or 'no interface'}); hulls must be co-simulation"))
    else:
        binary = f"binaries/{_PLATFORMS[md.fmiVersion]}/{md.coSimulation.modelIdentifier}{fmpy.sharedLibraryExtension}"
        with zipfile.ZipFile(path) as zf:
            if binary not in zf.namelist():
                problems.append(HullFmuProblem("fmu", path, f"no binary for this platform ({binary})"))
    for finding in validate_fmu(path):
        defect = known_defect(md.generationTool, finding)
        if defect is None:
            problems.append(HullFmuProblem("fmu", path, f"fmpy's validator: {finding}"))
        else:
            warnings.warn(HullFmuWarning(f"{path}: accepted despite fmpy's validator ({finding}): {defect.name}, "
                                         f"a known defect of {md.generationTool}; harmless for a hull, as "
                                         f"{defect.harmless}"), stacklevel=2)
    return problems + variable_problems(md, interface, parameter_values, check_values=True)
