"""ArduPilot Rover's own SITL simulator for the tests: real `ardurover` boats in a loopback-only network namespace.

`USV_SWARM_ARDUROVER` names the binary; without it the tests look in the place
`scripts/build-sitl.sh` installs to (`default_ardurover`) and skip, saying so, when it is
not there, or when this machine cannot make a network namespace (root or CAP_SYS_ADMIN).
Every boat of a test runs inside one namespace that has only its own loopback, so
nothing a test starts can reach or be reached from any network; the test's own MAVLink
sockets are made inside it (`Namespace.call`), and its Zenoh traffic uses Unix sockets,
which are files, not network addresses.

Instance I of SITL serves SERIAL0, SERIAL1 and SERIAL2 on TCP ports 5760, 5762 and 5763
plus 10 I. ArduPilot accepts unsigned frames on channel 0 (SERIAL0) even with a signing
key set, so signing is tested on SERIAL1; `Observer` watches a boat on SERIAL2, a link of
its own, so what it measures is the vehicle's, not the bridge's, view.
"""

from __future__ import annotations

import ctypes
import os
import queue
import subprocess
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.connection import connect

ARDUROVER_ENV = "USV_SWARM_ARDUROVER"
#: ArduPilot's SITL parameter defaults for each boat model, as its autotest uses them.
MODEL_PARAMS = {
    "motorboat": ("rover.parm", "motorboat.parm"),
    "motorboat-skid": ("rover.parm", "motorboat.parm", "rover-skid.parm"),
}
SERIAL_PORT_OFFSETS = {0: 0, 1: 2, 2: 3}
_CLONE_NEWNET = 0x40000000


def default_ardurover() -> Path:
    """Where scripts/build-sitl.sh installs the binary (beside it: default_params/)."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "usv-swarm" / "sitl" / "bin" / "ardurover"


def ardurover_or_skip() -> Path:
    """The ardurover binary; the test is skipped, saying where it looked, if there is none."""
    named = os.environ.get(ARDUROVER_ENV)
    binary = Path(named) if named else default_ardurover()
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        where = f"{ARDUROVER_ENV}={named}" if named else f"{ARDUROVER_ENV} unset and nothing at {binary}"
        pytest.skip(f"no ArduPilot SITL binary ({where}); scripts/build-sitl.sh builds one")
    return binary


def param_files(binary: Path, model: str) -> list[Path]:
    """ArduPilot's default parameter files of `model`, beside an installed binary or in its build tree."""
    # Installed: <place>/bin/ardurover and <place>/default_params; in a build tree:
    # <ardupilot>/build/sitl/bin/ardurover and <ardupilot>/Tools/autotest/default_params.
    places = [binary.parent.parent / "default_params"]
    if len(binary.parents) > 3:
        places.append(binary.parents[3] / "Tools" / "autotest" / "default_params")
    for folder in places:
        files = [folder / name for name in MODEL_PARAMS[model]]
        if all(f.is_file() for f in files):
            return files
    pytest.skip(f"no {', '.join(MODEL_PARAMS[model])} beside {binary} (default_params/) or in its source tree")


class Namespace:
    """A network namespace with nothing but its loopback, deleted at exit."""

    def __init__(self, name: str):
        self.name = name
        self.prefix = ["ip", "netns", "exec", name]

    def __enter__(self) -> Namespace:
        try:
            subprocess.run(["ip", "netns", "add", self.name], check=True, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.CalledProcessError) as exc:
            reason = (getattr(exc, "stderr", "") or str(exc)).strip()
            pytest.skip(f"cannot make a network namespace here (needs root or CAP_SYS_ADMIN): {reason}")
        subprocess.run(["ip", "-n", self.name, "link", "set", "lo", "up"], check=True, timeout=10)
        return self

    def __exit__(self, *exc) -> None:
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True, timeout=10)

    def call(self, fn: Callable, *args, **kwargs):
        """`fn(*args, **kwargs)` on a thread inside the namespace: the sockets it makes stay in it."""
        result: queue.Queue = queue.Queue()

        def inside():
            try:
                fd = os.open(f"/run/netns/{self.name}", os.O_RDONLY)
                try:
                    libc = ctypes.CDLL(None, use_errno=True)
                    if libc.setns(fd, _CLONE_NEWNET) != 0:
                        raise OSError(ctypes.get_errno(), f"setns into {self.name}")
                finally:
                    os.close(fd)
                result.put((True, fn(*args, **kwargs)))
            except BaseException as exc:  # handed to the caller's thread
                result.put((False, exc))

        thread = threading.Thread(target=inside)
        thread.start()
        thread.join()
        ok, value = result.get()
        if not ok:
            raise value
        return value


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    heading_deg: float = 0.0

    @property
    def argument(self) -> str:
        return f"{self.lat_deg:.9f},{self.lon_deg:.9f},0,{self.heading_deg:g}"


class SitlBoat:
    """One `ardurover` process in `namespace`, its eeprom and log in `folder`."""

    def __init__(self, namespace: Namespace, binary: Path, folder: Path, *, model: str = "motorboat",
                 instance: int = 0, home: Home = Home(43.0, 5.0), system: int = 1,
                 params: dict[str, float] | None = None):
        self.namespace, self.instance, self.system, self.home, self.model = namespace, instance, system, home, model
        folder.mkdir(parents=True, exist_ok=True)
        defaults = param_files(binary, model)
        if params:
            extra = folder / "test.parm"
            extra.write_text("".join(f"{name} {value}\n" for name, value in params.items()))
            defaults.append(extra)
        self.log_path = folder / "ardurover.log"
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                namespace.prefix + [str(binary), "--model", model, "--speedup", "1", "-I", str(instance),
                                    "--home", home.argument, "--sysid", str(system), "--serial0", "tcp:0",
                                    "--defaults", ",".join(map(str, defaults))],
                cwd=folder, stdout=log, stderr=subprocess.STDOUT)

    def port(self, serial: int) -> int:
        return 5760 + 10 * self.instance + SERIAL_PORT_OFFSETS[serial]

    def url(self, serial: int = 0) -> str:
        """The bridge's URL of SERIALn."""
        return f"tcp:127.0.0.1:{self.port(serial)}"

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> SitlBoat:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: What an Observer asks the boat to send, and how often [Hz].
OBSERVED_MESSAGES = {
    # Dense fixes: a record is compared with the fixes around its time, not one held sample.
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 25.0, mavlink2.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink2.MAVLINK_MSG_ID_VFR_HUD: 10.0, mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
    mavlink2.MAVLINK_MSG_ID_RC_CHANNELS: 10.0, mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0,
}
#: EKF_STATUS_REPORT flags of an EKF that knows the boat's absolute position, now and predicted.
#: SYS_STATUS's pre-arm bit alone comes up about 20 s before this, when arming still fails
#: ("AHRS: not using configured AHRS type").
EKF_POSITION_READY = (mavlink2.EKF_ATTITUDE | mavlink2.EKF_VELOCITY_HORIZ | mavlink2.EKF_POS_HORIZ_ABS
                      | mavlink2.EKF_PRED_POS_HORIZ_ABS)


@dataclass(frozen=True)
class Seen:
    received_s: float
    msg: mavlink2.MAVLink_message


class Observer:
    """A ground station of its own on a boat's SERIAL2: records what the vehicle says, with arrival times."""

    def __init__(self, boat: SitlBoat, *, system: int = 250, timeout_s: float = 30.0):
        self.boat = boat
        self._conn = boat.namespace.call(self._connect, boat, system, timeout_s)
        self._lock = threading.Lock()
        self._seen: dict[str, list[Seen]] = defaultdict(list)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()
        self._requested = 0.0

    @staticmethod
    def _connect(boat: SitlBoat, system: int, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return connect(boat.url(2), source_system=system, source_component=mavlink2.MAV_COMP_ID_MISSIONPLANNER)
            except OSError:
                if time.monotonic() > deadline or boat.proc.poll() is not None:
                    raise RuntimeError(f"SITL boat {boat.system}: nothing listens on SERIAL2 "
                                       f"({boat.url(2)}); see {boat.log_path}") from None
                time.sleep(0.2)

    def _receive(self) -> None:
        while not self._stop.is_set():
            msg = self._conn.recv_match(blocking=True, timeout=0.2)
            if msg is None or msg.get_type() == "BAD_DATA" or msg.get_srcSystem() != self.boat.system:
                continue
            with self._lock:
                self._seen[msg.get_type()].append(Seen(time.monotonic(), msg))

    def request_streams(self) -> None:
        for message_id, rate_hz in OBSERVED_MESSAGES.items():
            self._conn.mav.command_long_send(self.boat.system, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             message_id, 1e6 / rate_hz, 0, 0, 0, 0, 0)
        self._conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def seen(self, msg_type: str, since_s: float = 0.0) -> list[Seen]:
        with self._lock:
            return [s for s in self._seen[msg_type] if s.received_s >= since_s]

    def latest(self, msg_type: str):
        seen = self.seen(msg_type)
        return seen[-1].msg if seen else None

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        """Until the boat passes its pre-arm checks and knows where it is (EKF ready: about 40 s after boot)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.boat.proc.poll() is not None:
                raise RuntimeError(f"SITL boat {self.boat.system} exited {self.boat.proc.returncode}; "
                                   f"see {self.boat.log_path}")
            if time.monotonic() - self._requested > 2.0:  # until the boat listens
                self.request_streams()
                self._requested = time.monotonic()
            status, ekf = self.latest("SYS_STATUS"), self.latest("EKF_STATUS_REPORT")
            if (status is not None and status.onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_PREARM_CHECK
                    and ekf is not None and ekf.flags & EKF_POSITION_READY == EKF_POSITION_READY
                    and not ekf.flags & mavlink2.EKF_UNINITIALIZED):
                return
            time.sleep(0.2)
        raise TimeoutError(f"SITL boat {self.boat.system} not ready to arm within {timeout_s:g} s; "
                           f"see {self.boat.log_path}")

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        self._conn.mav.send(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._conn.close()

    def __enter__(self) -> Observer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
