"""Hull sections of scenario files: swapping the hull is a change of the file, mixed
fleets, and every kind of bad hull section or bad FMU refused before anything starts."""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import PROJECT_ROOT, SCENARIOS
from fmu_build import ensure_fmu
from plants import CompositePlant, FmuPlant, check_plant_conformance
from usv_swarm.inprocess import make_plant, run_inprocess
from usv_swarm.scenario import ScenarioError, load_scenario, scenario_to_dict

SCENE = """
[run]
step_s = 0.05
duration_s = 20.0

# Written out, so that the closed-loop comparisons do not move with the controller's defaults.
[controller]
usv_safe_radius_m = 10.0
usv_avoid_radius_m = 20.0
virtual_control = "feedforward"
yaw_switching = "boundary_layer"
boundary_layer_width = 0.1
task_speed_limit_mps = 10.0

[operator]
sigma_m2 = 80.0
target = [[0.0, 0.0, 0.0], [20.0, 20.0, 10.0]]

[[usv]]
id = 1
x = 0.0
y = 25.0
psi = 0.4
[[usv]]
id = 2
x = 0.0
y = -25.0
psi = -0.3
[[usv]]
id = 3
x = -25.0
y = 0.0
[[usv]]
id = 4
x = 25.0
y = 0.0
u = 1.0
"""

RENAMED = """
[hull]
fmu = "builtin:usv3dof_renamed"
[hull.variables]
tau_u = "Fx_body"
tau_v = "Fy_body"
tau_r = "Mz_body"
x = "pos_north"
y = "pos_east"
psi = "yaw"
u = "vel_surge"
v = "vel_sway"
r = "rate_yaw"
x0 = "pos_north_start"
y0 = "pos_east_start"
psi0 = "yaw_start"
u0 = "vel_surge_start"
v0 = "vel_sway_start"
r0 = "rate_yaw_start"
m11 = "M_11"
m22 = "M_22"
m33 = "M_33"
du = "D_11"
dv = "D_22"
dr = "D_33"
"""

ENU_DEG = """
[hull]
fmu = "builtin:usv3dof_enu_deg"
frame = "ENU"
angle_unit = "deg"
[hull.variables]
tau_u = "force_surge"
tau_r = "moment_yaw_ccw"
x = "east"
y = "north"
psi = "heading_deg"
u = "speed_surge"
v = "speed_sway_port"
r = "yaw_rate_dps"
x0 = "east_start"
y0 = "north_start"
psi0 = "heading_deg_start"
u0 = "speed_surge_start"
v0 = "speed_sway_port_start"
r0 = "yaw_rate_dps_start"
m11 = "mass_surge"
m22 = "mass_sway"
m33 = "inertia_yaw"
du = "damping_surge"
dv = "damping_sway"
dr = "damping_yaw"
"""


def otter_section(key: str, masses=True, model="du = 77.55\ndv = 30.6\ndr = 130.4") -> str:
    text = f"""
[{key}]
fmu = "builtin:otter"
[{key}.variables]
tau_u = "thrust_surge_N"
tau_r = "moment_yaw_Nm"
x = "north_m"
y = "east_m"
psi = "heading_rad"
u = "surge_mps"
v = "sway_mps"
r = "yaw_rate_radps"
x0 = "north0_m"
y0 = "east0_m"
psi0 = "heading0_rad"
u0 = "surge0_mps"
v0 = "sway0_mps"
r0 = "yaw_rate0_radps"
"""
    if masses:
        text += 'm11 = "mass_surge_kg"\nm22 = "mass_sway_kg"\nm33 = "inertia_yaw_kgm2"\n'
    if model:
        text += f"[{key}.model]\n{model}\n"
    return text


def mixed(scene: str = SCENE) -> str:
    """USVs 2 and 3 on the Otter, 1 and 4 on the fleet's usv3dof."""
    scene = scene.replace("id = 2\n", 'id = 2\nhull = "otter"\n').replace("id = 3\n", 'id = 3\nhull = "otter"\n')
    return scene + otter_section("hulls.otter")


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def problems_of(tmp_path: Path, text: str) -> str:
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(str(path)) and "Traceback" not in message
    return message


def trajectory(tmp_path: Path, text: str, name: str) -> np.ndarray:
    out = tmp_path / name
    metrics = run_inprocess(load_scenario(write(tmp_path, text, f"{name}.toml")), out, progress=False)
    assert metrics["complete"]
    rows = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    return np.column_stack([rows[c] for c in ("x", "y", "psi", "u", "v", "r", "tau_u", "tau_r")])


@pytest.fixture(scope="module")
def usv3dof_trajectory(tmp_path_factory):
    return trajectory(tmp_path_factory.mktemp("usv3dof"), SCENE, "usv3dof")


# ---------------------------------------------------------------- swapping the hull

def test_renamed_hull_through_the_scenario_map_runs_bitwise_like_usv3dof(tmp_path, usv3dof_trajectory):
    """Closed loop, through the scenario file: same states and same controller output."""
    assert np.array_equal(trajectory(tmp_path, SCENE + RENAMED, "renamed"), usv3dof_trajectory)


def test_enu_degree_hull_through_the_scenario_conversions_runs_like_usv3dof(tmp_path, usv3dof_trajectory):
    """Closed loop over 400 steps. The conversions' round-off (5e-14 per run in open
    loop, test_hulls_plants) grows through the controller, whose yaw law amplifies it:
    measured 2e-10 (states) and 1e-9 (tau) of each column's magnitude with this
    scene's gains, 4e-8 and 6e-7 with a task speed limit of 5 m/s. A sign or unit
    error in a conversion gives differences of order one."""
    got = trajectory(tmp_path, SCENE + ENU_DEG, "enu_deg")
    scale = np.maximum(np.abs(usv3dof_trajectory).max(axis=0), 1.0)
    np.testing.assert_allclose(got / scale, usv3dof_trajectory / scale, rtol=0, atol=1e-6)


def test_the_otter_flies_the_same_scene(tmp_path):
    scene = SCENE.replace("[controller]", "[controller]\ntau_u_max_n = 239.364\ntau_r_max_nm = 52.699")
    scenario = load_scenario(write(tmp_path, scene + otter_section("hull")))
    metrics = run_inprocess(scenario, None, progress=False)
    assert metrics["complete"] and metrics["separation_violations"] == 0
    with make_plant(scenario) as plant:
        plant.setup(scenario.initial_states())
        assert isinstance(plant, FmuPlant) and plant.hull_parameters()["m11"].tolist() == [60.5] * 4


# ---------------------------------------------------------------- mixed fleets

def test_mixed_fleet_runs_and_each_usv_gets_its_hull(tmp_path):
    scenario = load_scenario(write(tmp_path, mixed()))
    assert [scenario.hull_of(i).name for i in scenario.usv_ids] == ["default", "otter", "otter", "default"]
    with pytest.raises(ValueError, match="several hulls"):
        scenario.hull
    metrics = run_inprocess(scenario, None, progress=False)
    assert metrics["complete"] and metrics["separation_violations"] == 0


def test_make_plant_hosts_any_subset_of_a_mixed_fleet_in_the_order_asked(tmp_path):
    scenario = load_scenario(write(tmp_path, mixed()))
    ids = (3, 1, 2)
    rows = [scenario.usv_ids.index(i) for i in ids]
    with make_plant(scenario, ids) as plant:
        assert isinstance(plant, CompositePlant) and plant.vehicle_ids == ids
        plant.setup(scenario.initial_states()[rows])
        assert plant.hull_parameters()["m33"].tolist() == [45.265, 636e5, 45.265]
    check_plant_conformance(lambda: make_plant(scenario, ids), scenario.initial_states()[rows])
    with make_plant(scenario, [4, 1]) as plant:
        assert isinstance(plant, FmuPlant)  # one hull model: no composite


def test_mixed_scenario_round_trips(tmp_path):
    import tomli_w

    s = load_scenario(write(tmp_path, mixed()))
    again = load_scenario(write(tmp_path, tomli_w.dumps(scenario_to_dict(s)), "resolved.toml"))
    assert scenario_to_dict(again) == scenario_to_dict(s)
    assert again.usvs == s.usvs and dict(again.hulls["otter"].model) == {"du": 77.55, "dv": 30.6, "dr": 130.4}


@pytest.mark.parametrize("name", ["mixed_fleet", "otter_sim1_static_obstacles"])
def test_shipped_hull_scenarios_run_without_violations(name):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    metrics = run_inprocess(scenario, None, progress=False)
    assert metrics["complete"]
    assert metrics["separation_violations"] == 0
    assert metrics["min_separation_m"] > scenario.controller.usv_safe_radius_m
    assert metrics["clearance_violations"] == 0 and metrics["min_obstacle_clearance_m"] > 0.0
    assert metrics["tracking_error_rms_after_20s_m"] < 2.0 * np.sqrt(scenario.operator.sigma_m2)


# ---------------------------------------------------------------- bad hull sections

OTTER_ONLY = SCENE + otter_section("hull")


@pytest.mark.parametrize("text, fragments", [
    (SCENE + '[hull]\nfmu = "builtin:usv3dof"\nframes = "ENU"\n', ["hull.frames = 'ENU'", "unknown key"]),
    (SCENE + '[hull]\nframe = "NWU"\n', ["hull.frame = 'NWU'", "expected one of NED, ENU"]),
    (SCENE + '[hull]\nangle_unit = "grad"\n', ["hull.angle_unit = 'grad'", "rad, deg"]),
    (SCENE + '[hull]\nfmu = "builtin:nosuch"\n', ["hull.fmu = 'builtin:nosuch'", "no such built-in hull", "otter"]),
    (SCENE + '[hull]\nfmu = "nosuch.fmu"\n', ["hull.fmu = 'nosuch.fmu'", "no such file"]),
    (OTTER_ONLY.replace('tau_r = "moment_yaw_Nm"\n', 'tau_r = "moment_yaw_Nm"\nthrust = "x"\n'),
     ["hull.variables.thrust = 'x'", "unknown key"]),
    (OTTER_ONLY.replace('psi = "heading_rad"\n', "").replace('r0 = "yaw_rate0_radps"\n', ""),
     ["hull.variables: missing roles psi, r0"]),
    (OTTER_ONLY.replace("[hull.model]", "[hull.scale]\nx = 0.0\n[hull.model]"), ["hull.scale.x = 0.0", "not be 0"]),
    (OTTER_ONLY.replace("[hull.model]", "[hull.scale]\nx0 = 2.0\n[hull.model]"), ["hull.scale.x0", "unknown key"]),
    (OTTER_ONLY.replace("du = 77.55", "du = -77.55"), ["hull.model.du = -77.55", "> 0"]),
    (OTTER_ONLY.replace("du = 77.55", "du = nan"), ["hull.model.du = nan", "finite"]),
    (OTTER_ONLY.replace("du = 77.55", "du = 77.55\nm11 = 60.0"),
     ["hull.model.m11 = 60.0", "also mapped to the FMU's 'mass_surge_kg'"]),
    (SCENE.replace("id = 2\n", 'id = 2\nhull = "smal"\n') + otter_section("hulls.small"),
     ["usv[1].hull = 'smal'", "no such hull (defined: default, small"]),
    (SCENE + otter_section("hulls.default"), ["hulls.default: 'default' is the name of the [hull] section"]),
    (SCENE + otter_section("hulls.'a b'"), ["hulls.a b: a hull name has letters"]),
    (SCENE.replace("x = 25.0\ny = 0.0\n", "x = 5.0\ny = 24.0\n"), ["usv[3]", "from usv[0] (id 1), inside the USVs' safe radius"]),
], ids=["unknown key", "frame", "angle unit", "unknown built-in", "no file", "unknown role", "missing roles",
        "zero scale", "scale of an initial state", "negative model", "NaN model", "model and map", "unknown hull name",
        "hull named default", "bad hull name", "USVs start too close"])
def test_bad_hull_sections_are_named(tmp_path, text, fragments):
    message = problems_of(tmp_path, text)
    for fragment in fragments:
        assert fragment in message


def test_a_missing_controller_model_names_the_hull_and_the_roles(tmp_path):
    message = problems_of(tmp_path, mixed().replace("[hulls.otter.model]\ndu = 77.55\n", "[hulls.otter.model]\n"))
    assert "hulls.otter: the controller's model has no du: map them to FMU parameters in " \
           "hulls.otter.variables or give them in hulls.otter.model" in message
    message = problems_of(tmp_path, SCENE + otter_section("hull", masses=False, model=""))
    assert "hull: the controller's model has no m11, m22, m33, du, dv, dr" in message


def test_all_problems_of_the_hull_sections_come_at_once(tmp_path):
    text = mixed().replace("dv = 30.6", "dv = 0.0").replace('x = "north_m"', 'x = "north"')
    text = text.replace("[controller]", '[hull]\nframe = "up"\n\n[controller]')
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, text))
    assert [p.split(" ")[0] for p in info.value.problems] == ["hull.frame", "hulls.otter.model.dv",
                                                             "hulls.otter.variables.x"]
    text = mixed().replace('x = "north_m"', 'x = "north"').replace('tau_u = "thrust_surge_N"', 'tau_u = "tau_u"')
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, text))
    assert [p.split(" =")[0] for p in info.value.problems] == ["hulls.otter.variables.tau_u",
                                                               "hulls.otter.variables.x"]


# ---------------------------------------------------------------- bad FMUs

def edited_fmu(tmp_path: Path, name: str, edit) -> Path:
    """A copy of usv3dof.fmu whose modelDescription.xml went through `edit`."""
    source, target = ensure_fmu("usv3dof"), tmp_path / f"{name}.fmu"
    with zipfile.ZipFile(source) as src, zipfile.ZipFile(target, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = edit(data.decode()).encode()
            dst.writestr(item, data)
    return target


def model_exchange_only(xml: str) -> str:
    return re.sub(r"<CoSimulation .*?</CoSimulation>", '<ModelExchange modelIdentifier="usv3dof" />', xml,
                  flags=re.S)


def undefined_unit(xml: str) -> str:
    return xml.replace('<Real unit="N.m" start="0.0" />', '<Real unit="furlong" start="0.0" />', 1)


def integer_input(xml: str) -> str:
    return xml.replace('<Real unit="N" start="0.0" />', '<Integer start="0" />', 1)


@pytest.mark.parametrize("edit, map_, fragments", [
    (model_exchange_only, "", ["hull.fmu = ", "not a co-simulation FMU (it offers model exchange)"]),
    (undefined_unit, "", ["hull.fmu = ", "fmpy's validator: The unit \"furlong\" of variable \"tau_r\"", "is not defined"]),
    (integer_input, "", ["hull.variables.tau_u = 'tau_u'", "of type Integer, expected Real",
                         "without a hull.variables table the roles take usv3dof's names"]),
    (lambda xml: xml, RENAMED.split("[hull.variables]")[1].replace('"Fx_body"', '"pos_north"', 1)
     .replace('x = "pos_north"', 'x = "Fx_body"'),
     ["hull.variables.tau_u = 'pos_north'", "causality 'output', expected 'input'",
      "hull.variables.x = 'Fx_body'", "causality 'input', expected 'output'"]),
    (lambda xml: xml, RENAMED.split("[hull.variables]")[1].replace('"M_11"', '"mass"'),
     ["hull.variables.m11 = 'mass'", "variable 'mass' is missing"]),
], ids=["model exchange only", "validator", "wrong type", "wrong causality", "missing variable"])
def test_bad_fmus_are_named_and_nothing_starts(tmp_path, edit, map_, fragments):
    """Through the command line: exit code 2, the problems on stderr, no results folder."""
    source = "builtin:usv3dof_renamed" if map_ else edited_fmu(tmp_path, "bad", edit).name
    text = SCENE + f'[hull]\nfmu = "{source}"\n' + (f"[hull.variables]{map_}" if map_ else "")
    path = write(tmp_path, text)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "run", str(path), "--mode", "inprocess",
                           "--out", str(out)], capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert str(path) in proc.stderr and "Traceback" not in proc.stderr
    for fragment in fragments:
        assert fragment in proc.stderr
    assert not out.exists()


def test_a_hull_parameter_the_fmu_starts_at_zero_is_refused(tmp_path):
    message = problems_of(tmp_path, SCENE + '[hull]\nfmu = "builtin:usv3dof"\n[hull.parameters]\nm22 = 0.0\n')
    assert "hull.variables.m22 = 'm22': m22 = 0.0" in message and "must be > 0" in message
    message = problems_of(tmp_path, SCENE + '[hull]\n[hull.parameters]\nx0 = 1.0\nmass = 2.0\n')
    assert "hull.parameters.x0 = 'x0': 'x0' holds the initial state (x0)" in message
    assert "hull.parameters.mass = 'mass': parameter 'mass' is not a variable of the FMU" in message


def test_a_fmu_without_a_binary_for_this_platform_is_refused(tmp_path):
    source, target = ensure_fmu("usv3dof"), tmp_path / "nobinary.fmu"
    with zipfile.ZipFile(source) as src, zipfile.ZipFile(target, "w") as dst:
        for item in src.infolist():
            if not item.filename.startswith("binaries/"):
                dst.writestr(item, src.read(item))
    message = problems_of(tmp_path, SCENE + '[hull]\nfmu = "nobinary.fmu"\n')
    assert "no binary for this platform (binaries/linux64/usv3dof.so)" in message


def test_an_unused_hull_is_checked_as_a_table_but_its_fmu_is_not_opened(tmp_path):
    text = SCENE + otter_section("hulls.spare").replace('fmu = "builtin:otter"', f'fmu = "{tmp_path / "x.fmu"}"')
    assert "no such file" in problems_of(tmp_path, text)
    (tmp_path / "x.fmu").write_bytes(b"not a zip")
    assert load_scenario(write(tmp_path, text)).hulls["spare"].fmu == str(tmp_path / "x.fmu")
    text = text.replace("id = 2\n", 'id = 2\nhull = "spare"\n')
    assert "hulls.spare.fmu" in problems_of(tmp_path, text) and "cannot read" in problems_of(tmp_path, text)
