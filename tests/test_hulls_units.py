"""Units a hull FMU declares: converted to SI by the loader, a map that says otherwise refused.

The FMU is usv3dof built here with forces in kN and kN.m and angles in deg and deg/s (a
variable table and model.c of its own, compiled by fmu_build like the project's models)."""

from __future__ import annotations

import dataclasses
import math
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from fmpy import read_model_description

import fmu_build
from conftest import PROJECT_ROOT
from fmu_build import build_fmu, ensure_fmu
from plants import USV3DOF_INTERFACE
from plants.fmu_units import resolve_declared_units
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import ScenarioError, load_scenario
from test_distributed_lockstep import write_scenario

SOURCE_ROOT = Path(fmu_build.__file__).parent
UNITS = {"kN": {"kg": 1, "m": 1, "s": -2, "factor": 1e3}, "kN.m": {"kg": 1, "m": 2, "s": -2, "factor": 1e3},
         "deg": {"rad": 1, "factor": math.pi / 180}, "deg/s": {"rad": 1, "s": -1, "factor": math.pi / 180}}
UNIT_OF = {"tau_u": "kN", "tau_v": "kN", "tau_r": "kN.m", "psi": "deg", "psi0": "deg", "r": "deg/s", "r0": "deg/s"}
MODEL_C = """\
/* usv3dof's Eq. 1 with tau in kN and kN.m, heading and yaw rate in deg and deg/s. */
#include <math.h>

#include "model.h"

static const double RAD_PER_DEG = 3.14159265358979323846 / 180.0;

void model_derivatives(const double w[], double der[])
{
    const double m11 = w[VR_m11], m22 = w[VR_m22], m33 = w[VR_m33];
    const double du = w[VR_du], dv = w[VR_dv], dr = w[VR_dr];
    const double psi = w[VR_psi] * RAD_PER_DEG, r = w[VR_r] * RAD_PER_DEG;
    const double u = w[VR_u], v = w[VR_v];
    const double tau_u = 1e3 * w[VR_tau_u], tau_v = 1e3 * w[VR_tau_v], tau_r = 1e3 * w[VR_tau_r];

    der[VR_u] = (m22 * v * r - du * u + tau_u) / m11;
    der[VR_v] = (-m11 * u * r - dv * v + tau_v) / m22;
    der[VR_r] = ((m11 - m22) * u * v - dr * r + tau_r) / m33 / RAD_PER_DEG;
    der[VR_x] = u * cos(psi) - v * sin(psi);
    der[VR_y] = u * sin(psi) + v * cos(psi);
    der[VR_psi] = w[VR_r];
}
"""


@pytest.fixture(scope="module")
def kn_deg_fmu(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("units_src")
    shutil.copytree(SOURCE_ROOT / "fmi2", src / "fmi2")
    table = tomllib.loads((SOURCE_ROOT / "usv3dof" / "variables.toml").read_text())
    table["model"]["identifier"] = "usv3dof_kn_deg"
    table["units"].update(UNITS)
    for variable in table["variables"]:
        variable["unit"] = UNIT_OF.get(variable["name"], variable["unit"])
    (src / "usv3dof_kn_deg").mkdir()
    (src / "usv3dof_kn_deg" / "variables.toml").write_text(tomli_w.dumps(table))
    (src / "usv3dof_kn_deg" / "model.c").write_text(MODEL_C)
    return build_fmu("usv3dof_kn_deg", tmp_path_factory.mktemp("units_fmu"), source_root=src)


def _scenario(folder: Path, fmu: str, hull_keys: str = "") -> Path:
    path = write_scenario(folder, 1.0, n_usv=3, step_s=0.02)
    path.write_text(path.read_text().replace("[operator]", f'[hull]\nfmu = "{fmu}"\n{hull_keys}\n[operator]'))
    return path


def _states(out: Path) -> np.ndarray:
    return np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)


def test_declared_kn_and_degrees_are_converted_and_the_hull_runs_as_usv3dof(kn_deg_fmu, tmp_path):
    scenario = load_scenario(_scenario(tmp_path, str(kn_deg_fmu)))
    interface = scenario.hull.interface
    assert interface.angle_unit == "deg"
    assert dict(interface.scale) == pytest.approx({"tau_u": 1e-3, "tau_r": 1e-3}, rel=1e-15)
    run_inprocess(scenario, tmp_path / "kn_deg", progress=False)
    reference = tmp_path / "ref"
    reference.mkdir()
    run_inprocess(load_scenario(_scenario(reference, "builtin:usv3dof")), reference / "out", progress=False)
    got, ref = _states(tmp_path / "kn_deg"), _states(reference / "out")
    assert abs(ref["tau_r"]).max() > 1e5 and abs(ref["r"]).max() > 1e-3  # it is steered
    for column in ("x", "y", "psi", "u", "v", "r", "tau_u", "tau_r"):
        np.testing.assert_allclose(got[column], ref[column], rtol=1e-7, atol=1e-9 * abs(ref[column]).max(),
                                   err_msg=column)
    # The results' scenario.toml holds the conversions, and loading it again agrees with the FMU.
    assert load_scenario(tmp_path / "kn_deg" / "scenario.toml").hull.interface == interface


def test_a_map_that_states_the_declared_units_itself_is_taken_as_it_is(kn_deg_fmu, tmp_path):
    path = _scenario(tmp_path, str(kn_deg_fmu), 'angle_unit = "deg"\n[hull.scale]\ntau_u = 0.001\ntau_r = 0.001\n')
    interface = load_scenario(path).hull.interface
    assert interface.angle_unit == "deg" and dict(interface.scale) == {"tau_u": 0.001, "tau_r": 0.001}


def test_a_map_that_contradicts_the_declared_units_is_refused_naming_fmu_variable_and_both_units(kn_deg_fmu,
                                                                                                tmp_path):
    path = _scenario(tmp_path, str(kn_deg_fmu), 'angle_unit = "rad"\n[hull.scale]\ntau_u = 1.0\n')
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "run", str(path), "--mode", "inprocess",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, cwd=PROJECT_ROOT,
                          timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"{path}: 3 problem(s) in the scenario:" in proc.stderr
    fmu = kn_deg_fmu
    for line in (f"hull.angle_unit = 'rad': the FMU {fmu} declares 'psi' (psi) in 'deg', but angle_unit = 'rad' "
                 "converts it from rad: leave angle_unit out to take the FMU's unit, or correct it",
                 f"hull.angle_unit = 'rad': the FMU {fmu} declares 'r' (r) in 'deg/s', but angle_unit = 'rad' "
                 "converts it from rad/s",
                 f"hull.scale.tau_u = 1.0: the FMU {fmu} declares 'tau_u' (tau_u) in 'kN' (1000 N), but "
                 "scale.tau_u = 1.0 converts it from N"):
        assert line in proc.stderr
    assert not (tmp_path / "out").exists()


def test_degrees_asked_of_an_fmu_that_declares_radians_are_refused(tmp_path):
    with pytest.raises(ScenarioError, match=r"hull.angle_unit = 'deg': the FMU .*usv3dof.fmu declares 'psi' \(psi\) "
                                            r"in 'rad', but angle_unit = 'deg' converts it from deg"):
        load_scenario(_scenario(tmp_path, "builtin:usv3dof", 'angle_unit = "deg"\n'))


def _md(fmu: Path):
    return read_model_description(str(fmu), validate=False)


def test_an_fmu_without_declared_units_keeps_the_map_as_it_is(kn_deg_fmu):
    md = _md(kn_deg_fmu)
    for variable in md.modelVariables:
        variable.unit = None
    deg = dataclasses.replace(USV3DOF_INTERFACE, angle_unit="deg", scale={"tau_u": 2.0})
    for interface, given in ((USV3DOF_INTERFACE, False), (deg, True)):
        assert resolve_declared_units(md, interface, angle_unit_given=given, fmu="f.fmu") == (interface, [])
    assert resolve_declared_units(_md(ensure_fmu("usv3dof")), USV3DOF_INTERFACE, angle_unit_given=False,
                                  fmu="f.fmu") == (USV3DOF_INTERFACE, [])


def test_units_named_without_base_units_are_read_by_name_and_unknown_ones_refused(kn_deg_fmu):
    md = _md(kn_deg_fmu)
    md.unitDefinitions = [u for u in md.unitDefinitions if u.name != "kN"]  # FMI allows a bare unit name
    variables = {v.name: v for v in md.modelVariables}
    variables["tau_r"].unit = "furlong.stone"
    interface, problems = resolve_declared_units(md, USV3DOF_INTERFACE, angle_unit_given=False, fmu="f.fmu")
    assert interface.scale["tau_u"] == pytest.approx(1e-3)
    assert [(p.key, p.value) for p in problems] == [("variables.tau_r", "tau_r")]
    assert problems[0].message.startswith("the FMU f.fmu declares 'tau_r' (tau_r) in 'furlong.stone', a unit "
                                          "usv-swarm cannot convert: the modelDescription gives it no base units")


def test_a_unit_of_the_wrong_quantity_or_split_between_a_state_and_its_start_is_refused(kn_deg_fmu):
    md = _md(kn_deg_fmu)
    mapped_wrong = dataclasses.replace(USV3DOF_INTERFACE, parameters={**USV3DOF_INTERFACE.parameters, "m11": "x"})
    _, problems = resolve_declared_units(md, mapped_wrong, angle_unit_given=False, fmu="f.fmu")
    assert [p.message for p in problems] == [
        "the FMU f.fmu declares 'x' (m11) in 'm', a length; the role m11 is a mass [kg]"]
    {v.name: v for v in md.modelVariables}["psi0"].unit = "rad"
    _, problems = resolve_declared_units(md, USV3DOF_INTERFACE, angle_unit_given=False, fmu="f.fmu")
    assert [p.message for p in problems] == [
        "the FMU f.fmu declares 'psi0' (psi0) in 'rad' but 'psi' (psi) in 'deg': the initial state takes its "
        "state's conversion, so both need one unit"]


def test_a_unit_given_through_a_declared_type_counts_as_the_variables_own(kn_deg_fmu):
    from fmpy.model_description import SimpleType

    md = _md(kn_deg_fmu)
    tau_u = next(v for v in md.modelVariables if v.name == "tau_u")
    tau_u.unit, tau_u.declaredType = None, SimpleType(name="Force_kN", type="Real", unit="kN")
    interface, problems = resolve_declared_units(md, USV3DOF_INTERFACE, angle_unit_given=False, fmu="f.fmu")
    assert problems == [] and interface.scale["tau_u"] == pytest.approx(1e-3)
