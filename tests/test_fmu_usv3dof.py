"""Tests of the usv3dof hull FMU built by fmu_build (Eq. 1 of the paper).

Reference solutions come from scipy's DOP853 on this file's own right-hand side
of Eq. 1, never from the FMU's C code.
"""

from __future__ import annotations

import ctypes
import math
import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import calloc, free, platform, read_model_description, sharedLibraryExtension, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2Discard, fmi2Error,
                       fmi2LastSuccessfulTime, fmi2Terminated)
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

import fmu_build
from fmu_build import FmuBuildError, build_fmu, ensure_fmu

SOURCE_ROOT = Path(fmu_build.__file__).parent
PROJECT_ROOT = SOURCE_ROOT.parent

INPUTS = ("tau_u", "tau_v", "tau_r")
STATES = ("x", "y", "psi", "u", "v", "r")
INITIAL = ("x0", "y0", "psi0", "u0", "v0", "r0")
#: The paper's hull (NOTES.md, "Simulations"), SI units.
HULL = {"m11": 120e3, "m22": 177.9e3, "m33": 636e5, "du": 215e2, "dv": 147e3, "dr": 802e4}
UNITS = {"tau_u": "N", "tau_v": "N", "tau_r": "N.m", "x": "m", "y": "m", "psi": "rad", "u": "m/s",
         "v": "m/s", "r": "rad/s", "m11": "kg", "m22": "kg", "m33": "kg.m2", "du": "kg/s", "dv": "kg/s",
         "dr": "kg.m2/s", "x0": "m", "y0": "m", "psi0": "rad", "u0": "m/s", "v0": "m/s", "r0": "rad/s",
         "h_max": "s"}
#: The sea and the air (current over ground in NED, true wind), inputs after the table of Eq. 1's.
SEA_INPUTS = ("current_north", "current_east", "wind_speed", "wind_from")
#: The hull's wind load parameters and their defaults (fmu_build/usv3dof/README.md).
WIND = {"wind_area_front": 10.0, "wind_area_side": 30.0, "length_overall": 13.0, "wind_cx": 0.7, "wind_cy": 0.825,
        "wind_cn": 0.125, "air_density": 1.226}
SEA_UNITS = {"current_north": "m/s", "current_east": "m/s", "wind_speed": "m/s", "wind_from": "rad",
             "wind_area_front": "m2", "wind_area_side": "m2", "length_overall": "m", "wind_cx": "1", "wind_cy": "1",
             "wind_cn": "1", "air_density": "kg/m3"}
TAU_U_MAX, TAU_R_MAX = 1e6, 1e9  # the paper's saturation limits [N], [N.m]
HOLD = 0.1  # [s] inputs are held constant over each interval of this length
FMI2_CS_FUNCTIONS = (
    "fmi2GetTypesPlatform", "fmi2GetVersion", "fmi2SetDebugLogging", "fmi2Instantiate", "fmi2FreeInstance",
    "fmi2SetupExperiment", "fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2Terminate",
    "fmi2Reset", "fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString", "fmi2SetReal",
    "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString", "fmi2GetFMUstate", "fmi2SetFMUstate",
    "fmi2FreeFMUstate", "fmi2SerializedFMUstateSize", "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate",
    "fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives", "fmi2GetRealOutputDerivatives",
    "fmi2DoStep", "fmi2CancelStep", "fmi2GetStatus", "fmi2GetRealStatus", "fmi2GetIntegerStatus",
    "fmi2GetBooleanStatus", "fmi2GetStringStatus",
)


# ---------------------------------------------------------------- fixtures and helpers

@pytest.fixture(scope="session")
def fmu_path() -> Path:
    """The project's usv3dof FMU, built if missing or stale."""
    return ensure_fmu("usv3dof")


@pytest.fixture(scope="session")
def fmu_unzipdir(fmu_path, tmp_path_factory) -> Path:
    unzipdir = tmp_path_factory.mktemp("usv3dof")
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(unzipdir)
    return unzipdir


@pytest.fixture(scope="session")
def model_description(fmu_unzipdir):
    return read_model_description(fmu_unzipdir)


class Log:
    """Collects the FMU's log messages through the logger callback."""

    def __init__(self):
        self.records: list[tuple[int, str, str]] = []
        self._logger = fmi2CallbackLoggerTYPE(self._log)  # kept alive as long as the FMU
        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = self._logger
        self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)

    def _log(self, env, instance_name, status, category, message):
        self.records.append((status, category.decode(), message.decode()))

    def last(self, status: int) -> str:
        messages = [m for s, _, m in self.records if s == status]
        assert messages, f"no message with status {status} in {self.records}"
        return messages[-1]


def open_slave(unzipdir, model_description, name):
    """An instantiated FMU2Slave and the Log of its messages."""
    slave = FMU2Slave(guid=model_description.guid, unzipDirectory=str(unzipdir),
                      modelIdentifier=model_description.coSimulation.modelIdentifier, instanceName=name)
    log = Log()
    slave.instantiate(callbacks=log.callbacks)
    return slave, log


@pytest.fixture
def new_slave(fmu_unzipdir, model_description):
    """Factory of `open_slave`; every slave it made is freed at teardown."""
    made = []

    def make(name="hull"):
        made.append(open_slave(fmu_unzipdir, model_description, name))
        return made[-1]

    yield make
    for slave, _ in made:
        slave.freeInstance()


@pytest.fixture(scope="session")
def vr(model_description) -> dict[str, int]:
    return {v.name: v.valueReference for v in model_description.modelVariables}


def initialise(slave, vr, initial_state=(0.0,) * 6, start_time=0.0, **parameters):
    """Set the initial state and parameters, then run the FMI initialisation."""
    values = dict(zip(INITIAL, initial_state), **parameters)
    slave.setReal([vr[n] for n in values], list(values.values()))
    slave.setupExperiment(startTime=start_time)
    slave.enterInitializationMode()
    slave.exitInitializationMode()


def eq1(t, s, tau_u, tau_v, tau_r, p=HULL):
    """Eq. 1 in components (NOTES.md, "Frames and states"), with tau = (tau_u, tau_v, tau_r)."""
    x, y, psi, u, v, r = s
    return [u * math.cos(psi) - v * math.sin(psi),
            u * math.sin(psi) + v * math.cos(psi),
            r,
            (p["m22"] * v * r - p["du"] * u + tau_u) / p["m11"],
            (-p["m11"] * u * r - p["dv"] * v + tau_v) / p["m22"],
            ((p["m11"] - p["m22"]) * u * v - p["dr"] * r + tau_r) / p["m33"]]


def reference(initial_state, schedule) -> np.ndarray:
    """DOP853 solution at the end of every hold interval, integrated interval by
    interval so that no step straddles an input jump. Row 0 is the initial state."""
    out = [np.asarray(initial_state, float)]
    for k, tau in enumerate(schedule):
        sol = solve_ivp(eq1, (k * HOLD, (k + 1) * HOLD), out[-1], method="DOP853", rtol=1e-12, atol=1e-12,
                        args=tuple(tau))
        assert sol.success, sol.message
        out.append(sol.y[:, -1])
    return np.array(out)


def run_fmu(slave, vr, initial_state, schedule, step, start_time=0.0) -> np.ndarray:
    """Drive an instantiated slave with `schedule` (zero-order hold over HOLD), reading
    the state at the end of every hold interval. Time = start + step count x step."""
    initialise(slave, vr, initial_state, start_time)
    per_hold = round(HOLD / step)
    assert math.isclose(per_hold * step, HOLD)
    in_vr, out_vr = [vr[n] for n in INPUTS], [vr[n] for n in STATES]
    out = [slave.getReal(out_vr)]
    count = 0
    for tau in schedule:
        slave.setReal(in_vr, list(tau))
        for _ in range(per_hold):
            slave.doStep(currentCommunicationPoint=start_time + count * step, communicationStepSize=step)
            count += 1
        out.append(slave.getReal(out_vr))
    return np.array(out)


def relative_error(result: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per state: largest deviation over the run divided by the state's largest magnitude."""
    return np.abs(result - ref).max(axis=0) / np.abs(ref).max(axis=0)


def tau_schedule(duration=120.0) -> list[tuple[float, float, float]]:
    """(tau_u, tau_v, tau_r) per hold interval: steps, staircase ramps, sines, and the
    saturation limits +-1e6 N (held for seconds) and +-1e9 N.m (held for one interval
    each way: held longer, the hull would spin at tens of rad/s)."""
    schedule = []
    for k in range(round(duration / HOLD)):
        t = k * HOLD
        if t < 5:
            tau_u = 0.0
        elif t < 30:
            tau_u = 5e5
        elif t < 50:
            tau_u = 5e5 - 1e6 * (t - 30) / 20
        elif t < 52:
            tau_u = TAU_U_MAX
        elif t < 54:
            tau_u = -TAU_U_MAX
        elif t < 90:
            tau_u = 3e5 + 2e5 * math.sin(0.3 * t)
        else:
            tau_u = TAU_U_MAX
        if t < 10:
            tau_r = 0.0
        elif t < 40:
            tau_r = 2e6
        elif k in (400, 601):
            tau_r = TAU_R_MAX
        elif k in (401, 600):
            tau_r = -TAU_R_MAX
        elif t < 60:
            tau_r = -3e6 + 6e6 * (t - 40.2) / 19.8
        elif t < 90:
            tau_r = 1e6 * math.sin(0.5 * t)
        else:
            tau_r = -1.5e6
        tau_v = 1e5 if 20 <= t < 25 else -2e5 if 70 <= t < 72 else 0.0
        schedule.append((tau_u, tau_v, tau_r))
    return schedule


INITIAL_STATE = (10.0, -20.0, 0.3, 2.0, -0.5, 0.01)
STEPS = (0.001, 0.01, 0.05, 0.1)


@pytest.fixture(scope="module")
def tau_reference():
    return reference(INITIAL_STATE, tau_schedule())


@pytest.fixture(scope="module")
def tau_runs(fmu_unzipdir, model_description, vr):
    """The FMU's response to tau_schedule() for each communication step in STEPS."""
    runs = {}
    for step in STEPS:
        slave, _ = open_slave(fmu_unzipdir, model_description, f"hull_{step}")
        try:
            runs[step] = run_fmu(slave, vr, INITIAL_STATE, tau_schedule(), step)
        finally:
            slave.freeInstance()
    return runs


# ---------------------------------------------------------------- the FMU as a file

def test_validator_reports_no_problem(fmu_path):
    assert validate_fmu(str(fmu_path)) == []


def test_fmu_carries_its_sources_for_a_rebuild(fmu_unzipdir, model_description):
    listed = model_description.buildConfigurations[0].sourceFileSets[0].sourceFiles
    on_disk = sorted(p.name for p in (fmu_unzipdir / "sources").glob("*.c"))
    assert sorted(listed) == on_disk == ["fmi2_slave.c", "model.c"]
    for header in ("variables.h", "model.h", "fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"):
        assert (fmu_unzipdir / "sources" / header).is_file()
    assert (fmu_unzipdir / "binaries" / platform / f"usv3dof{sharedLibraryExtension}").is_file()


def test_binary_exports_the_fmi_functions_only(fmu_unzipdir):
    lib = ctypes.CDLL(str(fmu_unzipdir / "binaries" / platform / f"usv3dof{sharedLibraryExtension}"))
    missing = [f for f in FMI2_CS_FUNCTIONS if not hasattr(lib, f)]
    assert missing == []
    # -fvisibility=hidden keeps the model's and the boilerplate's own symbols private.
    assert not hasattr(lib, "model_derivatives")


def _header_tables(text: str):
    enum = {m[1]: int(m[2]) for m in re.finditer(r"^\s+VR_(\w+) = (\d+),$", text, re.M)}
    rows = {m[1]: (m[2].lower(), float(m[3]), bool(int(m[4])))
            for m in re.finditer(r"X\((\w+),\s+CAUSALITY_(\w+), ([^,]+), ([01])\)", text)}
    states = dict(re.findall(r"X\((\w+), (\w+)\)", text))
    return enum, rows, states


def test_header_and_model_description_agree(fmu_unzipdir):
    enum, rows, states = _header_tables((fmu_unzipdir / "sources" / "variables.h").read_text())
    root = ET.parse(fmu_unzipdir / "modelDescription.xml").getroot()
    scalars = root.findall("ModelVariables/ScalarVariable")
    xml_vr = {sv.get("name"): int(sv.get("valueReference")) for sv in scalars}
    assert enum == xml_vr
    assert list(rows) == list(enum)  # the X-macro rows are in value-reference order
    for sv in scalars:
        causality, start, _ = rows[sv.get("name")]
        assert causality == sv.get("causality")
        if causality != "output":
            assert start == float(sv.find("Real").get("start"))
    index = {sv.get("name"): i + 1 for i, sv in enumerate(scalars)}
    name_of = {i: n for n, i in index.items()}
    initial_unknowns = {name_of[int(u.get("index"))]: name_of[int(u.get("dependencies"))]
                        for u in root.findall("ModelStructure/InitialUnknowns/Unknown")}
    assert initial_unknowns == states
    guid = re.search(r'INSTANTIATION_TOKEN "(.*)"', (fmu_unzipdir / "sources" / "variables.h").read_text())[1]
    assert guid == root.get("guid")


def test_variables_are_the_specified_ones(model_description):
    variables = {v.name: v for v in model_description.modelVariables}
    assert list(variables) == [*INPUTS, *STATES, *HULL, *INITIAL, "h_max", *SEA_INPUTS, *WIND]
    assert {n: v.unit for n, v in variables.items()} == {**UNITS, **SEA_UNITS}
    assert all(variables[n].causality == "input" and float(variables[n].start) == 0.0 for n in INPUTS + SEA_INPUTS)
    assert all(variables[n].causality == "output" and variables[n].start is None for n in STATES)
    parameters = {n: float(v.start) for n, v in variables.items() if v.causality == "parameter"}
    assert parameters == {**HULL, **dict.fromkeys(INITIAL, 0.0), "h_max": 0.01, **WIND}
    assert all(variables[n].variability == "fixed" for n in parameters)


def test_log_categories_of_the_description_are_accepted(new_slave, model_description):
    slave, log = new_slave()
    names = [c.name for c in model_description.logCategories]
    slave.setDebugLogging(True, names)
    slave.setupExperiment()
    assert (0, "logCalls", "fmi2SetupExperiment") in log.records
    with pytest.raises(FMICallException) as e:
        slave.setDebugLogging(True, ["logEverything"])
    assert e.value.status == fmi2Error
    assert "unknown log category logEverything" in log.last(fmi2Error)


# ---------------------------------------------------------------- dynamics

@pytest.mark.parametrize("step", STEPS)
def test_matches_dop853_reference(tau_runs, tau_reference, step):
    """Over 120 s of steps, ramps, sines and saturation values of tau, every state
    matches DOP853 (rtol 1e-12) to 1e-6 relative, the deviation of each state being
    divided by that state's largest magnitude over the run."""
    assert np.all(relative_error(tau_runs[step], tau_reference) < 1e-6)
    # The run visits the whole flight envelope the test claims to cover.
    assert np.abs(tau_reference[:, 3]).max() > 30.0 and np.abs(tau_reference[:, 5]).max() > 1.5


def test_results_agree_across_communication_steps(tau_runs, tau_reference):
    scale = np.abs(tau_reference).max(axis=0)
    for step in STEPS[1:]:
        assert np.all(np.abs(tau_runs[step] - tau_runs[STEPS[0]]).max(axis=0) / scale < 1e-7)
    # 0.01, 0.05 and 0.1 s all take the same 0.01 s sub-steps (h_max = 0.01).
    for step in (0.05, 0.1):
        np.testing.assert_allclose(tau_runs[step], tau_runs[0.01], rtol=0, atol=1e-11 * scale.max())


def _rk4(s, tau, h, n):
    s = np.asarray(s, float)
    dt = h / n
    for _ in range(n):
        k1 = np.array(eq1(0, s, *tau))
        k2 = np.array(eq1(0, s + dt / 2 * k1, *tau))
        k3 = np.array(eq1(0, s + dt / 2 * k2, *tau))
        k4 = np.array(eq1(0, s + dt * k3, *tau))
        s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


@pytest.mark.parametrize("step, h_max, substeps", [
    (0.27, 0.03, 9),  # 0.27 / 0.03 = 9.000000000000002 in binary: still 9 sub-steps
    (0.07, 0.01, 7),  # 7.000000000000001
    (0.25, 0.1, 3),   # not a multiple: 3 sub-steps of 0.0833 s, none longer than h_max
    (0.05, 0.1, 1),
])
def test_substeps_are_ceil_of_step_over_h_max(new_slave, vr, step, h_max, substeps):
    slave, _ = new_slave()
    # Spinning at 5 rad/s makes the RK4 truncation error, hence the sub-step count, visible.
    state, tau = (0.0, 0.0, 0.0, 10.0, 2.0, 5.0), (TAU_U_MAX, 0.0, 5e7)
    slave.setReal([vr[n] for n in INPUTS], list(tau))
    initialise(slave, vr, state, h_max=h_max)
    slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=step)
    result = np.array(slave.getReal([vr[n] for n in STATES]))
    np.testing.assert_allclose(result, _rk4(state, tau, step, substeps), rtol=1e-13, atol=1e-15)
    # One sub-step more or less gives a clearly different result, so the count is pinned down.
    for other in (substeps - 1, substeps + 1):
        if other >= 1:
            assert np.abs(result - _rk4(state, tau, step, other)).max() > 1e-8


def test_two_instances_evolve_independently(new_slave, vr):
    schedule_a = tau_schedule(20.0)
    schedule_b = [(-0.5 * tu, 2e4, -2.0 * tr) for tu, _, tr in schedule_a]
    initial_a, initial_b = INITIAL_STATE, (-100.0, 50.0, -1.0, 0.0, 0.3, -0.02)
    (a, _), (b, _) = new_slave("a"), new_slave("b")
    initialise(a, vr, initial_a, start_time=5.0)
    initialise(b, vr, initial_b, start_time=5.0)
    in_vr, out_vr = [vr[n] for n in INPUTS], [vr[n] for n in STATES]
    runs = {"a": [a.getReal(out_vr)], "b": [b.getReal(out_vr)]}
    step, per_hold, count = 0.01, 10, 0
    for tau_a, tau_b in zip(schedule_a, schedule_b):
        a.setReal(in_vr, list(tau_a))
        b.setReal(in_vr, list(tau_b))
        for _ in range(per_hold):  # interleaved, as the plants package steps its hulls
            t = 5.0 + count * step
            a.doStep(currentCommunicationPoint=t, communicationStepSize=step)
            b.doStep(currentCommunicationPoint=t, communicationStepSize=step)
            count += 1
        runs["a"].append(a.getReal(out_vr))
        runs["b"].append(b.getReal(out_vr))
    ref_a, ref_b = reference(initial_a, schedule_a), reference(initial_b, schedule_b)
    assert np.all(relative_error(np.array(runs["a"]), ref_a) < 1e-6)
    assert np.all(relative_error(np.array(runs["b"]), ref_b) < 1e-6)
    assert np.abs(ref_a - ref_b).max(axis=0).min() > 0.1


def test_reset_restarts_deterministically(new_slave, vr):
    schedule = tau_schedule(5.0)
    slave, _ = new_slave()
    first = run_fmu(slave, vr, INITIAL_STATE, schedule, 0.01)
    slave.reset()
    second = run_fmu(slave, vr, INITIAL_STATE, schedule, 0.01)
    np.testing.assert_array_equal(first, second)


def test_outputs_start_from_initial_parameters_during_initialisation(new_slave, vr):
    slave, _ = new_slave()
    slave.setupExperiment()
    slave.enterInitializationMode()
    slave.setReal([vr[n] for n in INITIAL], list(INITIAL_STATE))
    assert slave.getReal([vr[n] for n in STATES]) == list(INITIAL_STATE)


# ---------------------------------------------------------------- refused use

def _refused(call, log, status=fmi2Error) -> str:
    with pytest.raises(FMICallException) as e:
        call()
    assert e.value.status == status
    return log.last(status)


@pytest.mark.parametrize("name, value, text", [
    ("tau_u", math.nan, "tau_u = nan"),
    ("tau_v", -math.inf, "tau_v = -inf"),
    ("tau_r", math.inf, "tau_r = inf"),
])
def test_non_finite_input_is_refused_when_set(new_slave, vr, name, value, text):
    slave, log = new_slave()
    initialise(slave, vr)
    assert text + " is not finite" in _refused(lambda: slave.setReal([vr[name]], [value]), log)


def test_non_finite_parameter_is_refused_when_set(new_slave, vr):
    slave, log = new_slave()
    assert "m33 = nan is not finite" in _refused(lambda: slave.setReal([vr["m33"]], [math.nan]), log)


@pytest.mark.parametrize("name, value", [
    ("m11", 0.0), ("m22", -1.0), ("m33", -636e5), ("du", 0.0), ("dv", -1e-3), ("dr", -802e4),
    ("h_max", 0.0), ("h_max", -0.01),
])
def test_non_positive_mass_damping_or_h_max_is_refused_at_initialisation(new_slave, vr, name, value):
    slave, log = new_slave()
    slave.setReal([vr[name]], [value])
    slave.setupExperiment()
    slave.enterInitializationMode()
    message = _refused(slave.exitInitializationMode, log)
    assert f"{name} = {value:.17g} must be > 0" in message


@pytest.mark.parametrize("step", [0.0, -0.01, math.inf, math.nan])
def test_bad_communication_step_is_refused(new_slave, vr, step):
    slave, log = new_slave()
    initialise(slave, vr)
    message = _refused(lambda: slave.doStep(0.0, step), log)
    assert f"communicationStepSize = {step:.17g} must be finite and > 0" in message


def test_step_from_a_wrong_communication_point_is_refused(new_slave, vr):
    slave, log = new_slave()
    initialise(slave, vr, start_time=2.0)
    slave.doStep(2.0, 0.5)
    message = _refused(lambda: slave.doStep(2.0, 0.5), log)
    assert "currentCommunicationPoint = 2, but the last step ended at 2.5" in message


def test_step_before_initialisation_is_refused(new_slave):
    slave, log = new_slave()
    message = _refused(lambda: slave.doStep(0.0, 0.01), log)
    assert "fmi2DoStep: not allowed in state instantiated" in message
    slave.reset()
    slave.setupExperiment()
    slave.enterInitializationMode()
    assert "fmi2DoStep: not allowed in state initializationMode" in _refused(lambda: slave.doStep(0.0, 0.01), log)


def test_fixed_parameter_after_initialisation_is_refused(new_slave, vr):
    slave, log = new_slave()
    initialise(slave, vr)
    message = _refused(lambda: slave.setReal([vr["m11"]], [1e5]), log)
    assert "m11 = 100000 refused: m11 is a fixed parameter and the state is stepComplete" in message


def test_setting_an_output_is_refused(new_slave, vr):
    slave, log = new_slave()
    assert "x = 1 refused: x is an output" in _refused(lambda: slave.setReal([vr["x"]], [1.0]), log)


def test_refused_set_changes_nothing(new_slave, vr):
    slave, log = new_slave()
    initialise(slave, vr)
    with pytest.raises(FMICallException):
        slave.setReal([vr["tau_u"], vr["tau_r"]], [5e5, math.nan])
    assert slave.getReal([vr["tau_u"]]) == [0.0]


def test_unknown_value_references_are_refused(new_slave, vr):
    slave, log = new_slave()
    initialise(slave, vr)
    assert "no Real variable has value reference 999" in _refused(lambda: slave.getReal([999]), log)
    for getter, kind in [("getInteger", "Integer"), ("getBoolean", "Boolean"), ("getString", "String")]:
        slave.reset()
        initialise(slave, vr)
        message = _refused(lambda: getattr(slave, getter)([0]), log)
        assert f"fmi2{getter[0].upper()}{getter[1:]}: no {kind} variable has value reference 0" in message


def test_after_an_error_only_reset_recovers(new_slave, vr):
    slave, log = new_slave()
    initialise(slave, vr)
    _refused(lambda: slave.setReal([vr["tau_u"]], [math.nan]), log)
    assert "fmi2DoStep: not allowed in state error" in _refused(lambda: slave.doStep(0.0, 0.01), log)
    slave.reset()
    initialise(slave, vr)
    slave.doStep(0.0, 0.01)


def test_wrong_guid_is_refused(fmu_unzipdir):
    log = Log()
    slave = FMU2Slave(guid="{00000000-0000-0000-0000-000000000000}", unzipDirectory=str(fmu_unzipdir),
                      modelIdentifier="usv3dof", instanceName="hull")
    try:
        with pytest.raises(Exception, match="Failed to instantiate"):
            slave.instantiate(callbacks=log.callbacks)
        assert "GUID {00000000-0000-0000-0000-000000000000} does not match" in log.last(fmi2Error)
    finally:
        slave.freeLibrary()


def test_overflowing_step_is_discarded_and_keeps_the_last_state(new_slave, vr):
    slave, log = new_slave()
    initialise(slave, vr)
    slave.setReal([vr["tau_u"], vr["tau_r"]], [TAU_U_MAX, TAU_R_MAX])
    slave.doStep(0.0, 0.01)
    before = slave.getReal([vr[n] for n in STATES])
    slave.setReal([vr["tau_u"], vr["tau_r"]], [1e300, 1e300])
    message = _refused(lambda: slave.doStep(0.01, 1.0), log, status=fmi2Discard)
    assert re.search(r"fmi2DoStep: (x|y|psi|u|v|r) = -?(inf|nan) at t = ", message)
    assert slave.getReal([vr[n] for n in STATES]) == before
    assert slave.getBooleanStatus(fmi2Terminated) is True
    assert slave.getRealStatus(fmi2LastSuccessfulTime) == 0.01
    assert "not allowed in state stepFailed" in _refused(lambda: slave.doStep(0.01, 0.01), log)


# ---------------------------------------------------------------- building

def _copy_sources(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    for folder in ("fmi2", "usv3dof"):
        shutil.copytree(SOURCE_ROOT / folder, src / folder)
    return src


def _guid_of(fmu: Path) -> str:
    with zipfile.ZipFile(fmu) as zf:
        return ET.fromstring(zf.read("modelDescription.xml")).get("guid")


def test_ensure_fmu_rebuilds_only_when_a_source_changes(tmp_path):
    src, out = _copy_sources(tmp_path), tmp_path / "out"
    first = ensure_fmu(out_dir=out, source_root=src)
    assert first == out / "usv3dof.fmu"
    stat, guid_first = first.stat(), _guid_of(first)
    assert ensure_fmu(out_dir=out, source_root=src).stat().st_ino == stat.st_ino
    assert first.stat().st_mtime_ns == stat.st_mtime_ns

    with open(src / "usv3dof" / "model.c", "a") as f:
        f.write("/* a changed source */\n")
    second = ensure_fmu(out_dir=out, source_root=src)
    assert second.stat().st_ino != stat.st_ino
    guid_after_source_change = _guid_of(second)
    assert guid_after_source_change != guid_first

    table = src / "usv3dof" / "variables.toml"
    table.write_text(table.read_text().replace("start = 0.01", "start = 0.005"))
    third = ensure_fmu(out_dir=out, source_root=src)
    assert _guid_of(third) != guid_after_source_change
    h_max = next(v for v in read_model_description(third).modelVariables if v.name == "h_max")
    assert float(h_max.start) == 0.005
    assert [p.name for p in out.iterdir()] == ["usv3dof.fmu"]  # no temporary build left behind


def test_guid_follows_the_sources(tmp_path):
    src = _copy_sources(tmp_path)
    first = _guid_of(build_fmu(out_dir=tmp_path / "a", source_root=src))
    assert _guid_of(build_fmu(out_dir=tmp_path / "b", source_root=src)) == first
    table = src / "usv3dof" / "variables.toml"
    table.write_text(table.read_text().replace('description = "Yaw moment"', 'description = "Yaw torque"'))
    assert _guid_of(build_fmu(out_dir=tmp_path / "c", source_root=src)) != first


def test_concurrent_ensure_fmu_calls_leave_one_valid_fmu(tmp_path):
    src, out = _copy_sources(tmp_path), tmp_path / "out"
    code = ("import sys; from pathlib import Path; from fmu_build import ensure_fmu; "
            "print(ensure_fmu(out_dir=Path(sys.argv[1]), source_root=Path(sys.argv[2])))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(PROJECT_ROOT), os.environ.get("PYTHONPATH", "")])}
    procs = [subprocess.Popen([sys.executable, "-c", code, str(out), str(src)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(3)]
    results = [p.communicate(timeout=60) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], results
    assert {stdout.strip() for stdout, _ in results} == {str(out / "usv3dof.fmu")}
    assert [p.name for p in out.iterdir()] == ["usv3dof.fmu"]
    assert validate_fmu(str(out / "usv3dof.fmu")) == []


def test_compiler_errors_raise_fmu_build_error_with_stderr(tmp_path):
    src = _copy_sources(tmp_path)
    model_c = src / "usv3dof" / "model.c"
    model_c.write_text(model_c.read_text().replace("der[VR_psi] = r;", "der[VR_psi] = r; int unused_here;"))
    with pytest.raises(FmuBuildError, match=r"unused variable .unused_here.") as e:
        build_fmu(out_dir=tmp_path / "out", source_root=src)
    assert isinstance(e.value, RuntimeError)
    assert not (tmp_path / "out" / "usv3dof.fmu").exists()


def test_bad_table_raises_fmu_build_error(tmp_path):
    src = _copy_sources(tmp_path)
    table = src / "usv3dof" / "variables.toml"
    table.write_text(table.read_text().replace('unit = "N.m"', 'unit = "N.m"\nunits = "typo"', 1))
    with pytest.raises(FmuBuildError, match=r"tau_r.*unknown keys \['units'\]"):
        build_fmu(out_dir=tmp_path / "out", source_root=src)
    with pytest.raises(FmuBuildError, match="no model 'nosuchhull'"):
        ensure_fmu("nosuchhull", out_dir=tmp_path / "out", source_root=src)


def test_default_out_dir_is_the_project_build_folder(fmu_path):
    assert fmu_path == PROJECT_ROOT / "build" / "fmu" / "usv3dof.fmu"


@pytest.mark.skipif(shutil.which("cmake") is None, reason="fmpy rebuilds FMUs with CMake, which is not installed")
def test_fmpy_rebuilds_the_binary_from_the_sources(fmu_path, tmp_path):
    from fmpy.build import build_platform_binary

    unzipdir = tmp_path / "rebuilt"
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(unzipdir)
    shutil.rmtree(unzipdir / "binaries")
    (tmp_path / "cmake").mkdir()
    build_platform_binary(unzipdir.resolve(), build_dir=tmp_path / "cmake", all_warnings=True)
    assert (unzipdir / "binaries" / platform / f"usv3dof{sharedLibraryExtension}").is_file()
    start = {"tau_u": 4e5, "tau_r": 3e6, "u0": 1.0}
    original = simulate_fmu(str(fmu_path), stop_time=10.0, output_interval=0.1, start_values=start)
    rebuilt = simulate_fmu(str(unzipdir), stop_time=10.0, output_interval=0.1, start_values=start)
    for name in STATES:
        np.testing.assert_allclose(rebuilt[name], original[name], rtol=1e-12, atol=1e-12)
    assert original["u"][-1] > 5.0
