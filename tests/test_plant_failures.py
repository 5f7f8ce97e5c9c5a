"""An FMU that fails: a non-finite state reported as OK, fmi2Error, fmi2Fatal.

Through the real test FMU of tests/faulty_fmu (the shared boilerplate with fault
injection), in process and as `usv-swarm run` subprocesses (in process and over
Zenoh lockstep): one clear message naming the USV and the time, exit code 3, no
traceback, no crash, and a results folder marked incomplete with the reason.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import PROJECT_ROOT
from faulty_fmu.build import FAULT_KINDS
from plants import FmuPlant, PlantError
from test_distributed_lockstep import write_scenario

pytestmark = pytest.mark.timeout(180)
DT = 0.01


def faulty_plant(fmu, kind: str, fault_time_s: float, ids=(1, 2)) -> FmuPlant:
    plant = FmuPlant(fmu, ids, parameter_values=[{"fault_kind": 0.0, "fault_time": 1e300}]
                     + [{"fault_kind": float(FAULT_KINDS[kind]), "fault_time": fault_time_s}] * (len(ids) - 1))
    plant.setup(np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]] * len(ids)))
    return plant


def step_until_failure(plant: FmuPlant, max_steps: int = 1000) -> PlantError:
    for _ in range(max_steps):
        try:
            plant.step(np.zeros((len(plant.vehicle_ids), 2)), DT)
        except PlantError as exc:
            return exc
    raise AssertionError("the plant never failed")


def test_a_nan_state_reported_as_ok_is_caught_at_the_plant_naming_usv_and_time(faulty_fmu):
    with faulty_plant(faulty_fmu, "nan_ok", 0.5) as plant:
        exc = step_until_failure(plant)
        assert str(exc).startswith("USV 2, t = 0.51 s: non-finite state from the FMU after the step from "
                                   "t = 0.5 s: x = nan")
        assert exc.vehicle_id == 2 and exc.time_s == pytest.approx(0.51)
        # The plant stays at its last finite state and refuses to go on.
        assert np.all(np.isfinite(plant.state())) and plant.time_s == pytest.approx(0.5)
        with pytest.raises(PlantError, match=r"step\(\) refused: the plant failed earlier \(USV 2, t = 0.51 s"):
            plant.step(np.zeros((2, 2)), DT)


def run_cli(*args, timeout=150):
    return subprocess.run([sys.executable, "-m", "usv_swarm", *args], capture_output=True, text=True,
                          cwd=PROJECT_ROOT, timeout=timeout)


def faulty_scenario(tmp_path, fmu, kind: str, fault_time_s: float = 0.5):
    path = write_scenario(tmp_path, 2.0, n_usv=3, obstacles=False)
    text = path.read_text(encoding="utf-8")
    text += (f'\n[hull]\nfmu = "{fmu}"\n'
             f"parameters = {{ fault_kind = {FAULT_KINDS[kind]}.0, fault_time = {fault_time_s} }}\n")
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["inprocess", "lockstep"])
@pytest.mark.parametrize("kind, says", [
    # The state at t = 0.51 s is non-finite; the step from t = 0.5 s fails.
    ("nan_ok", "t = 0.51 s: non-finite state from the FMU after the step from t = 0.5 s: x = nan"),
    ("error", "t = 0.5 s: fmi2DoStep returned fmi2Error"),
    ("fatal", "t = 0.5 s: fmi2DoStep returned fmi2Fatal (FMI: the FMU is corrupt; none of its instances is "
              "called again"),
])
def test_a_failing_fmu_ends_the_run_with_exit_3_one_message_and_an_incomplete_result(
        tmp_path, faulty_fmu, mode, kind, says):
    out = tmp_path / "out"
    proc = run_cli("run", str(faulty_scenario(tmp_path, faulty_fmu, kind)), "--mode", mode, "--out", str(out),
                   "--quiet", "--no-plots")
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr and "aborting, as a corrupt FMU would crash" not in proc.stderr
    assert f"USV 1, {says}" in proc.stderr
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["complete"] is False
    assert f"USV 1, {says}" in metrics["incomplete_reason"]
    # Lockstep: the plant node aborts the run at once, not after a silence of --input-timeout.
    assert "nothing received" not in metrics["incomplete_reason"]
    # Steps 0 .. 50 (t = 0.5 s) were recorded, for every USV.
    assert metrics["steps"] == 51
    rows = (out / "trajectory.csv").read_text(encoding="utf-8").splitlines()
    assert len(rows) == 1 + 51 * 3


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["inprocess", "lockstep"])
def test_the_error_of_a_run_with_a_progress_bar_is_a_line_of_its_own(tmp_path, faulty_fmu, mode):
    """The bar is closed before the error is printed: "...262.06step/s]usv-swarm: plant failed" was one line."""
    proc = run_cli("run", str(faulty_scenario(tmp_path, faulty_fmu, "nan_ok")), "--mode", mode,
                   "--out", str(tmp_path / "out"), "--no-plots")
    assert proc.returncode == 3, proc.stderr
    line = next(ln for ln in proc.stderr.split("\n") if "USV 1, t = 0.51 s" in ln)
    assert line.startswith("usv-swarm: "), repr(line)


def test_a_plant_that_lets_a_non_finite_state_through_ends_the_in_process_run_naming_the_usv(tmp_path):
    """FmuPlant refuses a non-finite state itself; a plant of the user's may not: the controller refuses
    it (`controller.NonFiniteState`) and the run ends naming the USV and the time, without a NaN tau."""
    from plants.numpy_hull import NumpyHullPlant
    from usv_swarm.inprocess import run_inprocess
    from usv_swarm.scenario import load_scenario

    class Leaky(NumpyHullPlant):
        def state(self):
            states = super().state()
            if self.time_s >= 0.5:
                states[2, 0] = np.nan
            return states

    scenario = load_scenario(write_scenario(tmp_path, 2.0, n_usv=3, obstacles=False))
    plant = Leaky(scenario.usv_ids, {"m11": 120e3, "m22": 177.9e3, "m33": 636e5, "du": 215e2, "dv": 147e3,
                                     "dr": 802e4})
    with pytest.raises(PlantError, match=r"^USV 3, t = 0.5 s: the state of the USVs in rows \[2\] is not finite"):
        run_inprocess(scenario, tmp_path / "out", progress=False, plant=plant)
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["complete"] is False and metrics["steps"] == 50
