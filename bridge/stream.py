"""The bridge's core, without Zenoh: start the links, stream each USV's mapped tau, stop safely.

Call order: `start_links` (first HEARTBEAT, the vehicle's parameters, mode, arming,
telemetry requests) ->
`Bridge` -> any number of `receive_tau` / `receive_state` / `step` -> `Bridge.shutdown`.
`step(now_s)` is driven by an injected clock; each link sends at its own rate.

Per link: before the first tau it streams zero setpoints (so a GUIDED target or an
RC override never expires into the autopilot's own timeout); with fresh tau it streams
the profile's setpoint; when tau goes stale (older than `staleness_timeout_s`) or the
controller flags SAFE_STOP, it sends a zero setpoint and requests HOLD, and from then
on streams zeros. It never leaves HOLD by itself: re-engaging a boat after a fault is
the operator's decision (restart the bridge, or change mode from the ground station).
`Bridge.shutdown` ends every link in HOLD and, with `disarm_at_end`, disarmed.
"""

from __future__ import annotations

import enum
import logging
import math
from concurrent.futures import Future, wait
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from bridge.clock import PeriodicTimer
from bridge.config import BridgeConfig
from bridge.connection import LinkError, LinkOpenError, SigningRequired
from bridge.link import HeartbeatTimeout, MavlinkLink
from bridge.params import AT_REST, RoverMode, VesselState
from bridge.profiles import Profile, get_profile
from bridge.vehicle_params import VehicleParamsError, vehicle_autopilot
from runtime.wire import STATE_DTYPE, Message, StateFlag, TauFlag

logger = logging.getLogger(__name__)

EventSink = Callable[[dict], None]


class BridgeStartError(LinkError):
    """One or more links failed to start; `errors` maps each USV to its exception."""

    def __init__(self, errors: dict[int, Exception], total: int):
        self.errors = dict(sorted(errors.items()))
        super().__init__(f"{len(errors)} of {total} MAVLink links failed to start:\n"
                         + "\n".join(f"  USV {usv}: {exc}" for usv, exc in self.errors.items()))

    @property
    def no_heartbeat(self) -> bool:
        return any(isinstance(exc, HeartbeatTimeout) for exc in self.errors.values())

    @property
    def open_failed(self) -> bool:
        return any(isinstance(exc, LinkOpenError) for exc in self.errors.values())

    @property
    def misconfigured(self) -> bool:
        """Some vehicle is not the boat the scenario describes, or cannot be mapped to as it is set up."""
        return any(isinstance(exc, VehicleParamsError) and not isinstance(exc, TimeoutError)
                   for exc in self.errors.values())


def _start_link(link: MavlinkLink, config: BridgeConfig, profile: Profile) -> None:
    try:
        _start_link_steps(link, config, profile)
    except TimeoutError as exc:
        # A vehicle with a signing key answers nothing unsigned but on its trusted channel 0:
        # every request times out, and the only sign of why is that its own frames are signed.
        if link.signed_frames_unverified:
            raise SigningRequired(f"{exc}; the vehicle signs its frames ({link.signed_frames_unverified} signed "
                                  "received) and ignores unsigned ones on this link: give the bridge its signing "
                                  "key ([bridge] signing_key_file or --signing-key)") from None
        raise


def _start_link_steps(link: MavlinkLink, config: BridgeConfig, profile: Profile) -> None:
    link.wait_heartbeat(config.heartbeat_timeout_s)
    commands = dict(ack_timeout_s=config.command_ack_timeout_s, attempts=config.command_attempts)
    # Before the mode changes: a boat the scenario describes wrongly is left as it was.
    if config.read_vehicle_params:
        link.autopilot = vehicle_autopilot(link, profile, **commands)
    if config.set_mode:
        link.set_mode(profile.vehicle_mode, confirm_timeout_s=config.confirm_timeout_s, **commands)
    if config.arm:
        link.arm(confirm_timeout_s=config.confirm_timeout_s, **commands)
    if link.config.telemetry:
        link.request_telemetry(link.config.stream_rate_hz, **commands)


def start_links(links: Sequence[MavlinkLink], config: BridgeConfig) -> None:
    """Wait for every vehicle's HEARTBEAT, read its parameters, set its mode, arm it, ask for telemetry, as configured.

    The links start in parallel (each on its own command thread); every failure is
    collected and raised once in a `BridgeStartError` naming each USV.
    """
    profile = get_profile(config.profile)
    futures = {link.usv: link.submit(_start_link, link, config, profile) for link in links}
    errors = {usv: future.exception() for usv, future in futures.items() if future.exception() is not None}
    if errors:
        raise BridgeStartError(errors, len(links))


class Phase(enum.Enum):
    WAITING = "waiting for tau"
    STREAMING = "streaming"
    HOLDING = "holding"


@dataclass(frozen=True)
class TauSample:
    tau_u_n: float
    tau_r_n_m: float
    flags: int
    received_s: float


class LinkStreamer:
    """One USV's stream: its timer, its phase, its HOLD request."""

    def __init__(self, link: MavlinkLink, profile: Profile, config: BridgeConfig, start_s: float,
                 on_event: EventSink):
        self.link = link
        self.usv = link.usv
        self.phase = Phase.WAITING
        self.hold: Future | None = None
        self.timer = PeriodicTimer(1.0 / link.config.stream_rate_hz, start_s)
        #: Setpoints replaced by the zero setpoint because the tau or the state was unusable.
        self.refused = 0
        self._profile = profile
        self._config = config
        self._on_event = on_event

    def _targets(self) -> dict:
        return dict(target_system=self.link.config.target_system,
                    target_component=self.link.config.target_component,
                    time_boot_ms=self.link.time_boot_ms())

    def send_zero(self) -> None:
        self.link.send(self._profile.zero_setpoint(self._config.hull, self.link.autopilot,
                                                   **self._targets()))

    def step(self, now_s: float, tau: TauSample | None, state: VesselState) -> None:
        if self.link.lost is not None or not self.timer.poll(now_s):
            return
        fresh = (tau is not None and now_s - tau.received_s <= self._config.staleness_timeout_s
                 and not tau.flags & TauFlag.SAFE_STOP)
        if self.phase is Phase.WAITING and fresh:
            self.phase = Phase.STREAMING
            self._on_event({"event": "streaming", "usv": self.usv})
        if self.phase is Phase.STREAMING and fresh:
            message, refusal = self._profile.checked_setpoint(tau.tau_u_n, tau.tau_r_n_m, state, self._config.hull,
                                                              self.link.autopilot, **self._targets())
            self.link.send(message)
            if refusal is not None:
                self._refused(refusal)
            return
        self.send_zero()
        if self.phase is Phase.STREAMING:
            if tau.flags & TauFlag.SAFE_STOP:
                reason = "controller commands a safe stop"
            else:
                reason = f"tau is {now_s - tau.received_s:.2f} s old"
            self.request_hold(reason)

    def _refused(self, reason: str) -> None:
        self.refused += 1
        if self.refused <= 3 or math.log10(self.refused).is_integer():
            logger.error("USV %d: zero setpoint sent instead (%d so far): %s", self.usv, self.refused, reason)
            self._on_event({"event": "setpoint_refused", "usv": self.usv, "count": self.refused, "reason": reason})

    def request_hold(self, reason: str) -> Future:
        """Ask for HOLD on the link's command thread (after the zero setpoint the caller sent)."""
        self.phase = Phase.HOLDING
        logger.warning("USV %d: %s: zero setpoints, requesting HOLD", self.usv, reason)
        self._on_event({"event": "hold", "usv": self.usv, "reason": reason, "result": "requested"})
        self.hold = self.link.submit(self.link.set_mode, RoverMode.HOLD,
                                     ack_timeout_s=self._config.command_ack_timeout_s,
                                     attempts=self._config.command_attempts,
                                     confirm_timeout_s=self._config.confirm_timeout_s)
        self.hold.add_done_callback(self._hold_done)
        return self.hold

    def _hold_done(self, future: Future) -> None:
        if future.cancelled():
            return
        error = future.exception()
        if error is None:
            logger.info("USV %d: HOLD confirmed", self.usv)
            self._on_event({"event": "hold", "usv": self.usv, "result": "confirmed"})
        else:
            logger.error("USV %d: HOLD failed: %s", self.usv, error)
            self._on_event({"event": "hold", "usv": self.usv, "result": "failed", "error": str(error)})

    def request_disarm(self) -> Future:
        """Ask for disarming on the link's command thread (once HOLD is confirmed)."""
        self._on_event({"event": "disarm", "usv": self.usv, "result": "requested"})
        future = self.link.submit(self.link.disarm, ack_timeout_s=self._config.command_ack_timeout_s,
                                  attempts=self._config.command_attempts,
                                  confirm_timeout_s=self._config.confirm_timeout_s)
        future.add_done_callback(self._disarm_done)
        return future

    def _disarm_done(self, future: Future) -> None:
        if future.cancelled():
            return
        error = future.exception()
        if error is None:
            logger.info("USV %d: disarmed", self.usv)
            self._on_event({"event": "disarm", "usv": self.usv, "result": "confirmed"})
        else:
            logger.error("USV %d: disarming failed: %s", self.usv, error)
            self._on_event({"event": "disarm", "usv": self.usv, "result": "failed", "error": str(error)})

    @property
    def held(self) -> bool:
        return self.hold is not None and self.hold.done() and not self.hold.cancelled() \
            and self.hold.exception() is None


class Bridge:
    """Every link's stream, fed with the latest TAU and STATE records."""

    def __init__(self, config: BridgeConfig, links: Sequence[MavlinkLink], start_s: float,
                 on_event: EventSink = lambda event: None):
        self.config = config
        profile = get_profile(config.profile)
        self.streamers = {link.usv: LinkStreamer(link, profile, config, start_s, on_event) for link in links}
        self._tau: dict[int, TauSample] = {}
        self._state: dict[int, VesselState] = {}

    def receive_tau(self, message: Message, received_s: float) -> None:
        """Take the TAU records of one message; USVs without a link are ignored."""
        for record in message.records:
            usv = int(record["usv"])
            if usv in self.streamers:
                self._tau[usv] = TauSample(float(record["tau_u"]), float(record["tau_r"]), int(record["flags"]),
                                           received_s)

    def receive_state(self, message: Message) -> None:
        """Take the STATE records of one message, used where a link has no telemetry of its own."""
        for record in message.records:
            usv = int(record["usv"])
            if usv in self.streamers:
                self._state[usv] = VesselState(*(float(record[f]) for f in ("x", "y", "psi", "u", "v", "r")))

    def state_of(self, usv: int, now_s: float) -> VesselState:
        """The vehicle's own fresh telemetry if its link has it, else the latest STATE record, else rest."""
        link = self.streamers[usv].link
        telemetry = link.telemetry() if link.config.telemetry else None
        if telemetry is not None and now_s - telemetry.received_s <= self.config.staleness_timeout_s:
            return telemetry.state
        return self._state.get(usv, AT_REST)

    def step(self, now_s: float) -> float:
        """Send what is due at `now_s`; return when the next send is due."""
        for usv, streamer in self.streamers.items():
            streamer.step(now_s, self._tau.get(usv), self.state_of(usv, now_s))
        return min(streamer.timer.next_due_s for streamer in self.streamers.values())

    def telemetry_records(self, now_s: float) -> np.ndarray:
        """STATE records of the vehicles whose links publish telemetry and have fresh telemetry."""
        rows = []
        for usv, streamer in self.streamers.items():
            if not streamer.link.config.telemetry:
                continue
            telemetry = streamer.link.telemetry()
            if telemetry is None or now_s - telemetry.received_s > self.config.staleness_timeout_s:
                continue
            s = telemetry.state
            flags = 0 if streamer.phase is Phase.STREAMING else StateFlag.ZERO_THRUST
            rows.append((usv, s.x, s.y, s.psi, s.u, s.v, s.r, flags))
        return np.array(rows, dtype=STATE_DTYPE)

    def shutdown(self, timeout_s: float | None = None) -> dict[int, Exception]:
        """Zero setpoints on every link, then HOLD where not already confirmed, then (`disarm_at_end`) disarm.

        Each stage waits for the acks and confirmations of every link at once, at most
        `timeout_s`. A vehicle is disarmed only once it is confirmed in HOLD. Returns the
        failures by USV (empty when every vehicle is confirmed in HOLD, and disarmed if asked).
        """
        if timeout_s is None:
            timeout_s = (self.config.command_attempts * self.config.command_ack_timeout_s
                         + self.config.confirm_timeout_s + 1.0)
        pending: dict[int, Future] = {}
        for usv, streamer in self.streamers.items():
            if streamer.link.lost is not None:
                continue
            streamer.send_zero()
            if streamer.held:
                continue
            if streamer.hold is not None and not streamer.hold.done():
                pending[usv] = streamer.hold
            else:
                pending[usv] = streamer.request_hold("bridge shutting down")
        errors = _failures(pending, timeout_s, "HOLD")
        if self.config.disarm_at_end:
            disarming = {usv: streamer.request_disarm() for usv, streamer in self.streamers.items()
                         if streamer.link.lost is None and streamer.held}
            errors.update(_failures(disarming, timeout_s, "disarming"))
        return dict(sorted(errors.items()))


def _failures(pending: dict[int, Future], timeout_s: float, what: str) -> dict[int, Exception]:
    """Wait for every future at once; the exception (or time-out) of each that failed, by USV."""
    wait(pending.values(), timeout=timeout_s)
    errors: dict[int, Exception] = {}
    for usv, future in pending.items():
        if not future.done():
            errors[usv] = TimeoutError(f"USV {usv}: {what} not confirmed within {timeout_s:g} s")
        elif future.exception() is not None:
            errors[usv] = future.exception()
    return errors
