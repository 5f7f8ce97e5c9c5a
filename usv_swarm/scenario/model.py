"""What a scenario is: the typed, immutable objects a scenario file loads into.

`usv_swarm.scenario` reads and writes the files; everything that runs a scenario
works on these objects only, in SI units and the scenario's NED frame.
"""

from __future__ import annotations

import bisect
import functools
import math

from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Mapping

import numpy as np

from controller import ControllerParams
from plants import HullInterface
from plants.environment import UniformEnvironment
from runtime.geo import GeoOrigin

if TYPE_CHECKING:
    from bridge.config import BridgeConfig

#: `hull.fmu` value naming one of the project's own hull FMUs, built on demand.
BUILTIN_FMU_PREFIX = "builtin:"
#: The name of the fleet's hull, the ``[hull]`` section: every USV without a ``hull`` key.
DEFAULT_HULL = "default"
#: `[[usv]] plant` values.
PLANT_KINDS = ("fmu", "mavlink")


class ScenarioError(ValueError):
    """A scenario file that cannot be run; the message lists every problem found."""

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        super().__init__(f"{source}: {len(problems)} problem(s) in the scenario:\n  - "
                         + "\n  - ".join(problems))


def _segment_value(t: float, times: tuple, values: tuple, k: int) -> float:
    """numpy's interpolation on segment k (times[k] < t < times[k + 1]), its operations in its order."""
    slope = (values[k + 1] - values[k]) / (times[k + 1] - times[k])
    value = slope * (t - times[k]) + values[k]
    if math.isnan(value):  # numpy tries the other end, then a flat segment's value
        value = slope * (t - times[k + 1]) + values[k + 1]
        if math.isnan(value) and values[k] == values[k + 1]:
            value = values[k]
    return value


@dataclass(frozen=True)
class Track:
    """A piecewise-linear path through timed waypoints (t [s], x north [m], y east [m]).

    Before the first and after the last waypoint the point holds still.
    """

    t_s: tuple[float, ...]
    x_m: tuple[float, ...]
    y_m: tuple[float, ...]

    def position(self, t: float) -> np.ndarray:
        """(x, y) at t [m], as np.interp gives it (to the bit), in floats: the run loops ask every step, and
        np.interp of a scalar over tuples costs 5 us."""
        times = self.t_s
        t = float(t)
        if len(times) > 1 and math.isnan(t):
            return np.array([t, t])
        if len(times) == 1 or t <= times[0] or t >= times[-1]:
            k = 0 if t <= times[0] else -1
            return np.array([self.x_m[k], self.y_m[k]])
        k = bisect.bisect_right(times, t) - 1
        if times[k] == t:
            return np.array([self.x_m[k], self.y_m[k]])
        return np.array([_segment_value(t, times, self.x_m, k), _segment_value(t, times, self.y_m, k)])

    def velocity(self, t: float) -> np.ndarray:
        """The slope of the segment holding t [m/s]; zero outside the track's span."""
        times = self.t_s
        if len(times) < 2 or t < times[0] or t >= times[-1]:
            return np.zeros(2)
        k = bisect.bisect_right(times, t) - 1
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
    #: sigma_d in the controller's `sigma_normalisation` [m^2]; derived from `rms_radius_m` when that is given.
    sigma_m2: float
    #: The RMS distance from the centre the file asked for instead of sigma_m2 (`[operator] rms_radius_m`) [m].
    rms_radius_m: float | None = None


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
    #: The hull's own |tau_u| [N] and |tau_r| [N m] bounds; None: the fleet's `[controller]` values.
    tau_u_max_n: float | None = None
    tau_r_max_nm: float | None = None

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
class EnvironmentSpec:
    """The `[environment]` table: a steady, uniform current and wind, and whether every hull must take them."""

    uniform: UniformEnvironment
    #: True: a hull FMU without the environment inputs is an error, not a hull in still water.
    require: bool = False
    #: The hulls some USV uses whose FMU lacks the inputs (`plants.environment.ENVIRONMENT_INPUTS`).
    ignored_by: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        f = self.uniform
        return {"current_north_mps": f.current_north_mps, "current_east_mps": f.current_east_mps,
                "wind_speed_mps": f.wind_speed_mps, "wind_from_rad": f.wind_from_rad, "require": self.require}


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
    #: The WGS-84 point whose tangent plane is the scenario's NED frame (`[geo] origin`), if any.
    geo: GeoOrigin | None = None
    #: The current and wind the hulls float in (`[environment]`); None: still water and still air.
    environment: EnvironmentSpec | None = None
    #: The `[bridge]` table as read, its relative paths made absolute: what `scenario_to_dict` writes
    #: back, so that the scenario read again has the same `bridge`.
    bridge_table: Mapping | None = None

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

    def actuator_limits(self, usv_ids=None) -> tuple[np.ndarray, np.ndarray] | None:
        """Each USV's (tau_u_max [N], tau_r_max [N m]) in `usv_ids` order (default the scenario's),
        a hull without its own taking `[controller]`'s; None when no hull has its own, so that
        such a run is the fleet-wide one exactly."""
        ids = self.usv_ids if usv_ids is None else tuple(usv_ids)
        hulls = [self.hull_of(i) for i in ids]
        if all(h.tau_u_max_n is None and h.tau_r_max_nm is None for h in hulls):
            return None
        c = self.controller
        return (np.array([c.tau_u_max_n if h.tau_u_max_n is None else h.tau_u_max_n for h in hulls]),
                np.array([c.tau_r_max_nm if h.tau_r_max_nm is None else h.tau_r_max_nm for h in hulls]))

    def initial_states(self) -> np.ndarray:
        return np.array([u.initial_state for u in self.usvs], dtype=float)

    def obstacle_arrays(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Obstacle positions (m, 2), velocities (m, 2), safe and avoidance radii (m,) at time t."""
        pos, vel, r_safe, r_avoid, moving = self._obstacle_constants
        pos, vel = pos.copy(), vel.copy()
        for j in moving:
            track = self.obstacles[j].track
            pos[j] = track.position(t)
            vel[j] = track.velocity(t)
        return pos, vel, r_safe.copy(), r_avoid.copy()

    @functools.cached_property
    def _obstacle_constants(self):
        """What `obstacle_arrays` gives at every t, the positions of still obstacles included, and the
        moving ones' indices: run loops call it every step (sim 1: a seventh of the in-process step)."""
        still = [ob.track.position(0.0) if len(ob.track.t_s) == 1 else np.zeros(2) for ob in self.obstacles]
        moving = [j for j, ob in enumerate(self.obstacles) if len(ob.track.t_s) > 1]
        return (np.array(still, dtype=float).reshape(-1, 2), np.zeros((len(self.obstacles), 2)),
                np.array([ob.radius_safe_m for ob in self.obstacles], dtype=float),
                np.array([ob.radius_avoid_m for ob in self.obstacles], dtype=float), moving)

    def command(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The operator's X_h = (x, y, sigma_d) and its time derivative at t."""
        p = self.operator.target.position(t)
        v = self.operator.target.velocity(t)
        return np.array([p[0], p[1], self.operator.sigma_m2]), np.array([v[0], v[1], 0.0])

