"""Pure checks of values a person types: command-line timings and teleop commands.

Each either returns the value or raises with a message naming the option or field
and the value; argparse turns `argparse.ArgumentTypeError` into its usage error
(exit code 2), the operator node replies with the `ValueError`'s message.
"""

from __future__ import annotations

import argparse
import math

#: A teleop centre farther than this from the scenario's origin is refused [m]: 1000 km is
#: beyond any USV mission, and keeps squared errors and their sums far from overflow.
MAX_COMMAND_DISTANCE_M = 1e6
#: The largest distance variance sigma_d a teleop command may ask for [m^2]: a spread of 10 km.
MAX_SIGMA_M2 = 1e8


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


def check_teleop_command(x_m: float, y_m: float, sigma_m2: float) -> tuple[float, float, float]:
    """X_h = (x, y, sigma_d) of a teleop command, or `ValueError` naming every field out of range."""
    problems = []
    for name, value in (("x", x_m), ("y", y_m)):
        if not (math.isfinite(value) and abs(value) <= MAX_COMMAND_DISTANCE_M):
            problems.append(f"{name} = {value!r} m: must be finite and within +-{MAX_COMMAND_DISTANCE_M:g} m")
    if not (math.isfinite(sigma_m2) and 0 < sigma_m2 <= MAX_SIGMA_M2):
        problems.append(f"sigma = {sigma_m2!r} m^2: must be finite, > 0 and <= {MAX_SIGMA_M2:g} m^2")
    if problems:
        raise ValueError("; ".join(problems))
    return float(x_m), float(y_m), float(sigma_m2)
