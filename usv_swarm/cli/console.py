"""`usv-swarm console`: the operator's web page, live on a running swarm or replaying a results folder.

It joins a run as `usv-swarm teleop` does (a local run through its private sockets and
secret, a deployment through the user's Zenoh config), watches what the recorder watches,
and steers through the operator's ``teleop`` and ``stop`` queryables (`usv_swarm.console.live`).
The page is served by `usv_swarm.console.server`; docs/console.md describes it.
"""

from __future__ import annotations

import secrets
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from usv_swarm.cli.exit_codes import EXIT_BAD_INPUT, EXIT_RUN_FAILED
from usv_swarm.cli.arguments import port_number

if TYPE_CHECKING:
    from usv_swarm.console.live import LiveRun

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


def add_console_command(subparsers):
    from usv_swarm.cli.help import command_text
    from runtime.zenoh_config import add_zenoh_arguments

    p = subparsers.add_parser("console", help="the operator's web page: live map, steering, safe stop, replay "
                                              "(docs/console.md)", **command_text("console"))
    p.add_argument("--replay", metavar="RESULTS_DIR",
                   help="replay a finished results folder with a time slider instead of joining a run")
    p.add_argument("--scenario", help="the run's scenario (default for a local run: the one it was started with); "
                                      "its swarm name unless --swarm is given")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="address the web server binds to; anything but 127.0.0.1 lets other hosts reach it "
                        "(the token still guards it)")
    p.add_argument("--port", type=port_number, default=DEFAULT_PORT, help="web server port (0: any free port)")
    add_zenoh_arguments(p)
    p.set_defaults(func=_cmd_console)


def _fail(message: str, code: int) -> int:
    print(f"usv-swarm console: {message}", file=sys.stderr)
    return code


def _cmd_console(args) -> int:
    from usv_swarm.results.plots import ResultsFolderError

    if args.replay is not None:
        from usv_swarm.console.replay import load_replay

        try:
            replay = load_replay(Path(args.replay))
        except ResultsFolderError as exc:
            return _fail(f"--replay {args.replay}: {exc}", EXIT_BAD_INPUT)
        return _serve(args, replay=replay)
    joined = _join(args)
    if isinstance(joined, int):
        return joined
    try:
        return _serve(args, live=joined)
    finally:
        joined.close()


def _join(args) -> LiveRun | int:
    """The run's `LiveRun`, or an exit code after saying why it cannot be joined."""
    from runtime.localrun import LocalRunError, RunAuth, find_run
    from usv_swarm.scenario import ScenarioError, load_scenario
    from runtime.wire import DEFAULT_RUN_ID, Keys
    from runtime.zenoh_config import make_config

    scenario_path = args.scenario
    try:
        if args.connect or args.zenoh_config:
            # A deployment the user configured: the run is the one its nodes were given.
            if scenario_path is None:
                return _fail("give --scenario FILE: the console draws the run with its scenario", EXIT_BAD_INPUT)
            scenario = load_scenario(scenario_path)
            keys = Keys(args.swarm or scenario.run.swarm, args.run_id or DEFAULT_RUN_ID)
            conf = make_config(args.listen, args.connect, args.zenoh_config,
                               mode="client" if args.connect else "peer")
            where = ", ".join(args.connect) or args.zenoh_config
        else:
            # A local run: exactly one of this user's live runs, joined with its own secret, linked
            # to every node (peers do not route for each other).
            swarm = args.swarm or (load_scenario(scenario_path).run.swarm if scenario_path else None)
            try:
                run = find_run(args.run_id, swarm)
                auth = RunAuth.from_run_dir(run.dir)
            except LocalRunError as exc:
                return _fail(str(exc), EXIT_RUN_FAILED)
            if "operator" not in run.endpoints:
                return _fail(f"{run.describe()} has no operator node", EXIT_RUN_FAILED)
            scenario = load_scenario(scenario_path or run.scenario)
            keys = Keys(run.swarm, run.run_id)
            conf = make_config(connect=list(run.endpoints.values()), auth=auth)
            where = run.describe()
    except ScenarioError as exc:
        return _fail(str(exc), EXIT_BAD_INPUT)
    except ValueError as exc:  # a swarm name or run id that is no key chunk
        return _fail(str(exc), EXIT_BAD_INPUT)
    import zenoh

    try:
        from usv_swarm.console.live import LiveRun  # here: it imports the controller, which --help needs not

        return LiveRun(conf, keys, scenario, where)
    except zenoh.ZError as exc:
        return _fail(f"cannot join {where}: {exc}", EXIT_RUN_FAILED)


def _serve(args, *, live: LiveRun | None = None, replay: dict | None = None) -> int:
    try:
        from usv_swarm.console.server import ConsoleServer

        server = ConsoleServer((args.host, args.port), secrets.token_urlsafe(18), live=live, replay=replay)
    except OSError as exc:
        return _fail(f"--host {args.host} --port {args.port}: cannot listen: {exc.strerror or exc}", EXIT_BAD_INPUT)
    what = f"replaying {args.replay}" if replay is not None else f"on {live.where}"
    print(f"usv-swarm console {what}: open {server.url}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    thread = threading.Thread(target=server.serve_forever, name="console-http", daemon=True)
    thread.start()
    while not stop.wait(1.0):
        pass
    server.shutdown()
    server.server_close()
    return 0
