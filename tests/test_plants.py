"""The plant interface: conformance of every implementation, the FMU plant's errors and batching."""

import numpy as np
import pytest

from plants import FmuPlant, PlantError, check_plant_conformance
from plants.conformance import ConformanceError
from plants.numpy_hull import NumpyHullPlant

PAPER_HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
INITIAL = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                    [50.0, -20.0, 1.0, 2.0, 0.1, 0.01],
                    [-30.0, 40.0, -2.5, 0.0, 0.0, 0.0]])


def test_numpy_plant_conforms():
    check_plant_conformance(lambda: NumpyHullPlant((1, 2, 3), PAPER_HULL), INITIAL)


def test_fmu_plant_conforms(usv3dof_fmu):
    check_plant_conformance(lambda: FmuPlant(usv3dof_fmu, (1, 2, 3)), INITIAL)


def test_conformance_check_catches_a_nondeterministic_plant():
    class Drifting(NumpyHullPlant):
        calls = 0

        def setup(self, initial_state, start_time_s=0.0):
            Drifting.calls += 1
            super().setup(np.asarray(initial_state) + 1e-9 * Drifting.calls, start_time_s)

    with pytest.raises(ConformanceError, match="not deterministic"):
        check_plant_conformance(lambda: Drifting((1, 2, 3), PAPER_HULL), INITIAL)


def test_fmu_plant_matches_numpy_reference_in_a_batch(usv3dof_fmu):
    """Both integrate Eq. 1 with the same RK4 scheme and sub-steps: they agree to round-off."""
    rng = np.random.default_rng(3)
    ids = tuple(range(1, 7))
    init = np.column_stack([rng.uniform(-100, 100, (6, 2)), rng.uniform(-3, 3, 6), rng.uniform(0, 5, 6),
                            np.zeros(6), np.zeros(6)])
    with FmuPlant(usv3dof_fmu, ids) as fmu, NumpyHullPlant(ids, PAPER_HULL) as ref:
        fmu.setup(init)
        ref.setup(init)
        for k in range(300):
            tau = np.column_stack([rng.uniform(-1e6, 1e6, 6), rng.uniform(-1e9, 1e9, 6)])
            fmu.step(tau, 0.05)
            ref.step(tau, 0.05)
        scale = np.maximum(np.abs(ref.state()), 1.0)
        np.testing.assert_allclose(fmu.state() / scale, ref.state() / scale, rtol=0, atol=1e-9)
        assert fmu.time_s == pytest.approx(15.0, abs=1e-12)


def test_fmu_plant_reports_hull_parameters_and_sets_them(usv3dof_fmu):
    with FmuPlant(usv3dof_fmu, (4, 5), parameter_values=[{}, {"m11": 2.0e5}]) as plant:
        plant.setup(np.zeros((2, 6)))
        params = plant.hull_parameters()
        np.testing.assert_array_equal(params["m11"], [120e3, 2.0e5])
        np.testing.assert_array_equal(params["dr"], [802e4, 802e4])
        plant.step(np.array([[1e5, 0.0], [1e5, 0.0]]), 1.0)
        u = plant.state()[:, 3]
        assert u[0] > u[1] > 0  # the heavier hull accelerates less


def test_nan_tau_raises_plant_error_naming_vehicle_time_and_log(usv3dof_fmu):
    with FmuPlant(usv3dof_fmu, (7, 8)) as plant:
        plant.setup(np.zeros((2, 6)))
        plant.step(np.zeros((2, 2)), 0.1)
        with pytest.raises(PlantError) as info:
            plant.step(np.array([[0.0, 0.0], [np.nan, 0.0]]), 0.1)
    text = str(info.value)
    assert info.value.vehicle_id == 8
    assert "USV 8" in text and "t = 0.1 s" in text
    assert "tau_u" in info.value.log


def test_bad_parameter_is_refused_at_setup(usv3dof_fmu):
    with FmuPlant(usv3dof_fmu, (1,), parameter_values={"m33": -1.0}) as plant:
        with pytest.raises(PlantError, match="USV 1") as info:
            plant.setup(np.zeros((1, 6)))
    assert "m33" in info.value.log


def test_fmu_plant_refuses_a_hull_interface_that_does_not_match(usv3dof_fmu):
    from dataclasses import replace

    from plants import USV3DOF_INTERFACE

    bad = replace(USV3DOF_INTERFACE, tau_u="thrust", state=("x", "y", "psi", "u", "v", "m11"))
    with pytest.raises(PlantError, match=r"'thrust' is missing.*'m11' has causality 'parameter'"):
        FmuPlant(usv3dof_fmu, (1,), interface=bad)


def test_unknown_parameter_name_is_refused(usv3dof_fmu):
    with pytest.raises(PlantError, match="'mass' is not a variable"):
        FmuPlant(usv3dof_fmu, (1,), parameter_values={"mass": 1.0})
