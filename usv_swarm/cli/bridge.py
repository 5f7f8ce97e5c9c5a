"""``usv-swarm node bridge`` and ``usv-swarm export-mavlink``: the MAVLink bridge's command line.

The bridge itself (`bridge.node.main`, `bridge.export.export_tlogs`) takes what it serves as
arguments; here the scenario file becomes them: its `[bridge]` table, its mavlink USVs
(hardware in the loop, `bridge.hil`), its `[geo]` origin and its digest. Exit codes are the
bridge's (`bridge.node.EXIT_OK` ...). ``python -m usv_swarm.cli.bridge SCENARIO`` is the
node without the rest of the `usv-swarm` command line.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path

import zenoh

from bridge.config import BridgeConfig, BridgeConfigError, parse_bridge_config
from bridge.connection import LinkError, LinkOpenError
from bridge.export import ExportError, export_tlogs
from bridge.hil import HilConfigError
from bridge.node import (EXIT_COMMAND, EXIT_CONFIG, EXIT_LINK, EXIT_NO_HEARTBEAT, EXIT_OK, EXIT_RUN, main)
from bridge.profiles import PROFILES, UnknownProfileError
from bridge.signing import SigningKeyError
from bridge.stream import BridgeStartError
from runtime.clocks import use_fifo_scheduling
from runtime.geo import GeoOrigin
from runtime.node import START_TIMEOUT_S
from runtime.wire import DEFAULT_RUN_ID
from runtime.zenoh_config import make_config, run_auth_from_environment
from usv_swarm.cli.arguments import fifo_priority, positive_seconds




def read_bridge_table(path: Path | str) -> dict:
    """The raw `[bridge]` table of a TOML file (a scenario); `BridgeConfigError` if there is none."""
    from usv_swarm.scenario import ScenarioError, read_toml

    try:
        document = read_toml(path)
    except ScenarioError as exc:
        raise BridgeConfigError(str(path), exc.problems) from None
    if "bridge" not in document:
        raise BridgeConfigError(str(path), ["bridge: section missing"])
    return document["bridge"]


def has_mavlink_plants(path: Path | str) -> bool:
    """Whether the TOML file is a scenario with a `[[usv]]` whose ``plant = "mavlink"``."""
    from usv_swarm.scenario import ScenarioError, read_toml

    try:
        document = read_toml(path)
    except ScenarioError:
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
    parser.add_argument("--start-timeout", type=positive_seconds, default=START_TIMEOUT_S, metavar="S",
                        help="with mavlink plants: how long to wait for the run to start [s]")
    parser.add_argument("--input-timeout", type=positive_seconds, default=5.0, metavar="S",
                        help="with mavlink plants: how long to wait for the recorder at the end [s]")
    parser.add_argument("--realtime-priority", type=fifo_priority, default=10, metavar="P",
                        help="realtime: run under SCHED_FIFO at priority P, as the plant, controller and operator "
                             "nodes do (0: the normal scheduler); where the OS refuses, normally, with a warning")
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


def node_from_args(args: argparse.Namespace) -> int:
    """``usv-swarm node bridge`` as its own process: under SCHED_FIFO in realtime runs, then `run_from_args`.

    Only here, in the node's own process: a policy set in a process that runs the bridge in a thread
    (a test, a user's script) would pass to every process it starts (a test suite whose nodes all ran
    under SCHED_FIFO starved its host).
    """
    if args.mode == "realtime":
        # Before Zenoh starts its threads, which then inherit the policy: the bridge paces setpoints
        # and, with mavlink plants, is a plant node on the run's critical path.
        refused = use_fifo_scheduling(args.realtime_priority)
        if refused:
            logging.getLogger("bridge").warning("%s", refused)
    return run_from_args(args)


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``usv-swarm node bridge`` with parsed `args`; return the exit code."""
    from runtime.errors import RunEnded, StartRefused
    from usv_swarm.nodes import scenario_digest
    from usv_swarm.scenario import ScenarioError, load_geo_origin, load_scenario

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format=f"%(asctime)s bridge '{args.name}' %(levelname)s: %(message)s")
    if getattr(args, "exit_with_parent", None):
        from runtime.node import exit_with_parent

        exit_with_parent(args.exit_with_parent, EXIT_RUN)
    try:
        scenario = load_scenario(args.config) if has_mavlink_plants(args.config) else None
        # A file with a [geo] origin puts every boat's telemetry in its frame, HIL or not.
        origin = scenario.geo if scenario is not None else load_geo_origin(args.config)
        config = _config_from_args(args, scenario)
        swarm = args.swarm or (scenario.run.swarm if scenario is not None else "default")
        main(zenoh_config(connect=args.connect, listen=args.listen, config_file=args.zenoh_config),
             swarm, config, args.out, name=args.name, scenario=scenario, mode=args.mode,
             start_timeout_s=args.start_timeout, input_timeout_s=args.input_timeout, run_id=args.run_id,
             origin=origin, scenario_digest=scenario_digest(scenario) if scenario is not None else "")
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


def results_origin(results_dir: Path | str) -> GeoOrigin | None:
    """The `[geo] origin` of a results folder's scenario.toml, None without one (or without the file)."""
    path = Path(results_dir) / "scenario.toml"
    if not path.is_file():
        return None
    from usv_swarm.scenario import ScenarioError, load_geo_origin

    try:
        return load_geo_origin(path)
    except ScenarioError as exc:
        raise ExportError(str(exc)) from None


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
        written = export_tlogs(args.results_dir, args.profile, config, results_origin(args.results_dir))
    except (BridgeConfigError, ExportError, UnknownProfileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    for path in written:
        print(path)
    return EXIT_OK


if __name__ == "__main__":
    from usv_swarm.cli.help import HelpfulParser

    sys.exit(node_from_args(add_bridge_arguments(HelpfulParser(prog="python -m usv_swarm.cli.bridge")).parse_args()))
