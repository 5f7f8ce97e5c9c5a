"""Reading a scenario file's values: each check records its problem with the key path and goes on."""

from __future__ import annotations

import math
from typing import Any

from usv_swarm.scenario_model import Track


class Reader:
    """Walks the raw TOML, collecting problems with their key paths instead of stopping."""

    def __init__(self, source: str):
        self.source = source
        self.problems: list[str] = []

    def problem(self, path: str, value: Any, why: str):
        self.problems.append(f"{path} = {value!r}: {why}")

    def table(self, raw: Any, path: str, allowed: set[str], required: set[str] = frozenset()) -> dict:
        if not isinstance(raw, dict):
            self.problem(path, raw, "expected a table")
            return {}
        for key in sorted(set(raw) - allowed):
            self.problem(f"{path}.{key}" if path else key, raw[key],
                         f"unknown key (allowed here: {', '.join(sorted(allowed))})")
        for key in sorted(required - set(raw)):
            self.problems.append(f"{path + '.' if path else ''}{key}: missing (required)")
        return raw

    def number(self, raw: dict, key: str, path: str, default: float | None = None, *,
               positive: bool = False, non_negative: bool = False) -> float:
        full = f"{path}.{key}" if path else key
        if key not in raw:
            if default is None:
                self.problems.append(f"{full}: missing (required)")
                return math.nan
            return default
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.problem(full, value, "expected a number")
            return math.nan
        value = float(value)
        if not math.isfinite(value):
            self.problem(full, value, "must be finite")
        elif positive and value <= 0:
            self.problem(full, value, "must be > 0")
        elif non_negative and value < 0:
            self.problem(full, value, "must be >= 0")
        return value

    def integer(self, raw: dict, key: str, path: str, default: int | None = None) -> int:
        full = f"{path}.{key}" if path else key
        if key not in raw:
            if default is None:
                self.problems.append(f"{full}: missing (required)")
                return -1
            return default
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, int):
            self.problem(full, value, "expected an integer")
            return -1
        return value

    def string(self, raw: dict, key: str, path: str, default: str | None = None) -> str:
        full = f"{path}.{key}" if path else key
        if key not in raw:
            if default is None:
                self.problems.append(f"{full}: missing (required)")
            return default or ""
        value = raw[key]
        if not isinstance(value, str) or not value:
            self.problem(full, value, "expected a non-empty string")
            return ""
        return value

    def track(self, raw: Any, path: str) -> Track | None:
        if not isinstance(raw, list) or not raw:
            self.problem(path, raw, "expected a non-empty array of [t_s, x_m, y_m] points")
            return None
        times, xs, ys = [], [], []
        for i, point in enumerate(raw):
            where = f"{path}[{i}]"
            if (not isinstance(point, list) or len(point) != 3
                    or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in point)):
                self.problem(where, point, "expected [t_s, x_m, y_m], three numbers")
                return None
            if not all(math.isfinite(c) for c in point):
                self.problem(where, point, "must be finite")
                return None
            if times and point[0] <= times[-1]:
                self.problem(f"{where}[0]", point[0],
                             f"waypoint times must increase (previous waypoint at t = {times[-1]} s)")
                return None
            times.append(float(point[0]))
            xs.append(float(point[1]))
            ys.append(float(point[2]))
        return Track(tuple(times), tuple(xs), tuple(ys))
