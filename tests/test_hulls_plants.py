"""Plants on foreign hull FMUs: the variable map and the conversions, FMI 3.0, and mixed fleets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_build import ensure_fmu
from plants import (CompositePlant, FmuPlant, HullInterface, PlantError, USV3DOF_INTERFACE,
                    check_plant_conformance)
from plants.numpy_hull import NumpyHullPlant

PAPER_HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
INITIAL = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                    [50.0, -20.0, 1.0, 2.0, 0.1, 0.01],
                    [-30.0, 40.0, -2.5, 0.0, 0.0, 0.0]])

RENAMED = HullInterface(
    tau_u="Fx_body", tau_r="Mz_body", tau_v="Fy_body",
    state=("pos_north", "pos_east", "yaw", "vel_surge", "vel_sway", "rate_yaw"),
    initial_state=("pos_north_start", "pos_east_start", "yaw_start", "vel_surge_start", "vel_sway_start",
                   "rate_yaw_start"),
    parameters=dict(m11="M_11", m22="M_22", m33="M_33", du="D_11", dv="D_22", dr="D_33"))
ENU_DEG = HullInterface(
    tau_u="force_surge", tau_r="moment_yaw_ccw", tau_v="force_sway_port",
    state=("east", "north", "heading_deg", "speed_surge", "speed_sway_port", "yaw_rate_dps"),
    initial_state=("east_start", "north_start", "heading_deg_start", "speed_surge_start",
                   "speed_sway_port_start", "yaw_rate_dps_start"),
    parameters=dict(m11="mass_surge", m22="mass_sway", m33="inertia_yaw", du="damping_surge",
                    dv="damping_sway", dr="damping_yaw"),
    frame="ENU", angle_unit="deg")
OTTER = HullInterface(
    tau_u="thrust_surge_N", tau_r="moment_yaw_Nm", tau_v=None,
    state=("north_m", "east_m", "heading_rad", "surge_mps", "sway_mps", "yaw_rate_radps"),
    initial_state=("north0_m", "east0_m", "heading0_rad", "surge0_mps", "sway0_mps", "yaw_rate0_radps"),
    parameters=dict(m11="mass_surge_kg", m22="mass_sway_kg", m33="inertia_yaw_kgm2"))
OTTER_MODEL = dict(du=77.55, dv=30.6, dr=130.4)


def _run(plant, taus, dt=0.05):
    plant.setup(INITIAL)
    out = [plant.state()]
    for tau in taus:
        plant.step(tau, dt)
        out.append(plant.state())
    return np.array(out)


@pytest.fixture(scope="module")
def taus():
    """Forces the paper's hull turns and drifts under, so every state and sign matters."""
    rng = np.random.default_rng(7)
    return [np.column_stack([rng.uniform(-2e5, 1e6, 3), rng.uniform(-1e8, 1e8, 3)]) for _ in range(300)]


@pytest.fixture(scope="module")
def usv3dof_run(taus):
    with FmuPlant(ensure_fmu("usv3dof"), (1, 2, 3)) as plant:
        return _run(plant, taus), plant.hull_parameters()


def test_renamed_hull_with_its_map_is_bitwise_usv3dof(usv3dof_run, taus):
    with FmuPlant(ensure_fmu("usv3dof_renamed"), (1, 2, 3), interface=RENAMED) as plant:
        states, params = _run(plant, taus), plant.hull_parameters()
    assert np.array_equal(states, usv3dof_run[0])
    assert {k: v.tolist() for k, v in params.items()} == {k: v.tolist() for k, v in usv3dof_run[1].items()}


def test_enu_degree_hull_with_conversions_gives_usv3dof_to_round_off(usv3dof_run, taus):
    """The conversions are exact up to rad <-> deg and pi/2 - psi rounding; over 300
    steps that stays below 1e-12 of each state's magnitude (measured 5e-14)."""
    with FmuPlant(ensure_fmu("usv3dof_enu_deg"), (1, 2, 3), interface=ENU_DEG) as plant:
        states = _run(plant, taus)
    ref = usv3dof_run[0]
    assert np.abs(ref[-1, :, 5]).max() > 0.1 and np.abs(ref[-1, :, 4]).max() > 0.1  # it turns and drifts
    scale = np.maximum(np.abs(ref).max(axis=0), 1.0)
    np.testing.assert_allclose(states / scale, ref / scale, rtol=0, atol=1e-12)


def test_enu_degree_hull_without_conversions_is_far_off(usv3dof_run, taus):
    """The converse: mapping the names alone, the conventions' differences show."""
    import dataclasses

    names_only = dataclasses.replace(ENU_DEG, frame="NED", angle_unit="rad")
    with FmuPlant(ensure_fmu("usv3dof_enu_deg"), (1, 2, 3), interface=names_only) as plant:
        states = _run(plant, taus)
    assert np.abs(states[-1] - usv3dof_run[0][-1]).max() > 10.0


def test_conversions_follow_the_documented_formulas():
    state = np.array([[100.0, -40.0, 0.3, 2.0, 0.5, -0.02]])
    fmu = ENU_DEG.state_to_fmu(state)[0]
    np.testing.assert_allclose(fmu, [-40.0, 100.0, math.degrees(math.pi / 2 - 0.3), 2.0, -0.5, math.degrees(0.02)],
                               rtol=1e-15)
    np.testing.assert_allclose(ENU_DEG.state_from_fmu(fmu[None]), state, rtol=1e-15)
    np.testing.assert_array_equal(ENU_DEG.tau_to_fmu(np.array([[5.0, 7.0]])), [[5.0, -7.0]])
    scaled = HullInterface(**{**USV3DOF_INTERFACE.__dict__, "scale": {"tau_u": 1e-3, "x": 1e-3, "m11": 1e-3}})
    np.testing.assert_array_equal(scaled.tau_to_fmu(np.array([[5000.0, 7.0]])), [[5.0, 7.0]])
    assert scaled.state_to_fmu(state)[0, 0] == pytest.approx(0.1)
    assert scaled.parameter_from_fmu("m11", 120.0) == pytest.approx(120e3)
    state_out = USV3DOF_INTERFACE.state_from_fmu(state)
    state_out[:] = 0.0
    assert state[0, 0] == 100.0  # a new array, never a view


@pytest.mark.parametrize("changes, message", [
    ({"frame": "NWU"}, "frame must be one of"),
    ({"angle_unit": "grad"}, "angle_unit must be one of"),
    ({"scale": {"psi0": 2.0}}, "unknown scale roles"),
    ({"scale": {"x": 0.0}}, "finite non-zero"),
])
def test_bad_interfaces_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        HullInterface(**{**USV3DOF_INTERFACE.__dict__, **changes})


def test_fmi3_plant_conforms_and_equals_fmi2(usv3dof_run, taus):
    path = ensure_fmu("usv3dof_fmi3")
    check_plant_conformance(lambda: FmuPlant(path, (1, 2, 3)), INITIAL)
    with FmuPlant(path, (1, 2, 3)) as plant:
        assert plant.fmi_version == "3.0"
        assert np.array_equal(_run(plant, taus), usv3dof_run[0])


def test_fmi3_plant_reports_a_discarded_step_with_the_fmu_log():
    with FmuPlant(ensure_fmu("usv3dof_fmi3"), (4,), parameter_values={"m33": 1e-300}) as plant:
        plant.setup(np.zeros((1, 6)))
        with pytest.raises(PlantError, match=r"USV 4.*fmi3DoStep returned fmi3Discard") as info:
            plant.step(np.array([[0.0, 1e300]]), 1.0)
    assert "state kept" in info.value.log


def test_otter_plant_conforms_with_its_controller_model():
    def make():
        return FmuPlant(ensure_fmu("otter"), (1, 2, 3), interface=OTTER, controller_model=OTTER_MODEL)

    check_plant_conformance(make, INITIAL)
    with make() as plant:
        plant.setup(INITIAL)
        params = plant.hull_parameters()
    assert params["m11"].tolist() == [60.5] * 3 and params["dv"].tolist() == [30.6] * 3


def test_a_plant_without_a_complete_controller_model_says_which_roles_are_missing():
    with FmuPlant(ensure_fmu("otter"), (1,), interface=OTTER, controller_model={"du": 77.55}) as plant:
        plant.setup(np.zeros((1, 6)))
        with pytest.raises(PlantError, match=r"no hull parameters for \['dv', 'dr'\]"):
            plant.hull_parameters()
    with pytest.raises(ValueError, match=r"\['m11'\] are mapped"):
        FmuPlant(ensure_fmu("otter"), (1,), interface=OTTER, controller_model={"m11": 60.0})


def _mixed(ids=(5, 1, 9, 2)):
    big = FmuPlant(ensure_fmu("usv3dof"), (1, 9))
    small = FmuPlant(ensure_fmu("otter"), (5, 2), interface=OTTER, controller_model=OTTER_MODEL)
    return CompositePlant([big, small], ids)


def test_composite_of_two_hull_models_conforms():
    check_plant_conformance(_mixed, np.vstack([INITIAL, [[10.0, 10.0, 0.5, 1.0, 0.0, 0.0]]]))


def test_composite_rows_follow_its_vehicle_order():
    taus = [np.array([[100.0, 5.0], [2e5, 1e6], [3e5, -1e6], [-50.0, -5.0]])] * 20
    with _mixed() as mixed, FmuPlant(ensure_fmu("usv3dof"), (1, 9)) as big, \
            FmuPlant(ensure_fmu("otter"), (5, 2), interface=OTTER, controller_model=OTTER_MODEL) as small:
        init = np.vstack([INITIAL, [[10.0, 10.0, 0.5, 1.0, 0.0, 0.0]]])
        mixed.setup(init)
        big.setup(init[[1, 2]])
        small.setup(init[[0, 3]])
        for tau in taus:
            mixed.step(tau, 0.1)
            big.step(tau[[1, 2]], 0.1)
            small.step(tau[[0, 3]], 0.1)
        assert np.array_equal(mixed.state()[[1, 2]], big.state())
        assert np.array_equal(mixed.state()[[0, 3]], small.state())
        assert mixed.hull_parameters()["m11"].tolist() == [60.5, 120e3, 120e3, 60.5]
        assert mixed.time_s == pytest.approx(2.0)


def test_composite_raises_the_errors_of_all_failing_parts_at_once():
    with _mixed() as mixed:
        mixed.setup(np.zeros((4, 6)))
        with pytest.raises(PlantError, match=r"2 plants failed:\n- USV 1.*\n(.*\n)*- USV 5"):
            mixed.step(np.full((4, 2), np.nan), 0.1)


def test_composite_refuses_ids_that_are_not_its_parts():
    with pytest.raises(ValueError, match="not the parts' vehicles"):
        CompositePlant([NumpyHullPlant((1, 2), PAPER_HULL)], (1, 3))
    with pytest.raises(ValueError, match="in two parts"):
        CompositePlant([NumpyHullPlant((1, 2), PAPER_HULL), NumpyHullPlant((2,), PAPER_HULL)])


def test_each_instance_logs_into_its_own_vehicle_even_with_several_plants_alive():
    """fmpy's logger proxy keeps one Python logger in a C static; the plants must not
    hand a message to the last plant created, nor crash when that one is closed."""
    first = FmuPlant(ensure_fmu("usv3dof"), (1, 2))
    second = FmuPlant(ensure_fmu("usv3dof"), (3,))
    second.close()
    try:
        first.setup(np.zeros((2, 6)))
        with pytest.raises(PlantError) as info:
            first.step(np.array([[np.nan, 0.0], [0.0, 0.0]]), 0.1)
        assert info.value.vehicle_id == 1 and "tau_u" in info.value.log
        assert "[Error]" not in first._logs[1].text() and "[Error]" in first._logs[0].text()
    finally:
        first.close()
