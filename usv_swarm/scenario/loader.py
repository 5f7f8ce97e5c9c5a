"""Scenario files: TOML in, typed immutable objects out, validated as a whole.

Every problem found in a file is collected and reported at once in one
`ScenarioError`, each naming the file, the key path and the value, so a user
fixes a file in one pass. Unknown keys are refused: a typo must not become a
silent default. The format is documented in docs/scenarios.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from controller import PRESETS, ControllerParams, ControllerParamsError, sigma_divisor
from plants.environment import ENVIRONMENT_INPUTS, UniformEnvironment, takes_environment
from runtime.geo import GeoOrigin
from usv_swarm.scenario.hulls import check_fmu, hull_to_dict, hulls_from
from usv_swarm.scenario.model import (BUILTIN_FMU_PREFIX, DEFAULT_HULL, PLANT_KINDS, HullSpec, ObstacleSpec,
                                      EnvironmentSpec, OperatorSpec, RunSpec, Scenario, ScenarioError, Track,
                                      UsvSpec)
from usv_swarm.scenario.reader import Reader
from runtime.wire import check_key_chunk

__all__ = ["BUILTIN_FMU_PREFIX", "DEFAULT_HULL", "PLANT_KINDS", "HullSpec", "ObstacleSpec", "OperatorSpec",
           "RunSpec", "Scenario", "ScenarioError", "Track", "UsvSpec", "load_scenario", "parse_scenario",
           "scenario_to_dict"]

_TOP_KEYS = {"run", "geo", "hull", "hulls", "controller", "operator", "usv", "obstacle", "bridge", "environment"}
_ENVIRONMENT_KEYS = {"current_north_mps", "current_east_mps", "wind_speed_mps", "wind_from_rad", "require"}
_RUN_KEYS = {"name", "swarm", "step_s", "duration_s", "seed", "snapshot_times_s"}
_OPERATOR_KEYS = {"sigma_m2", "rms_radius_m", "target", "target_lat_lon"}
_USV_KEYS = {"id", "x", "y", "lat_lon", "psi", "u", "v", "r", "hull", "plant"}
_OBSTACLE_POSITION_KEYS = ("x", "y", "lat_lon", "track", "track_lat_lon")
_OBSTACLE_KEYS = {"id", *_OBSTACLE_POSITION_KEYS, "radius_safe_m", "radius_avoid_m"}


def _controller_from(reader: Reader, raw: Any) -> ControllerParams:
    allowed = {f.name for f in dataclasses.fields(ControllerParams) if f.init} | {"preset"}
    raw = reader.table(raw, "controller", allowed)
    values = {}
    for key, value in raw.items():
        if key not in allowed:
            continue
        if isinstance(value, float) and not math.isfinite(value):
            reader.problem(f"controller.{key}", value, "must be finite")
            continue
        values[key] = value
    preset = values.pop("preset", None)
    if preset is not None and (not isinstance(preset, str) or preset not in PRESETS):
        reader.problem("controller.preset", preset, f"unknown preset; known: {', '.join(map(repr, PRESETS))}")
        preset = None
    # TOML has no None: false is how a file turns the limit off.
    limit = values.get("task_speed_limit_mps")
    if limit is False:
        values["task_speed_limit_mps"] = None
    elif limit is True:
        reader.problem("controller.task_speed_limit_mps", limit, "expected a speed in m/s, or false for no limit")
        del values["task_speed_limit_mps"]
    try:
        return ControllerParams(**values) if preset is None else ControllerParams.from_preset(preset, **values)
    except (ControllerParamsError, TypeError, ValueError) as exc:
        reader.problems.append(f"controller: {exc}")
        return ControllerParams()


def parse_scenario(raw: dict, source: str, base_dir: Path) -> Scenario:
    """Validate a raw TOML document; raise `ScenarioError` listing every problem."""
    rd = Reader(source)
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

    # Before every table with positions: lat/lon values are converted at its origin as they are read.
    geo = rd.read_geo(raw["geo"]) if "geo" in raw else None

    hulls, hull_names, given_keys = hulls_from(rd, raw, base_dir)

    controller = _controller_from(rd, raw.get("controller", {}))

    op_raw = rd.table(raw.get("operator", {}), "operator", _OPERATOR_KEYS)
    spread_keys = {"sigma_m2", "rms_radius_m"} & set(op_raw)
    if not spread_keys:
        rd.problems.append("operator.sigma_m2: missing (required: sigma_m2 [m^2], or rms_radius_m [m] instead)")
    elif len(spread_keys) == 2:
        rd.problem("operator.rms_radius_m", op_raw["rms_radius_m"],
                   f"give either sigma_m2 or rms_radius_m, not both (sigma_m2 = {op_raw['sigma_m2']!r})")
    sigma = rd.number(op_raw, "sigma_m2", "operator", default=0.0, positive=True)
    rms_radius = rd.number(op_raw, "rms_radius_m", "operator", default=0.0, positive=True) \
        if "rms_radius_m" in op_raw else None
    target = rd.track_in(op_raw, "target", "operator")
    if not {"target", "target_lat_lon"} & set(op_raw):
        rd.problems.append("operator.target: missing (required: target = [[t_s, x_m, y_m], ...] or "
                           "target_lat_lon = [[t_s, lat_deg, lon_deg], ...])")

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
        u_raw = rd.table(u_raw, path, _USV_KEYS, required={"id"})
        uid = rd.integer(u_raw, "id", path)
        if "id" in u_raw and not 0 <= uid < 2**32:
            rd.problem(f"{path}.id", uid, "must be in 0 .. 2^32-1")
        if uid in seen_ids:
            rd.problem(f"{path}.id", uid, f"duplicate USV id (also usv[{seen_ids[uid]}])")
        seen_ids.setdefault(uid, i)
        start = rd.position(u_raw, path)
        if start is None:
            rd.problems.append(f"{path}: no start position: give x and y [m] or lat_lon = [lat_deg, lon_deg]")
            start = (math.nan, math.nan)
        state = (*start, *(rd.number(u_raw, key, path, default=0.0) for key in ("psi", "u", "v", "r")))
        hull = rd.string(u_raw, "hull", path, default=DEFAULT_HULL)
        if hull and hull not in hull_names:
            rd.problem(f"{path}.hull", hull, f"no such hull (defined: {', '.join(sorted(hull_names))}; "
                                             "a named hull is a [hulls.<name>] section)")
        plant = rd.string(u_raw, "plant", path, default="fmu")
        if plant not in PLANT_KINDS:
            rd.problem(f"{path}.plant", plant, f"unknown plant kind; known: {', '.join(PLANT_KINDS)}")
        usvs.append(UsvSpec(uid, state, hull or DEFAULT_HULL, plant))

    if rms_radius is not None and usvs and len(spread_keys) == 1:
        # sigma = (n / N_n) RMS^2: the variance that asks for this RMS radius in the controller's normalisation.
        n = len(usvs)
        sigma = rms_radius * rms_radius * (n / sigma_divisor(n, controller.sigma_normalisation))
    operator = OperatorSpec(target=target or Track.still(0.0, 0.0), sigma_m2=sigma, rms_radius_m=rms_radius)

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
        if "id" in o_raw and not 0 <= oid < 2**32:
            rd.problem(f"{path}.id", oid, "must be in 0 .. 2^32-1 (the OBSTACLES message's uint32)")
        if oid in seen_obstacles:
            rd.problem(f"{path}.id", oid, "duplicate obstacle id")
        seen_obstacles.add(oid)
        has_point = any(k in o_raw for k in ("x", "y", "lat_lon"))
        has_track = any(k in o_raw for k in ("track", "track_lat_lon"))
        if has_point == has_track:
            rd.problem(path, {k: o_raw[k] for k in _OBSTACLE_POSITION_KEYS if k in o_raw},
                       "give either x and y or lat_lon (a static obstacle), or track or track_lat_lon (a moving one)")
            continue
        track = rd.track_in(o_raw, "track", path) if has_track else Track.still(*rd.position(o_raw, path))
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
    bridge = bridge_table = None
    bridge_failed = False
    if "bridge" in raw:
        from bridge.config import BridgeConfigError, parse_bridge_config

        try:
            bridge = parse_bridge_config(raw["bridge"], source)
            bridge_table = json.loads(json.dumps(raw["bridge"]))  # a deep copy, plain TOML types
            if bridge.signing_key_file is not None:
                bridge_table["signing_key_file"] = str(Path(bridge.signing_key_file).resolve())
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
        if usv.plant == "mavlink" and "geo" not in raw:
            rd.problem(f"usv[{i}].plant", usv.plant, "mavlink plants report GPS positions: the scenario needs "
                                                     "[geo] origin = [lat_deg, lon_deg] to put them in its frame")
    environment = _read_environment(rd, raw["environment"]) if "environment" in raw else None
    # The FMUs are opened last, after everything the file alone can tell, and only
    # for the hulls that run: a hull no USV uses costs no build and no validation.
    for name in sorted({u.hull for u in usvs} & set(hulls)):
        hulls[name] = check_fmu(rd, hulls[name], given_keys[name])
    if environment is not None and not rd.problems:
        environment = _environment_takers(rd, environment, [hulls[n] for n in sorted({u.hull for u in usvs})])
    if rd.problems:
        raise ScenarioError(source, rd.problems)
    return Scenario(source=source, run=run, hulls=MappingProxyType(hulls), usvs=tuple(usvs), operator=operator,
                    obstacles=tuple(obstacles), controller=controller, bridge=bridge, geo=geo,
                    environment=environment, bridge_table=bridge_table)


def _read_environment(rd: Reader, raw: Any) -> EnvironmentSpec | None:
    """`[environment]`: a steady current over ground (NED, m/s) and a true wind (speed, the direction
    it comes from in rad, from north towards east), the same everywhere; `require` makes a hull
    without the environment inputs an error."""
    known_problems = len(rd.problems)
    table = rd.table(raw, "environment", _ENVIRONMENT_KEYS)
    values = [rd.number(table, key, "environment", 0.0) for key in
              ("current_north_mps", "current_east_mps", "wind_speed_mps", "wind_from_rad")]
    if values[2] < 0:
        rd.problem("environment.wind_speed_mps", values[2], "must be >= 0 (the direction is wind_from_rad)")
    require = table.get("require", False)
    if not isinstance(require, bool):
        rd.problem("environment.require", require, "expected true or false")
    if len(rd.problems) > known_problems:
        return None
    return EnvironmentSpec(UniformEnvironment(*values), require=bool(require))


def _environment_takers(rd: Reader, environment: EnvironmentSpec, hulls) -> EnvironmentSpec:
    """The environment with the hulls that ignore it (their FMU lacks the inputs); a problem for each
    such hull when the scenario requires the environment."""
    from fmpy import read_model_description

    from plants.fmu_exporters import embedded_python

    ignored = []
    for hull in hulls:
        path = hull.fmu_path()
        md = read_model_description(str(path))
        if not takes_environment(md):
            why = f"has no environment inputs ({', '.join(ENVIRONMENT_INPUTS)})"
        elif embedded_python(path, md) is not None:
            why = "embeds Python: its plant runs in a process of its own, which does not pass the environment"
        else:
            continue
        ignored.append(hull.name)
        if environment.require:
            rd.problem(f"{hull.key}.fmu", hull.fmu, f"{why}, and [environment] require = true")
    return dataclasses.replace(environment, ignored_by=tuple(ignored))


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raise `ScenarioError` naming every problem."""
    path = Path(path)
    return parse_scenario(read_toml(path), str(path), path.parent)


def load_geo_origin(path: str | Path) -> GeoOrigin | None:
    """The `[geo] origin` of a TOML file (a scenario, a results folder's scenario.toml, a bridge file), None
    without one; `ScenarioError` naming the problems of a malformed one."""
    raw = read_toml(Path(path))
    if "geo" not in raw:
        return None
    reader = Reader(str(path))
    origin = reader.read_geo(raw["geo"])
    if reader.problems:
        raise ScenarioError(str(path), reader.problems)
    return origin


def read_toml(path: str | Path) -> dict:
    """A TOML file of the project (a scenario, a results folder's scenario.toml, a bridge file) as a
    document; `ScenarioError` naming the file and why it cannot be read. The one reader of them all."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(str(path), ["file not found"]) from None
    except IsADirectoryError:
        raise ScenarioError(str(path), ["is a folder, not a scenario file"]) from None
    except OSError as exc:
        raise ScenarioError(str(path), [f"cannot read the file: {exc.strerror or exc}"]) from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(str(path), [f"not UTF-8 text (byte {exc.start}): TOML files are UTF-8"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(path), [f"not valid TOML: {exc}"]) from None


def _track_rows(track: Track) -> list[list[float]]:
    return [[t, x, y] for t, x, y in zip(track.t_s, track.x_m, track.y_m)]



def scenario_to_dict(s: Scenario) -> dict:
    """The resolved scenario (every default filled in) as a TOML-ready document."""
    # Every field set is written, so the file reloads to this controller whatever the defaults
    # become (an unset k5 follows k4 either way); the preset's name, when the fields match
    # one, says at a glance which law ran.
    preset = s.controller.preset
    controller = {} if preset is None else {"preset": preset}
    for f in dataclasses.fields(s.controller):
        value = getattr(s.controller, f.name)
        if f.name == "task_speed_limit_mps" and value is None:
            controller[f.name] = False
        elif f.init and value is not None:
            controller[f.name] = value.value if hasattr(value, "value") else value
    doc = {"run": dataclasses.asdict(s.run)}
    if s.geo is not None:
        # Positions are written in metres, converted on load: the origin keeps them placed on the earth.
        doc["geo"] = {"origin": [s.geo.lat_deg, s.geo.lon_deg]}
    if s.environment is not None:
        doc["environment"] = s.environment.to_dict()
    if s.bridge_table is not None:
        doc["bridge"] = s.bridge_table
    doc.update({
        "hull": hull_to_dict(s.hulls[DEFAULT_HULL]),
        "hulls": {name: hull_to_dict(h) for name, h in s.hulls.items() if name != DEFAULT_HULL},
        "controller": controller,
        "operator": ({"sigma_m2": s.operator.sigma_m2} if s.operator.rms_radius_m is None
                     else {"rms_radius_m": s.operator.rms_radius_m}) | {"target": _track_rows(s.operator.target)},
        "usv": [dict(zip(("id", "x", "y", "psi", "u", "v", "r", "hull"), (u.id, *u.initial_state, u.hull)))
                | ({"plant": u.plant} if u.plant != "fmu" else {}) for u in s.usvs],
        "obstacle": [{"id": o.id, "track": _track_rows(o.track), "radius_safe_m": o.radius_safe_m,
                      "radius_avoid_m": o.radius_avoid_m} for o in s.obstacles],
    })
    return doc
