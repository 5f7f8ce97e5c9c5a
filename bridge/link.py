"""One MAVLink 2 link to one vehicle, behaving as a well-mannered ground station.

Threads and call order. `MavlinkLink.open` -> any of `wait_heartbeat`, `send`,
`set_mode`, `arm`, ... -> `close`. A `ReceiveHub` thread receives on every link it
is given (one of its own when none is), waiting on all their sockets at once. A
`HeartbeatPump` thread (both in `bridge.hub`) sends the 1 Hz HEARTBEATs of every
link, so neither the setpoint stream nor a command waiting for its ACK can delay them.
`send` may be called from any thread; each frame is sent and logged under the link's
lock, which is held for one frame only. Commands (`command_long`, `set_mode`, `arm`,
`disarm`) block until
acknowledged and confirmed; `submit` runs them on the link's own worker thread instead.

Every wait that can time out raises a named exception (`HeartbeatTimeout`,
`CommandTimeout`, `NotConfirmed`); none returns None.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Sequence

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.clock import Clock, wall_clock_us
from bridge.config import LinkConfig
from bridge.connection import (CommandRefused, CommandTimeout, HeartbeatTimeout, NotConfirmed, command_name,
                               open_connection, result_name)
from bridge.hub import ReceiveHub
from bridge.params import RoverMode, VesselState
from bridge.signing import SignatureGuard, SigningCounts
from bridge.telemetry import mode_name, state_from_global_position, state_from_telemetry
from bridge.tlog import TlogWriter
from runtime.geo import GeoOrigin

logger = logging.getLogger(__name__)

_STATUSTEXT_LOG_LEVELS = {
    mavlink2.MAV_SEVERITY_EMERGENCY: logging.CRITICAL, mavlink2.MAV_SEVERITY_ALERT: logging.CRITICAL,
    mavlink2.MAV_SEVERITY_CRITICAL: logging.CRITICAL, mavlink2.MAV_SEVERITY_ERROR: logging.ERROR,
    mavlink2.MAV_SEVERITY_WARNING: logging.WARNING, mavlink2.MAV_SEVERITY_NOTICE: logging.INFO,
    mavlink2.MAV_SEVERITY_INFO: logging.INFO, mavlink2.MAV_SEVERITY_DEBUG: logging.DEBUG,
}


@dataclass(frozen=True)
class VehicleHeartbeat:
    """The vehicle's latest HEARTBEAT; `count` numbers them from 1 as they arrive."""

    custom_mode: int
    base_mode: int
    system_status: int
    received_s: float
    count: int
    #: MAV_AUTOPILOT_*: which firmware the vehicle runs.
    autopilot: int = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True)
class StatusText:
    received_s: float
    severity: int
    text: str


@dataclass(frozen=True)
class Telemetry:
    """The vehicle's state from its latest position and ATTITUDE; `received_s` of the older."""

    state: VesselState
    received_s: float


class MavlinkLink:
    """One vehicle's link: sends (and logs) frames, receives its HEARTBEAT, acks, telemetry and STATUSTEXT."""

    def __init__(self, conn, config: LinkConfig, *, clock: Clock, tlog: TlogWriter | None = None,
                 signing: SignatureGuard | None = None, on_statustext: Callable[[int, StatusText], None] | None = None,
                 wall_clock: Callable[[], int] = wall_clock_us, origin: GeoOrigin | None = None):
        self.config = config
        #: The scenario's `[geo] origin`: with it the state is GLOBAL_POSITION_INT projected into the
        #: scenario's frame; without, LOCAL_POSITION_NED in the autopilot's own EKF frame.
        self.origin = origin
        #: The autopilot parameters the mapping uses: the configured ones, then the vehicle's once read.
        self.autopilot = config.autopilot
        self.url = config.url
        self.usv = config.usv
        self._conn = conn
        self._clock = clock
        self._tlog = tlog
        self._signing = signing
        self._on_statustext = on_statustext
        self._wall_clock = wall_clock
        self._start_s = clock.now_s()
        self._lock = threading.Lock()
        self._heartbeat_changed = threading.Condition()
        self._heartbeat: VehicleHeartbeat | None = None
        self._acks: queue.Queue[tuple[mavlink2.MAVLink_command_ack_message, int]] = queue.Queue()
        self._command_lock = threading.Lock()
        #: Every PARAM_VALUE from the vehicle, for `bridge.vehicle_params` to take.
        self.param_values: queue.Queue[mavlink2.MAVLink_param_value_message] = queue.Queue()
        self._local_position: tuple[mavlink2.MAVLink_local_position_ned_message, float] | None = None
        self._global_position: tuple[mavlink2.MAVLink_global_position_int_message, float] | None = None
        self._attitude: tuple[mavlink2.MAVLink_attitude_message, float] | None = None
        self.statustexts: list[StatusText] = []
        self.bad_frames = 0
        self.lost: str | None = None
        self._closing = threading.Event()
        self._hub: ReceiveHub | None = None
        self._own_hub = False
        self._commands = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"usv{self.usv}-commands")
        if signing is not None:
            signing.install(conn.mav)
        if isinstance(conn, mavutil.mavtcp):
            # mavtcp prints and retries on EOF or reset, forever in a receive loop; record it once instead.
            conn.handle_eof = conn.handle_disconnect = self._on_connection_lost

    @classmethod
    def open(cls, config: LinkConfig, *, clock: Clock, tlog: TlogWriter | None = None,
             signing_key: bytes | None = None, hub: ReceiveHub | None = None,
             on_statustext: Callable[[int, StatusText], None] | None = None,
             wall_clock: Callable[[], int] = wall_clock_us, origin: GeoOrigin | None = None) -> MavlinkLink:
        """Open `config.url` and start receiving on `hub` (a private one if None).

        Raises `LinkOpenError` when the URL cannot be opened.
        """
        link = cls(open_connection(config), config, clock=clock, tlog=tlog,
                   signing=SignatureGuard(signing_key) if signing_key is not None else None,
                   on_statustext=on_statustext, wall_clock=wall_clock, origin=origin)
        link.start(hub)
        return link

    # -- sending -----------------------------------------------------------------------------

    def start(self, hub: ReceiveHub | None = None) -> None:
        """Start receiving on `hub`, or on a hub of the link's own that `close` stops."""
        self._own_hub = hub is None
        self._hub = ReceiveHub().start() if hub is None else hub
        self._hub.add(self)

    @property
    def fd(self) -> int:
        return self._conn.fd

    def time_boot_ms(self) -> int:
        """Milliseconds since the link opened, the bridge's "time since boot" in setpoints."""
        return int((self._clock.now_s() - self._start_s) * 1000) & 0xFFFFFFFF

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Sign (if signing), send and log one message."""
        with self._lock:
            self._conn.mav.send(msg)
            if self._tlog is not None:
                self._tlog.write(self._wall_clock(), msg.get_msgbuf())

    def send_heartbeat(self) -> None:
        self.send(mavlink2.MAVLink_heartbeat_message(
            type=mavlink2.MAV_TYPE_GCS, autopilot=mavlink2.MAV_AUTOPILOT_INVALID, base_mode=0,
            custom_mode=0, system_status=mavlink2.MAV_STATE_ACTIVE, mavlink_version=3))
        if self._tlog is not None:
            self._tlog.flush()

    # -- receiving ---------------------------------------------------------------------------

    def _on_connection_lost(self) -> None:
        if self.lost is None:
            self.lost = f"{self.url}: connection closed by the vehicle"
            logger.error("USV %d: %s", self.usv, self.lost)

    def receive_available(self) -> None:
        """Parse and handle every frame that has arrived; called by the hub when the socket is readable."""
        while True:
            try:
                with self._lock:
                    if self._closing.is_set():
                        return
                    msg = self._conn.recv_msg()
            except OSError as exc:
                self._on_connection_lost()
                logger.error("USV %d: receiving on %s failed: %s", self.usv, self.url, exc)
                return
            if msg is None:
                return
            self._dispatch(msg)

    def _dispatch(self, msg: mavlink2.MAVLink_message) -> None:
        msg_type = msg.get_type()
        if msg_type == "BAD_DATA":
            self.bad_frames += 1
            return
        now_s = self._clock.now_s()
        if self._tlog is not None:
            self._tlog.write(self._wall_clock(), msg.get_msgbuf())
        if msg.get_srcSystem() != self.config.target_system:
            return
        from_autopilot = msg.get_srcComponent() == self.config.target_component
        if msg_type == "HEARTBEAT" and from_autopilot:
            with self._heartbeat_changed:
                count = self._heartbeat.count + 1 if self._heartbeat else 1
                self._heartbeat = VehicleHeartbeat(msg.custom_mode, msg.base_mode, msg.system_status, now_s,
                                                   count, msg.autopilot)
                self._heartbeat_changed.notify_all()
        elif msg_type == "COMMAND_ACK" and msg.target_system in (0, self.config.own_system):
            self._acks.put((msg, self._heartbeat.count if self._heartbeat else 0))
        elif msg_type == "STATUSTEXT":
            status = StatusText(now_s, msg.severity, msg.text)
            self.statustexts.append(status)
            logger.log(_STATUSTEXT_LOG_LEVELS.get(msg.severity, logging.INFO), "USV %d says: %s",
                       self.usv, msg.text)
            if self._on_statustext is not None:
                self._on_statustext(self.usv, status)
        elif msg_type == "LOCAL_POSITION_NED" and from_autopilot:
            self._local_position = (msg, now_s)
        elif msg_type == "GLOBAL_POSITION_INT" and from_autopilot:
            self._global_position = (msg, now_s)
        elif msg_type == "ATTITUDE" and from_autopilot:
            self._attitude = (msg, now_s)
        elif msg_type == "PARAM_VALUE" and from_autopilot:
            self.param_values.put(msg)

    @property
    def heartbeat(self) -> VehicleHeartbeat | None:
        """The vehicle's latest HEARTBEAT, None before the first."""
        return self._heartbeat

    @property
    def signing_counts(self) -> SigningCounts | None:
        return self._signing.counts if self._signing is not None else None

    @property
    def signed_frames_unverified(self) -> int:
        """Signed frames from the vehicle while this link has no key (it then ignores our unsigned ones)."""
        return self._conn.mav.signing.sig_count if self._signing is None else 0

    def telemetry(self) -> Telemetry | None:
        """The vehicle's state from its latest telemetry, None before both messages have arrived."""
        position, attitude = (self._local_position if self.origin is None else self._global_position), self._attitude
        if position is None or attitude is None:
            return None
        if self.origin is None:
            state = state_from_telemetry(position[0], attitude[0])
        else:
            state = state_from_global_position(position[0], attitude[0], self.origin)
        return Telemetry(state, min(position[1], attitude[1]))

    def _await_heartbeat(self, predicate: Callable[[VehicleHeartbeat], bool], *, newer_than: int,
                         timeout_s: float, error: Callable[[VehicleHeartbeat | None], Exception]
                         ) -> VehicleHeartbeat:
        def satisfied() -> bool:
            heartbeat = self._heartbeat
            return heartbeat is not None and heartbeat.count > newer_than and predicate(heartbeat)

        with self._heartbeat_changed:
            if not self._heartbeat_changed.wait_for(satisfied, timeout=timeout_s):
                raise error(self._heartbeat)
            return self._heartbeat

    def wait_heartbeat(self, timeout_s: float) -> VehicleHeartbeat:
        """The vehicle's first HEARTBEAT; `HeartbeatTimeout` naming the URL if none comes in `timeout_s`.

        When frames came but were refused for their signature, the error says so: the
        vehicle is there, its key (or its signing) is not the bridge's.
        """
        def error(_) -> HeartbeatTimeout:
            message = (f"{self.url}: no HEARTBEAT from system {self.config.target_system} component "
                       f"{self.config.target_component} within {timeout_s:g} s")
            counts = self.signing_counts
            if counts is not None and counts.refused:
                message += (f"; {counts.refused} frames from the vehicle refused: bad signature "
                            f"{counts.bad_signature}, unsigned {counts.unsigned}, replayed {counts.replayed}; "
                            "check the signing key")
            return HeartbeatTimeout(message)

        return self._await_heartbeat(lambda heartbeat: True, newer_than=0, timeout_s=timeout_s, error=error)

    # -- commands ----------------------------------------------------------------------------

    def submit(self, fn: Callable, *args, **kwargs) -> Future:
        """Run `fn(*args, **kwargs)` on this link's command thread, one command after the other."""
        return self._commands.submit(fn, *args, **kwargs)

    def command_long(self, command: int, params: Sequence[float], *, ack_timeout_s: float,
                     attempts: int) -> int:
        """Send COMMAND_LONG until its COMMAND_ACK, `confirmation` counting the attempts from 0.

        Returns how many vehicle HEARTBEATs had arrived when the ACCEPTED ack did, so a
        caller can look for the result in the ones after. Raises `CommandRefused` (any
        result but ACCEPTED or IN_PROGRESS, by name) or `CommandTimeout`.
        """
        name = command_name(command)
        padded = tuple(params) + (0.0,) * (7 - len(params))
        with self._command_lock:
            self._drain_acks()
            for confirmation in range(attempts):
                self.send(mavlink2.MAVLink_command_long_message(
                    self.config.target_system, self.config.target_component, command, confirmation, *padded))
                try:
                    ack, heartbeats_at_ack = self._await_ack(command, ack_timeout_s)
                except queue.Empty:
                    logger.info("USV %d: no ack for %s (attempt %d of %d)", self.usv, name, confirmation + 1,
                                attempts)
                    continue
                if ack.result != mavlink2.MAV_RESULT_ACCEPTED:
                    raise CommandRefused(f"{self.url}: vehicle {self.config.target_system} refused {name}: "
                                         f"{result_name(ack.result)}", command=command, result=ack.result)
                return heartbeats_at_ack
        raise CommandTimeout(f"{self.url}: no COMMAND_ACK for {name} from vehicle {self.config.target_system} "
                             f"after {attempts} attempts {ack_timeout_s:g} s apart")

    def _drain_acks(self) -> None:
        while True:
            try:
                self._acks.get_nowait()
            except queue.Empty:
                return

    def _await_ack(self, command: int, timeout_s: float) -> tuple[mavlink2.MAVLink_command_ack_message, int]:
        """The next final ack of `command`; IN_PROGRESS restarts the wait. Raises queue.Empty on timeout.

        A round trip is waited for in real time, whatever clock drives the periodic sends.
        """
        deadline_s = time.monotonic() + timeout_s
        while True:
            ack, heartbeats = self._acks.get(timeout=max(0.0, deadline_s - time.monotonic()))
            if ack.command != command:
                continue
            if ack.result == mavlink2.MAV_RESULT_IN_PROGRESS:
                deadline_s = time.monotonic() + timeout_s
                continue
            return ack, heartbeats

    def set_mode(self, mode: RoverMode | int, *, ack_timeout_s: float, attempts: int,
                 confirm_timeout_s: float) -> VehicleHeartbeat:
        """Request Rover mode `mode` (MAV_CMD_DO_SET_MODE) and return the HEARTBEAT that shows it."""
        heartbeats_at_ack = self.command_long(
            mavlink2.MAV_CMD_DO_SET_MODE, (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode)),
            ack_timeout_s=ack_timeout_s, attempts=attempts)
        return self._await_heartbeat(
            lambda heartbeat: heartbeat.custom_mode == mode, newer_than=heartbeats_at_ack,
            timeout_s=confirm_timeout_s,
            error=lambda last: NotConfirmed(
                f"{self.url}: vehicle {self.config.target_system} accepted {mode_name(mode)} but its HEARTBEAT "
                f"shows {mode_name(last.custom_mode) if last else 'nothing'} after {confirm_timeout_s:g} s"))

    def arm(self, *, ack_timeout_s: float, attempts: int, confirm_timeout_s: float) -> VehicleHeartbeat:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM) and return the HEARTBEAT that shows it armed."""
        return self._arm_disarm(True, ack_timeout_s=ack_timeout_s, attempts=attempts,
                                confirm_timeout_s=confirm_timeout_s)

    def disarm(self, *, ack_timeout_s: float, attempts: int, confirm_timeout_s: float) -> VehicleHeartbeat:
        """Disarm (MAV_CMD_COMPONENT_ARM_DISARM, param1 = 0) and return the HEARTBEAT that shows it disarmed."""
        return self._arm_disarm(False, ack_timeout_s=ack_timeout_s, attempts=attempts,
                                confirm_timeout_s=confirm_timeout_s)

    def _arm_disarm(self, arm: bool, *, ack_timeout_s: float, attempts: int,
                    confirm_timeout_s: float) -> VehicleHeartbeat:
        heartbeats_at_ack = self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,),
                                              ack_timeout_s=ack_timeout_s, attempts=attempts)
        return self._await_heartbeat(
            lambda heartbeat: heartbeat.armed == arm, newer_than=heartbeats_at_ack, timeout_s=confirm_timeout_s,
            error=lambda _: NotConfirmed(
                f"{self.url}: vehicle {self.config.target_system} accepted {'arming' if arm else 'disarming'} "
                f"but its HEARTBEAT shows it {'disarmed' if arm else 'armed'} after {confirm_timeout_s:g} s"))

    def request_telemetry(self, rate_hz: float, *, ack_timeout_s: float, attempts: int) -> None:
        """Ask for the position messages and ATTITUDE at `rate_hz` (MAV_CMD_SET_MESSAGE_INTERVAL).

        GLOBAL_POSITION_INT is asked for even when the state is not taken from it, so that the
        tlog puts the boat on a ground station's map.
        """
        for message_id in (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                           mavlink2.MAVLINK_MSG_ID_ATTITUDE):
            self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (message_id, 1e6 / rate_hz),
                              ack_timeout_s=ack_timeout_s, attempts=attempts)

    def close(self) -> None:
        """Stop receiving and commanding, and close the connection (the log is the caller's); idempotent."""
        if self._closing.is_set():
            return
        self._commands.shutdown(wait=True, cancel_futures=True)
        self._closing.set()
        if self._hub is not None:
            self._hub.remove(self)
            if self._own_hub:
                self._hub.stop()
        with self._lock:
            self._conn.close()
