"""Scenario files: TOML in, typed immutable objects out, validated as a whole.

Every problem found in a file is collected and reported at once in one
`ScenarioError`, each naming the file, the key path and the value, so a user
fixes a file in one pass. Unknown keys are refused: a typo must not become a
silent default. The format is documented in docs/scenarios.md.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from controller import ControllerParams, ControllerParamsError
from plants import (HULL_PARAMETER_ROLES, INITIAL_STATE_ROLES, STATE_ROLES, HullInterface, USV3DOF_INTERFACE,
                    check_hull_fmu)
from plants.hull import ANGLE_UNITS, FRAMES, SCALED_ROLES
from usv_swarm.wire import check_key_chunk

if TYPE_CHECKING:
    from bridge.config import BridgeConfig

#: `hull.fmu` value naming one of the project's own hull FMUs, built on demand.
BUILTIN_FMU_PREFIX = "builtin:"
#: The name of the fleet's hull, the ``[hull]`` section: every USV without a ``hull`` key.
DEFAULT_HULL = "default"
#: Roles every variable map must name; tau_v and the hull parameters are optional.
REQUIRED_ROLES = ("tau_u", "tau_r", *STATE_ROLES, *INITIAL_STATE_ROLES)
VARIABLE_ROLES = (*REQUIRED_ROLES[:2], "tau_v", *REQUIRED_ROLES[2:], *HULL_PARAMETER_ROLES)
_HULL_NAME = re.compile(r"[A-Za-z0-9_-]+\Z")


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
    """One vehicle, its start state (NED, body velocities) and the name of its hull."""

    id: int
    initial_state: tuple[float, float, float, float, float, float]
    hull: str = DEFAULT_HULL
    #: What serves the vehicle in a distributed run: "fmu" (a plant node) or "mavlink" (the
    #: MAVLink bridge, closing the loop on a real autopilot; realtime runs only).
    plant: str = "fmu"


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
    """One hull model: the FMU, its variable map and conventions, parameter values to set,
    and the controller's model for the hull parameters the map does not name.

    `parameters` are FMU variable name -> value in the FMU's units; `model` is
    role (m11 .. dr) -> SI value. Together the map's hull parameters and `model`
    name every role of `plants.HULL_PARAMETER_ROLES`, each once.
    """

    fmu: str
    interface: HullInterface
    parameters: Mapping[str, float] = field(default_factory=dict)
    model: Mapping[str, float] = field(default_factory=dict)
    name: str = DEFAULT_HULL

    def __post_init__(self):
        object.__setattr__(self, "parameters", MappingProxyType(dict(self.parameters)))
        object.__setattr__(self, "model", MappingProxyType(dict(self.model)))

    @property
    def key(self) -> str:
        """Where the hull is in the scenario file: ``hull`` or ``hulls.<name>``."""
        return "hull" if self.name == DEFAULT_HULL else f"hulls.{self.name}"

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
    #: Every hull of the file by name; `DEFAULT_HULL` is the ``[hull]`` section.
    hulls: Mapping[str, HullSpec]
    usvs: tuple[UsvSpec, ...]
    operator: OperatorSpec
    obstacles: tuple[ObstacleSpec, ...]
    controller: ControllerParams
    #: The MAVLink bridge's links and profile (`[bridge]`, see docs/mavlink.md), if any.
    bridge: BridgeConfig | None = None

    @property
    def usv_ids(self) -> tuple[int, ...]:
        return tuple(u.id for u in self.usvs)

    @property
    def mavlink_usv_ids(self) -> tuple[int, ...]:
        """The USVs served by the MAVLink bridge (`[[usv]] plant = "mavlink"`), in scenario order."""
        return tuple(u.id for u in self.usvs if u.plant == "mavlink")

    @property
    def fmu_usv_ids(self) -> tuple[int, ...]:
        """The USVs simulated on an FMU by plant nodes, in scenario order."""
        return tuple(u.id for u in self.usvs if u.plant != "mavlink")

    def hull_of(self, usv_id: int) -> HullSpec:
        """The hull USV `usv_id` runs on."""
        for usv in self.usvs:
            if usv.id == usv_id:
                return self.hulls[usv.hull]
        raise KeyError(f"no USV {usv_id} in the scenario (its USVs: {list(self.usv_ids)})")

    @property
    def hull(self) -> HullSpec:
        """The hull of every USV; a `ValueError` for a mixed fleet (use `hull_of`)."""
        used = sorted({u.hull for u in self.usvs})
        if len(used) != 1:
            raise ValueError(f"{self.source}: the fleet has several hulls ({', '.join(used)}); use hull_of(usv_id)")
        return self.hulls[used[0]]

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


_TOP_KEYS = {"run", "hull", "hulls", "controller", "operator", "usv", "obstacle", "bridge"}
_RUN_KEYS = {"name", "swarm", "step_s", "duration_s", "seed", "snapshot_times_s"}
_HULL_KEYS = {"fmu", "frame", "angle_unit", "variables", "scale", "parameters", "model"}
_OPERATOR_KEYS = {"sigma_m2", "target"}
_USV_KEYS = {"id", "x", "y", "psi", "u", "v", "r", "hull", "plant"}
#: `[[usv]] plant` values.
PLANT_KINDS = ("fmu", "mavlink")
_OBSTACLE_KEYS = {"id", "x", "y", "track", "radius_safe_m", "radius_avoid_m"}


def _builtin_models() -> list[str]:
    import fmu_build

    return sorted(p.parent.name for p in Path(fmu_build.__file__).parent.glob("*/variables.toml"))


def _variable_map(rd: _Reader, raw: Any, path: str) -> dict[str, str]:
    """role -> FMU name: usv3dof's names when the table is absent, else exactly the table."""
    if raw is None:
        return USV3DOF_INTERFACE.names()
    if not isinstance(raw, dict):
        rd.problem(path, raw, "expected a table of role = \"FMU variable name\"")
        return {}
    rd.table(raw, path, set(VARIABLE_ROLES))
    names = {role: rd.string(raw, role, path) for role in VARIABLE_ROLES if role in raw}
    missing = [role for role in REQUIRED_ROLES if role not in raw]
    if missing:
        rd.problems.append(f"{path}: missing roles {', '.join(missing)} (a variable map names every role "
                           f"of {', '.join(REQUIRED_ROLES)}; tau_v and {', '.join(HULL_PARAMETER_ROLES)} "
                           "are optional)")
    return names


def _numbers(rd: _Reader, raw: Any, path: str, allowed: set[str] | None, *, positive=False) -> dict[str, float]:
    raw = rd.table(raw, path, allowed if allowed is not None else set(raw if isinstance(raw, dict) else ()))
    return {key: rd.number(raw, key, path, positive=positive) for key in raw
            if allowed is None or key in allowed}


def _hull_from(rd: _Reader, raw: Any, name: str, base_dir: Path) -> HullSpec | None:
    """One [hull] or [hulls.<name>] table, its problems recorded.

    None when the FMU or the variable map cannot be known; otherwise the spec, even
    if other keys (parameters, model) have problems, so that its FMU is still checked
    and every problem of the file comes out at once.
    """
    key = "hull" if name == DEFAULT_HULL else f"hulls.{name}"
    before = len(rd.problems)
    raw = rd.table(raw, key, _HULL_KEYS, required=set() if name == DEFAULT_HULL else {"fmu"})
    fmu = rd.string(raw, "fmu", key, default=BUILTIN_FMU_PREFIX + "usv3dof")
    if fmu.startswith(BUILTIN_FMU_PREFIX):
        if fmu[len(BUILTIN_FMU_PREFIX):] not in _builtin_models():
            rd.problem(f"{key}.fmu", fmu, f"no such built-in hull (built-in: {', '.join(_builtin_models())})")
    elif fmu:
        fmu_path = (base_dir / fmu).resolve()
        if not fmu_path.is_file():
            rd.problem(f"{key}.fmu", fmu, f"no such file ({fmu_path})")
        fmu = str(fmu_path)
    frame = rd.string(raw, "frame", key, default="NED")
    if frame and frame not in FRAMES:
        rd.problem(f"{key}.frame", frame, f"expected one of {', '.join(FRAMES)}")
    angle_unit = rd.string(raw, "angle_unit", key, default="rad")
    if angle_unit and angle_unit not in ANGLE_UNITS:
        rd.problem(f"{key}.angle_unit", angle_unit, f"expected one of {', '.join(ANGLE_UNITS)}")
    names = _variable_map(rd, raw.get("variables"), f"{key}.variables")
    scale = _numbers(rd, raw.get("scale", {}), f"{key}.scale", set(SCALED_ROLES))
    for role, factor in scale.items():
        if factor == 0:
            rd.problem(f"{key}.scale.{role}", factor, "must not be 0")
    known = len(rd.problems) == before
    parameters = _numbers(rd, raw.get("parameters", {}), f"{key}.parameters", None)
    model = _numbers(rd, raw.get("model", {}), f"{key}.model", set(HULL_PARAMETER_ROLES), positive=True)
    for role in sorted(set(model) & set(names)):
        rd.problem(f"{key}.model.{role}", model[role],
                   f"{role} is also mapped to the FMU's {names[role]!r} in {key}.variables: give it once")
    missing = [role for role in HULL_PARAMETER_ROLES if role not in names and role not in model]
    if missing:
        rd.problems.append(f"{key}: the controller's model has no {', '.join(missing)}: map them to FMU "
                           f"parameters in {key}.variables or give them in {key}.model [SI units]")
    if not known:
        return None
    interface = HullInterface(
        tau_u=names["tau_u"], tau_r=names["tau_r"], tau_v=names.get("tau_v"),
        state=tuple(names[r] for r in STATE_ROLES), initial_state=tuple(names[r] for r in INITIAL_STATE_ROLES),
        parameters={r: names[r] for r in HULL_PARAMETER_ROLES if r in names},
        frame=frame, angle_unit=angle_unit, scale=scale)
    return HullSpec(fmu=fmu, interface=interface, parameters=parameters, model=model, name=name)


def _check_fmu(rd: _Reader, hull: HullSpec, explicit_map: bool):
    """The FMU of a hull some USV uses: file, version, kind, validator, every mapped variable."""
    try:
        path = hull.fmu_path()
    except Exception as exc:  # FmuBuildError, or anything else ensure_fmu runs into
        rd.problem(f"{hull.key}.fmu", hull.fmu, f"cannot build the built-in hull: {exc}")
        return
    hint = "" if explicit_map else f" (without a {hull.key}.variables table the roles take usv3dof's names)"
    for found in check_hull_fmu(path, hull.interface, hull.parameters):
        where = f"{hull.key}.{found.key}"
        value = hull.fmu if found.key == "fmu" else found.value
        rd.problem(where, value, found.message + (hint if found.key.startswith("variables.") else ""))


def _hulls_from(rd: _Reader, raw: dict, base_dir: Path) -> tuple[dict[str, HullSpec], set[str], set[str]]:
    """The hulls whose FMU and map are known, by name; every hull name defined; those whose section maps variables."""
    sections = {DEFAULT_HULL: raw.get("hull", {})}
    named = raw.get("hulls", {})
    if not isinstance(named, dict):
        rd.problem("hulls", named, "expected a table of named hulls, [hulls.<name>]")
        named = {}
    for name, section in named.items():
        if name == DEFAULT_HULL:
            rd.problems.append(f"hulls.{name}: {DEFAULT_HULL!r} is the name of the [hull] section; choose another")
        elif not _HULL_NAME.match(name):
            rd.problems.append(f"hulls.{name}: a hull name has letters, digits, '_' and '-' only")
        else:
            sections[name] = section
    hulls = {}
    for name, section in sections.items():
        hull = _hull_from(rd, section, name, base_dir)
        if hull is not None:
            hulls[name] = hull
    explicit = {name for name, section in sections.items() if isinstance(section, dict) and "variables" in section}
    return hulls, set(sections), explicit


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
    try:
        check_key_chunk("swarm name", run.swarm)
    except ValueError:
        rd.problem("run.swarm", run.swarm, "must be 1-64 ASCII letters, digits, '-' or '_' (a Zenoh key chunk)")
    if run.step_s > 0 and run.duration_s > 0:
        ratio = run.duration_s / run.step_s
        if not math.isfinite(ratio):
            rd.problem("run.step_s", run.step_s, f"{run.duration_s!r} s / {run.step_s!r} s is not a countable "
                                                 "number of steps")
        elif abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
            rd.problem("run.duration_s", run.duration_s, f"must be a whole number of steps of {run.step_s} s")

    hulls, hull_names, explicit_map = _hulls_from(rd, raw, base_dir)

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
        hull = rd.string(u_raw, "hull", path, default=DEFAULT_HULL)
        if hull and hull not in hull_names:
            rd.problem(f"{path}.hull", hull, f"no such hull (defined: {', '.join(sorted(hull_names))}; "
                                             "a named hull is a [hulls.<name>] section)")
        plant = rd.string(u_raw, "plant", path, default="fmu")
        if plant not in PLANT_KINDS:
            rd.problem(f"{path}.plant", plant, f"unknown plant kind; known: {', '.join(PLANT_KINDS)}")
        usvs.append(UsvSpec(uid, state, hull or DEFAULT_HULL, plant))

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

    r_r = controller.usv_safe_radius_m
    for i, usv in enumerate(usvs):
        p = np.array(usv.initial_state[:2])
        for j, other in enumerate(usvs[:i]):
            d = float(np.hypot(*(p - np.array(other.initial_state[:2]))))
            if d <= r_r:
                rd.problem(f"usv[{i}]", {"x": usv.initial_state[0], "y": usv.initial_state[1]},
                           f"starts {d:.3g} m from usv[{j}] (id {other.id}), inside the USVs' safe radius "
                           f"r_r = {r_r} m")
        for ob in obstacles:
            d = float(np.hypot(*(p - ob.track.position(0.0))))
            if d <= ob.radius_safe_m:
                rd.problem(f"usv[{i}]", {"x": usv.initial_state[0], "y": usv.initial_state[1]},
                           f"starts {d:.3g} m from obstacle {ob.id}, inside its safe radius "
                           f"{ob.radius_safe_m} m")
    bridge = None
    bridge_failed = False
    if "bridge" in raw:
        from bridge.config import BridgeConfigError, parse_bridge_config

        try:
            bridge = parse_bridge_config(raw["bridge"], source)
        except BridgeConfigError as exc:
            rd.problems.extend(exc.problems)
            bridge_failed = True
        else:
            unknown = sorted({link.usv for link in bridge.links} - {u.id for u in usvs})
            if unknown:
                rd.problem("bridge.links", unknown, "links name USV ids that the scenario has no [[usv]] for")
            # A mavlink plant's state is its vehicle's telemetry: its link always has it on.
            mavlink_ids = {u.id for u in usvs if u.plant == "mavlink"}
            bridge = dataclasses.replace(bridge, links=tuple(
                dataclasses.replace(link, telemetry=True) if link.usv in mavlink_ids else link
                for link in bridge.links))
    linked = {link.usv for link in bridge.links} if bridge is not None else set()
    for i, usv in enumerate(usvs):
        if usv.plant == "mavlink" and usv.id not in linked and not bridge_failed:
            rd.problem(f"usv[{i}].plant", usv.plant,
                       f"needs a [[bridge.links]] entry with usv = {usv.id} (the link to its autopilot)")
    # The FMUs are opened last, after everything the file alone can tell, and only
    # for the hulls that run: a hull no USV uses costs no build and no validation.
    for name in sorted({u.hull for u in usvs} & set(hulls)):
        _check_fmu(rd, hulls[name], name in explicit_map)
    if rd.problems:
        raise ScenarioError(source, rd.problems)
    return Scenario(source=source, run=run, hulls=MappingProxyType(hulls), usvs=tuple(usvs), operator=operator,
                    obstacles=tuple(obstacles), controller=controller, bridge=bridge)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raise `ScenarioError` naming every problem."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(str(path), ["file not found"]) from None
    except IsADirectoryError:
        raise ScenarioError(str(path), ["is a folder, not a scenario file"]) from None
    except OSError as exc:
        raise ScenarioError(str(path), [f"cannot read the file: {exc.strerror or exc}"]) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(path), [f"not valid TOML: {exc}"]) from None
    return parse_scenario(raw, str(path), path.parent)


def _track_rows(track: Track) -> list[list[float]]:
    return [[t, x, y] for t, x, y in zip(track.t_s, track.x_m, track.y_m)]


def _hull_to_dict(hull: HullSpec) -> dict:
    itf = hull.interface
    return {"fmu": hull.fmu, "frame": itf.frame, "angle_unit": itf.angle_unit, "variables": itf.names(),
            "scale": dict(itf.scale), "parameters": dict(hull.parameters), "model": dict(hull.model)}


def scenario_to_dict(s: Scenario) -> dict:
    """The resolved scenario (every default filled in) as a TOML-ready document."""
    controller = {}
    for f in dataclasses.fields(s.controller):
        value = getattr(s.controller, f.name)
        if f.init and value is not None:
            controller[f.name] = value.value if hasattr(value, "value") else value
    return {
        "run": dataclasses.asdict(s.run),
        "hull": _hull_to_dict(s.hulls[DEFAULT_HULL]),
        "hulls": {name: _hull_to_dict(h) for name, h in s.hulls.items() if name != DEFAULT_HULL},
        "controller": controller,
        "operator": {"sigma_m2": s.operator.sigma_m2, "target": _track_rows(s.operator.target)},
        "usv": [dict(zip(("id", "x", "y", "psi", "u", "v", "r", "hull"), (u.id, *u.initial_state, u.hull)))
                for u in s.usvs],
        "obstacle": [{"id": o.id, "track": _track_rows(o.track), "radius_safe_m": o.radius_safe_m,
                      "radius_avoid_m": o.radius_avoid_m} for o in s.obstacles],
    }
