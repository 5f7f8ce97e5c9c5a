"""Hull plants on FMI 2.0 or 3.0 co-simulation FMUs, stepped through fmpy.

Two layers: `_Fmi2Instance` / `_Fmi3Instance` mirror the few FMI calls a hull
needs, with value-reference and value buffers bound once (fmpy's convenience
methods rebuild ctypes arrays on every call); `FmuPlant` is the friendly layer,
which checks every status in one place and converts between the FMU's
conventions and the project's (`plants.hull.HullInterface`). One extraction of
the FMU serves every vehicle; each vehicle is its own FMU instance.

`check_hull_fmu` answers, without instantiating anything, whether an FMU file can
serve as a hull with a given interface: the scenario loader reports its findings.
"""

from __future__ import annotations

import ctypes
import functools
import itertools
import math
import shutil
import zipfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import fmpy
import numpy as np
from fmpy import calloc, extract, free, read_model_description
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.fmi3 import FMU3Slave, fmi3Boolean, fmi3Float64
from fmpy.logging import addLoggerProxy
from fmpy.validation import validate_fmu

from plants.base import Plant, PlantError
from plants.hull import HULL_PARAMETER_ROLES, INITIAL_STATE_ROLES, STATE_ROLES, HullInterface, USV3DOF_INTERFACE

_STATUS_NAMES = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")
_STATUS_WARNING = 1
_STATUS_ERROR = 3
_LOG_LINES_KEPT = 50
#: The Real type's name per FMI version.
_REAL_TYPES = {"2.0": "Real", "3.0": "Float64"}
#: The binaries/ sub-folder of this machine per FMI version.
_PLATFORMS = {"2.0": fmpy.platform, "3.0": fmpy.platform_tuple}


def _status_name(status: int) -> str:
    return _STATUS_NAMES[status] if 0 <= status < len(_STATUS_NAMES) else str(status)


class _InstanceLog:
    """The last log lines of one FMU instance, kept to explain a failure."""

    def __init__(self):
        self.lines: deque[str] = deque(maxlen=_LOG_LINES_KEPT)

    def add(self, status, category, message):
        self.lines.append(f"[{_status_name(status)}] {(category or b'').decode(errors='replace')}: "
                          f"{(message or b'').decode(errors='replace')}")

    def fmi3(self, _env, status, category, message):
        self.add(status, category, message)

    def text(self) -> str:
        return "\n".join(self.lines)


# fmpy's logger proxy formats the variadic FMI 2.0 log message in C, but keeps the
# one Python logger it forwards to in a C static: the last one registered gets
# every instance's messages, and dies with its owner. So all FMI 2.0 instances
# share this one logger, which lives as long as the module, and it hands each
# message to its instance's log by the componentEnvironment pointer.
_FMI2_LOGS: dict[int, _InstanceLog] = {}
_FMI2_ENVIRONMENTS = itertools.count(1)


def _fmi2_log_dispatch(env, _instance_name, status, category, message):
    log = _FMI2_LOGS.get(env or 0)
    if log is not None:
        log.add(status, category, message)


_FMI2_LOGGER = fmi2CallbackLoggerTYPE(_fmi2_log_dispatch)


#: The status categories FMI 2.0 and 3.0 recommend (FMI 2.0, 2.2.4): with these alone
#: switched on, an FMU reports its problems but not its call trace, which costs
#: more than the step itself when every call goes through a Python logger.
_STATUS_CATEGORIES = ("logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal")


def _status_categories(md):
    names = [c.name for c in md.logCategories if c.name in _STATUS_CATEGORIES]
    return (ctypes.c_char_p * len(names))(*(n.encode() for n in names)), len(names)


def _doubles_at(buf, offset: int):
    return ctypes.cast(ctypes.addressof(buf) + offset * ctypes.sizeof(ctypes.c_double),
                       ctypes.POINTER(ctypes.c_double))


class _Fmi2Instance:
    """One FMI 2.0 co-simulation instance; every call returns the FMI status."""

    prefix = "fmi2"

    def __init__(self, md, unzip_dir: str, name: str, log: _InstanceLog):
        self._slave = FMU2Slave(guid=md.guid, unzipDirectory=unzip_dir,
                                modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        self._env = next(_FMI2_ENVIRONMENTS)
        _FMI2_LOGS[self._env] = log
        callbacks = fmi2CallbackFunctions()
        callbacks.logger = _FMI2_LOGGER
        callbacks.componentEnvironment = self._env
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(callbacks))
        self._callbacks = callbacks  # kept alive as long as the instance
        try:
            self._slave.instantiate(callbacks=callbacks, loggingOn=True)
        except Exception:
            self._slave.freeLibrary()
            del _FMI2_LOGS[self._env]
            raise
        self._c = self._slave.component
        self._fns = self._slave._functions
        categories, n = _status_categories(md)
        if n:
            self._fns["fmi2SetDebugLogging"](self._c, 1, n, categories)

    def set_values(self, vrs, n: int, values) -> int:
        return self._fns["fmi2SetReal"](self._c, vrs, n, values)

    def get_values(self, vrs, n: int, values) -> int:
        return self._fns["fmi2GetReal"](self._c, vrs, n, values)

    def bind(self, in_vr, n_in: int, in_ptr, out_vr, n_out: int, out_ptr):
        """(set_inputs(), do_step(t, h), get_outputs()), each returning the status."""
        do_step = self._fns["fmi2DoStep"]
        return (functools.partial(self._fns["fmi2SetReal"], self._c, in_vr, n_in, in_ptr),
                lambda t, h: do_step(self._c, t, h, 1),
                functools.partial(self._fns["fmi2GetReal"], self._c, out_vr, n_out, out_ptr))

    def initialize(self, start_time_s: float):
        """Yield (function, status) of the calls from instantiated to stepping."""
        yield "fmi2SetupExperiment", self._fns["fmi2SetupExperiment"](self._c, 0, 0.0, start_time_s, 0, 0.0)
        yield "fmi2EnterInitializationMode", self._fns["fmi2EnterInitializationMode"](self._c)
        yield "fmi2ExitInitializationMode", self._fns["fmi2ExitInitializationMode"](self._c)

    def reset(self) -> int:
        return self._fns["fmi2Reset"](self._c)

    def close(self):
        try:
            self._slave.fmi2Terminate(self._c)
        except Exception:
            pass  # terminate is refused in some states; freeing the instance is what matters
        self._slave.fmi2FreeInstance(self._c)
        self._slave.freeLibrary()
        _FMI2_LOGS.pop(self._env, None)


class _Fmi3Instance:
    """One FMI 3.0 co-simulation instance; every call returns the FMI status."""

    prefix = "fmi3"

    def __init__(self, md, unzip_dir: str, name: str, log: _InstanceLog):
        self._slave = FMU3Slave(guid=md.instantiationToken, unzipDirectory=unzip_dir,
                                modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        try:
            self._slave.instantiate(loggingOn=True, logMessage=log.fmi3)
        except Exception:
            self._slave.freeLibrary()
            raise
        self._c = self._slave.component
        self._fns = self._slave._functions
        categories, n = _status_categories(md)
        if n:
            self._fns["fmi3SetDebugLogging"](self._c, True, n, categories)
        self._flags = [fmi3Boolean(), fmi3Boolean(), fmi3Boolean()]
        self._last_time = fmi3Float64()

    def set_values(self, vrs, n: int, values) -> int:
        return self._fns["fmi3SetFloat64"](self._c, vrs, n, values, n)

    def get_values(self, vrs, n: int, values) -> int:
        return self._fns["fmi3GetFloat64"](self._c, vrs, n, values, n)

    def bind(self, in_vr, n_in: int, in_ptr, out_vr, n_out: int, out_ptr):
        do_step = self._fns["fmi3DoStep"]
        event, terminate, early = (ctypes.byref(f) for f in self._flags)
        last = ctypes.byref(self._last_time)
        terminate_flag = self._flags[1]

        def step(t, h):
            status = do_step(self._c, t, h, True, event, terminate, early, last)
            # An FMU that asks to end the simulation cannot go on, whatever its status.
            return _STATUS_ERROR if status <= _STATUS_WARNING and terminate_flag.value else status

        return (functools.partial(self._fns["fmi3SetFloat64"], self._c, in_vr, n_in, in_ptr, n_in),
                step,
                functools.partial(self._fns["fmi3GetFloat64"], self._c, out_vr, n_out, out_ptr, n_out))

    def initialize(self, start_time_s: float):
        yield "fmi3EnterInitializationMode", self._fns["fmi3EnterInitializationMode"](
            self._c, False, 0.0, start_time_s, False, 0.0)
        yield "fmi3ExitInitializationMode", self._fns["fmi3ExitInitializationMode"](self._c)

    def reset(self) -> int:
        return self._fns["fmi3Reset"](self._c)

    def close(self):
        try:
            self._slave.fmi3Terminate(self._c)
        except Exception:
            pass  # terminate is refused in some states; freeing the instance is what matters
        self._slave.fmi3FreeInstance(self._c)
        self._slave.freeLibrary()


_INSTANCE_TYPES = {"2.0": _Fmi2Instance, "3.0": _Fmi3Instance}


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


def _variable_problems(md, interface: HullInterface, parameter_values: Mapping[str, float], *,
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
    (co-simulation), a binary for this platform, fmpy's validator, every mapped
    variable (present, scalar, Real or Float64, causality: inputs for tau, outputs
    for the state, parameters for the initial state and the values to set), each
    variable mapped to one role only, and hull parameters > 0 after their scale.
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
    problems += [HullFmuProblem("fmu", path, f"fmpy's validator: {p}") for p in validate_fmu(path)]
    return problems + _variable_problems(md, interface, parameter_values, check_values=True)


class FmuPlant(Plant):
    """Vehicles simulated by instances of one FMI 2.0 or 3.0 co-simulation hull FMU.

    Parameters
    ----------
    fmu_path
        The hull FMU.
    vehicle_ids
        The vehicles this plant hosts; row i of every array belongs to ``vehicle_ids[i]``.
    interface
        Which FMU variable plays which role and the FMU's conventions (default:
        the project's ``usv3dof``). States, inputs and hull parameters are
        converted, so the Plant interface stays in the project's conventions.
    parameter_values
        FMU parameter values by variable name, in the FMU's own units, either one
        mapping for all vehicles or one per vehicle; set before initialisation.
    controller_model
        Hull parameters (role -> SI value) for the roles `interface.parameters`
        does not map; `hull_parameters` reports them for every vehicle.
    """

    def __init__(self, fmu_path: str | Path, vehicle_ids: Sequence[int],
                 interface: HullInterface = USV3DOF_INTERFACE,
                 parameter_values: Mapping[str, float] | Sequence[Mapping[str, float]] = (),
                 controller_model: Mapping[str, float] | None = None):
        self.vehicle_ids = tuple(int(i) for i in vehicle_ids)
        if not self.vehicle_ids:
            raise ValueError("FmuPlant needs at least one vehicle id")
        if len(set(self.vehicle_ids)) != len(self.vehicle_ids):
            raise ValueError(f"FmuPlant: duplicate vehicle ids in {self.vehicle_ids}")
        self.fmu_path = Path(fmu_path)
        self.interface = interface
        self._identity = interface.is_identity
        k = len(self.vehicle_ids)
        if isinstance(parameter_values, Mapping):
            parameter_values = [parameter_values] * k
        if len(parameter_values) not in (0, k):
            raise ValueError(f"FmuPlant: {len(parameter_values)} parameter sets for {k} vehicles")
        self._parameter_values = [dict(p) for p in parameter_values] or [{}] * k
        self._controller_model = dict(controller_model or {})
        both = sorted(set(self._controller_model) & set(interface.parameters))
        unknown = sorted(set(self._controller_model) - set(HULL_PARAMETER_ROLES))
        if both or unknown:
            raise ValueError(f"FmuPlant: controller_model roles {both + unknown} are mapped to FMU "
                             f"variables or unknown; give only roles of {HULL_PARAMETER_ROLES} the map leaves out")

        md = read_model_description(str(self.fmu_path))
        if md.fmiVersion not in _INSTANCE_TYPES or md.coSimulation is None:
            raise PlantError(f"{self.fmu_path}: not an FMI 2.0 or 3.0 co-simulation FMU "
                             f"(fmiVersion {md.fmiVersion!r})")
        self.fmi_version = md.fmiVersion
        # Values are the FMU's to refuse (at initialisation, with its log): only names are checked here.
        problems = _variable_problems(md, interface, {n: v for p in self._parameter_values for n, v in p.items()},
                                      check_values=False)
        if problems:
            raise PlantError(f"{self.fmu_path} does not match the hull interface: "
                             + "; ".join(p.message for p in problems))
        self._vr = {v.name: v.valueReference for v in md.modelVariables}

        self._unzip_dir = extract(str(self.fmu_path))
        self._time_origin_s = 0.0
        self._step_count = 0
        self._dt_s: float | None = None
        self._logs = [_InstanceLog() for _ in self.vehicle_ids]
        self._instances = []
        self._setup_done = False
        try:
            for vid, log in zip(self.vehicle_ids, self._logs):
                try:
                    self._instances.append(_INSTANCE_TYPES[md.fmiVersion](md, self._unzip_dir, f"usv{vid}", log))
                except Exception as exc:  # fmpy raises a bare Exception when instantiation fails
                    raise PlantError(f"{self.fmi_version} instantiation failed: {exc}", vehicle_id=vid,
                                     log=log.text()) from None
        except BaseException:
            self.close()
            raise
        self._build_buffers()

    # -- set-up helpers ---------------------------------------------------------------

    def _build_buffers(self):
        itf = self.interface
        k = len(self.vehicle_ids)
        vr_type = ctypes.c_uint
        self._in_vr = (vr_type * 2)(self._vr[itf.tau_u], self._vr[itf.tau_r])
        self._out_vr = (vr_type * 6)(*(self._vr[name] for name in itf.state))
        self._in_buf = (ctypes.c_double * (2 * k))()
        self._out_buf = (ctypes.c_double * (6 * k))()
        self._in_view = np.frombuffer(self._in_buf, dtype=np.float64).reshape(k, 2)
        self._out_view = np.frombuffer(self._out_buf, dtype=np.float64).reshape(k, 6)
        self._calls = [inst.bind(self._in_vr, 2, _doubles_at(self._in_buf, 2 * i),
                                 self._out_vr, 6, _doubles_at(self._out_buf, 6 * i))
                       for i, inst in enumerate(self._instances)]

    def _check(self, index: int, function: str, status: int):
        if status > _STATUS_WARNING:
            raise PlantError(f"{function} returned {function[:4]}{_status_name(status)}",
                             vehicle_id=self.vehicle_ids[index], time_s=self.time_s, log=self._logs[index].text())

    def _call(self, index: int, function: str, status: int):
        self._check(index, self._instances[index].prefix + function, status)

    def _set_values(self, index: int, values: Mapping[str, float]):
        names = list(values)
        vrs = (ctypes.c_uint * len(names))(*(self._vr[n] for n in names))
        vals = (ctypes.c_double * len(names))(*(float(values[n]) for n in names))
        self._call(index, "SetReal" if self.fmi_version == "2.0" else "SetFloat64",
                   self._instances[index].set_values(vrs, len(names), vals))

    # -- the Plant interface ----------------------------------------------------------

    def setup(self, initial_state: np.ndarray, start_time_s: float = 0.0) -> None:
        initial_state = np.asarray(initial_state, dtype=float)
        k = len(self.vehicle_ids)
        if initial_state.shape != (k, 6):
            raise ValueError(f"initial_state must have shape ({k}, 6), got {initial_state.shape}")
        if not np.all(np.isfinite(initial_state)):
            raise ValueError(f"initial_state holds non-finite values: {initial_state}")
        self._time_origin_s = float(start_time_s)
        self._step_count = 0
        self._dt_s = None
        start = self.interface.state_to_fmu(initial_state)
        for i, inst in enumerate(self._instances):
            if self._setup_done:
                self._call(i, "Reset", inst.reset())
            values = dict(self._parameter_values[i])
            values.update(zip(self.interface.initial_state, start[i]))
            if self.interface.tau_v is not None:
                values[self.interface.tau_v] = 0.0
            self._set_values(i, values)
            for function, status in inst.initialize(self._time_origin_s):
                self._check(i, function, status)
        self._setup_done = True
        self._read_outputs()

    def _read_outputs(self):
        for i, (_, _, get_outputs) in enumerate(self._calls):
            self._call(i, "GetReal" if self.fmi_version == "2.0" else "GetFloat64", get_outputs())

    def step(self, tau: np.ndarray, dt_s: float) -> None:
        if not self._setup_done:
            raise PlantError("step() before setup()")
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"step size must be positive and finite, got dt_s = {dt_s!r}")
        if dt_s != self._dt_s:
            # Rebase the time origin so that time stays origin + count * dt, not a running sum.
            self._time_origin_s = self.time_s
            self._step_count = 0
            self._dt_s = float(dt_s)
        self._in_view[:] = tau if self._identity else self.interface.tau_to_fmu(tau)
        t_now = self.time_s
        for i, (set_inputs, do_step, get_outputs) in enumerate(self._calls):
            status = set_inputs()
            if status:
                self._call(i, "SetReal" if self.fmi_version == "2.0" else "SetFloat64", status)
            status = do_step(t_now, dt_s)
            if status:
                # A Discard ends the run here: retrying the same step would loop forever.
                self._call(i, "DoStep", status)
            status = get_outputs()
            if status:
                self._call(i, "GetReal" if self.fmi_version == "2.0" else "GetFloat64", status)
        self._step_count += 1

    def state(self) -> np.ndarray:
        return self._out_view.copy() if self._identity else self.interface.state_from_fmu(self._out_view)

    @property
    def time_s(self) -> float:
        if self._dt_s is None:
            return self._time_origin_s
        return self._time_origin_s + self._step_count * self._dt_s

    def hull_parameters(self) -> dict[str, np.ndarray]:
        mapped = [r for r in HULL_PARAMETER_ROLES if r in self.interface.parameters]
        missing = [r for r in HULL_PARAMETER_ROLES if r not in mapped and r not in self._controller_model]
        if missing:
            raise PlantError(f"{self.fmu_path}: no hull parameters for {missing}: the hull interface maps no "
                             "FMU variable to them and no controller model gives them")
        k = len(self._instances)
        params = {role: np.full(k, float(value)) for role, value in self._controller_model.items()}
        if mapped:
            vrs = (ctypes.c_uint * len(mapped))(*(self._vr[self.interface.parameters[r]] for r in mapped))
            buf = (ctypes.c_double * len(mapped))()
            values = np.empty((k, len(mapped)))
            for i, inst in enumerate(self._instances):
                self._call(i, "GetReal" if self.fmi_version == "2.0" else "GetFloat64",
                           inst.get_values(vrs, len(mapped), buf))
                values[i] = buf[:]
            for j, role in enumerate(mapped):
                params[role] = self.interface.parameter_from_fmu(role, values[:, j])
        return {role: params[role] for role in HULL_PARAMETER_ROLES}

    def close(self) -> None:
        for inst in getattr(self, "_instances", []):
            inst.close()
        self._instances = []
        self._calls = []
        if getattr(self, "_unzip_dir", None):
            shutil.rmtree(self._unzip_dir, ignore_errors=True)
            self._unzip_dir = None
