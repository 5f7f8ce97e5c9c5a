"""Hull plants on FMI 2.0 co-simulation FMUs, stepped through fmpy.

One extraction of the FMU serves every vehicle; each vehicle is its own FMU
instance. The step loop calls the FMI functions that fmpy loaded from the
shared library directly, with value-reference and value buffers built once,
because fmpy's convenience methods rebuild ctypes arrays on every call.
"""

from __future__ import annotations

import ctypes
import math
import shutil
from collections import deque
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2OK,
    fmi2Warning,
)
from fmpy import calloc, free
from fmpy.logging import addLoggerProxy

from plants.base import Plant, PlantError
from plants.hull import HULL_PARAMETER_ROLES, HullInterface, USV3DOF_INTERFACE

_STATUS_NAMES = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")
_LOG_LINES_KEPT = 50


class _InstanceLog:
    """The last log lines of one FMU instance, kept to explain a failure."""

    def __init__(self):
        self.lines: deque[str] = deque(maxlen=_LOG_LINES_KEPT)

    def __call__(self, _env, instance_name, status, category, message):
        label = _STATUS_NAMES[status] if 0 <= status < len(_STATUS_NAMES) else str(status)
        self.lines.append(f"[{label}] {(category or b'').decode(errors='replace')}: "
                          f"{(message or b'').decode(errors='replace')}")

    def text(self) -> str:
        return "\n".join(self.lines)


class FmuPlant(Plant):
    """Vehicles simulated by instances of one FMI 2.0 co-simulation hull FMU.

    Parameters
    ----------
    fmu_path
        The hull FMU.
    vehicle_ids
        The vehicles this plant hosts; row i of every array belongs to ``vehicle_ids[i]``.
    interface
        Which FMU variable plays which role (default: the project's ``usv3dof``).
    parameter_values
        FMU parameter values by variable name, either one mapping for all
        vehicles or one per vehicle; set before initialisation.
    """

    def __init__(self, fmu_path: str | Path, vehicle_ids: Sequence[int],
                 interface: HullInterface = USV3DOF_INTERFACE,
                 parameter_values: Mapping[str, float] | Sequence[Mapping[str, float]] = ()):
        self.vehicle_ids = tuple(int(i) for i in vehicle_ids)
        if not self.vehicle_ids:
            raise ValueError("FmuPlant needs at least one vehicle id")
        if len(set(self.vehicle_ids)) != len(self.vehicle_ids):
            raise ValueError(f"FmuPlant: duplicate vehicle ids in {self.vehicle_ids}")
        self.fmu_path = Path(fmu_path)
        self.interface = interface
        k = len(self.vehicle_ids)
        if isinstance(parameter_values, Mapping):
            parameter_values = [parameter_values] * k
        if len(parameter_values) not in (0, k):
            raise ValueError(f"FmuPlant: {len(parameter_values)} parameter sets for {k} vehicles")
        self._parameter_values = [dict(p) for p in parameter_values] or [{}] * k

        md = read_model_description(str(self.fmu_path))
        if md.fmiVersion != "2.0" or md.coSimulation is None:
            raise PlantError(f"{self.fmu_path}: not an FMI 2.0 co-simulation FMU "
                             f"(fmiVersion {md.fmiVersion!r})")
        variables = {v.name: v for v in md.modelVariables}
        self._all_vr = {name: v.valueReference for name, v in variables.items()}
        self._vr = self._resolve_value_references(variables)
        for params in self._parameter_values:
            for name in params:
                if name not in variables:
                    raise PlantError(f"{self.fmu_path}: parameter {name!r} is not a variable of the FMU")

        self._unzip_dir = extract(str(self.fmu_path))
        self._time_origin_s = 0.0
        self._step_count = 0
        self._dt_s: float | None = None
        self._logs = [_InstanceLog() for _ in self.vehicle_ids]
        self._callbacks = []
        self._slaves: list[FMU2Slave] = []
        self._setup_done = False
        try:
            for vid, log in zip(self.vehicle_ids, self._logs):
                slave = FMU2Slave(guid=md.guid, unzipDirectory=self._unzip_dir,
                                  modelIdentifier=md.coSimulation.modelIdentifier,
                                  instanceName=f"usv{vid}")
                callbacks = fmi2CallbackFunctions()
                callbacks.logger = fmi2CallbackLoggerTYPE(log)
                callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
                callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
                addLoggerProxy(ctypes.byref(callbacks))
                self._callbacks.append(callbacks)
                try:
                    slave.instantiate(callbacks=callbacks, loggingOn=True)
                except Exception as exc:
                    raise PlantError(f"fmi2Instantiate failed: {exc}", vehicle_id=vid,
                                     log=log.text()) from None
                self._slaves.append(slave)
        except BaseException:
            self.close()
            raise
        self._build_buffers()

    # -- set-up helpers ---------------------------------------------------------------

    def _resolve_value_references(self, variables) -> dict[str, int]:
        itf = self.interface
        wanted = [(itf.tau_u, "input"), (itf.tau_r, "input")]
        if itf.tau_v is not None:
            wanted.append((itf.tau_v, "input"))
        wanted += [(name, "output") for name in itf.state]
        wanted += [(name, "parameter") for name in itf.initial_state]
        wanted += [(name, "parameter") for name in itf.parameters.values()]
        problems = []
        for name, causality in wanted:
            var = variables.get(name)
            if var is None:
                problems.append(f"variable {name!r} is missing")
            elif var.causality != causality:
                problems.append(f"variable {name!r} has causality {var.causality!r}, expected {causality!r}")
            elif var.type != "Real":
                problems.append(f"variable {name!r} is of type {var.type}, expected Real")
        if problems:
            raise PlantError(f"{self.fmu_path} does not match the hull interface: " + "; ".join(problems))
        return {name: variables[name].valueReference for name, _ in wanted}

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
        size = ctypes.sizeof(ctypes.c_double)
        double_ptr = ctypes.POINTER(ctypes.c_double)

        def at(buf, offset):
            return ctypes.cast(ctypes.addressof(buf) + offset * size, double_ptr)

        self._calls = []
        for i, slave in enumerate(self._slaves):
            fns = slave._functions
            self._calls.append((
                slave.component,
                fns["fmi2SetReal"],
                at(self._in_buf, 2 * i),
                fns["fmi2DoStep"],
                fns["fmi2GetReal"],
                at(self._out_buf, 6 * i),
            ))

    def _check(self, index: int, function: str, status: int):
        if status > fmi2Warning:
            label = _STATUS_NAMES[status] if 0 <= status < len(_STATUS_NAMES) else str(status)
            raise PlantError(f"{function} returned fmi2{label}", vehicle_id=self.vehicle_ids[index],
                             time_s=self.time_s, log=self._logs[index].text())

    def _set_reals(self, index: int, values: Mapping[str, float]):
        slave = self._slaves[index]
        names = list(values)
        vrs = (ctypes.c_uint * len(names))(*(self._all_vr[n] for n in names))
        vals = (ctypes.c_double * len(names))(*(float(values[n]) for n in names))
        self._check(index, "fmi2SetReal", slave._functions["fmi2SetReal"](slave.component, vrs, len(names), vals))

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
        for i, slave in enumerate(self._slaves):
            fns = slave._functions
            if self._setup_done:
                self._check(i, "fmi2Reset", fns["fmi2Reset"](slave.component))
            values = dict(self._parameter_values[i])
            values.update(zip(self.interface.initial_state, initial_state[i]))
            if self.interface.tau_v is not None:
                values[self.interface.tau_v] = 0.0
            self._set_reals(i, values)
            self._check(i, "fmi2SetupExperiment",
                        fns["fmi2SetupExperiment"](slave.component, 0, 0.0, self._time_origin_s, 0, 0.0))
            self._check(i, "fmi2EnterInitializationMode", fns["fmi2EnterInitializationMode"](slave.component))
            self._check(i, "fmi2ExitInitializationMode", fns["fmi2ExitInitializationMode"](slave.component))
        self._setup_done = True
        self._read_outputs()

    def _read_outputs(self):
        for i, (component, _, _, _, get_real, out_ptr) in enumerate(self._calls):
            self._check(i, "fmi2GetReal", get_real(component, self._out_vr, 6, out_ptr))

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
        self._in_view[:] = tau
        t_now = self.time_s
        for i, (component, set_real, in_ptr, do_step, get_real, out_ptr) in enumerate(self._calls):
            status = set_real(component, self._in_vr, 2, in_ptr)
            if status != fmi2OK:
                self._check(i, "fmi2SetReal", status)
            status = do_step(component, t_now, dt_s, 1)
            if status != fmi2OK:
                # A Discard ends the run here: retrying the same step would loop forever.
                self._check(i, "fmi2DoStep", status)
            status = get_real(component, self._out_vr, 6, out_ptr)
            if status != fmi2OK:
                self._check(i, "fmi2GetReal", status)
        self._step_count += 1

    def state(self) -> np.ndarray:
        return self._out_view.copy()

    @property
    def time_s(self) -> float:
        if self._dt_s is None:
            return self._time_origin_s
        return self._time_origin_s + self._step_count * self._dt_s

    def hull_parameters(self) -> dict[str, np.ndarray]:
        roles = [r for r in HULL_PARAMETER_ROLES if r in self.interface.parameters]
        missing = [r for r in HULL_PARAMETER_ROLES if r not in roles]
        if missing:
            raise PlantError(f"{self.fmu_path}: the hull interface names no variable for {missing}; "
                             "give the controller's hull model in the scenario instead")
        vrs = (ctypes.c_uint * len(roles))(*(self._vr[self.interface.parameters[r]] for r in roles))
        values = np.empty((len(self._slaves), len(roles)))
        buf = (ctypes.c_double * len(roles))()
        for i, slave in enumerate(self._slaves):
            self._check(i, "fmi2GetReal", slave._functions["fmi2GetReal"](slave.component, vrs, len(roles), buf))
            values[i] = buf[:]
        return {role: values[:, j].copy() for j, role in enumerate(roles)}

    def close(self) -> None:
        for slave in getattr(self, "_slaves", []):
            try:
                slave.fmi2Terminate(slave.component)
            except Exception:
                pass  # terminate is refused in some states; freeing the instance is what matters
            slave.fmi2FreeInstance(slave.component)
            slave.freeLibrary()
        self._slaves = []
        self._calls = []
        if getattr(self, "_unzip_dir", None):
            shutil.rmtree(self._unzip_dir, ignore_errors=True)
            self._unzip_dir = None
