"""Argument types of the command line: timings, counts, priorities and ports a person types.

Each either returns the value or raises `argparse.ArgumentTypeError` with a message naming
the value; argparse turns it into its usage error (exit code 2).
"""

from __future__ import annotations

import argparse
import math

def _whole_number(text: str, low: int, high: float, expected: str, allowed: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(f"must be {allowed}, got {text!r}")
    return value


def port_number(text: str) -> int:
    """An argparse type: a TCP port, 0 (any free one) to 65535."""
    return _whole_number(text, 0, 65535, "a port number", "0-65535")


def positive_seconds(text: str) -> float:
    """An argparse type: a finite number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be finite and > 0 s, got {text!r}")
    return value


def positive_count(text: str) -> int:
    """An argparse type: a whole number >= 1."""
    return _whole_number(text, 1, math.inf, "a whole number", ">= 1")


def fifo_priority(text: str) -> int:
    """An argparse type: a SCHED_FIFO priority 1-99, or 0 for the normal scheduler."""
    return _whole_number(text, 0, 99, "a whole number 0-99", "0 (normal scheduling) or a priority 1-99")
