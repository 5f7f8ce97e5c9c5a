"""Zenoh session configuration shared by every node, the router and teleop.

The embedded default is a peer with multicast scouting off: nodes find each other
through the endpoints they are given (`--connect`) and through gossip from those,
so nothing leaves the hosts and links the user did not name. A config file
(`--zenoh-config`, JSON5, Zenoh's own format) replaces the defaults; `--listen`
and `--connect` given on the command line still override its endpoints.

A node started by `usv-swarm run` finds its run's folder in the environment
(`runtime.localrun.RUN_DIR_ENV`) and authenticates with the run's secret
(Zenoh user/password): it then accepts links only from the nodes of its run.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Sequence

import zenoh

from runtime.localrun import RUN_DIR_ENV, RunAuth
from runtime.wire import DEFAULT_RUN_ID

#: Zenoh modes a session can open in; nodes are peers, `usv-swarm router` is a router.
MODES = ("peer", "router", "client")


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, swarm: bool = True, endpoints: bool = True):
    """The options every Zenoh command shares: endpoints, config file, swarm name and run id."""
    group = parser.add_argument_group("zenoh")
    if endpoints:
        group.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                           help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
        group.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                           help="endpoint of a peer or router to connect to, e.g. tcp/192.0.2.1:7447 "
                                "(repeatable)")
    group.add_argument("--zenoh-config", metavar="FILE",
                       help="Zenoh JSON5 config file; replaces the embedded peer defaults "
                            "(the secure multi-host configuration: docs/security.md)")
    if swarm:
        group.add_argument("--swarm", help="swarm name, the second chunk of every key "
                                           "(default: the scenario's run.swarm)")
        group.add_argument("--run-id", default=None, metavar="ID",
                           help=f"run id, the third chunk of every key: nodes of one run share it "
                                f"(default {DEFAULT_RUN_ID!r}; `usv-swarm run` makes a fresh one)")


#: How long a client node keeps trying to reach its router at the start (unless its file says) [ms].
CLIENT_CONNECT_TIMEOUT_MS = 10_000


def make_config(listen: Sequence[str] = (), connect: Sequence[str] = (),
                config_file: str | Path | None = None, mode: str = "peer",
                auth: RunAuth | None = None) -> zenoh.Config:
    """A session config: the file if given, else a peer without multicast scouting; then endpoints.

    With a file, `mode` only applies when the file sets none: the file is the user's choice.
    `auth` makes every link of the session authenticate with a local run's secret.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} is not one of {MODES}")
    if config_file is not None:
        conf = zenoh.Config.from_file(str(config_file))
        if json.loads(conf.get_json("mode")) is None:
            conf.insert_json5("mode", json.dumps(mode))
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if auth is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth.zenoh_json()))
    if json.loads(conf.get_json("mode")) == "client" and json.loads(conf.get_json("connect/timeout_ms")) is None:
        # Zenoh's client tries its router once and gives up: nodes and router would have to start in
        # order (a CI run lost that race). Retrying for a while lets them start in any order.
        conf.insert_json5("connect/timeout_ms", str(CLIENT_CONNECT_TIMEOUT_MS))
    return conf


def run_auth_from_environment() -> RunAuth | None:
    """The local run's secret when this process was started by `usv-swarm run`, else None."""
    run_dir = os.environ.get(RUN_DIR_ENV)
    return RunAuth.from_run_dir(run_dir) if run_dir else None


def config_from_args(args: argparse.Namespace, mode: str = "peer") -> zenoh.Config:
    return make_config(args.listen, args.connect, args.zenoh_config, mode, auth=run_auth_from_environment())
