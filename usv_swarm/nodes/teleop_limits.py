"""The limits of a teleop command X_h = (x, y, sigma_d): what the operator node and the console accept.

`check_teleop_command` returns the command or raises `ValueError` naming every field out of range;
the operator node replies to `usv-swarm teleop` with that message.
"""

from __future__ import annotations

import math

#: A teleop centre farther than this from the scenario's origin is refused [m]: 1000 km is
#: beyond any USV mission, and keeps squared errors and their sums far from overflow.
MAX_COMMAND_DISTANCE_M = 1e6
#: The largest distance variance sigma_d a teleop command may ask for [m^2]: a spread of 10 km.
MAX_SIGMA_M2 = 1e8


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
