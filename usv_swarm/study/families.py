"""Stress families of issue 11: pure functions seed -> scenario document (the raw dict a TOML file gives).

Each family perturbs one of the project's scenes with numpy ``default_rng(seed)``; the same
seed gives the same document, byte for byte once written. `family_scenario` loads one, with a
study's duration and controller overrides, through the scenario loader (so every value is
validated as a file's would be). Used by `usv-swarm study` (docs/study.md) and
`bench/bench_safety.py`.

| family | scene | drawn per seed |
| --- | --- | --- |
| `jittered_starts` | sim 1 | every start moved by U(-15, 15) m in x and y, heading U(-pi, pi) |
| `faster_target` | sim 2 | the target's speed x U(1.5, 2) (its waypoint times divided) |
| `obstacle_on_path` | sim 1 | obstacle 4 (r_o 25 m, R_o 50 m) at the target's position at U(10, 70) s |
| `ship_crossings` | sim 2 | each ship's track turned by U(-60, 60) deg about its crossing point, passing it U(-10, 10) s off |
| `n_usvs` | sim 1 course | n = U{6..48} USVs on a 25 m grid, moved by U(-5, 5) m, RMS radius sqrt(n 80 m^2), `mean_square` |
| `other_hulls` | sim 1, six 2 m Otters (scaled x 0.2; odd seeds) or six 4 m hulls with their own limits (x 4/13; even seeds) | starts moved by U(-3, 3) m / U(-4.6, 4.6) m, heading U(-pi, pi) |
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Callable

import numpy as np

from usv_swarm.scenario import Scenario, parse_scenario, read_toml
from usv_swarm.study.spread import paper_rms_radius_m, sim1_course_document

__all__ = ["FAMILIES", "SCENARIOS", "family_document", "family_scenario", "jitter_starts",
           "target_position", "with_faster_target", "with_obstacle_on_path"]

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
JITTER_M = 15.0
#: The Otter scene is sim 1 scaled by L = 0.2 (scenarios/otter_sim1_static_obstacles.toml), the
#: 4 m hull's by L = 4/13 (scenarios/hull4m_sim1_limits.toml): the jitter scales with them.
OTTER_JITTER_M = JITTER_M * 0.2
HULL4M_JITTER_M = JITTER_M * 4.0 / 13.0
OTHER_HULL_SCENES = {1: ("otter_sim1_static_obstacles", OTTER_JITTER_M), 0: ("hull4m_sim1_limits", HULL4M_JITTER_M)}
#: Below half the 25 m start grid, so the grid's cells never swap or touch.
N_USVS_JITTER_M = 5.0
FAST_RANGE = (1.5, 2.0)
ON_PATH_TIME_RANGE_S = (10.0, 70.0)
ON_PATH_OBSTACLE = {"id": 4, "radius_safe_m": 25.0, "radius_avoid_m": 50.0}
#: The target times whose positions sim 2's three ships cross (the file's comment).
SIM2_CROSSING_TIMES_S = (17.0, 40.0, 65.0)
SHIP_TIME_SHIFT_S = 10.0
SHIP_TURN_RAD = math.radians(60.0)
N_RANGE = (6, 48)


def _scene(name: str) -> dict:
    return read_toml(SCENARIOS / f"{name}.toml")


def target_position(doc: dict, t: float) -> tuple[float, float]:
    """The operator's target at `t` [s], linear between the waypoints and held beyond them."""
    times, xs, ys = np.array(doc["operator"]["target"], dtype=float).T
    return float(np.interp(t, times, xs)), float(np.interp(t, times, ys))


def jitter_starts(doc: dict, rng: np.random.Generator, jitter_m: float, headings: bool = True) -> dict:
    """Every start moved by U(-jitter_m, jitter_m) in x and y and, with `headings`, a heading U(-pi, pi).

    A draw with two USVs closer than r_r (which the scenario loader refuses) is drawn again.
    """
    r_r = doc["controller"]["usv_safe_radius_m"]
    while True:
        usvs = []
        for u in doc["usv"]:
            dx, dy = rng.uniform(-jitter_m, jitter_m, 2)
            moved = dict(u, x=u["x"] + float(dx), y=u["y"] + float(dy))
            if headings:
                moved["psi"] = float(rng.uniform(-math.pi, math.pi))
            usvs.append(moved)
        p = np.array([(u["x"], u["y"]) for u in usvs])
        d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
        if d[np.triu_indices(len(p), 1)].min() > r_r:
            return dict(doc, usv=usvs)


def with_faster_target(doc: dict, factor: float) -> dict:
    """The target `factor` times faster along the same waypoints."""
    out = copy.deepcopy(doc)
    out["operator"]["target"] = [[t / factor, x, y] for t, x, y in doc["operator"]["target"]]
    return out


def with_obstacle_on_path(doc: dict, position: tuple[float, float]) -> dict:
    """One more static obstacle at `position` [m], the size of sim 1's (r_o 25 m, R_o 50 m)."""
    out = copy.deepcopy(doc)
    out["obstacle"].append({**ON_PATH_OBSTACLE, "track": [[0.0, *position]]})
    return out


def _named(doc: dict, family: str, seed: int) -> dict:
    doc["run"].update(name=f"{family}_seed{seed}", seed=seed)
    return doc


def jittered_starts(seed: int) -> dict:
    return _named(jitter_starts(_scene("paper_sim1_static_obstacles"), np.random.default_rng(seed), JITTER_M),
                  "jittered_starts", seed)


def faster_target(seed: int) -> dict:
    factor = float(np.random.default_rng(seed).uniform(*FAST_RANGE))
    return _named(with_faster_target(_scene("paper_sim2_moving_obstacles"), factor), "faster_target", seed)


def obstacle_on_path(seed: int) -> dict:
    doc = _scene("paper_sim1_static_obstacles")
    t = float(np.random.default_rng(seed).uniform(*ON_PATH_TIME_RANGE_S))
    return _named(with_obstacle_on_path(doc, target_position(doc, t)), "obstacle_on_path", seed)


def ship_crossings(seed: int) -> dict:
    """Sim 2's ships on straight tracks at their own speed, turned and shifted in time.

    The pivot of ship i is the point of its track nearest the target's position at
    `SIM2_CROSSING_TIMES_S[i]`; the new track passes it at the old time plus the shift.
    """
    rng = np.random.default_rng(seed)
    doc = _scene("paper_sim2_moving_obstacles")
    t_end = float(doc["run"]["duration_s"])
    for ship, t_cross in zip(doc["obstacle"], SIM2_CROSSING_TIMES_S):
        (t0, *a), (t1, *b) = ship["track"]
        a, b = np.array(a), np.array(b)
        vel = (b - a) / (t1 - t0)
        goal = np.array(target_position(doc, t_cross))
        t_pivot = t0 + float(np.dot(goal - a, vel) / np.dot(vel, vel))
        pivot = a + vel * (t_pivot - t0)
        turn = rng.uniform(-SHIP_TURN_RAD, SHIP_TURN_RAD)
        c, s = math.cos(turn), math.sin(turn)
        vel = np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1]])
        t_pass = t_pivot + rng.uniform(-SHIP_TIME_SHIFT_S, SHIP_TIME_SHIFT_S)
        ship["track"] = [[0.0, *map(float, pivot - vel * t_pass)], [t_end, *map(float, pivot + vel * (t_end - t_pass))]]
    return _named(doc, "ship_crossings", seed)


def n_usvs(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(N_RANGE[0], N_RANGE[1] + 1))
    doc = sim1_course_document(n, paper_rms_radius_m(n), sigma_normalisation="mean_square")
    doc["run"]["snapshot_times_s"] = [15.0, 50.0, 80.0]
    return _named(jitter_starts(doc, rng, N_USVS_JITTER_M, headings=False), "n_usvs", seed)


def other_hulls(seed: int) -> dict:
    """Odd seeds: six 2 m Otters; even seeds: six 4 m hulls with their own actuator limits."""
    scene, jitter_m = OTHER_HULL_SCENES[seed % 2]
    return _named(jitter_starts(_scene(scene), np.random.default_rng(seed), jitter_m), "other_hulls", seed)


FAMILIES: dict[str, Callable[[int], dict]] = {f.__name__: f for f in (
    jittered_starts, faster_target, obstacle_on_path, ship_crossings, n_usvs, other_hulls)}


def family_document(family: str, seed: int, *, duration_s: float | None = None,
                    controller: dict | None = None) -> dict:
    """The document of `family` for `seed`, with a study's duration [s] and `[controller]` keys laid over it."""
    doc = FAMILIES[family](seed)
    if duration_s is not None:
        doc["run"]["duration_s"] = duration_s
        # The scene's snapshot times may lie beyond a shorter run; the default ones follow it.
        doc["run"].pop("snapshot_times_s", None)
    if controller:
        doc["controller"] = {**doc.get("controller", {}), **controller}
    return doc


def family_scenario(family: str, seed: int, *, duration_s: float | None = None, controller: dict | None = None,
                    source: str | None = None) -> Scenario:
    """`family_document`, loaded; a problem raises `ScenarioError` naming `source` and the key."""
    doc = family_document(family, seed, duration_s=duration_s, controller=controller)
    return parse_scenario(doc, source or f"family {family}, seed {seed}", SCENARIOS)
