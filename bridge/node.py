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

import argparse
import json
import logging
import signal
import sys
import threading
import time
import tomllib
from contextlib import ExitStack, contextmanager
from dataclasses import replace
from pathlib import Path

import zenoh

from bridge.clock import Clock, MonotonicClock, PeriodicTimer
from bridge.config import BridgeConfig, BridgeConfigError, parse_bridge_config
from bridge.export import ExportError, export_tlogs
from bridge.hil import HilConfigError, hil_usv_ids, run_hil
from bridge.hub import HeartbeatPump, ReceiveHub
from bridge.connection import LinkError, LinkOpenError
from bridge.link import MavlinkLink, StatusText
from bridge.profiles import PROFILES, UnknownProfileError
from bridge.signing import SigningKeyError, load_signing_key
from bridge.stream import Bridge, BridgeStartError, start_links
from bridge.tlog import TlogWriter, tlog_path
from usv_swarm.geo import GeoOrigin
from usv_swarm.nodes.common import START_TIMEOUT_S
from usv_swarm.wire import DEFAULT_RUN_ID, MsgType, WireError, Keys, decode, encode
from usv_swarm.zenoh_config import make_config, run_auth_from_environment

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
         input_timeout_s: float = 5.0, run_id: str = DEFAULT_RUN_ID, origin: GeoOrigin | None = None) -> None:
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
                        start_timeout_s=start_timeout_s, input_timeout_s=input_timeout_s)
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


# -- command line ------------------------------------------------------------------------------


def read_bridge_table(path: Path | str) -> dict:
    """The raw `[bridge]` table of a TOML file (a scenario); `BridgeConfigError` if there is none."""
    try:
        with open(path, "rb") as f:
            document = tomllib.load(f)
    except OSError as exc:
        raise BridgeConfigError(str(path), [f"cannot read the file: {exc.strerror}"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise BridgeConfigError(str(path), [f"not valid TOML: {exc}"]) from None
    except UnicodeDecodeError as exc:
        raise BridgeConfigError(str(path), [f"not UTF-8 text (byte {exc.start}): TOML files are UTF-8"]) from None
    if "bridge" not in document:
        raise BridgeConfigError(str(path), ["bridge: section missing"])
    return document["bridge"]


def has_mavlink_plants(path: Path | str) -> bool:
    """Whether the TOML file is a scenario with a `[[usv]]` whose ``plant = "mavlink"``."""
    try:
        with open(path, "rb") as f:
            document = tomllib.load(f)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False  # read_bridge_table says why
    usvs = document.get("usv", [])
    return isinstance(usvs, list) and any(isinstance(u, dict) and u.get("plant") == "mavlink" for u in usvs)


def load_bridge_config(path: Path | str) -> BridgeConfig:
    """The validated `[bridge]` section of a TOML file."""
    return parse_bridge_config(read_bridge_table(path), str(path))


def zenoh_config(*, connect: list[str], listen: list[str], config_file: str | None) -> zenoh.Config:
    """The node's Zenoh config, as every node makes it: multicast scouting off unless a config file turns
    it on, and the local run's secret when `usv-swarm run` started this node."""
    return make_config(listen, connect, config_file, auth=run_auth_from_environment())


def add_bridge_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``usv-swarm node bridge``."""
    parser.add_argument("config", type=Path, help="TOML file (the scenario) with the [bridge] section")
    parser.add_argument("--swarm", help="swarm name of the Zenoh keys (default: the scenario's [run] swarm "
                                         "with mavlink plants, else 'default')")
    parser.add_argument("--name", default="bridge", help="node name (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("results"),
                        help="directory for mavlink/usv<N>.tlog (default: %(default)s)")
    parser.add_argument("--profile", choices=sorted(PROFILES), help="override [bridge] profile")
    parser.add_argument("--signing-key", type=Path, metavar="FILE",
                        help="32-byte MAVLink 2 signing key; overrides [bridge] signing_key_file")
    parser.add_argument("--arm", action="store_true", help="arm every vehicle after the mode change")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="realtime",
                        help="the run's mode, with mavlink plants; only realtime can serve them")
    parser.add_argument("--start-timeout", type=float, default=START_TIMEOUT_S, metavar="S",
                        help="with mavlink plants: how long to wait for the run to start [s]")
    parser.add_argument("--input-timeout", type=float, default=5.0, metavar="S",
                        help="with mavlink plants: how long to wait for the recorder at the end [s]")
    parser.add_argument("--exit-with-parent", type=int, metavar="PID", help=argparse.SUPPRESS)
    _add_zenoh_arguments(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    return parser


def _add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file")
    parser.add_argument("--run-id", default=DEFAULT_RUN_ID, metavar="ID",
                        help="run id, the third chunk of every key (default: %(default)s)")


def _config_from_args(args: argparse.Namespace, scenario=None) -> BridgeConfig:
    table = read_bridge_table(args.config)
    if args.profile:
        table = dict(table, profile=args.profile)
    if args.arm:
        table = dict(table, arm=True)
    config = parse_bridge_config(table, str(args.config))
    if scenario is not None:  # a mavlink plant's link always has telemetry (as in the scenario)
        ids = set(scenario.mavlink_usv_ids)
        config = replace(config, links=tuple(replace(link, telemetry=True) if link.usv in ids else link
                                             for link in config.links))
    # A key given on the command line is relative to the working directory, not to the scenario.
    return config.with_signing_key(args.signing_key) if args.signing_key else config


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``usv-swarm node bridge`` with parsed `args`; return the exit code."""
    from usv_swarm.nodes.errors import RunEnded, StartRefused
    from usv_swarm.scenario import ScenarioError, load_geo_origin, load_scenario

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format=f"%(asctime)s bridge '{args.name}' %(levelname)s: %(message)s")
    if getattr(args, "exit_with_parent", None):
        from usv_swarm.nodes import _exit_with_parent

        _exit_with_parent(args.exit_with_parent)
    try:
        scenario = load_scenario(args.config) if has_mavlink_plants(args.config) else None
        # A file with a [geo] origin puts every boat's telemetry in its frame, HIL or not.
        origin = scenario.geo if scenario is not None else load_geo_origin(args.config)
        config = _config_from_args(args, scenario)
        swarm = args.swarm or (scenario.run.swarm if scenario is not None else "default")
        main(zenoh_config(connect=args.connect, listen=args.listen, config_file=args.zenoh_config),
             swarm, config, args.out, name=args.name, scenario=scenario, mode=args.mode,
             start_timeout_s=args.start_timeout, input_timeout_s=args.input_timeout, run_id=args.run_id,
             origin=origin)
    except (BridgeConfigError, SigningKeyError, UnknownProfileError, ScenarioError, HilConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except StartRefused as exc:
        print(f"error: {exc.reason}", file=sys.stderr)
        return EXIT_CONFIG
    except RunEnded as exc:
        print(f"error: {exc.reason}", file=sys.stderr)
        return EXIT_RUN
    except BridgeStartError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if exc.open_failed:
            return EXIT_LINK
        if exc.no_heartbeat:
            return EXIT_NO_HEARTBEAT
        return EXIT_CONFIG if exc.misconfigured else EXIT_COMMAND
    except LinkOpenError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_LINK
    except LinkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_COMMAND
    return EXIT_OK


def add_export_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Arguments of ``usv-swarm export-mavlink DIR --profile P``."""
    parser.add_argument("results_dir", type=Path, help="a finished run's directory (with trajectory.csv)")
    parser.add_argument("--profile", required=True, choices=sorted(PROFILES), help="mapping profile")
    parser.add_argument("--config", type=Path,
                        help="TOML file with a [bridge] section for system ids, rates and autopilot parameters "
                             "(default: vehicle system id = USV + 1, ArduPilot defaults)")
    return parser


def run_export_from_args(args: argparse.Namespace) -> int:
    """Run ``usv-swarm export-mavlink`` with parsed `args`; return the exit code."""
    try:
        config = load_bridge_config(args.config) if args.config else None
        written = export_tlogs(args.results_dir, args.profile, config)
    except (BridgeConfigError, ExportError, UnknownProfileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    for path in written:
        print(path)
    return EXIT_OK


if __name__ == "__main__":
    from usv_swarm.cli_help import HelpfulParser

    sys.exit(run_from_args(add_bridge_arguments(HelpfulParser(prog="python -m bridge.node")).parse_args()))
