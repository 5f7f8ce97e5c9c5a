"""An `FmuPlant` in a child process of its own, for FMUs that must not share the host's process.

An FMU that embeds Python (pythonfmu) may abort the process it runs in when that process
exits, after the results are written: the exit code of the run would then be 134 whatever
the run did. `ProcessPlant` keeps the FMU in a child: the host sends each call over a pipe
and gets the result back; the child ends with ``os._exit`` once the plant is closed, so the
interpreter's finalisation, where the embedded interpreter crashes, never runs. Should the
child die anyway, its death is the child's exit status, never the host's: during the run
it is a `PlantError` (the run ends incomplete, its results kept), after ``close`` a
`HullFmuWarning` (the results are complete).

Protocol: the host writes pickled ``(method, args)`` requests on the child's stdin and
reads pickled ``("ok", value)`` or ``("error", kind, message, vehicle_id, time_s, log)``
replies from a copy of the child's stdout; the child's fd 1 is pointed at its stderr, so a
model that prints cannot corrupt the replies.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from plants.base import Plant, PlantError
from plants.fmu_exporters import HullFmuWarning
from plants.hull import HullInterface

#: How long `close` waits for the child to end before killing it [s].
CLOSE_TIMEOUT_S = 10.0
_PROJECT_ROOT = str(Path(__file__).resolve().parent.parent)


def _plain(fields: Mapping[str, Any]) -> dict[str, Any]:
    """`fields` with each mapping value a dict: read-only mapping proxies (HullInterface's, HullSpec's)
    do not pickle."""
    return {name: dict(value) if isinstance(value, Mapping) else value for name, value in fields.items()}


class ProcessPlant(Plant):
    """`FmuPlant(fmu_path, vehicle_ids, **kwargs)` run in a child process; the same Plant interface.

    `reason` says why the FMU gets a process of its own (it goes into every error message).
    Call order and errors are `FmuPlant`'s; `state` and `time_s` are served from the copy
    the child sends back with each `setup` and `step`, so a step costs one round trip.
    """

    def __init__(self, fmu_path: str | Path, vehicle_ids, *, reason: str, interface: HullInterface,
                 **kwargs):
        self.vehicle_ids = tuple(int(i) for i in vehicle_ids)
        self.fmu_path = Path(fmu_path)
        self.reason = reason
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_PROJECT_ROOT, env.get("PYTHONPATH")) if p)
        self._proc = subprocess.Popen([sys.executable, "-c", "from plants.process import serve; serve()"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self._closed = False
        #: Why no call goes to the child any more, once none does.
        self._ended = "the plant is closed"
        self._state: np.ndarray | None = None
        self._time_s = 0.0
        try:
            self._call("open", str(self.fmu_path), self.vehicle_ids, _plain(vars(interface)), _plain(kwargs))
        except BaseException:
            self._end(kill=True)
            raise

    def _where(self) -> str:
        return f"the plant process of {self.fmu_path.name} (USV {', '.join(map(str, self.vehicle_ids))}; {self.reason})"

    def _call(self, method: str, *args):
        if self._closed:
            raise PlantError(f"{method}() refused: {self._ended}")
        try:
            pickle.dump((method, args), self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self._proc.stdin.flush()
            reply = pickle.load(self._proc.stdout)
        except (BrokenPipeError, EOFError, pickle.UnpicklingError):
            code = self._end(kill=True)
            self._ended = f"{self._where()} died during {method}(): {_exit_text(code)}"
            raise PlantError(self._ended) from None
        if reply[0] == "ok":
            return reply[1]
        _, kind, message, vehicle_id, time_s, log = reply
        if kind == "ValueError":
            raise ValueError(message)
        error = PlantError(message if kind == "PlantError" else f"{kind}: {message}")
        error.vehicle_id, error.time_s, error.log = vehicle_id, time_s, log
        raise error

    def setup(self, initial_state: np.ndarray, start_time_s: float = 0.0) -> None:
        self._state, self._time_s = self._call("setup", np.asarray(initial_state, dtype=float), start_time_s)

    def step(self, tau: np.ndarray, dt_s: float) -> None:
        self._state, self._time_s = self._call("step", np.asarray(tau, dtype=float), dt_s)

    def state(self) -> np.ndarray:
        if self._state is None:
            raise PlantError("state() before setup()")
        return self._state.copy()

    @property
    def time_s(self) -> float:
        return self._time_s

    def hull_parameters(self) -> dict[str, np.ndarray]:
        return self._call("hull_parameters")

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self._proc.pid

    def close(self) -> None:
        if self._closed:
            return
        try:
            self._call("close")
            problem = None
        except PlantError as exc:
            problem = str(exc)
        code = self._end(kill=False)
        if problem is None and code != 0:
            problem = f"{self._where()} ended with {_exit_text(code)} after closing"
        if problem is not None:
            # The work is done and recorded: a model that fails in its teardown costs nothing more.
            warnings.warn(HullFmuWarning(f"{problem} (after the run: its results are complete)"), stacklevel=2)

    def _end(self, *, kill: bool) -> int:
        """End the child (killed when `kill` or when it does not end in time); its exit code."""
        self._closed = True
        for pipe in (self._proc.stdin, self._proc.stdout):
            try:
                pipe.close()
            except OSError:
                pass
        if kill:
            self._proc.kill()
        try:
            return self._proc.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            return self._proc.wait()


def _exit_text(code: int | None) -> str:
    if code is not None and code < 0:
        return f"signal {signal.Signals(-code).name}"
    return f"exit code {code}"


def serve() -> None:
    """The child's loop: open an `FmuPlant`, answer requests until ``close`` or the host's end."""
    from plants.fmu import FmuPlant

    requests = os.fdopen(os.dup(0), "rb")
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
    os.dup2(2, 1)
    # Ctrl-C reaches the whole process group: the host handles it and closes this plant.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    plant = None
    while True:
        try:
            method, args = pickle.load(requests)
        except EOFError:  # the host is gone
            method, args = "close", ()
        try:
            if method == "open":
                path, ids, interface, kwargs = args
                plant = FmuPlant(path, ids, interface=HullInterface(**interface), **kwargs)
                value = None
            elif method in ("setup", "step"):
                getattr(plant, method)(*args)
                value = (plant.state(), plant.time_s)
            elif method == "hull_parameters":
                value = plant.hull_parameters()
            else:
                if plant is not None:
                    plant.close()
                value = None
            reply = ("ok", value)
        except Exception as exc:
            reply = ("error", type(exc).__name__, str(exc), getattr(exc, "vehicle_id", None),
                     getattr(exc, "time_s", None), getattr(exc, "log", ""))
        try:
            pickle.dump(reply, replies, protocol=pickle.HIGHEST_PROTOCOL)
            replies.flush()
        except BrokenPipeError:
            method = "close"
        if method == "close":
            # No interpreter finalisation: that is where an embedded interpreter crashes.
            os._exit(0)
