"""Hull plants on FMI 2.0 or 3.0 co-simulation FMUs, stepped through fmpy.

Two layers: `plants.fmi_calls` mirrors the few FMI calls a hull needs, with
value-reference and value buffers bound once (fmpy's convenience methods rebuild
ctypes arrays on every call); `FmuPlant` is the friendly layer, which checks
every status in one place and converts between the FMU's conventions and the
project's (`plants.hull.HullInterface`). One extraction of the FMU serves every
vehicle; each vehicle is its own FMU instance.

Failures follow FMI's rules (FMI 2.0, 2.1.3; FMI 3.0, 2.2.3): after an Error an
instance is only freed (not terminated); after a Fatal no function of the FMU is
called again, for any instance, not even to free it. A state that turns
non-finite, which an FMU may report with an OK status, is caught here too.
Whether an FMU can serve as a hull at all is `plants.fmu_check`'s question.
"""

from __future__ import annotations

import ctypes
import math
import shutil
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from fmpy import extract, read_model_description

from plants.base import Plant, PlantError
from plants.environment import ENVIRONMENT_INPUTS, Environment, takes_environment
from plants.fmi_calls import (INSTANCE_TYPES, STATUS_ERROR, STATUS_FATAL, STATUS_WARNING, InstanceLog, doubles_at,
                              status_name)
from plants.fmu_check import variable_problems
from plants.hull import HULL_PARAMETER_ROLES, HullInterface, USV3DOF_INTERFACE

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
        converted, so the Plant interface stays in the project's conventions. It is
        taken as given: the units the FMU declares are the scenario loader's to read
        (`plants.fmu_units.resolve_declared_units`).
    parameter_values
        FMU parameter values by variable name, in the FMU's own units, either one
        mapping for all vehicles or one per vehicle; set before initialisation.
    controller_model
        Hull parameters (role -> SI value) for the roles `interface.parameters`
        does not map; `hull_parameters` reports them for every vehicle.
    tau_limits
        The hull's bounds (|tau_u| [N], |tau_r| [N.m]), each possibly None: `step` clips tau to
        them, so the hull never receives more than its actuators give whoever sends tau
        (a teleoperator, a controller with another fleet's limits). None: tau as received.
    environment
        The current and wind (`plants.environment`), set on the FMU's environment inputs before
        every step at each vehicle's position, when it has them (`takes_environment`); None: the
        inputs are left at their start values (still water and still air for fmu_build's hulls).
    """

    def __init__(self, fmu_path: str | Path, vehicle_ids: Sequence[int],
                 interface: HullInterface = USV3DOF_INTERFACE,
                 parameter_values: Mapping[str, float] | Sequence[Mapping[str, float]] = (),
                 controller_model: Mapping[str, float] | None = None,
                 tau_limits: tuple[float | None, float | None] = (None, None),
                 environment: Environment | None = None):
        self.vehicle_ids = tuple(int(i) for i in vehicle_ids)
        if not self.vehicle_ids:
            raise ValueError("FmuPlant needs at least one vehicle id")
        if len(set(self.vehicle_ids)) != len(self.vehicle_ids):
            raise ValueError(f"FmuPlant: duplicate vehicle ids in {self.vehicle_ids}")
        self.fmu_path = Path(fmu_path)
        self.interface = interface
        self._identity = interface.is_identity
        for name, limit in zip(("tau_u", "tau_r"), tau_limits):
            if limit is not None and not (math.isfinite(limit) and limit > 0):
                raise ValueError(f"FmuPlant: the {name} limit must be positive and finite, got {limit!r}")
        self._tau_limits = tau_limits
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
        if md.fmiVersion not in INSTANCE_TYPES or md.coSimulation is None:
            raise PlantError(f"{self.fmu_path}: not an FMI 2.0 or 3.0 co-simulation FMU "
                             f"(fmiVersion {md.fmiVersion!r})")
        self.fmi_version = md.fmiVersion
        # Values are the FMU's to refuse (at initialisation, with its log): only names are checked here.
        problems = variable_problems(md, interface, {n: v for p in self._parameter_values for n, v in p.items()},
                                      check_values=False)
        if problems:
            raise PlantError(f"{self.fmu_path} does not match the hull interface: "
                             + "; ".join(p.message for p in problems))
        self._vr = {v.name: v.valueReference for v in md.modelVariables}
        #: Whether the FMU has the environment inputs; without them `environment` is not applied.
        self.takes_environment = takes_environment(md)
        self._environment = environment if self.takes_environment else None

        self._unzip_dir = extract(str(self.fmu_path))
        self._time_origin_s = 0.0
        self._step_count = 0
        self._dt_s: float | None = None
        self._logs = [InstanceLog() for _ in self.vehicle_ids]
        self._instances = []
        self._setup_done = False
        #: Why the plant cannot step any more (a failed call, a non-finite state), or None.
        self._failure: str | None = None
        #: An instance returned Fatal: no function of the FMU may be called again, for any instance.
        self._fatal = False
        try:
            for vid, log in zip(self.vehicle_ids, self._logs):
                try:
                    self._instances.append(INSTANCE_TYPES[md.fmiVersion](md, self._unzip_dir, f"usv{vid}", log))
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
        # The outputs before the current step, put back when a step ends non-finite.
        self._last_outputs = np.zeros((k, 6))
        self._calls = [inst.bind(self._in_vr, 2, doubles_at(self._in_buf, 2 * i),
                                 self._out_vr, 6, doubles_at(self._out_buf, 6 * i))
                       for i, inst in enumerate(self._instances)]
        if self._environment is not None:
            n_env = len(ENVIRONMENT_INPUTS)
            self._env_vr = (vr_type * n_env)(*(self._vr[name] for name in ENVIRONMENT_INPUTS))
            self._env_buf = (ctypes.c_double * (n_env * k))()
            self._env_view = np.frombuffer(self._env_buf, dtype=np.float64).reshape(k, n_env)

    def _check(self, index: int, function: str, status: int):
        if status <= STATUS_WARNING:
            return
        message = f"{function} returned {function[:4]}{status_name(status)}"
        if status == STATUS_FATAL:
            self._fatal = True
            message += (" (FMI: the FMU is corrupt; none of its instances is called again, "
                        "not even to free it)")
        elif status == STATUS_ERROR:
            self._instances[index].in_error = True
        self._fail(message, index, self.time_s)

    def _fail(self, message: str, index: int, time_s: float):
        """Record why the plant cannot go on and raise it, naming the vehicle and the time."""
        error = PlantError(message, vehicle_id=self.vehicle_ids[index], time_s=time_s,
                           log=self._logs[index].text())
        self._failure = str(error).split("\n", 1)[0]
        raise error

    def _refuse_if_failed(self, call: str):
        if self._fatal or (self._failure is not None and call != "setup"):
            raise PlantError(f"{call}() refused: the plant failed earlier ({self._failure})")

    def _check_finite(self, time_s: float, what: str):
        """Refuse a non-finite state: an FMU may return one with an OK status.

        The outputs of the last finite state are put back, so that `state` stays valid.
        """
        finite = np.isfinite(self._out_view)
        if finite.all():
            return
        outputs = self._out_view.copy()
        self._out_view[:] = self._last_outputs
        rows = np.flatnonzero(~finite.all(axis=1))
        bad = ", ".join(f"{self.interface.state[j]} = {float(outputs[rows[0], j])!r}"
                        for j in np.flatnonzero(~finite[rows[0]]))
        also = f" (also USV {', '.join(str(self.vehicle_ids[i]) for i in rows[1:])})" if len(rows) > 1 else ""
        self._fail(f"non-finite state from the FMU {what}: {bad}{also}", int(rows[0]), time_s)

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
        self._refuse_if_failed("setup")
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
                inst.in_error = False  # a Reset leaves the error state (FMI 2.0, 2.1.3)
            values = dict(self._parameter_values[i])
            values.update(zip(self.interface.initial_state, start[i]))
            if self.interface.tau_v is not None:
                values[self.interface.tau_v] = 0.0
            self._set_values(i, values)
            for function, status in inst.initialize(self._time_origin_s):
                self._check(i, function, status)
        self._setup_done = True
        self._failure = None
        self._last_outputs[:] = np.nan  # no finite state to go back to
        self._read_outputs()
        self._check_finite(self._time_origin_s, "at initialisation")

    def _read_outputs(self):
        for i, (_, _, get_outputs) in enumerate(self._calls):
            self._call(i, "GetReal" if self.fmi_version == "2.0" else "GetFloat64", get_outputs())

    def step(self, tau: np.ndarray, dt_s: float) -> None:
        if not self._setup_done:
            raise PlantError("step() before setup()")
        self._refuse_if_failed("step")
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"step size must be positive and finite, got dt_s = {dt_s!r}")
        if dt_s != self._dt_s:
            # Rebase the time origin so that time stays origin + count * dt, not a running sum.
            self._time_origin_s = self.time_s
            self._step_count = 0
            self._dt_s = float(dt_s)
        tau = self._clip(tau)
        self._in_view[:] = tau if self._identity else self.interface.tau_to_fmu(tau)
        t_now = self.time_s
        self._last_outputs[:] = self._out_view
        t_arg, h_arg = ctypes.c_double(t_now), ctypes.c_double(dt_s)
        if self._environment is not None:
            self._set_environment(t_now)
        for i, (set_inputs, do_step, get_outputs) in enumerate(self._calls):
            status = set_inputs()
            if status:
                self._call(i, "SetReal" if self.fmi_version == "2.0" else "SetFloat64", status)
            status = do_step(t_arg, h_arg)
            if status:
                # A Discard ends the run here: retrying the same step would loop forever.
                self._call(i, "DoStep", status)
            status = get_outputs()
            if status:
                self._call(i, "GetReal" if self.fmi_version == "2.0" else "GetFloat64", status)
        self._check_finite(t_now + dt_s, f"after the step from t = {t_now:.6g} s")
        self._step_count += 1

    def _set_environment(self, t_s: float):
        """The current and wind at each vehicle's position now, held over the step."""
        self._env_view[:] = self._environment.sample(t_s, self.state()[:, :2])
        if not np.isfinite(self._env_view).all():
            row = int(np.flatnonzero(~np.isfinite(self._env_view).all(axis=1))[0])
            self._fail(f"non-finite environment {dict(zip(ENVIRONMENT_INPUTS, self._env_view[row].tolist()))}",
                       row, t_s)
        n_env = len(ENVIRONMENT_INPUTS)
        for i, inst in enumerate(self._instances):
            self._call(i, "SetReal" if self.fmi_version == "2.0" else "SetFloat64",
                       inst.set_values(self._env_vr, n_env, doubles_at(self._env_buf, n_env * i)))

    def _clip(self, tau: np.ndarray) -> np.ndarray:
        if self._tau_limits == (None, None):
            return tau
        tau = np.array(tau, dtype=float)
        for col, limit in enumerate(self._tau_limits):
            if limit is not None:
                tau[:, col] = np.clip(tau[:, col], -limit, limit)
        return tau

    def state(self) -> np.ndarray:
        return self._out_view.copy() if self._identity else self.interface.state_from_fmu(self._out_view)

    @property
    def time_s(self) -> float:
        if self._dt_s is None:
            return self._time_origin_s
        return self._time_origin_s + self._step_count * self._dt_s

    def hull_parameters(self) -> dict[str, np.ndarray]:
        if self._fatal:
            self._refuse_if_failed("hull_parameters")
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
            if getattr(self, "_fatal", False):
                inst.abandon()
            else:
                inst.close()
        self._instances = []
        self._calls = []
        if getattr(self, "_unzip_dir", None):
            shutil.rmtree(self._unzip_dir, ignore_errors=True)
            self._unzip_dir = None
