"""Scenario files: TOML in, typed immutable objects out, validated as a whole.

Every problem found in a file is collected and reported at once in one
`ScenarioError`, each naming the file, the key path and the value, so a user
fixes a file in one pass. Unknown keys are refused: a typo must not become a
silent default. The format is documented in docs/scenarios.md.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller import ControllerParams, ControllerParamsError
from plants import HULL_PARAMETER_ROLES, HullInterface, USV3DOF_INTERFACE

#: `hull.fmu` value naming the project's own hull FMU, built on demand.
BUILTIN_FMU_PREFIX = "builtin:"


class ScenarioError(ValueError):
    """A scenario file that cannot be run; the message lists every problem found."""

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        super().__init__(f"{source}: {len(problems)} problem(s) in the scenario:\n  - "
                         + "\n  - ".join(problems))


@dataclass(frozen=True)
class Track:
    """A piecewise-linear path through timed waypoints (t [s], x north [m], y east [m]).

    Before the first and after the last waypoint the point holds still.
    """

    t_s: tuple[float, ...]
    x_m: tuple[float, ...]
    y_m: tuple[float, ...]

    def position(self, t: float) -> np.ndarray:
        return np.array([np.interp(t, self.t_s, self.x_m), np.interp(t, self.t_s, self.y_m)])

    def velocity(self, t: float) -> np.ndarray:
        """The slope of the segment holding t [m/s]; zero outside the track's span."""
        times = self.t_s
        if len(times) < 2 or t < times[0] or t >= times[-1]:
            return np.zeros(2)
        k = int(np.searchsorted(times, t, side="right")) - 1
        dt = times[k + 1] - times[k]
        return np.array([(self.x_m[k + 1] - self.x_m[k]) / dt, (self.y_m[k + 1] - self.y_m[k]) / dt])

    @classmethod
    def still(cls, x_m: float, y_m: float) -> "Track":
        return cls((0.0,), (x_m,), (y_m,))


@dataclass(frozen=True)
class UsvSpec:
    """One vehicle and its start state (NED, body velocities)."""

    id: int
    initial_state: tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class ObstacleSpec:
    """A static or moving obstacle with its safe radius r_o and avoidance radius R_o [m]."""

    id: int
    track: Track
    radius_safe_m: float
    radius_avoid_m: float


@dataclass(frozen=True)
class OperatorSpec:
    """The operator's task: the target the swarm's centre follows and the distance variance sigma_d."""

    target: Track
    sigma_m2: float


@dataclass(frozen=True)
class HullSpec:
    """Which FMU simulates the hulls, its variable names, and parameter values to set."""

    fmu: str
    interface: HullInterface
    parameters: dict[str, float] = field(default_factory=dict)

    def fmu_path(self) -> Path:
        """The FMU file, building the project's own FMU when it is missing or stale."""
        if self.fmu.startswith(BUILTIN_FMU_PREFIX):
            from fmu_build import ensure_fmu

            return ensure_fmu(self.fmu[len(BUILTIN_FMU_PREFIX):])
        return Path(self.fmu)


@dataclass(frozen=True)
class RunSpec:
    """Timing and identity of a run."""

    name: str
    swarm: str
    step_s: float
    duration_s: float
    seed: int
    #: The times of the path snapshots in the plots (the paper's Figs. 4 and 9) [s].
    snapshot_times_s: tuple[float, ...] = ()

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s / self.step_s))


@dataclass(frozen=True)
class Scenario:
    """Everything a run needs, loaded from one file."""

    source: str
    run: RunSpec
    hull: HullSpec
    usvs: tuple[UsvSpec, ...]
    operator: OperatorSpec
    obstacles: tuple[ObstacleSpec, ...]
    controller: ControllerParams

    @property
    def usv_ids(self) -> tuple[int, ...]:
        return tuple(u.id for u in self.usvs)

    def initial_states(self) -> np.ndarray:
        return np.array([u.initial_state for u in self.usvs], dtype=float)

    def obstacle_arrays(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Obstacle positions (m, 2), velocities (m, 2), safe and avoidance radii (m,) at time t."""
        m = len(self.obstacles)
        pos = np.empty((m, 2))
        vel = np.empty((m, 2))
        for j, ob in enumerate(self.obstacles):
            pos[j] = ob.track.position(t)
            vel[j] = ob.track.velocity(t)
        r_safe = np.array([ob.radius_safe_m for ob in self.obstacles], dtype=float)
        r_avoid = np.array([ob.radius_avoid_m for ob in self.obstacles], dtype=float)
        return pos, vel, r_safe, r_avoid

    def command(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The operator's X_h = (x, y, sigma_d) and its time derivative at t."""
        p = self.operator.target.position(t)
        v = self.operator.target.velocity(t)
        return np.array([p[0], p[1], self.operator.sigma_m2]), np.array([v[0], v[1], 0.0])


class _Reader:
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


_TOP_KEYS = {"run", "hull", "controller", "operator", "usv", "obstacle"}
_RUN_KEYS = {"name", "swarm", "step_s", "duration_s", "seed", "snapshot_times_s"}
_HULL_KEYS = {"fmu", "parameters", "variables"}
_OPERATOR_KEYS = {"sigma_m2", "target"}
_USV_KEYS = {"id", "x", "y", "psi", "u", "v", "r"}
_OBSTACLE_KEYS = {"id", "x", "y", "track", "radius_safe_m", "radius_avoid_m"}
_VARIABLE_ROLES = {"tau_u", "tau_r", "tau_v", "x", "y", "psi", "u", "v", "r",
                   "x0", "y0", "psi0", "u0", "v0", "r0", *HULL_PARAMETER_ROLES}


def _interface_from(reader: _Reader, raw: Any) -> HullInterface:
    base = USV3DOF_INTERFACE
    names = {"tau_u": base.tau_u, "tau_r": base.tau_r, "tau_v": base.tau_v,
             **dict(zip(("x", "y", "psi", "u", "v", "r"), base.state)),
             **dict(zip(("x0", "y0", "psi0", "u0", "v0", "r0"), base.initial_state)),
             **dict(base.parameters)}
    raw = reader.table(raw, "hull.variables", _VARIABLE_ROLES)
    for role in raw:
        if role in _VARIABLE_ROLES:
            names[role] = reader.string(raw, role, "hull.variables")
    return HullInterface(
        tau_u=names["tau_u"], tau_r=names["tau_r"], tau_v=names["tau_v"],
        state=tuple(names[r] for r in ("x", "y", "psi", "u", "v", "r")),
        initial_state=tuple(names[r] for r in ("x0", "y0", "psi0", "u0", "v0", "r0")),
        parameters={r: names[r] for r in HULL_PARAMETER_ROLES})


def _controller_from(reader: _Reader, raw: Any) -> ControllerParams:
    allowed = {f.name for f in dataclasses.fields(ControllerParams) if f.init}
    raw = reader.table(raw, "controller", allowed)
    values = {}
    for key, value in raw.items():
        if key not in allowed:
            continue
        if isinstance(value, float) and not math.isfinite(value):
            reader.problem(f"controller.{key}", value, "must be finite")
            continue
        values[key] = value
    try:
        return ControllerParams(**values)
    except (ControllerParamsError, TypeError, ValueError) as exc:
        reader.problems.append(f"controller: {exc}")
        return ControllerParams()


def parse_scenario(raw: dict, source: str, base_dir: Path) -> Scenario:
    """Validate a raw TOML document; raise `ScenarioError` listing every problem."""
    rd = _Reader(source)
    rd.table(raw, "", _TOP_KEYS, required={"run", "usv", "operator"})

    run_raw = rd.table(raw.get("run", {}), "run", _RUN_KEYS)
    run = RunSpec(
        name=rd.string(run_raw, "name", "run", default=Path(source).stem),
        swarm=rd.string(run_raw, "swarm", "run", default="swarm"),
        step_s=rd.number(run_raw, "step_s", "run", positive=True),
        duration_s=rd.number(run_raw, "duration_s", "run", positive=True),
        seed=rd.integer(run_raw, "seed", "run", default=0))
    snapshots = run_raw.get("snapshot_times_s")
    if snapshots is None:
        snapshots = [f * run.duration_s for f in (0.2, 0.6, 1.0)] if math.isfinite(run.duration_s) else []
    elif (not isinstance(snapshots, list) or not snapshots
          or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= run.duration_s
                 for v in snapshots)):
        rd.problem("run.snapshot_times_s", snapshots, "expected an array of times within [0, duration_s]")
        snapshots = []
    run = dataclasses.replace(run, snapshot_times_s=tuple(float(v) for v in snapshots))
    if any(ch in run.swarm for ch in "/*$?# "):
        rd.problem("run.swarm", run.swarm, "must be one Zenoh key chunk, without / * $ ? # or spaces")
    if run.step_s > 0 and run.duration_s > 0:
        ratio = run.duration_s / run.step_s
        if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
            rd.problem("run.duration_s", run.duration_s, f"must be a whole number of steps of {run.step_s} s")

    hull_raw = rd.table(raw.get("hull", {}), "hull", _HULL_KEYS)
    fmu = rd.string(hull_raw, "fmu", "hull", default=BUILTIN_FMU_PREFIX + "usv3dof")
    if fmu and not fmu.startswith(BUILTIN_FMU_PREFIX):
        fmu_path = (base_dir / fmu).resolve()
        if not fmu_path.is_file():
            rd.problem("hull.fmu", fmu, f"no such file ({fmu_path})")
        fmu = str(fmu_path)
    params_raw = rd.table(hull_raw.get("parameters", {}), "hull.parameters", set(hull_raw.get("parameters", {})))
    hull_params = {}
    for key in params_raw:
        value = rd.number(params_raw, key, "hull.parameters")
        if key in HULL_PARAMETER_ROLES and not value > 0:
            rd.problem(f"hull.parameters.{key}", value, "hull masses and damping must be > 0")
        hull_params[key] = value
    hull = HullSpec(fmu=fmu, interface=_interface_from(rd, hull_raw.get("variables", {})),
                    parameters=hull_params)

    controller = _controller_from(rd, raw.get("controller", {}))

    op_raw = rd.table(raw.get("operator", {}), "operator", _OPERATOR_KEYS, required={"sigma_m2", "target"})
    sigma = rd.number(op_raw, "sigma_m2", "operator", default=math.nan if "sigma_m2" in op_raw else 0.0,
                      positive=True)
    target = rd.track(op_raw["target"], "operator.target") if "target" in op_raw else None
    operator = OperatorSpec(target=target or Track.still(0.0, 0.0), sigma_m2=sigma)

    usvs = []
    usv_list = raw.get("usv", [])
    if not isinstance(usv_list, list):
        rd.problem("usv", usv_list, "expected an array of tables [[usv]]")
        usv_list = []
    if "usv" in raw and len(usv_list) < 2:
        rd.problem("usv", f"{len(usv_list)} vehicle(s)", "a swarm needs at least 2 [[usv]] entries")
    seen_ids: dict[int, int] = {}
    for i, u_raw in enumerate(usv_list):
        path = f"usv[{i}]"
        u_raw = rd.table(u_raw, path, _USV_KEYS, required={"id", "x", "y"})
        uid = rd.integer(u_raw, "id", path)
        if "id" in u_raw and not 0 <= uid < 2**32:
            rd.problem(f"{path}.id", uid, "must be in 0 .. 2^32-1")
        if uid in seen_ids:
            rd.problem(f"{path}.id", uid, f"duplicate USV id (also usv[{seen_ids[uid]}])")
        seen_ids.setdefault(uid, i)
        state = tuple(rd.number(u_raw, key, path, default=None if key in ("x", "y") else 0.0)
                      for key in ("x", "y", "psi", "u", "v", "r"))
        usvs.append(UsvSpec(uid, state))

    obstacles = []
    obstacle_list = raw.get("obstacle", [])
    if not isinstance(obstacle_list, list):
        rd.problem("obstacle", obstacle_list, "expected an array of tables [[obstacle]]")
        obstacle_list = []
    seen_obstacles: set[int] = set()
    for i, o_raw in enumerate(obstacle_list):
        path = f"obstacle[{i}]"
        o_raw = rd.table(o_raw, path, _OBSTACLE_KEYS, required={"id"})
        oid = rd.integer(o_raw, "id", path)
        if oid in seen_obstacles:
            rd.problem(f"{path}.id", oid, "duplicate obstacle id")
        seen_obstacles.add(oid)
        has_point, has_track = ("x" in o_raw or "y" in o_raw), "track" in o_raw
        if has_point == has_track:
            rd.problem(path, {k: o_raw[k] for k in ("x", "y", "track") if k in o_raw},
                       "give either x and y (a static obstacle) or track (a moving one)")
            continue
        if has_track:
            track = rd.track(o_raw["track"], f"{path}.track")
        else:
            track = Track.still(rd.number(o_raw, "x", path), rd.number(o_raw, "y", path))
        r_safe = rd.number(o_raw, "radius_safe_m", path, default=controller.obstacle_safe_radius_m, positive=True)
        r_avoid = rd.number(o_raw, "radius_avoid_m", path, default=controller.obstacle_avoid_radius_m,
                            positive=True)
        if r_safe >= r_avoid:
            rd.problem(f"{path}.radius_safe_m", r_safe,
                       f"the safe radius must be smaller than the avoidance radius ({r_avoid} m)")
        if track is not None:
            obstacles.append(ObstacleSpec(oid, track, r_safe, r_avoid))

    for i, usv in enumerate(usvs):
        p = np.array(usv.initial_state[:2])
        for ob in obstacles:
            d = float(np.hypot(*(p - ob.track.position(0.0))))
            if d <= ob.radius_safe_m:
                rd.problem(f"usv[{i}]", {"x": usv.initial_state[0], "y": usv.initial_state[1]},
                           f"starts {d:.3g} m from obstacle {ob.id}, inside its safe radius "
                           f"{ob.radius_safe_m} m")
    if rd.problems:
        raise ScenarioError(source, rd.problems)
    return Scenario(source=source, run=run, hull=hull, usvs=tuple(usvs), operator=operator,
                    obstacles=tuple(obstacles), controller=controller)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raise `ScenarioError` naming every problem."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(str(path), ["file not found"]) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(path), [f"not valid TOML: {exc}"]) from None
    return parse_scenario(raw, str(path), path.parent)


def _track_rows(track: Track) -> list[list[float]]:
    return [[t, x, y] for t, x, y in zip(track.t_s, track.x_m, track.y_m)]


def scenario_to_dict(s: Scenario) -> dict:
    """The resolved scenario (every default filled in) as a TOML-ready document."""
    itf = s.hull.interface
    variables = {"tau_u": itf.tau_u, "tau_r": itf.tau_r,
                 **dict(zip(("x", "y", "psi", "u", "v", "r"), itf.state)),
                 **dict(zip(("x0", "y0", "psi0", "u0", "v0", "r0"), itf.initial_state)),
                 **dict(itf.parameters)}
    if itf.tau_v is not None:
        variables["tau_v"] = itf.tau_v
    controller = {}
    for f in dataclasses.fields(s.controller):
        value = getattr(s.controller, f.name)
        if f.init and value is not None:
            controller[f.name] = value.value if hasattr(value, "value") else value
    return {
        "run": dataclasses.asdict(s.run),
        "hull": {"fmu": s.hull.fmu, "parameters": dict(s.hull.parameters), "variables": variables},
        "controller": controller,
        "operator": {"sigma_m2": s.operator.sigma_m2, "target": _track_rows(s.operator.target)},
        "usv": [dict(zip(("id", "x", "y", "psi", "u", "v", "r"), (u.id, *u.initial_state))) for u in s.usvs],
        "obstacle": [{"id": o.id, "track": _track_rows(o.track), "radius_safe_m": o.radius_safe_m,
                      "radius_avoid_m": o.radius_avoid_m} for o in s.obstacles],
    }
