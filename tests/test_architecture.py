"""The layers of the code, read from its source: imports run one way and nowhere in a circle.

From the bottom: `controller`, `plants` and `fmu_build` (the numerics, the hulls, the FMU builds)
import none of the project's other packages; `runtime` (the Zenoh runtime every node shares) imports
only them; `bridge` imports only the packages below it; `usv_swarm` composes them all. Every import
statement counts, those inside functions too, and none may close a circle between two files or
between two of usv_swarm's subpackages. docs/architecture.md draws the picture.
"""

import ast
from pathlib import Path

import pytest

from conftest import PROJECT_ROOT

LAYERS = {"controller": 0, "plants": 0, "fmu_build": 0, "runtime": 1, "bridge": 2, "usv_swarm": 3}


def _modules() -> dict[str, Path]:
    """Every module of the project's packages by dotted name (a package by its __init__)."""
    modules = {}
    for package in LAYERS:
        for path in (PROJECT_ROOT / package).rglob("*.py"):
            parts = path.relative_to(PROJECT_ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules `name` imports, anywhere in its source."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # `from a import b` imports the module a.b if there is one, else a name of a.
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in modules:  # `import a.b.c` of a module a.b.c, or a name in a.b
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan's algorithm)."""
    index, low, on_stack, stack, components, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return components


def test_the_graph_is_read_from_the_source(graph):
    # A check that found no imports would pass on anything.
    assert "runtime.wire" in graph["runtime.node"]
    assert "usv_swarm.scenario" in graph["usv_swarm.cli"]  # imported inside a function
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_packages_import_only_the_layers_below_them(graph):
    wrong = sorted(f"{a} -> {b}" for a, targets in graph.items() for b in targets
                   if (la := LAYERS[a.split(".")[0]]) < (lb := LAYERS[b.split(".")[0]])
                   or (la == lb and a.split(".")[0] != b.split(".")[0]))
    assert wrong == []


def test_no_two_files_import_each_other_round_a_circle(graph):
    assert _cycles(graph) == []


def test_no_two_of_usv_swarms_subpackages_import_each_other_round_a_circle(graph):
    def part(name: str) -> str:
        return ".".join(name.split(".")[:2])

    subpackages: dict[str, set[str]] = {}
    for a, targets in graph.items():
        if a.startswith("usv_swarm."):
            subpackages.setdefault(part(a), set()).update(
                part(b) for b in targets if b.startswith("usv_swarm.") and part(b) != part(a))
    assert len(subpackages) >= 6
    assert _cycles(subpackages) == []
