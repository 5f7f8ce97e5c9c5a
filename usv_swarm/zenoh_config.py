"""Zenoh session configuration shared by every node, the router and teleop.

The embedded default is a peer with multicast scouting off: nodes find each other
through the endpoints they are given (`--connect`) and through gossip from those,
so nothing leaves the hosts and links the user did not name. A config file
(`--zenoh-config`, JSON5, Zenoh's own format) replaces the defaults; `--listen`
and `--connect` given on the command line still override its endpoints.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Sequence

import zenoh

#: Zenoh modes a session can open in; nodes are peers, `usv-swarm router` is a router.
MODES = ("peer", "router", "client")


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, swarm: bool = True):
    """The options every Zenoh command shares: endpoints, config file and swarm name."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    group.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint of a peer or router to connect to, e.g. tcp/192.0.2.1:7447 "
                            "(repeatable)")
    group.add_argument("--zenoh-config", metavar="FILE",
                       help="Zenoh JSON5 config file; replaces the embedded peer defaults")
    if swarm:
        group.add_argument("--swarm", help="swarm name, the second chunk of every key "
                                           "(default: the scenario's run.swarm)")


def make_config(listen: Sequence[str] = (), connect: Sequence[str] = (),
                config_file: str | Path | None = None, mode: str = "peer") -> zenoh.Config:
    """A session config: the file if given, else a peer without multicast scouting; then endpoints.

    With a file, `mode` only applies when the file sets none: the file is the user's choice.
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
    return conf


def config_from_args(args: argparse.Namespace, mode: str = "peer") -> zenoh.Config:
    return make_config(args.listen, args.connect, args.zenoh_config, mode)
