"""Read and check a model's variable table (``<model>/variables.toml``).

The table is the one place a model's variables are written down; `_codegen`
turns it into the C header and modelDescription.xml.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from ._errors import FmuBuildError

CAUSALITIES = ("input", "output", "parameter")
FMI_VERSIONS = ("2.0", "3.0")
SI_BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_MODEL_KEYS = {"identifier", "description", "max_step", "default_experiment", "fmi_version"}
_DERIVED_MODEL_KEYS = {"identifier", "description", "fmi_version", "derive_from"}
_EXPERIMENT_KEYS = {"start_time", "stop_time", "step_size"}
_VARIABLE_KEYS = {"name", "causality", "unit", "description", "start", "start_from", "positive"}
_TOP_KEYS = {"model", "units", "variables"}
_DERIVED_TOP_KEYS = {"model", "rename"}


@dataclass(frozen=True)
class Variable:
    """One Real variable; `value_reference` is its position in the table."""

    name: str
    value_reference: int
    causality: str
    unit: str
    description: str
    start: float | None
    start_from: str | None
    positive: bool


@dataclass(frozen=True)
class VariableTable:
    """A checked table: `variables` in value-reference order, `units` maps a unit
    name to its SI base-unit exponents (and an optional ``factor``: value in SI =
    factor x value in the unit), `max_step` names the sub-step parameter.

    `c_sources` is the model folder whose C files are compiled (the table's own
    folder, or the one it derives from); `aliases` maps each name the C code uses
    to the variable's name in this FMU (empty unless the table renames);
    `tables` lists every table file read, for the build's digest.
    """

    identifier: str
    description: str
    fmi_version: str
    max_step: str
    default_experiment: dict[str, float]
    units: dict[str, dict[str, float]]
    variables: tuple[Variable, ...]
    c_sources: Path
    aliases: dict[str, str]
    tables: tuple[Path, ...]

    @property
    def states(self) -> tuple[Variable, ...]:
        return tuple(v for v in self.variables if v.causality == "output")


def _refuse_unknown(where: str, given: dict, allowed: set[str]) -> None:
    unknown = sorted(set(given) - allowed)
    if unknown:
        raise FmuBuildError(f"{where}: unknown keys {unknown}; allowed are {sorted(allowed)}")


def _finite_number(where: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FmuBuildError(f"{where}: must be a finite number, got {value!r}")
    return float(value)


def _read(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise FmuBuildError(f"{path}: {e}") from e


def _fmi_version(path: Path, model: dict) -> str:
    version = model.get("fmi_version", "2.0")
    if version not in FMI_VERSIONS:
        raise FmuBuildError(f"{path} [model]: fmi_version must be one of {FMI_VERSIONS}, got {version!r}")
    return version


def load_table(path: Path) -> VariableTable:
    """Parse and check ``path``; raise `FmuBuildError` naming the file and the entry.

    A table with ``[model] derive_from = "<model>"`` takes the variables, units,
    max_step, default experiment and C sources of that sibling model folder,
    optionally renaming variables (``[rename] old = "new"``).
    """
    data = _read(path)
    model = data.get("model", {})
    if isinstance(model, dict) and "derive_from" in model:
        return _load_derived(path, data)
    _refuse_unknown(str(path), data, _TOP_KEYS)

    _refuse_unknown(f"{path} [model]", model, _MODEL_KEYS)
    for key in ("identifier", "description", "max_step"):
        if not isinstance(model.get(key), str):
            raise FmuBuildError(f"{path} [model]: '{key}' (a string) is required")
    fmi_version = _fmi_version(path, model)
    experiment = model.get("default_experiment", {})
    _refuse_unknown(f"{path} [model.default_experiment]", experiment, _EXPERIMENT_KEYS)
    experiment = {k: _finite_number(f"{path} [model.default_experiment] {k}", v) for k, v in experiment.items()}

    units = data.get("units", {})
    for unit, exponents in units.items():
        if not isinstance(exponents, dict):
            raise FmuBuildError(f"{path} [units] {unit!r}: must be a table of SI base-unit exponents")
        _refuse_unknown(f"{path} [units] {unit!r}", exponents, {*SI_BASE_UNITS, "factor"})
        if not all(isinstance(e, int) and not isinstance(e, bool) for k, e in exponents.items() if k != "factor"):
            raise FmuBuildError(f"{path} [units] {unit!r}: exponents must be integers")
        if "factor" in exponents and not _finite_number(f"{path} [units] {unit!r} factor", exponents["factor"]) > 0:
            raise FmuBuildError(f"{path} [units] {unit!r}: factor must be > 0")

    rows = data.get("variables", [])
    if not rows or not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
        raise FmuBuildError(f"{path}: the variables must be a non-empty array of tables, [[variables]]")
    variables = []
    for vr, row in enumerate(rows):
        where = f"{path} [[variables]] #{vr} ({row.get('name', '?')})"
        _refuse_unknown(where, row, _VARIABLE_KEYS)
        name, causality, unit = row.get("name"), row.get("causality"), row.get("unit")
        if not isinstance(name, str) or not _IDENTIFIER.match(name):
            raise FmuBuildError(f"{where}: name must be a C identifier, got {name!r}")
        if causality not in CAUSALITIES:
            raise FmuBuildError(f"{where}: causality must be one of {CAUSALITIES}, got {causality!r}")
        if unit not in units:
            raise FmuBuildError(f"{where}: unit {unit!r} is not defined in [units]")
        positive = row.get("positive", False)
        if not isinstance(positive, bool) or (positive and causality != "parameter"):
            raise FmuBuildError(f"{where}: 'positive' is a boolean and only parameters have it")
        if causality == "output":
            # The shared C code computes outputs only as RK4 states.
            if "start" in row or not isinstance(row.get("start_from"), str):
                raise FmuBuildError(f"{where}: an output is a state: give 'start_from' (its initial-value "
                                    "parameter) and no 'start'")
            start = None
        else:
            if "start_from" in row or "start" not in row:
                raise FmuBuildError(f"{where}: an {causality} needs 'start' and takes no 'start_from'")
            start = _finite_number(f"{where} start", row["start"])
        variables.append(Variable(name=name, value_reference=vr, causality=causality, unit=unit,
                                  description=str(row.get("description", "")), start=start,
                                  start_from=row.get("start_from"), positive=positive))

    names = [v.name for v in variables]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise FmuBuildError(f"{path}: duplicate variable names {duplicates}")
    parameters = {v.name for v in variables if v.causality == "parameter"}
    starts = [v.start_from for v in variables if v.causality == "output"]
    for v in variables:
        if v.causality == "output" and v.start_from not in parameters:
            raise FmuBuildError(f"{path}: start_from of {v.name} names {v.start_from!r}, which is not a parameter")
    if not starts:
        raise FmuBuildError(f"{path}: no outputs; the shared C code needs at least one state")
    if len(set(starts)) != len(starts):
        raise FmuBuildError(f"{path}: two states start from the same parameter")
    max_step = model["max_step"]
    if max_step not in parameters or not next(v for v in variables if v.name == max_step).positive:
        raise FmuBuildError(f"{path} [model]: max_step {max_step!r} must name a parameter with positive = true")

    return VariableTable(identifier=model["identifier"], description=model["description"],
                         fmi_version=fmi_version, max_step=max_step, default_experiment=experiment, units=units,
                         variables=tuple(variables), c_sources=path.parent, aliases={}, tables=(path,))


def _load_derived(path: Path, data: dict) -> VariableTable:
    _refuse_unknown(str(path), data, _DERIVED_TOP_KEYS)
    model = data["model"]
    _refuse_unknown(f"{path} [model]", model, _DERIVED_MODEL_KEYS)
    for key in ("identifier", "description", "derive_from"):
        if not isinstance(model.get(key), str):
            raise FmuBuildError(f"{path} [model]: '{key}' (a string) is required")
    base_path = path.parent.parent / model["derive_from"] / path.name
    if not base_path.is_file():
        raise FmuBuildError(f"{path} [model]: derive_from names {model['derive_from']!r}, but {base_path} "
                            "does not exist")
    if "derive_from" in _read(base_path).get("model", {}):
        raise FmuBuildError(f"{path} [model]: derive_from must name a model with its own table, "
                            f"but {base_path} derives from another")
    base = load_table(base_path)

    rename = data.get("rename", {})
    if not isinstance(rename, dict):
        raise FmuBuildError(f"{path} [rename]: must be a table of old name = \"new name\"")
    names = [v.name for v in base.variables]
    unknown = sorted(set(rename) - set(names))
    if unknown:
        raise FmuBuildError(f"{path} [rename]: {unknown} are not variables of {model['derive_from']}")
    for old, new in rename.items():
        if not isinstance(new, str) or not _IDENTIFIER.match(new):
            raise FmuBuildError(f"{path} [rename] {old}: the new name must be a C identifier, got {new!r}")
    clashing = sorted(new for old, new in rename.items() if new in names)
    if clashing:
        # The C code keeps the base's names as aliases; a new name equal to a base
        # name would make one C identifier mean two variables.
        raise FmuBuildError(f"{path} [rename]: new names {clashing} are names of {model['derive_from']}")
    new_names = [rename.get(n, n) for n in names]
    duplicates = sorted({n for n in new_names if new_names.count(n) > 1})
    if duplicates:
        raise FmuBuildError(f"{path} [rename]: duplicate variable names {duplicates} after renaming")

    def renamed(name):
        return rename.get(name, name) if name is not None else None

    variables = tuple(replace(v, name=renamed(v.name), start_from=renamed(v.start_from)) for v in base.variables)
    return VariableTable(identifier=model["identifier"], description=model["description"],
                         fmi_version=_fmi_version(path, model), max_step=renamed(base.max_step),
                         default_experiment=base.default_experiment, units=base.units, variables=variables,
                         c_sources=base.c_sources, aliases=dict(rename), tables=(path, *base.tables))
