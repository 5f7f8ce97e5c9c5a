"""A stand-in for an ArduPilot Rover on a real socket, to test and demonstrate the bridge without a boat.

It is not a vehicle model: it sends HEARTBEATs (and, if given a state, telemetry),
records and decodes every frame it receives, answers COMMAND_LONG as told (ignore the
first N, refuse some commands with a given result, or accept and apply mode changes
and arming), answers PARAM_REQUEST_READ and PARAM_REQUEST_LIST from its parameter
table as ArduPilot does (values cast to float, no answer for an unknown name), and can
sign like a real autopilot. Everything runs on one thread, as a
firmware main loop would.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Collection, Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.clock import PeriodicTimer
from bridge.connection import connect
from bridge.params import RoverMode, VesselState
from bridge.signing import SignatureGuard
from bridge.telemetry import telemetry_messages, vehicle_heartbeat
from runtime.geo import GeoOrigin

_POLL_S = 0.01


def _rover_defaults() -> dict[str, float]:
    defaults = {"WP_SPEED": 2.0, "ATC_STR_RAT_MAX": 120.0, "RCMAP_ROLL": 1, "RCMAP_THROTTLE": 3,
                "MOT_STR_THR_MIX": 0.5, "MOT_THST_EXPO": 0.0, "MOT_THR_MIN": 0, "MOT_THR_MAX": 100,
                "MOT_SLEWRATE": 100, "PILOT_STEER_TYPE": 0}
    for n in range(1, 17):
        defaults.update({f"RC{n}_MIN": 1100, f"RC{n}_TRIM": 1500, f"RC{n}_MAX": 1900, f"RC{n}_DZ": 0,
                         f"SERVO{n}_FUNCTION": 0})
    # Rover gives its steering and throttle inputs a deadzone, and those outputs their functions.
    defaults.update({"RC1_DZ": 30, "RC3_DZ": 30, "SERVO1_FUNCTION": 26, "SERVO3_FUNCTION": 70})
    return defaults


#: ArduPilot Rover's defaults of the parameters the bridge reads (steering on RC1 and SERVO1,
#: throttle on RC3 and SERVO3).
ROVER_DEFAULTS: Mapping[str, float] = _rover_defaults()
_REAL_PARAMETERS = {"WP_SPEED", "ATC_STR_RAT_MAX", "MOT_STR_THR_MIX", "MOT_THST_EXPO"}


def param_type(name: str) -> int:
    """The MAV_PARAM_TYPE ArduPilot gives a parameter of `ROVER_DEFAULTS` (RCMAP_* are AP_Int8)."""
    if name in _REAL_PARAMETERS:
        return mavlink2.MAV_PARAM_TYPE_REAL32
    return mavlink2.MAV_PARAM_TYPE_INT8 if name.startswith("RCMAP_") else mavlink2.MAV_PARAM_TYPE_INT16


@dataclass(frozen=True)
class Received:
    """A decoded frame and when it arrived [s, time.monotonic]."""

    received_s: float
    msg: mavlink2.MAVLink_message


class FakeAutopilot:
    """A fake Rover listening on `device` (``udpin:HOST:PORT`` or ``tcpin:HOST:PORT``; port 0 picks one)."""

    def __init__(self, device: str = "udpin:127.0.0.1:0", *, system: int = 1, component: int = 1,
                 mode: RoverMode | int = RoverMode.MANUAL, heartbeat_period_s: float = 0.2,
                 send_heartbeats: bool = True, ignore_commands: int = 0,
                 command_results: Mapping[int, int] | None = None, apply_commands: bool = True,
                 signing_key: bytes | None = None, telemetry_state: VesselState | None = None,
                 telemetry_period_s: float = 0.1, origin: GeoOrigin | None = None,
                 ekf_origin_m: tuple[float, float] = (0.0, 0.0), params: Mapping[str, float] | None = None,
                 param_ignore: Collection[str] = (), drop_param_requests: int = 0,
                 firmware: int = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA):
        """`params` override `ROVER_DEFAULTS`; names in `param_ignore` get no answer, as unknown ones;
        the first `drop_param_requests` PARAM_REQUEST_READs are dropped, as a full queue drops them."""
        self.system = system
        self.component = component
        self.mode = int(mode)
        self.armed = False
        self.telemetry_state = telemetry_state
        #: With an origin the fake also reports GLOBAL_POSITION_INT, the state taken in that origin's frame.
        self.origin = origin
        #: Where its EKF origin is, in that frame: LOCAL_POSITION_NED is relative to it.
        self.ekf_origin_m = ekf_origin_m
        self.params = {**ROVER_DEFAULTS, **(params or {})}
        self._param_ignore = set(param_ignore)
        self._drop_param_requests = drop_param_requests
        self._firmware = firmware
        self._conn = connect(device, source_system=system, source_component=component)
        self.signing = SignatureGuard(signing_key) if signing_key is not None else None
        if self.signing is not None:
            self.signing.install(self._conn.mav)
        self._scheme = device.partition(":")[0]
        self._socket = self._conn.listen if self._scheme == "tcpin" else self._conn.port
        self._send_heartbeats = send_heartbeats
        self._ignore_remaining = ignore_commands
        self._command_results = dict(command_results or {})
        self._apply_commands = apply_commands
        self._lock = threading.Lock()
        self._received_changed = threading.Condition()
        self.received: list[Received] = []
        self.sent_frames: list[bytes] = []
        self.bad_frames = 0
        now_s = time.monotonic()
        self._heartbeat_timer = PeriodicTimer(heartbeat_period_s, now_s)
        self._telemetry_timer = PeriodicTimer(telemetry_period_s, now_s)
        self._start_s = now_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"fake-autopilot-{system}", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self._socket.getsockname()[1]

    @property
    def url(self) -> str:
        """The URL a bridge link uses to reach this autopilot."""
        return f"{'tcp' if self._scheme == 'tcpin' else 'udpout'}:127.0.0.1:{self.port}"

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        with self._lock:
            self._conn.mav.send(msg)
            self.sent_frames.append(bytes(msg.get_msgbuf()))

    def send_raw(self, frame: bytes) -> None:
        """Put bytes on the wire as they are (forged or replayed frames)."""
        with self._lock:
            self._conn.write(frame)

    def statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        self.send(mavlink2.MAVLink_statustext_message(severity, text.encode()))

    def messages(self, msg_type: str, src_system: int | None = None) -> list[Received]:
        with self._received_changed:
            return [r for r in self.received if r.msg.get_type() == msg_type
                    and (src_system is None or r.msg.get_srcSystem() == src_system)]

    def wait_for(self, predicate: Callable[[mavlink2.MAVLink_message], bool], timeout_s: float,
                 what: str, *, start: int = 0) -> Received:
        """The first frame from index `start` on for which `predicate` holds; TimeoutError if none in time."""
        found: list[Received] = []

        def seen() -> bool:
            found[:] = [r for r in self.received[start:] if predicate(r.msg)][:1]
            return bool(found)

        with self._received_changed:
            if not self._received_changed.wait_for(seen, timeout=timeout_s):
                raise TimeoutError(f"fake autopilot {self.system}: no {what} within {timeout_s:g} s")
        return found[0]

    def _run(self) -> None:
        while not self._stop.is_set():
            now_s = time.monotonic()
            if self._send_heartbeats and self._heartbeat_timer.poll(now_s):
                self.send(vehicle_heartbeat(self.mode, self.armed, autopilot=self._firmware))
            if self.telemetry_state is not None and self._telemetry_timer.poll(now_s):
                for msg in telemetry_messages(self.telemetry_state, int((now_s - self._start_s) * 1000),
                                              self.origin, self.ekf_origin_m):
                    self.send(msg)
            if not self._conn.select(_POLL_S):
                continue
            while True:
                with self._lock:
                    msg = self._conn.recv_msg()
                if msg is None:
                    break
                self._handle(msg)

    def _handle(self, msg: mavlink2.MAVLink_message) -> None:
        if msg.get_type() == "BAD_DATA":
            self.bad_frames += 1
            return
        with self._received_changed:
            self.received.append(Received(time.monotonic(), msg))
            self._received_changed.notify_all()
        if getattr(msg, "target_system", None) != self.system:
            return
        if msg.get_type() == "COMMAND_LONG":
            self._answer(msg)
        elif msg.get_type() == "PARAM_REQUEST_READ":
            if self._drop_param_requests > 0:
                self._drop_param_requests -= 1
                return
            if msg.param_index == -1:
                name = msg.param_id
            elif 0 <= msg.param_index < len(self.params):
                name = list(self.params)[msg.param_index]
            else:
                return
            if name in self.params:
                self._send_param(name)
        elif msg.get_type() == "PARAM_REQUEST_LIST":
            for name in self.params:
                self._send_param(name)

    def _send_param(self, name: str) -> None:
        if name in self._param_ignore:
            return
        self.send(mavlink2.MAVLink_param_value_message(
            name.encode(), float(self.params[name]), param_type(name), len(self.params),
            list(self.params).index(name)))

    def _answer(self, command: mavlink2.MAVLink_command_long_message) -> None:
        if self._ignore_remaining > 0:
            self._ignore_remaining -= 1
            return
        result = self._command_results.get(command.command, mavlink2.MAV_RESULT_ACCEPTED)
        if result == mavlink2.MAV_RESULT_ACCEPTED and self._apply_commands:
            if command.command == mavlink2.MAV_CMD_DO_SET_MODE:
                self.mode = int(command.param2)
            elif command.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = command.param1 == 1.0
        self.send(mavlink2.MAVLink_command_ack_message(
            command=command.command, result=result, progress=0, result_param2=0,
            target_system=command.get_srcSystem(), target_component=command.get_srcComponent()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._conn.close()

    def __enter__(self) -> FakeAutopilot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
