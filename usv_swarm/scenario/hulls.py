"""The hull sections of a scenario file, `[hull]` and `[hulls.<name>]`: FMU, variable map,
conventions, parameters and the controller's model, and the checks of each used hull's FMU."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any

from plants import (HULL_PARAMETER_ROLES, INITIAL_STATE_ROLES, STATE_ROLES, HullInterface, USV3DOF_INTERFACE,
                    check_hull_fmu)
from plants.fmu_units import hull_fmu_units
from plants.hull import ANGLE_UNITS, FRAMES, SCALED_ROLES
from usv_swarm.scenario.model import BUILTIN_FMU_PREFIX, DEFAULT_HULL, HullSpec
from usv_swarm.scenario.reader import Reader

#: Roles every variable map must name; tau_v and the hull parameters are optional.
REQUIRED_ROLES = ("tau_u", "tau_r", *STATE_ROLES, *INITIAL_STATE_ROLES)
VARIABLE_ROLES = (*REQUIRED_ROLES[:2], "tau_v", *REQUIRED_ROLES[2:], *HULL_PARAMETER_ROLES)
_HULL_NAME = re.compile(r"[A-Za-z0-9_-]+\Z")
#: A hull's own actuator limits, named as the fleet's in [controller]; absent, the fleet's apply.
LIMIT_KEYS = ("tau_u_max_n", "tau_r_max_nm")
_HULL_KEYS = {"fmu", "frame", "angle_unit", "variables", "scale", "parameters", "model", *LIMIT_KEYS}


def _builtin_models() -> list[str]:
    from fmu_build import model_names

    return model_names()


def _variable_map(rd: Reader, raw: Any, path: str) -> dict[str, str]:
    """role -> FMU name: usv3dof's names when the table is absent, else exactly the table."""
    if raw is None:
        return USV3DOF_INTERFACE.names()
    if not isinstance(raw, dict):
        rd.problem(path, raw, "expected a table of role = \"FMU variable name\"")
        return {}
    rd.table(raw, path, set(VARIABLE_ROLES))
    names = {role: rd.string(raw, role, path) for role in VARIABLE_ROLES if role in raw}
    missing = [role for role in REQUIRED_ROLES if role not in raw]
    if missing:
        rd.problems.append(f"{path}: missing roles {', '.join(missing)} (a variable map names every role "
                           f"of {', '.join(REQUIRED_ROLES)}; tau_v and {', '.join(HULL_PARAMETER_ROLES)} "
                           "are optional)")
    return names


def _numbers(rd: Reader, raw: Any, path: str, allowed: set[str] | None, *, positive=False) -> dict[str, float]:
    raw = rd.table(raw, path, allowed if allowed is not None else set(raw if isinstance(raw, dict) else ()))
    return {key: rd.number(raw, key, path, positive=positive) for key in raw
            if allowed is None or key in allowed}


def _hull_from(rd: Reader, raw: Any, name: str, base_dir: Path) -> HullSpec | None:
    """One [hull] or [hulls.<name>] table, its problems recorded.

    None when the FMU or the variable map cannot be known; otherwise the spec, even
    if other keys (parameters, model) have problems, so that its FMU is still checked
    and every problem of the file comes out at once.
    """
    key = "hull" if name == DEFAULT_HULL else f"hulls.{name}"
    before = len(rd.problems)
    raw = rd.table(raw, key, _HULL_KEYS, required=set() if name == DEFAULT_HULL else {"fmu"})
    fmu = rd.string(raw, "fmu", key, default=BUILTIN_FMU_PREFIX + "usv3dof")
    if fmu.startswith(BUILTIN_FMU_PREFIX):
        if fmu[len(BUILTIN_FMU_PREFIX):] not in _builtin_models():
            rd.problem(f"{key}.fmu", fmu, f"no such built-in hull (built-in: {', '.join(_builtin_models())})")
    elif fmu:
        fmu_path = (base_dir / fmu).resolve()
        if not fmu_path.is_file():
            rd.problem(f"{key}.fmu", fmu, f"no such file ({fmu_path})")
        fmu = str(fmu_path)
    frame = rd.string(raw, "frame", key, default="NED")
    if frame and frame not in FRAMES:
        rd.problem(f"{key}.frame", frame, f"expected one of {', '.join(FRAMES)}")
    angle_unit = rd.string(raw, "angle_unit", key, default="rad")
    if angle_unit and angle_unit not in ANGLE_UNITS:
        rd.problem(f"{key}.angle_unit", angle_unit, f"expected one of {', '.join(ANGLE_UNITS)}")
    names = _variable_map(rd, raw.get("variables"), f"{key}.variables")
    scale = _numbers(rd, raw.get("scale", {}), f"{key}.scale", set(SCALED_ROLES))
    for role, factor in scale.items():
        if factor == 0:
            rd.problem(f"{key}.scale.{role}", factor, "must not be 0")
    known = len(rd.problems) == before
    limits = {k: rd.number(raw, k, key, positive=True) for k in LIMIT_KEYS if k in raw}
    parameters = _numbers(rd, raw.get("parameters", {}), f"{key}.parameters", None)
    model = _numbers(rd, raw.get("model", {}), f"{key}.model", set(HULL_PARAMETER_ROLES), positive=True)
    for role in sorted(set(model) & set(names)):
        rd.problem(f"{key}.model.{role}", model[role],
                   f"{role} is also mapped to the FMU's {names[role]!r} in {key}.variables: give it once")
    missing = [role for role in HULL_PARAMETER_ROLES if role not in names and role not in model]
    if missing:
        rd.problems.append(f"{key}: the controller's model has no {', '.join(missing)}: map them to FMU "
                           f"parameters in {key}.variables or give them in {key}.model [SI units]")
    if not known:
        return None
    interface = HullInterface(
        tau_u=names["tau_u"], tau_r=names["tau_r"], tau_v=names.get("tau_v"),
        state=tuple(names[r] for r in STATE_ROLES), initial_state=tuple(names[r] for r in INITIAL_STATE_ROLES),
        parameters={r: names[r] for r in HULL_PARAMETER_ROLES if r in names},
        frame=frame, angle_unit=angle_unit, scale=scale)
    return HullSpec(fmu=fmu, interface=interface, parameters=parameters, model=model, name=name, **limits)


def check_fmu(rd: Reader, hull: HullSpec, given: set[str]) -> HullSpec:
    """The FMU of a hull some USV uses: file, version, kind, validator, every mapped variable,
    the units it declares. The hull back with the conversions those units imply
    (`plants.fmu_units`); `given` are the keys its section has."""
    try:
        path = hull.fmu_path()
    except Exception as exc:  # FmuBuildError, or anything else ensure_fmu runs into
        rd.problem(f"{hull.key}.fmu", hull.fmu, f"cannot build the built-in hull: {exc}")
        return hull
    interface, found_units = hull_fmu_units(path, hull.interface, angle_unit_given="angle_unit" in given)
    hint = "" if "variables" in given else f" (without a {hull.key}.variables table the roles take usv3dof's names)"
    for found in check_hull_fmu(path, interface, hull.parameters) + found_units:
        where = f"{hull.key}.{found.key}"
        value = hull.fmu if found.key == "fmu" else found.value
        rd.problem(where, value, found.message + (hint if found.key.startswith("variables.") else ""))
    return dataclasses.replace(hull, interface=interface)


def hulls_from(rd: Reader, raw: dict, base_dir: Path) -> tuple[dict[str, HullSpec], set[str], dict[str, set[str]]]:
    """The hulls whose FMU and map are known, by name; every hull name defined; the keys each section gives."""
    sections = {DEFAULT_HULL: raw.get("hull", {})}
    named = raw.get("hulls", {})
    if not isinstance(named, dict):
        rd.problem("hulls", named, "expected a table of named hulls, [hulls.<name>]")
        named = {}
    for name, section in named.items():
        if name == DEFAULT_HULL:
            rd.problems.append(f"hulls.{name}: {DEFAULT_HULL!r} is the name of the [hull] section; choose another")
        elif not _HULL_NAME.match(name):
            rd.problems.append(f"hulls.{name}: a hull name has letters, digits, '_' and '-' only")
        else:
            sections[name] = section
    hulls = {}
    for name, section in sections.items():
        hull = _hull_from(rd, section, name, base_dir)
        if hull is not None:
            hulls[name] = hull
    given = {name: set(section) if isinstance(section, dict) else set() for name, section in sections.items()}
    return hulls, set(sections), given


def hull_to_dict(hull: HullSpec) -> dict:
    itf = hull.interface
    out = {"fmu": hull.fmu, "frame": itf.frame, "angle_unit": itf.angle_unit, "variables": itf.names(),
           "scale": dict(itf.scale), "parameters": dict(hull.parameters), "model": dict(hull.model)}
    # Only the limits the file gave: a hull without them keeps the scenario.toml it had.
    out.update({k: getattr(hull, k) for k in LIMIT_KEYS if getattr(hull, k) is not None})
    return out
