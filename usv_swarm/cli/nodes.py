"""The commands of the distributed co-simulation: `node`, `teleop` and `router`.

Each node is one OS process with its own Zenoh session: ``usv-swarm node
plant|controller|operator|recorder|bridge --scenario FILE ...``; the roles themselves are
`usv_swarm.nodes`. `register_commands` adds the commands to the `usv-swarm` parser;
``python -m usv_swarm.cli.nodes`` is the same commands without the rest of the command
line, which is how `usv_swarm.distributed` starts nodes (a launch then does not depend on
what else the main parser imports). The protocol is described in docs/protocol.md,
multi-host set-ups in docs/deployment.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import sys
import threading
import time

from usv_swarm.cli.exit_codes import EXIT_BAD_INPUT, EXIT_RUN_FAILED

#: How long `usv-swarm teleop` keeps trying to reach the operator and get its answer [s]. A loaded
#: host (an ArduPilot build beside the run) took more than Zenoh's 10 s client connect to open a link.
TELEOP_TIMEOUT_S = 20.0


def add_timing_arguments(parser: argparse.ArgumentParser) -> None:
    """The start, silence and staleness limits, shared by every node and by ``usv-swarm run``.

    Each must be finite and > 0 (a whole number >= 1 for --stale-periods): argparse refuses others.
    """
    from runtime.node import START_TIMEOUT_S
    from usv_swarm.cli.arguments import fifo_priority, positive_count, positive_seconds

    parser.add_argument("--start-timeout", type=positive_seconds, default=START_TIMEOUT_S, metavar="S",
                        help="how long to wait for the other nodes at the start [s]")
    parser.add_argument("--input-timeout", type=positive_seconds, default=5.0, metavar="S",
                        help="a connected member silent this long ends the run [s]")
    parser.add_argument("--stale-periods", type=positive_count, default=5, metavar="N",
                        help="realtime: TAU more than N steps old means zero thrust")
    parser.add_argument("--realtime-priority", type=fifo_priority, default=10, metavar="P",
                        help="realtime: the plant, controller and operator nodes run under SCHED_FIFO at "
                             "priority P (default 10; 0: the normal scheduler); where the OS refuses "
                             "(no CAP_SYS_NICE, rtprio limit), normally, with a warning")


def add_parquet_argument(parser: argparse.ArgumentParser) -> None:
    """Whether the results get Parquet files beside the CSV files (`usv_swarm.results.parquet`)."""
    from usv_swarm.results.options import AUTO_MIN_TRAJECTORY_ROWS, PARQUET_CHOICES

    parser.add_argument("--parquet", choices=PARQUET_CHOICES, default="auto",
                        help="also write trajectory.parquet, obstacles.parquet, task_errors.parquet: "
                             f"auto (default) from {AUTO_MIN_TRAJECTORY_ROWS:,} trajectory rows "
                             "(USVs x steps) on, on, off")


def add_foxglove_arguments(parser: argparse.ArgumentParser) -> None:
    """run.mcap for Foxglove and the live Foxglove WebSocket server (`usv_swarm.results.mcap`)."""
    from usv_swarm.results.options import AUTO_MAX_TRAJECTORY_ROWS, DEFAULT_WS_HOST, MCAP_CHOICES, ws_address_argument

    parser.add_argument("--mcap", choices=MCAP_CHOICES, default="auto",
                        help="also write run.mcap (poses, tau, task error, obstacles, target) to open in Foxglove: "
                             f"auto (default) up to {AUTO_MAX_TRAJECTORY_ROWS:,} trajectory rows (USVs x steps), "
                             "on, off")
    parser.add_argument("--foxglove-ws", type=ws_address_argument, metavar="[HOST:]PORT",
                        help="serve the same channels live to Foxglove over WebSocket at HOST:PORT "
                             f"(HOST default {DEFAULT_WS_HOST}, this host only; PORT 0: any free port)")


def register_commands(subparsers):
    """Add ``node`` (its roles and the MAVLink bridge's), ``teleop``, ``router`` and ``certs``
    (`usv_swarm.cli.certs`) to the `usv-swarm` subcommands."""
    from usv_swarm.cli.help import command_text
    from usv_swarm.cli.arguments import positive_seconds
    from runtime.zenoh_config import add_zenoh_arguments

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--scenario", required=True, help="scenario TOML file (the same on every node)")
    common.add_argument("--name", help="node name, unique in the swarm (default: the role; plant-<first USV>)")
    common.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep (default): every step waits for every input; realtime: paced by the clock")
    add_timing_arguments(common)
    common.add_argument("--exit-with-parent", type=int, metavar="PID", help=argparse.SUPPRESS)
    add_zenoh_arguments(common)

    p = subparsers.add_parser("node", help="run one node of the distributed co-simulation", **command_text("node"))
    roles = p.add_subparsers(dest="role", required=True, metavar="ROLE", title="roles")
    r = roles.add_parser("plant", parents=[common], help="host hulls of the swarm (FMU plants)",
                         description="Host USVs of the swarm on their hull FMUs and step them.")
    r.add_argument("--usv", type=_id_list,
                   help="comma-separated USV ids to host (default: all but those with plant = \"mavlink\")")
    r.add_argument("--hold-s", type=float, default=1.0, metavar="S",
                   help="after a failure, hold zero thrust this long before stopping [s]")
    roles.add_parser("controller", parents=[common], help="the swarm controller; coordinates the start",
                     description="The swarm controller: tau for every USV each step; coordinates the start.")
    roles.add_parser("operator", parents=[common], help="plays the scenario's target and obstacles, "
                                                        "takes teleop commands",
                     description="Plays the scenario's target and obstacles; takes `usv-swarm teleop` commands.")
    r = roles.add_parser("recorder", parents=[common], help="write the results folder as the run goes",
                         description="Writes the run's results folder as the run goes.")
    r.add_argument("--out", required=True, help="results folder")
    add_parquet_argument(r)
    add_foxglove_arguments(r)
    r.add_argument("--progress", action="store_true", help="print 'progress <steps>' lines on stdout")
    p.set_defaults(func=_cmd_node)

    p = subparsers.add_parser("teleop", help="send the operator node a live command X_h", **command_text("teleop"))
    p.add_argument("--center", nargs=2, type=float, required=True, metavar=("X", "Y"),
                   help="swarm centre, north and east [m]")
    p.add_argument("--sigma", type=float, required=True, metavar="S",
                   help="distance variance sigma_d [m^2] (> 0), in the run's [controller] sigma_normalisation: "
                        "(RMS radius)^2 / n as printed, (RMS radius)^2 with mean_square")
    p.add_argument("--scenario", help="take the swarm name from this scenario (or give --swarm); "
                                      "without --connect/--zenoh-config: steer this user's one live local run "
                                      "(of this swarm, or --run-id)")
    p.add_argument("--timeout", type=positive_seconds, default=TELEOP_TIMEOUT_S, metavar="S",
                   help="how long to keep trying to reach the operator and get its answer, in all "
                        f"(default {TELEOP_TIMEOUT_S:g}) [s]")
    add_zenoh_arguments(p)
    p.set_defaults(func=_cmd_teleop)

    p = subparsers.add_parser("router", help="run a Zenoh router (for nodes on several hosts)",
                              **command_text("router"))
    add_zenoh_arguments(p, swarm=False)
    p.set_defaults(func=_cmd_router)
    from usv_swarm.cli.bridge import add_bridge_arguments, node_from_args

    r = roles.add_parser("bridge", help="MAVLink bridge: tau to a boat's autopilot, one link per USV",
                         description="The MAVLink bridge: each USV's tau to its boat's autopilot as setpoints, "
                                     "its telemetry back (docs/mavlink.md, docs/hil.md).")
    add_bridge_arguments(r)
    r.set_defaults(func=node_from_args)
    from usv_swarm.cli.certs import add_certs_command

    add_certs_command(subparsers)


def _id_list(text: str) -> list[int]:
    try:
        ids = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not ids or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"expected distinct USV ids, got {text!r}")
    return ids


def _raise_terminated(signum, _frame):
    from runtime.errors import Terminated

    name = signal.Signals(signum).name
    raise Terminated(f"interrupted ({name}, Ctrl-C)" if signum == signal.SIGINT else f"stopped by {name}")


def _cmd_node(args) -> int:
    """Run one node, then end its process at once with the node's exit code.

    The interpreter's own shutdown after a node is done (its session and files are closed by then)
    took seconds on a loaded host, niced nodes most, and during it SIGTERM has its default action
    again: the run's teardown then found a node that had finished its part dead by signal, a crash
    to anyone reading the exit codes.
    """
    code = _node(args)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _node(args) -> int:
    from plants import PlantError
    from runtime.clocks import REALTIME_PATH_ROLES, use_fifo_scheduling
    from runtime.node import exit_with_parent, node_runtime
    from runtime.errors import RunEnded, StartRefused
    from runtime.localrun import LocalRunError
    from usv_swarm.scenario import ScenarioError, load_scenario
    from runtime.wire import DEFAULT_RUN_ID, Keys
    from runtime.zenoh_config import config_from_args
    from usv_swarm.nodes import scenario_digest
    from usv_swarm.results import ResultsWriteError

    if args.exit_with_parent:
        exit_with_parent(args.exit_with_parent, EXIT_RUN_FAILED)
    node_runtime()
    name = args.name or (f"plant-{args.usv[0]}" if args.role == "plant" and args.usv else args.role)
    log = logging.getLogger(f"usv_swarm.node.{name}")
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {args.role} '{name}' %(levelname)s: %(message)s")
    if args.mode == "realtime" and args.role in REALTIME_PATH_ROLES:
        # Before Zenoh starts its threads, which then inherit the policy.
        refused = use_fifo_scheduling(args.realtime_priority)
        if refused:
            log.warning("%s", refused)
    signal.signal(signal.SIGTERM, _raise_terminated)
    signal.signal(signal.SIGINT, _raise_terminated)
    plant = None
    try:
        scenario = load_scenario(args.scenario)
        node_args = dict(keys=Keys(args.swarm or scenario.run.swarm, args.run_id or DEFAULT_RUN_ID),
                         name=name, mode=args.mode,
                         scenario=scenario, digest=scenario_digest(scenario), log=log,
                         start_timeout_s=args.start_timeout, input_timeout_s=args.input_timeout)
        conf = config_from_args(args)
    except (ScenarioError, LocalRunError, ValueError) as exc:
        log.error("%s", exc)
        return EXIT_BAD_INPUT
    try:
        if args.role == "plant":
            from usv_swarm.inprocess import make_plant
            from usv_swarm.nodes import plant as plant_node

            ids = args.usv or list(scenario.fmu_usv_ids)
            unknown = sorted(set(ids) - set(scenario.usv_ids))
            if unknown:
                raise ScenarioError(args.scenario, [f"--usv {unknown}: not USVs of the scenario "
                                                    f"(its USVs: {list(scenario.usv_ids)})"])
            on_mavlink = sorted(set(ids) & set(scenario.mavlink_usv_ids))
            if on_mavlink:
                raise ScenarioError(args.scenario, [f"--usv {on_mavlink}: served by the MAVLink bridge "
                                                    "([[usv]] plant = \"mavlink\"), not by a plant node"])
            if not ids:
                raise ScenarioError(args.scenario, ["no USV for a plant node: every USV has plant = \"mavlink\" "
                                                    "(the bridge node serves them)"])
            plant = make_plant(scenario, ids)
            row = {u: i for i, u in enumerate(scenario.usv_ids)}
            plant.setup(scenario.initial_states()[[row[u] for u in ids]], start_time_s=0.0)
            return plant_node.main(conf, node_args, plant, stale_periods=args.stale_periods,
                                   hold_s=args.hold_s)
        if args.role == "controller":
            from usv_swarm.nodes import controller

            return controller.main(conf, node_args, stale_periods=args.stale_periods)
        if args.role == "operator":
            from usv_swarm.nodes import operator

            return operator.main(conf, node_args)
        from usv_swarm.nodes import recorder

        return recorder.main(conf, node_args, args.out, stale_periods=args.stale_periods,
                             progress_lines=args.progress, parquet=args.parquet, mcap=args.mcap,
                             foxglove_ws=args.foxglove_ws)
    except ScenarioError as exc:
        log.error("%s", exc)
        return EXIT_BAD_INPUT
    except StartRefused:  # the node logged why
        return EXIT_BAD_INPUT
    except PlantError as exc:
        log.error("plant failed: %s", exc)
        return EXIT_RUN_FAILED
    except ResultsWriteError:  # the recorder logged it and ended the run
        return EXIT_RUN_FAILED
    except RunEnded:
        return EXIT_RUN_FAILED
    except Exception as exc:
        log.error("failed: %r", exc, exc_info=True)
        return EXIT_RUN_FAILED
    finally:
        if plant is not None:
            plant.close()


def _cmd_teleop(args) -> int:
    import numpy as np
    import zenoh

    from runtime.localrun import LocalRunError, RunAuth, find_run
    from runtime.wire import COMMAND_DTYPE, DEFAULT_RUN_ID, Keys, MsgType, encode
    from runtime.zenoh_config import make_config

    if not args.sigma > 0:
        print(f"usv-swarm teleop: --sigma must be > 0 m^2, got {args.sigma}", file=sys.stderr)
        return EXIT_BAD_INPUT
    swarm = args.swarm
    if swarm is None and args.scenario is not None:
        from usv_swarm.scenario import ScenarioError, load_scenario

        try:
            swarm = load_scenario(args.scenario).run.swarm
        except ScenarioError as exc:
            print(f"usv-swarm teleop: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    if args.connect or args.zenoh_config:
        # A deployment the user configured: the run is the one its nodes were given.
        if swarm is None:
            print("usv-swarm teleop: give --swarm NAME or --scenario FILE", file=sys.stderr)
            return EXIT_BAD_INPUT
        keys = Keys(swarm, args.run_id or DEFAULT_RUN_ID)
        conf = make_config(args.listen, args.connect, args.zenoh_config, mode="client" if args.connect else "peer")
        where = ", ".join(args.connect) or args.zenoh_config
    else:
        # A local run: exactly one of this user's live runs, joined with its own secret.
        try:
            run = find_run(args.run_id, swarm)
            auth = RunAuth.from_run_dir(run.dir)
        except LocalRunError as exc:
            print(f"usv-swarm teleop: {exc}", file=sys.stderr)
            return EXIT_RUN_FAILED
        if "operator" not in run.endpoints:
            print(f"usv-swarm teleop: {run.describe()} has no operator node", file=sys.stderr)
            return EXIT_RUN_FAILED
        # A client of the operator itself: peers do not route queries for each other.
        keys = Keys(run.swarm, run.run_id)
        conf = make_config(connect=[run.endpoints["operator"]], mode="client", auth=auth)
        where = run.describe()
    record = np.zeros(1, dtype=COMMAND_DTYPE)
    record["x"], record["y"], record["sigma"] = args.center[0], args.center[1], args.sigma
    payload = encode(MsgType.COMMAND, record, epoch_ns=0, step=-1, t_s=0.0, wall_ns=0)
    deadline = time.monotonic() + args.timeout
    session = _open_until(conf, deadline)
    if isinstance(session, str):
        print(f"usv-swarm teleop: could not reach the operator within {args.timeout:g} s ({where}): {session}",
              file=sys.stderr)
        return EXIT_RUN_FAILED
    with session:
        seen = threading.Event()
        session.liveliness().declare_subscriber(
            keys.alive("operator", "*"), lambda s: seen.set() if s.kind == zenoh.SampleKind.PUT else None,
            history=True)
        if not seen.wait(max(0.0, deadline - time.monotonic())):
            print(f"usv-swarm teleop: no operator node within {args.timeout:g} s "
                  f"(no token on {keys.alive('operator', '*')}; {where})", file=sys.stderr)
            return EXIT_RUN_FAILED
        replies = queue.SimpleQueue()
        answer_s = max(0.1, deadline - time.monotonic())
        session.get(keys.teleop, replies.put, payload=payload, timeout=answer_s)
        try:
            reply = replies.get(timeout=answer_s + 1.0)
        except queue.Empty:
            print(f"usv-swarm teleop: the operator did not answer within {args.timeout:g} s", file=sys.stderr)
            return EXIT_RUN_FAILED
        if reply.ok is None:
            print(f"usv-swarm teleop: refused: {reply.err.payload.to_string()}", file=sys.stderr)
            return EXIT_RUN_FAILED
        ack = json.loads(reply.ok.payload.to_bytes())
        print(f"run {keys.run_id}: operator '{ack['node']}' takes X_h = {ack['X_h']} from step {ack['step']}")
    return 0


def _open_until(conf, deadline: float):
    """A Zenoh session on `conf`, tried again until `deadline` (monotonic); else Zenoh's last reason.

    Zenoh's client gives up after its own connect timeout, which a loaded host can exceed: each try
    gets the time that is left, and a try refused early is made again.
    """
    import zenoh

    while True:
        remaining_ms = max(1, int((deadline - time.monotonic()) * 1000))
        if json.loads(conf.get_json("mode")) == "client":
            conf.insert_json5("connect/timeout_ms", str(remaining_ms))
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                return str(exc).strip() or type(exc).__name__
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))


def _cmd_router(args) -> int:
    import zenoh

    from runtime.zenoh_config import config_from_args

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(config_from_args(args, mode="router"))
    except zenoh.ZError as exc:
        print(f"usv-swarm router: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    with session:
        endpoints = args.listen or ["the config's endpoints" if args.zenoh_config else "tcp/[::]:7447"]
        print(f"zenoh router {session.zid()} listening on {', '.join(endpoints)}", flush=True)
        while not stop.wait(1.0):
            pass
    return 0


if __name__ == "__main__":
    from usv_swarm.cli.help import HelpfulParser

    # The same help as `usv-swarm node ...`: the subcommands' parsers take this class.
    parser = HelpfulParser(prog="python -m usv_swarm.cli.nodes")
    register_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args()
    sys.exit(args.func(args))
