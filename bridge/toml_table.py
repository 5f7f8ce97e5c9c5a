"""One TOML table read key by key: every problem collected (key path and bad value), unknown keys refused."""

from __future__ import annotations

import math
from typing import Any, Callable


REQUIRED = object()


class Table:
    """Reads one TOML table, collecting problems instead of raising, and refuses unknown keys."""

    def __init__(self, table: Any, path: str, problems: list[str]):
        self.path = path
        self.problems = problems
        self.ok = isinstance(table, dict)
        if not self.ok:
            problems.append(f"{path} = {table!r}: expected a table")
        self.table: dict = table if self.ok else {}
        self._taken: set[str] = set()

    def key_path(self, key: str) -> str:
        return f"{self.path}.{key}"

    def has(self, key: str) -> bool:
        return key in self.table

    def problem(self, key: str, message: str) -> None:
        self.problems.append(f"{self.key_path(key)} = {self.table[key]!r}: {message}"
                             if key in self.table else f"{self.key_path(key)}: {message}")

    def take(self, key: str, kind: str, default: Any = REQUIRED,
             check: Callable[[Any], str | None] | None = None) -> Any:
        """The value of `key` if it is of `kind` and passes `check` (which returns a reason or None)."""
        self._taken.add(key)
        if key not in self.table:
            if default is REQUIRED:
                self.problems.append(f"{self.key_path(key)}: required key is missing")
                return None
            return default
        value = self.table[key]
        reason = kind_problem(value, kind) or (check(value) if check else None)
        if reason:
            self.problem(key, reason)
            return default if default is not REQUIRED else None
        return float(value) if kind == "number" else value

    def finish(self) -> None:
        for key in self.table:
            if key not in self._taken:
                self.problems.append(f"{self.key_path(key)}: unknown key; known keys: "
                                     f"{', '.join(sorted(self._taken))}")


def kind_problem(value: Any, kind: str) -> str | None:
    if kind == "number":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return "expected a number"
        if not math.isfinite(value):
            return "expected a finite number"
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            return "expected an integer"
    elif kind == "bool" and not isinstance(value, bool):
        return "expected true or false"
    elif kind == "str" and not isinstance(value, str):
        return "expected a string"
    return None


def positive(value: float) -> str | None:
    return None if value > 0 else "must be > 0"


def in_range(low: int, high: int, what: str = "") -> Callable[[int], str | None]:
    def check(value: int) -> str | None:
        return None if low <= value <= high else f"{what}must be in {low}..{high}"
    return check
