"""What a run writes beside its CSV files, as the command line asks for it: Parquet and Foxglove.

The options' choices, limits and checks only, without pyarrow or the Foxglove SDK: the command
line builds its parser from them (`usv-swarm --help` stays fast); `usv_swarm.results.parquet` and
`usv_swarm.results.mcap` write the files.
"""

from __future__ import annotations

import argparse

PARQUET_CHOICES = ("auto", "on", "off")
#: USVs x steps from which `--parquet auto` writes the Parquet files: about 200 MB of
#: trajectory.csv, some 10 s of parsing for `usv-swarm plot` on the project's machine.
AUTO_MIN_TRAJECTORY_ROWS = 10**6
MCAP_CHOICES = ("auto", "on", "off")
#: USVs x steps up to which `--mcap auto` writes run.mcap: 20 x paper simulation 1; its cost
#: per row is in docs/performance.md.
AUTO_MAX_TRAJECTORY_ROWS = 10**6
#: Live view: bound to the loopback interface unless a host is given.
DEFAULT_WS_HOST = "127.0.0.1"


def wants_parquet(choice: str, trajectory_rows: int) -> bool:
    """Whether a run with `trajectory_rows` rows (USVs x steps) writes Parquet under `choice`."""
    if choice not in PARQUET_CHOICES:
        raise ValueError(f"--parquet {choice!r}: expected one of {', '.join(PARQUET_CHOICES)}")
    return choice == "on" or (choice == "auto" and trajectory_rows >= AUTO_MIN_TRAJECTORY_ROWS)


class FoxgloveOptionError(ValueError):
    """A `--mcap` or `--foxglove-ws` value that cannot be used; the message names the option."""


def wants_mcap(choice: str, trajectory_rows: int) -> bool:
    """Whether a run with `trajectory_rows` rows (USVs x steps) writes run.mcap under `choice`."""
    if choice not in MCAP_CHOICES:
        raise FoxgloveOptionError(f"--mcap {choice!r}: expected one of {', '.join(MCAP_CHOICES)}")
    return choice == "on" or (choice == "auto" and trajectory_rows <= AUTO_MAX_TRAJECTORY_ROWS)


def parse_ws_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` of `--foxglove-ws` as (host, port); the host defaults to the loopback interface."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_WS_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535 or (sep and not host):
        raise FoxgloveOptionError(f"--foxglove-ws {text!r}: expected [HOST:]PORT, PORT an integer in 0-65535")
    return host, int(port)


def ws_address_argument(text: str) -> str:
    """argparse type of `--foxglove-ws`: `text` if `parse_ws_address` takes it, else argparse's error."""
    try:
        parse_ws_address(text)
    except FoxgloveOptionError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--foxglove-ws ")) from None
    return text
