"""The hull FMUs besides usv3dof: the FMI 3.0 build, the Otter, and the two test hulls
with foreign names and conventions; and the variable-table features they use."""

from __future__ import annotations

import ctypes
import math
import re
import shutil
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

import fmu_build
from fmu_build import FmuBuildError, build_fmu, ensure_fmu

SOURCE_ROOT = Path(fmu_build.__file__).parent
MODELS = ("usv3dof_fmi3", "otter", "usv3dof_renamed", "usv3dof_enu_deg")
FMI3_FUNCTIONS = sorted(name for name in dir(FMU3Slave) if name.startswith("fmi3"))


@pytest.fixture(scope="module", params=MODELS)
def model_fmu(request) -> tuple[str, Path]:
    return request.param, ensure_fmu(request.param)


def test_every_model_passes_fmpys_validator(model_fmu):
    _, path = model_fmu
    assert validate_fmu(str(path)) == []


def test_header_enum_and_model_description_agree(model_fmu, tmp_path):
    """Value references come from one table: the C enum equals the XML for every model."""
    name, path = model_fmu
    with zipfile.ZipFile(path) as zf:
        header = zf.read("sources/variables.h").decode()
        root = ET.fromstring(zf.read("modelDescription.xml"))
    enum = {m[1]: int(m[2]) for m in re.finditer(r"^\s+VR_(\w+) = (\d+),$", header, re.M)}
    tags = ("ModelVariables/ScalarVariable",) if root.get("fmiVersion") == "2.0" else ("ModelVariables/Float64",)
    xml = {v.get("name"): int(v.get("valueReference")) for tag in tags for v in root.findall(tag)}
    xml.pop("time", None)  # FMI 3.0's independent variable: VR_TIME in fmi3_slave.c, after the table
    assert enum == xml
    if root.get("fmiVersion") == "3.0":
        time = root.find("ModelVariables/Float64[@name='time']")
        assert int(time.get("valueReference")) == len(enum) and time.get("causality") == "independent"


def test_fmi3_binary_exports_every_fmi3_function_and_keeps_the_rest_hidden():
    path = ensure_fmu("usv3dof_fmi3")
    unzip = fmpy.extract(str(path))
    try:
        lib = ctypes.CDLL(str(Path(unzip) / "binaries" / fmpy.platform_tuple / f"usv3dof_fmi3{fmpy.sharedLibraryExtension}"))
        assert [f for f in FMI3_FUNCTIONS if not hasattr(lib, f)] == []
        assert not hasattr(lib, "model_derivatives") and not hasattr(lib, "rk4_step")
        with zipfile.ZipFile(path) as zf:
            build = ET.fromstring(zf.read("sources/buildDescription.xml"))
        files = [f.get("name") for f in build.iter("SourceFile")]
        assert files == ["fmi3_slave.c", "model.c"]
    finally:
        shutil.rmtree(unzip, ignore_errors=True)


def _simulate(path: Path, **start):
    return fmpy.simulate_fmu(str(path), stop_time=20.0, output_interval=0.05, start_values=start)


def test_fmi3_and_fmi2_builds_of_usv3dof_agree_bitwise():
    start = {"tau_u": 4e5, "tau_r": 3e6, "tau_v": -1e4, "u0": 1.0, "psi0": 0.3}
    a = _simulate(ensure_fmu("usv3dof"), **start)
    b = _simulate(ensure_fmu("usv3dof_fmi3"), **start)
    for name in ("x", "y", "psi", "u", "v", "r"):
        assert np.array_equal(a[name], b[name]), name
    assert a["u"][-1] > 5.0


def test_fmi3_instance_refuses_what_it_does_not_offer():
    path = ensure_fmu("usv3dof_fmi3")
    md = read_model_description(str(path))
    unzip = fmpy.extract(str(path))
    messages = []
    try:
        slave = FMU3Slave(guid=md.instantiationToken, unzipDirectory=unzip, modelIdentifier="usv3dof_fmi3",
                          instanceName="refusals")
        with pytest.raises(Exception, match="Failed to instantiate"):
            slave.instantiate(eventModeUsed=True, logMessage=lambda env, status, cat, msg: messages.append(msg))
        assert b"no event mode" in messages[-1]
        slave.instantiate(logMessage=lambda env, status, cat, msg: messages.append(msg))
        vr = {v.name: v.valueReference for v in md.modelVariables}
        slave.enterInitializationMode(startTime=2.0)
        slave.exitInitializationMode()
        slave.doStep(2.0, 0.5)
        assert slave.getFloat64([vr["time"]]) == [2.5]
        with pytest.raises(Exception):
            slave.setFloat64([vr["m11"]], [1.0])  # a fixed parameter after initialisation
        assert b"fixed parameter" in messages[-1]
        slave.freeInstance()
        slave.freeLibrary()
    finally:
        shutil.rmtree(unzip, ignore_errors=True)


# ---------------------------------------------------------------- the Otter

OTTER = {"m11": 60.5, "m22": 137.5, "m33": 45.265, "du": 24.4 * 9.81 / (6 * 0.5144), "dv": 0.0,
         "dr": 45.265, "dv2": 122.40929824086943, "dr2": 487.9155359217743, "arm": 0.395,
         "t_max": 0.5 * 24.4 * 9.81, "t_min": -0.5 * 13.6 * 9.81}


def _otter_rhs(_t, s, tau_u_cmd, tau_r_cmd, p=OTTER):
    """The README's equations, written again from it, with the propeller split and clipping."""
    x, y, psi, u, v, r = s
    t_port = min(max(tau_u_cmd / 2 + tau_r_cmd / (2 * p["arm"]), p["t_min"]), p["t_max"])
    t_stbd = min(max(tau_u_cmd / 2 - tau_r_cmd / (2 * p["arm"]), p["t_min"]), p["t_max"])
    tau_u, tau_r = t_port + t_stbd, p["arm"] * (t_port - t_stbd)
    return [u * math.cos(psi) - v * math.sin(psi), u * math.sin(psi) + v * math.cos(psi), r,
            (p["m22"] * v * r - p["du"] * u + tau_u) / p["m11"],
            (-p["m11"] * u * r - p["dv"] * v - p["dv2"] * abs(v) * v) / p["m22"],
            ((p["m11"] - p["m22"]) * u * v - p["dr"] * r - p["dr2"] * abs(r) * r + tau_r) / p["m33"]]


def test_otter_parameters_are_the_documented_ones():
    md = read_model_description(str(ensure_fmu("otter")))
    start = {v.name: float(v.start) for v in md.modelVariables if v.start is not None}
    names = {"m11": "mass_surge_kg", "m22": "mass_sway_kg", "m33": "inertia_yaw_kgm2", "du": "damping_surge_lin",
             "dv": "damping_sway_lin", "dr": "damping_yaw_lin", "dv2": "damping_sway_quad",
             "dr2": "damping_yaw_quad", "arm": "prop_arm_m", "t_max": "prop_thrust_max_N",
             "t_min": "prop_thrust_min_N"}
    for key, name in names.items():
        assert start[name] == pytest.approx(OTTER[key], rel=1e-6), name
    assert {v.name for v in md.modelVariables if v.causality == "input"} == {
        "thrust_surge_N", "moment_yaw_Nm", "current_north", "current_east", "wind_speed", "wind_from"}


def test_otter_matches_a_dop853_solution_of_its_readme_equations():
    """A turn under a command the propellers can deliver, then one they clip (x 10)."""
    path = ensure_fmu("otter")
    schedule = [(0.0, 150.0, 20.0), (10.0, 1500.0, 200.0), (20.0, 80.0, -30.0)]
    start = {"surge0_mps": 0.5, "heading0_rad": 0.2}
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzip = fmpy.extract(str(path))
    slave = fmpy.fmi2.FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier="otter", instanceName="o")
    states = ["north_m", "east_m", "heading_rad", "surge_mps", "sway_mps", "yaw_rate_radps"]
    try:
        slave.instantiate()
        slave.setReal([vr[n] for n in start], list(start.values()))
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        s = [0.0, 0.0, 0.2, 0.5, 0.0, 0.0]
        for k, (t0, tau_u, tau_r) in enumerate(schedule):
            slave.setReal([vr["thrust_surge_N"], vr["moment_yaw_Nm"]], [tau_u, tau_r])
            for i in range(1000):
                slave.doStep(t0 + i * 0.01, 0.01)
            sol = solve_ivp(_otter_rhs, (t0, t0 + 10.0), s, method="DOP853", rtol=1e-11, atol=1e-11,
                            args=(tau_u, tau_r))
            s = sol.y[:, -1]
            got = np.array(slave.getReal([vr[n] for n in states]))
            np.testing.assert_allclose(got, s, rtol=1e-8, atol=1e-8)
        slave.terminate()
        slave.freeInstance()
        slave.freeLibrary()
    finally:
        shutil.rmtree(unzip, ignore_errors=True)


@pytest.mark.parametrize("model", ["otter", "usv3dof_fmi3"])
def test_every_hull_at_rest_in_the_water_drifts_with_the_current(model):
    """The same four sea inputs in every hull of fmu_build (tests/test_fmu_sea.py has usv3dof's physics)."""
    names = {"otter": ("north_m", "east_m", "heading0_rad", "surge0_mps", "sway0_mps"),
             "usv3dof_fmi3": ("x", "y", "psi0", "u0", "v0")}[model]
    psi, c_n, c_e = 0.9, -0.3, 0.6
    result = _simulate(ensure_fmu(model), current_north=c_n, current_east=c_e, **{
        names[2]: psi, names[3]: c_n * math.cos(psi) + c_e * math.sin(psi),
        names[4]: -c_n * math.sin(psi) + c_e * math.cos(psi)})
    np.testing.assert_allclose(result[names[0]], c_n * result["time"], atol=1e-9)
    np.testing.assert_allclose(result[names[1]], c_e * result["time"], atol=1e-9)


def test_the_otter_into_a_head_wind_settles_where_thrust_damping_and_wind_balance():
    wind_speed, thrust = 10.0, 100.0
    result = _simulate(ensure_fmu("otter"), thrust_surge_N=thrust, wind_speed=wind_speed, wind_from=0.0)
    k = 0.5 * 1.226 * 0.7 * 0.43  # rho_a c_x A_FW, the README's defaults
    a, b, c = k, 2 * k * wind_speed + OTTER["du"], k * wind_speed ** 2 - thrust
    assert result["surge_mps"][-1] == pytest.approx((-b + math.sqrt(b * b - 4 * a * c)) / (2 * a), rel=1e-6)


def test_otter_top_speed_is_full_thrust_over_linear_surge_damping():
    result = _simulate(ensure_fmu("otter"), thrust_surge_N=1e4)  # clipped to 2 x 119.7 N
    assert result["surge_mps"][-1] == pytest.approx(2 * OTTER["t_max"] / OTTER["du"], rel=1e-6)
    assert result["surge_mps"][-1] == pytest.approx(6 * 0.5144, rel=1e-3)  # Umax of otter.py


# ---------------------------------------------------------------- derived tables

def _copy_models(tmp_path: Path, *models: str) -> Path:
    src = tmp_path / "src"
    for folder in ("fmi2", "fmi3", *models):
        shutil.copytree(SOURCE_ROOT / folder, src / folder)
    return src


def test_renamed_model_keeps_the_base_c_code_and_its_names_as_aliases():
    with zipfile.ZipFile(ensure_fmu("usv3dof_renamed")) as zf:
        header = zf.read("sources/variables.h").decode()
        model_c = zf.read("sources/model.c").decode()
    assert model_c == (SOURCE_ROOT / "usv3dof" / "model.c").read_text()
    assert "#define VR_tau_u VR_Fx_body" in header and "#define VR_MAX_STEP VR_max_substep" in header


def test_a_derived_model_is_rebuilt_when_its_base_changes(tmp_path):
    src, out = _copy_models(tmp_path, "usv3dof", "usv3dof_renamed"), tmp_path / "out"
    first = ensure_fmu("usv3dof_renamed", out, source_root=src)
    guid = read_model_description(str(first)).guid
    with open(src / "usv3dof" / "model.c", "a") as f:
        f.write("/* a changed base */\n")
    assert read_model_description(str(ensure_fmu("usv3dof_renamed", out, source_root=src))).guid != guid


@pytest.mark.parametrize("rename, message", [
    ('tau_u = "Fx"\nnope = "N"', r"\['nope'\] are not variables of usv3dof"),
    ('x = "y"', r"new names \['y'\] are names of usv3dof"),
    ('x = "a"\ny = "a"', r"duplicate variable names \['a'\]"),
    ('x = "1x"', "must be a C identifier"),
])
def test_bad_renames_are_refused(tmp_path, rename, message):
    src = _copy_models(tmp_path, "usv3dof", "usv3dof_renamed")
    table = src / "usv3dof_renamed" / "variables.toml"
    table.write_text(table.read_text().split("[rename]")[0] + "[rename]\n" + rename + "\n")
    with pytest.raises(FmuBuildError, match=message):
        build_fmu("usv3dof_renamed", tmp_path / "out", source_root=src)


def test_a_derived_table_takes_no_variables_of_its_own(tmp_path):
    src = _copy_models(tmp_path, "usv3dof", "usv3dof_fmi3")
    table = src / "usv3dof_fmi3" / "variables.toml"
    table.write_text(table.read_text() + '\n[[variables]]\nname = "extra"\n')
    with pytest.raises(FmuBuildError, match=r"unknown keys \['variables'\]"):
        build_fmu("usv3dof_fmi3", tmp_path / "out", source_root=src)
    table.write_text(table.read_text().split("[[variables]]")[0].replace('"3.0"', '"1.0"'))
    with pytest.raises(FmuBuildError, match="fmi_version must be one of"):
        build_fmu("usv3dof_fmi3", tmp_path / "out", source_root=src)
