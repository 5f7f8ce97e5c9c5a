"""The bridge as a Zenoh node: the swarm's TAU in, one MAVLink link per USV out, telemetry STATE back.

`main` is the node; `add_bridge_arguments` / `run_from_args` hang it under the CLI as
``usv-swarm node bridge``, and `add_export_arguments` / `run_export_from_args` give
``usv-swarm export-mavlink DIR --profile P``. Exit codes: `EXIT_OK`, `EXIT_CONFIG`
(bad configuration, key or profile, or a vehicle whose parameters differ from the
scenario's), `EXIT_NO_HEARTBEAT` (a vehicle is silent), `EXIT_COMMAND` (a parameter
read, mode change, arming, HOLD or disarming was refused, unanswered or not
confirmed), `EXIT_LINK` (a connection URL could not be opened), `EXIT_RUN` (hardware in
the loop: the run ended early, see `bridge.hil`).

When the scenario has USVs with ``[[usv]] plant = "mavlink"``, the node is their plant
node in a realtime distributed run (`bridge.hil`) and ends with the run.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import zenoh

from bridge.clock import Clock, MonotonicClock, PeriodicTimer
from bridge.config import BridgeConfig
from bridge.connection import LinkError
from bridge.hil import HilConfigError, hil_usv_ids, run_hil
from bridge.hub import HeartbeatPump, ReceiveHub
from bridge.link import MavlinkLink, StatusText
from bridge.signing import load_signing_key
from bridge.stream import Bridge, start_links
from bridge.tlog import TlogWriter, tlog_path
from runtime.geo import GeoOrigin
from runtime.node import START_TIMEOUT_S
from runtime.wire import DEFAULT_RUN_ID, MsgType, WireError, Keys, decode, encode

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_NO_HEARTBEAT = 3
EXIT_COMMAND = 4
EXIT_LINK = 5
EXIT_RUN = 6


class BridgeShutdownError(LinkError):
    """Some vehicles were not confirmed in HOLD (or, with disarm_at_end, disarmed) when the bridge stopped."""

    def __init__(self, errors: dict[int, Exception]):
        self.errors = errors
        super().__init__("not every vehicle is confirmed in HOLD and, where asked, disarmed:\n"
                         + "\n".join(f"  USV {usv}: {exc}" for usv, exc in sorted(errors.items())))


class _LatestByKey:
    """The latest payload per key expression, filled by Zenoh callbacks and emptied by the loop."""

    def __init__(self, clock: Clock):
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[bytes, float]] = {}

    def callback(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: copy and return; decoding is the loop's job.
        entry = (sample.payload.to_bytes(), self._clock.now_s())
        with self._lock:
            self._latest[str(sample.key_expr)] = entry

    def take(self) -> list[tuple[str, bytes, float]]:
        with self._lock:
            latest, self._latest = self._latest, {}
        return [(key, payload, received_s) for key, (payload, received_s) in latest.items()]


@contextmanager
def _stop_on_signals(stop: threading.Event):
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(zenoh_config: zenoh.Config, swarm: str, bridge_config: BridgeConfig, out_dir: Path | str, *,
         name: str = "bridge", stop: threading.Event | None = None, clock: Clock | None = None,
         scenario=None, mode: str = "realtime", start_timeout_s: float = START_TIMEOUT_S,
         input_timeout_s: float = 5.0, run_id: str = DEFAULT_RUN_ID, origin: GeoOrigin | None = None,
         scenario_digest: str = "") -> None:
    """Run the bridge node until `stop` is set (or, when `stop` is None, until SIGINT or SIGTERM).

    Opens every link and waits for its vehicle (`BridgeStartError` if any fails),
    declares the liveliness token ``keys.alive("bridge", name)``, then streams each
    USV's latest tau until stopped, and finally sends zero setpoints and HOLD on every
    link, then disarms (``disarm_at_end``) (`BridgeShutdownError` if a vehicle is not
    confirmed in HOLD, or disarmed). Logs go to
    ``out_dir/mavlink/usv<N>.tlog``; events (streaming, hold, statustext) to
    ``keys.event("bridge", name)`` as JSON. Without `stop` it must run on the main thread.

    With a `scenario` that has mavlink USVs (`[[usv]] plant = "mavlink"`) the node is
    instead their plant node in the scenario's run (`bridge.hil.run_hil`, realtime
    `mode` only) and returns once the run is done; a run ended early raises `RunEnded`.
    Telemetry is taken in `origin`'s frame (the scenario's `[geo] origin`; a scenario with
    mavlink plants has one), else in each autopilot's own EKF frame (LOCAL_POSITION_NED).
    """
    keys = Keys(swarm, run_id)
    clock = clock or MonotonicClock()
    if origin is None and scenario is not None:
        origin = scenario.geo
    hil_ids = hil_usv_ids(scenario, bridge_config)
    if hil_ids and mode != "realtime":
        raise HilConfigError(f"mavlink plants need --mode realtime, got {mode!r} "
                             "(lockstep cannot wait on a real boat)")
    signing_key = load_signing_key(bridge_config.signing_key_file) if bridge_config.signing_key_file else None
    with ExitStack() as stack:
        if stop is None:
            stop = threading.Event()
            stack.enter_context(_stop_on_signals(stop))
        session = stack.enter_context(zenoh.open(zenoh_config))

        def publish_event(event: dict) -> None:
            session.put(keys.event("bridge", name), json.dumps(event))

        def on_statustext(usv: int, status: StatusText) -> None:
            publish_event({"event": "statustext", "usv": usv, "severity": status.severity, "text": status.text})

        hub = ReceiveHub().start()
        stack.callback(hub.stop)
        links: list[MavlinkLink] = []
        for link_config in bridge_config.links:
            tlog = TlogWriter(tlog_path(out_dir, link_config.usv))
            stack.callback(tlog.close)
            link = MavlinkLink.open(link_config, clock=clock, tlog=tlog, signing_key=signing_key, hub=hub,
                                    on_statustext=on_statustext, origin=origin)
            stack.callback(link.close)
            links.append(link)
        pump = HeartbeatPump(links, clock).start()
        stack.callback(pump.stop)
        start_links(links, bridge_config)

        bridge = Bridge(bridge_config, links, clock.now_s(), on_event=publish_event)
        if hil_ids:
            logger.info("bridge %s: plant node of USV %s, %d links streaming %s", name,
                        ", ".join(map(str, hil_ids)), len(links), bridge_config.profile)
            try:
                run_hil(session, keys, name, scenario, bridge, hil_ids, clock, stop, mode=mode,
                        start_timeout_s=start_timeout_s, input_timeout_s=input_timeout_s,
                        scenario_digest=scenario_digest)
            finally:
                errors = bridge.shutdown()
                if errors:
                    logger.error("%s", BridgeShutdownError(errors))
            if errors:
                raise BridgeShutdownError(errors)
            return
        tau_inbox, state_inbox = _LatestByKey(clock), _LatestByKey(clock)
        stack.enter_context(session.declare_subscriber(keys.tau, tau_inbox.callback))
        stack.enter_context(session.declare_subscriber(keys.state_all, state_inbox.callback))
        stack.enter_context(session.liveliness().declare_token(keys.alive("bridge", name)))
        logger.info("bridge %s: %d links streaming %s", name, len(links), bridge_config.profile)
        try:
            _run(bridge, session, keys, name, tau_inbox, state_inbox, clock, stop)
        finally:
            errors = bridge.shutdown()
        if errors:
            raise BridgeShutdownError(errors)


def _run(bridge: Bridge, session: zenoh.Session, keys: Keys, name: str, tau_inbox: _LatestByKey,
         state_inbox: _LatestByKey, clock: Clock, stop: threading.Event) -> None:
    start_s = clock.now_s()
    own_state_key = keys.state(name)
    telemetry_rates_hz = [link.stream_rate_hz for link in bridge.config.links if link.telemetry]
    telemetry_timer = PeriodicTimer(1.0 / max(telemetry_rates_hz), start_s) if telemetry_rates_hz else None
    telemetry_step = 0
    run_epoch_ns = time.time_ns()
    refused_keys: set[str] = set()

    def decoded(key: str, payload: bytes):
        try:
            return decode(payload)
        except WireError as exc:
            if key not in refused_keys:
                refused_keys.add(key)
                logger.warning("bridge %s: ignoring payloads on %s: %s", name, key, exc)
            return None

    while not stop.is_set():
        for key, payload, received_s in tau_inbox.take():
            message = decoded(key, payload)
            if message is not None and message.type is MsgType.TAU:
                run_epoch_ns = message.epoch_ns
                bridge.receive_tau(message, received_s)
        for key, payload, _ in state_inbox.take():
            message = decoded(key, payload) if key != own_state_key else None
            if message is not None and message.type is MsgType.STATE:
                bridge.receive_state(message)
        now_s = clock.now_s()
        next_due_s = bridge.step(now_s)
        if telemetry_timer is not None:
            if telemetry_timer.poll(now_s):
                records = bridge.telemetry_records(now_s)
                if len(records):
                    session.put(own_state_key, encode(MsgType.STATE, records, epoch_ns=run_epoch_ns,
                                                      step=telemetry_step, t_s=now_s - start_s,
                                                      wall_ns=time.time_ns()))
                telemetry_step += 1
            next_due_s = min(next_due_s, telemetry_timer.next_due_s)
        stop.wait(max(0.0, next_due_s - clock.now_s()))
