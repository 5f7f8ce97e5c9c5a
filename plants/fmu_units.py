"""The units a hull FMU declares for its mapped variables, and the conversion they imply.

FMI 2.0 and 3.0 give a Real (Float64) variable a unit, by its ``unit`` attribute or through
its ``declaredType``; ``UnitDefinitions`` define a unit by SI base-unit exponents and a
factor: value in SI = factor x value in the unit (+ offset). `resolve_declared_units` turns
those of the mapped variables into the hull interface's own conversions:

- a role whose conversion the scenario does not give (no ``scale`` for it; for psi and r
  also no ``angle_unit``) takes the FMU's: ``angle_unit = "deg"`` when the heading (or, without
  a unit on the heading, the yaw rate) is in degrees, and a ``scale`` for any other factor
  (kN: scale 1e-3);
- a role whose conversion the scenario gives must agree with the FMU's declaration: a
  conflict (``angle_unit = "deg"`` for a heading declared in rad, or the reverse) is a
  problem naming the FMU, the variable and both units;
- a variable without a unit is left as the scenario says, so an FMU that declares none
  runs exactly as before.

Rad is left out when quantities are compared: exporters differ on whether an angle, a yaw
rate or a yaw damping carries it. Factors agree within `REL_TOL`: exporters round pi/180.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from plants.fmu_check import HullFmuProblem
from plants.hull import HULL_PARAMETER_ROLES, INITIAL_STATE_ROLES, STATE_ROLES, HullInterface

#: Two factors this close are the same unit (0.0174533 for pi/180 passes; kN against N does not).
REL_TOL = 1e-3
DEG = math.pi / 180.0

#: Each quantity a role has: its SI unit and its (kg, m, s) exponents.
QUANTITIES = {
    "force": ("N", (1, 1, -2)),
    "moment": ("N.m", (1, 2, -2)),
    "length": ("m", (0, 1, 0)),
    "angle": ("rad", (0, 0, 0)),
    "speed": ("m/s", (0, 1, -1)),
    "angular rate": ("rad/s", (0, 0, -1)),
    "mass": ("kg", (1, 0, 0)),
    "moment of inertia": ("kg.m2", (1, 2, 0)),
    "linear damping": ("kg/s", (1, 0, -1)),
    "yaw damping": ("kg.m2/s", (1, 2, -1)),
}
ROLE_QUANTITY = {"tau_u": "force", "tau_r": "moment", "x": "length", "y": "length", "psi": "angle",
                 "u": "speed", "v": "speed", "r": "angular rate", "m11": "mass", "m22": "mass",
                 "m33": "moment of inertia", "du": "linear damping", "dv": "linear damping", "dr": "yaw damping"}
#: Units read by name when the modelDescription names a unit without defining its base units
#: (allowed by FMI): name -> (quantity, factor to SI).
KNOWN_UNITS = {
    "N": ("force", 1.0), "kN": ("force", 1e3), "MN": ("force", 1e6),
    "N.m": ("moment", 1.0), "Nm": ("moment", 1.0), "kN.m": ("moment", 1e3), "kNm": ("moment", 1e3),
    "m": ("length", 1.0), "km": ("length", 1e3),
    "rad": ("angle", 1.0), "deg": ("angle", DEG),
    "m/s": ("speed", 1.0), "km/h": ("speed", 1 / 3.6), "kn": ("speed", 1852 / 3600),
    "rad/s": ("angular rate", 1.0), "deg/s": ("angular rate", DEG),
    "kg": ("mass", 1.0), "t": ("mass", 1e3),
    "kg.m2": ("moment of inertia", 1.0), "kg/s": ("linear damping", 1.0), "kg.m2/s": ("yaw damping", 1.0),
}
_ANGLE_ROLES = ("psi", "r")


@dataclass(frozen=True)
class DeclaredUnit:
    """A variable's unit: its name, SI value = `factor` x value, and its quantity (None: not one
    of `QUANTITIES`, or not knowable: neither defined by base units nor in `KNOWN_UNITS`)."""

    name: str
    factor: float
    quantity: str | None
    why_unknown: str = ""


def _unit_of(md, variable) -> DeclaredUnit | None:
    name = variable.unit or (variable.declaredType.unit if variable.declaredType is not None else None)
    if not name:
        return None
    definition = next((u for u in md.unitDefinitions if u.name == name), None)
    base = definition.baseUnit if definition is not None else None
    if base is None:
        if name in KNOWN_UNITS:
            return DeclaredUnit(name, KNOWN_UNITS[name][1], KNOWN_UNITS[name][0])
        return DeclaredUnit(name, 1.0, None, "the modelDescription gives it no base units and it is none of "
                                             f"{', '.join(KNOWN_UNITS)}")
    if base.offset or any((base.A, base.K, base.mol, base.cd)):
        return DeclaredUnit(name, base.factor, None, "it has an offset or base units other than kg, m, s, rad")
    exponents = (base.kg, base.m, base.s)
    quantity = next((q for q, (_, e) in QUANTITIES.items() if e == exponents), None)
    return DeclaredUnit(name, base.factor, quantity,
                        "" if quantity else f"its base units kg^{base.kg} m^{base.m} s^{base.s} are no hull quantity")


def _same(a: float, b: float) -> bool:
    return abs(a - b) <= REL_TOL * max(abs(a), abs(b))


def _describe(factor: float, quantity: str) -> str:
    si = QUANTITIES[quantity][0]
    if quantity in ("angle", "angular rate") and _same(factor, DEG):
        return "deg" if quantity == "angle" else "deg/s"
    return si if _same(factor, 1.0) else f"{factor:g} {si}"


def _unit_text(unit: DeclaredUnit, quantity: str) -> str:
    """'kN' as it is; a unit whose name does not say what it is, with its meaning: 'kilonewton' (1000 N)."""
    meaning = _describe(unit.factor, quantity)
    return repr(unit.name) if meaning == unit.name else f"{unit.name!r} ({meaning})"


def resolve_declared_units(md, interface: HullInterface, *, angle_unit_given: bool,
                           fmu: str) -> tuple[HullInterface, list[HullFmuProblem]]:
    """The interface with the conversions the FMU's declared units imply, and every conflict.

    `md` is the FMU's model description (fmpy), `fmu` its path for the messages;
    `angle_unit_given` says whether the scenario set ``angle_unit`` (else its "rad" is a default
    the FMU's units may replace). Variables the FMU lacks are left to `variable_problems`.
    """
    variables = {v.name: v for v in md.modelVariables}
    names = interface.names()
    problems: list[HullFmuProblem] = []
    groups = {"tau_u": ["tau_u"], "tau_r": ["tau_r"],
              **{s: [s, s0] for s, s0 in zip(STATE_ROLES, INITIAL_STATE_ROLES)},
              **{p: [p] for p in HULL_PARAMETER_ROLES if p in names}}
    declared: dict[str, tuple[str, DeclaredUnit]] = {}  # conversion role -> (first variable with a unit, its unit)
    for role, members in groups.items():
        quantity = ROLE_QUANTITY[role]
        for member in members:
            var = variables.get(names[member])
            unit = _unit_of(md, var) if var is not None else None
            if unit is None:
                continue
            where = f"the FMU {fmu} declares {var.name!r} ({member}) in {unit.name!r}"
            if unit.quantity is None:
                problems.append(HullFmuProblem(f"variables.{member}", var.name,
                                               f"{where}, a unit usv-swarm cannot convert: {unit.why_unknown}"))
            elif unit.quantity != quantity:
                problems.append(HullFmuProblem(f"variables.{member}", var.name,
                                               f"{where}, a {unit.quantity}; the role {member} is a {quantity} "
                                               f"[{QUANTITIES[quantity][0]}]"))
            elif role not in declared:
                declared[role] = (var.name, unit)
            elif not _same(unit.factor, declared[role][1].factor):
                first, first_unit = declared[role]
                problems.append(HullFmuProblem(f"variables.{member}", var.name,
                                               f"{where} but {first!r} ({role}) in {first_unit.name!r}: the "
                                               "initial state takes its state's conversion, so both need one unit"))
    angle_unit = interface.angle_unit
    if not angle_unit_given:
        angle = declared.get("psi") or declared.get("r")
        angle_unit = "deg" if angle is not None and _same(angle[1].factor, DEG) else "rad"
    scale = dict(interface.scale)
    for role, (name, unit) in declared.items():
        a = DEG if role in _ANGLE_ROLES and angle_unit == "deg" else 1.0
        if role in interface.scale or (role in _ANGLE_ROLES and angle_unit_given):
            given = a / abs(interface.scale.get(role, 1.0))
            if not _same(given, unit.factor):
                key, value = (f"scale.{role}", interface.scale[role]) if role in interface.scale \
                    else ("angle_unit", angle_unit)
                problems.append(HullFmuProblem(key, value, (
                    f"the FMU {fmu} declares {name!r} ({role}) in {_unit_text(unit, ROLE_QUANTITY[role])}, "
                    f"but {key} = {value!r} converts it "
                    f"from {_describe(given, ROLE_QUANTITY[role])}: leave {key} out to take the FMU's unit, "
                    "or correct it")))
        elif not _same(a, unit.factor):
            scale[role] = a / unit.factor
    return dataclasses.replace(interface, angle_unit=angle_unit, scale=scale), problems


def hull_fmu_units(fmu_path, interface: HullInterface, *,
                   angle_unit_given: bool) -> tuple[HullInterface, list[HullFmuProblem]]:
    """`resolve_declared_units` on the FMU file; an unreadable file is left to `check_hull_fmu` to report."""
    from fmpy import read_model_description

    try:
        md = read_model_description(str(fmu_path), validate=False)
    except Exception:  # fmpy raises bare Exceptions; check_hull_fmu reports this one
        return interface, []
    return resolve_declared_units(md, interface, angle_unit_given=angle_unit_given, fmu=str(fmu_path))
