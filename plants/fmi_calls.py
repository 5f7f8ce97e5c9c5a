"""The thin layer under `plants.fmu.FmuPlant`: the few FMI 2.0 and 3.0 calls a hull needs.

Each instance class mirrors the C API (every call returns the FMI status) with its
buffers bound once; checking the statuses is the friendly layer's job. An instance
knows the one thing FMI's rules make it need to know at the end: whether it
returned Error (then it is freed, not terminated), and `abandon` forgets an
instance of an FMU that returned Fatal without calling it.
"""

from __future__ import annotations

import ctypes
import functools
import itertools
from collections import deque

from fmpy import calloc, free
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.fmi3 import FMU3Slave, fmi3Boolean, fmi3Float64
from fmpy.logging import addLoggerProxy

_STATUS_NAMES = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")
STATUS_WARNING = 1
STATUS_ERROR = 3
STATUS_FATAL = 4
_LOG_LINES_KEPT = 50
#: Instances of FMUs that returned Fatal, kept for the life of the process: they are never
#: freed, and their callbacks (ctypes objects) must outlive any thread the FMU left running.
_ABANDONED: list = []


def status_name(status: int) -> str:
    return _STATUS_NAMES[status] if 0 <= status < len(_STATUS_NAMES) else str(status)


class InstanceLog:
    """The last log lines of one FMU instance, kept to explain a failure."""

    def __init__(self):
        self.lines: deque[str] = deque(maxlen=_LOG_LINES_KEPT)

    def add(self, status, category, message):
        self.lines.append(f"[{status_name(status)}] {(category or b'').decode(errors='replace')}: "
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
_FMI2_LOGS: dict[int, InstanceLog] = {}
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


def doubles_at(buf, offset: int):
    return ctypes.cast(ctypes.addressof(buf) + offset * ctypes.sizeof(ctypes.c_double),
                       ctypes.POINTER(ctypes.c_double))


#: An FMI function returning its status, without declared argument types: a step's calls then
#: pass ctypes objects made once, where fmpy's prototypes convert every argument on every call
#: (half of the ~2 us per hull and step). Every argument must be a ctypes object of the C type.
_UNCHECKED = ctypes.CFUNCTYPE(ctypes.c_int)


def _unchecked(function):
    return _UNCHECKED(ctypes.cast(function, ctypes.c_void_p).value)


class _Fmi2Instance:
    """One FMI 2.0 co-simulation instance; every call returns the FMI status."""

    prefix = "fmi2"

    def __init__(self, md, unzip_dir: str, name: str, log: InstanceLog):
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
        self.in_error = False
        categories, n = _status_categories(md)
        if n:
            self._fns["fmi2SetDebugLogging"](self._c, 1, n, categories)

    def set_values(self, vrs, n: int, values) -> int:
        return self._fns["fmi2SetReal"](self._c, vrs, n, values)

    def get_values(self, vrs, n: int, values) -> int:
        return self._fns["fmi2GetReal"](self._c, vrs, n, values)

    def bind(self, in_vr, n_in: int, in_ptr, out_vr, n_out: int, out_ptr):
        """(set_inputs(), do_step(t, h), get_outputs()), each returning the status; t and h `ctypes.c_double`."""
        c = ctypes.c_void_p(self._c)
        do_step, true = _unchecked(self._fns["fmi2DoStep"]), ctypes.c_int(1)
        return (functools.partial(_unchecked(self._fns["fmi2SetReal"]), c, in_vr, ctypes.c_size_t(n_in), in_ptr),
                lambda t, h: do_step(c, t, h, true),
                functools.partial(_unchecked(self._fns["fmi2GetReal"]), c, out_vr, ctypes.c_size_t(n_out), out_ptr))

    def initialize(self, start_time_s: float):
        """Yield (function, status) of the calls from instantiated to stepping."""
        yield "fmi2SetupExperiment", self._fns["fmi2SetupExperiment"](self._c, 0, 0.0, start_time_s, 0, 0.0)
        yield "fmi2EnterInitializationMode", self._fns["fmi2EnterInitializationMode"](self._c)
        yield "fmi2ExitInitializationMode", self._fns["fmi2ExitInitializationMode"](self._c)

    def reset(self) -> int:
        return self._fns["fmi2Reset"](self._c)

    def close(self):
        if not self.in_error:  # after fmi2Error only fmi2Reset and fmi2FreeInstance are allowed
            try:
                self._slave.fmi2Terminate(self._c)
            except Exception:
                pass  # terminate is refused in some states; freeing the instance is what matters
        self._slave.fmi2FreeInstance(self._c)
        self._slave.freeLibrary()
        _FMI2_LOGS.pop(self._env, None)

    def abandon(self):
        """Forget the instance without calling the FMU (after fmi2Fatal)."""
        _ABANDONED.append(self)
        _FMI2_LOGS.pop(self._env, None)


class _Fmi3Instance:
    """One FMI 3.0 co-simulation instance; every call returns the FMI status."""

    prefix = "fmi3"

    def __init__(self, md, unzip_dir: str, name: str, log: InstanceLog):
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
        self.in_error = False
        self._asked_to_terminate = False

    def set_values(self, vrs, n: int, values) -> int:
        return self._fns["fmi3SetFloat64"](self._c, vrs, n, values, n)

    def get_values(self, vrs, n: int, values) -> int:
        return self._fns["fmi3GetFloat64"](self._c, vrs, n, values, n)

    def bind(self, in_vr, n_in: int, in_ptr, out_vr, n_out: int, out_ptr):
        c = ctypes.c_void_p(self._c)
        do_step, true = _unchecked(self._fns["fmi3DoStep"]), fmi3Boolean(True)
        event, terminate, early = (ctypes.byref(f) for f in self._flags)
        last = ctypes.byref(self._last_time)
        terminate_flag = self._flags[1]

        def step(t, h):
            status = do_step(c, t, h, true, event, terminate, early, last)
            # An FMU that asks to end the simulation cannot go on, whatever its status.
            if status <= STATUS_WARNING and terminate_flag.value:
                self._asked_to_terminate = True
                return STATUS_ERROR
            return status

        n_in, n_out = ctypes.c_size_t(n_in), ctypes.c_size_t(n_out)
        return (functools.partial(_unchecked(self._fns["fmi3SetFloat64"]), c, in_vr, n_in, in_ptr, n_in),
                step,
                functools.partial(_unchecked(self._fns["fmi3GetFloat64"]), c, out_vr, n_out, out_ptr, n_out))

    def initialize(self, start_time_s: float):
        yield "fmi3EnterInitializationMode", self._fns["fmi3EnterInitializationMode"](
            self._c, False, 0.0, start_time_s, False, 0.0)
        yield "fmi3ExitInitializationMode", self._fns["fmi3ExitInitializationMode"](self._c)

    def reset(self) -> int:
        return self._fns["fmi3Reset"](self._c)

    def close(self):
        # After fmi3Error only fmi3Reset and fmi3FreeInstance are allowed; an FMU that asked
        # to end the simulation (terminateSimulation) expects fmi3Terminate.
        if not self.in_error or self._asked_to_terminate:
            try:
                self._slave.fmi3Terminate(self._c)
            except Exception:
                pass  # terminate is refused in some states; freeing the instance is what matters
        self._slave.fmi3FreeInstance(self._c)
        self._slave.freeLibrary()

    def abandon(self):
        """Forget the instance without calling the FMU (after fmi3Fatal)."""
        _ABANDONED.append(self)


INSTANCE_TYPES = {"2.0": _Fmi2Instance, "3.0": _Fmi3Instance}
