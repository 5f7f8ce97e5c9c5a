"""Per-hull actuator limits (controller, safety layer, plant) and the yaw-law gains derived from a hull."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import SCENARIOS
from controller import (ControllerParams, ControllerParamsError, GainRule, HullModel, allocated_body_force,
                        hull_time_ratios, safety_filter, yaw_gains)
from controller.gains import RHO_DT_MAX, fastest_rate, step_floor
from controller.safety import braking_distance, safety_constraints
from fmu_build import ensure_fmu
from plants import FmuPlant
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import ScenarioError, load_scenario, scenario_to_dict

PAPER = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
L4 = 4.0 / 13.0
#: The paper's hull at 4 m by Froude similarity (the [hull.parameters] of scenarios/hull4m_sim1_*.toml).
HULL4M = dict(m11=PAPER["m11"] * L4 ** 3, m22=PAPER["m22"] * L4 ** 3, m33=PAPER["m33"] * L4 ** 5,
              du=PAPER["du"] * L4 ** 2.5, dv=PAPER["dv"] * L4 ** 2.5, dr=PAPER["dr"] * L4 ** 4.5)
OTTER = dict(m11=60.5, m22=137.5, m33=45.265, du=77.55443234836703, dv=30.602324560217358, dr=130.42232573467626)


def fleet(*hulls: dict, **limits) -> HullModel:
    return HullModel(**{k: np.array([h[k] for h in hulls]) for k in PAPER}, **limits)


# ---------------------------------------------------------------- limits in the controller

def test_a_hull_without_limits_takes_the_fleets():
    params = ControllerParams(tau_u_max_n=500.0, tau_r_max_nm=70.0)
    hull = fleet(PAPER, OTTER)
    assert hull.surge_limit(params).tolist() == [500.0, 500.0] and hull.yaw_limit(params).tolist() == [70.0, 70.0]
    own = fleet(PAPER, OTTER, tau_u_max_n=[1e6, 239.364], tau_r_max_nm=[1e9, 52.699])
    assert own.surge_limit(params).tolist() == [1e6, 239.364] and own.yaw_limit(params).tolist() == [1e9, 52.699]


def test_limits_must_be_positive_and_one_per_usv():
    with pytest.raises(ValueError, match="tau_u_max_n must be positive"):
        fleet(PAPER, OTTER, tau_u_max_n=[1e6, -1.0])
    with pytest.raises(ValueError, match="tau_r_max_nm has shape"):
        fleet(PAPER, OTTER, tau_r_max_nm=[1e9])


def test_the_allocation_saturates_each_usv_at_its_own_limits():
    tau, sat_u, sat_r = allocated_body_force(np.array([[2e6, 0.0], [300.0, 5.0]]), np.array([-2e9, 60.0]),
                                             np.array([1e6, 239.364]), np.array([1e9, 52.699]))
    assert tau[:, 0].tolist() == [1e6, 239.364] and tau[:, 2].tolist() == [-1e9, 52.699]
    assert sat_u.tolist() == [True, True] and sat_r.tolist() == [True, True]


def _closing_pair():
    """Two Otters 7 m apart driving at each other at 6 m/s: too close for anything but full braking."""
    eta = np.array([[0.0, 0.0, 0.0], [7.0, 0.0, math.pi]])
    nu = np.array([[6.0, 0.0, 0.0], [6.0, 0.0, 0.0]])
    return eta, nu, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)


def test_the_safety_layer_brakes_each_usv_with_its_own_force():
    eta, nu, obstacles, obs_vel, r_o = _closing_pair()
    params = ControllerParams(usv_safe_radius_m=2.0, usv_avoid_radius_m=4.0, clamp_margin_m=0.1)
    T = np.array([300.0, 150.0])
    hull = fleet(OTTER, OTTER, tau_u_max_n=T)
    c = safety_constraints(eta, nu, obstacles, obs_vel, r_o, hull, params)
    # (S4) with each USV's own T in its braking distance (S1): head-on, so b = D.
    D = braking_distance(nu[:, 0], hull.m11, hull.du, T)
    assert c.h[0] == pytest.approx(7.0 - 2.0 - params.safety_margin_m - D[0] - D[1], rel=1e-12)
    out = safety_filter(eta, nu, np.array([300.0, 150.0]), obstacles, obs_vel, r_o, hull, params)
    assert out.braking.all() and out.tau_u.tolist() == [-300.0, -150.0]


def test_per_usv_limits_equal_to_the_fleets_change_nothing():
    eta, nu, obstacles, obs_vel, r_o = _closing_pair()
    params = ControllerParams(tau_u_max_n=200.0, usv_safe_radius_m=2.0, usv_avoid_radius_m=4.0, clamp_margin_m=0.1)
    same = fleet(OTTER, OTTER, tau_u_max_n=[200.0, 200.0])
    a = safety_filter(eta, nu, np.array([50.0, 80.0]), obstacles, obs_vel, r_o, fleet(OTTER, OTTER), params)
    b = safety_filter(eta, nu, np.array([50.0, 80.0]), obstacles, obs_vel, r_o, same, params)
    assert a.tau_u.tobytes() == b.tau_u.tobytes() and a.min_barrier_m == b.min_barrier_m


# ---------------------------------------------------------------- derived gains

def test_the_paper_hull_gets_the_given_gains_exactly():
    params = ControllerParams(gains="from_hull")
    g = yaw_gains(fleet(PAPER, PAPER), params, 0.01)
    for name in ("lam", "k6", "boundary_layer_width", "zeta", "omega"):
        assert np.asarray(getattr(g, name)).tolist() == [getattr(params, name)] * 2


def test_given_gains_are_the_fields_for_every_hull():
    g = yaw_gains(fleet(OTTER, HULL4M), ControllerParams(), 0.01)
    assert (g.lam, g.k6, g.boundary_layer_width, g.zeta, g.omega) == (0.2, 2.0, 0.1, 10.0, 20.0)


def test_a_froude_scaled_hull_gets_the_gains_time_scaled():
    s = math.sqrt(L4)
    yaw, surge = hull_time_ratios(fleet(HULL4M))
    assert yaw[0] == pytest.approx(s, rel=1e-12) and surge[0] == pytest.approx(s, rel=1e-12)
    g = yaw_gains(fleet(HULL4M), ControllerParams(gains="from_hull"), 0.01)
    assert g.lam[0] == pytest.approx(0.2 / s) and g.k6[0] == pytest.approx(2.0 / s ** 2)
    assert g.boundary_layer_width[0] == pytest.approx(0.1 / s)
    assert g.zeta[0] == pytest.approx(10.0 / s) and g.omega[0] == pytest.approx(20.0 / s ** 2)


def test_the_otter_is_held_at_the_step_floor():
    params = ControllerParams(gains="from_hull")
    yaw, surge = hull_time_ratios(fleet(OTTER))
    assert yaw[0] == pytest.approx(0.04377, rel=1e-3) and surge[0] == pytest.approx(0.13977, rel=1e-3)
    # The paper's fastest rate is k6 / boundary layer = 20 1/s: at dt = 0.01 s no ratio below 0.4.
    assert fastest_rate(params) == 20.0 and step_floor(params, 0.01) == pytest.approx(0.4)
    g = yaw_gains(fleet(OTTER), params, 0.01)
    assert g.k6[0] / g.boundary_layer_width[0] * 0.01 == pytest.approx(RHO_DT_MAX)
    assert g.zeta[0] == pytest.approx(25.0) and g.omega[0] == pytest.approx(125.0)
    # A finer step lets the yaw ratio through, and the filter follows the slower surge.
    fine = yaw_gains(fleet(OTTER), params, 0.001)
    assert fine.lam[0] == pytest.approx(0.2 / yaw[0]) and fine.zeta[0] == pytest.approx(10.0 / surge[0])


def test_an_unknown_gain_rule_is_refused_by_name():
    with pytest.raises(ControllerParamsError, match="gains must be one of 'given', 'from_hull', got 'hull'"):
        ControllerParams(gains="hull")
    assert ControllerParams(gains="from_hull").gains is GainRule.FROM_HULL


# ---------------------------------------------------------------- scenario files and the plant

def test_hull_limits_load_round_trip_and_are_absent_when_not_given(tmp_path):
    s = load_scenario(SCENARIOS / "mixed_fleet_hull_limits.toml")
    u_max, r_max = s.actuator_limits()
    otter = [u.hull == "otter" for u in s.usvs]
    assert u_max.tolist() == [239.364 if o else 1e6 for o in otter]
    assert r_max.tolist() == [52.699 if o else 1e9 for o in otter]
    doc = scenario_to_dict(s)
    assert doc["hulls"]["otter"]["tau_u_max_n"] == 239.364 and "tau_u_max_n" not in doc["hull"]
    assert load_scenario(SCENARIOS / "mixed_fleet.toml").actuator_limits() is None


@pytest.mark.parametrize("line, fragment", [
    ("tau_u_max_n = -5.0", "hull.tau_u_max_n = -5.0: must be > 0"),
    ("tau_r_max_nm = \"lots\"", "hull.tau_r_max_nm = 'lots': expected a number"),
])
def test_bad_hull_limits_name_the_field_the_file_and_the_value(tmp_path, line, fragment):
    text = (SCENARIOS / "hull4m_sim1_limits.toml").read_text()
    text = text.replace("tau_u_max_n = 9000.0\ntau_r_max_nm = 1.2e6\n", line + "\n")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(str(path)) and fragment in str(info.value)


def test_the_plant_clips_tau_to_its_hulls_limits():
    path = ensure_fmu("usv3dof")
    start = np.zeros((1, 6))
    with FmuPlant(path, [1], tau_limits=(1000.0, 2000.0)) as clipped, FmuPlant(path, [1]) as free:
        clipped.setup(start)
        free.setup(start)
        clipped.step(np.array([[5e5, -9e6]]), 1.0)
        free.step(np.array([[1000.0, -2000.0]]), 1.0)
        assert clipped.state().tobytes() == free.state().tobytes()
    with pytest.raises(ValueError, match="tau_r limit must be positive"):
        FmuPlant(path, [1], tau_limits=(None, 0.0))


# ---------------------------------------------------------------- the hulls on the sim 1 course

def _run(name: str, tmp_path):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    metrics = run_inprocess(scenario, tmp_path / name, progress=False)
    rows = np.genfromtxt(tmp_path / name / "trajectory.csv", delimiter=",", names=True)
    return scenario, metrics, rows


def _assert_within_own_limits(scenario, rows):
    """Every recorded tau of every USV within its hull's limits; returns the largest |tau| / limit of each."""
    u_max, r_max = scenario.actuator_limits()
    reached = {}
    for usv_id, tu, tr in zip(scenario.usv_ids, u_max, r_max):
        mine = rows["usv"] == usv_id
        assert np.abs(rows["tau_u"][mine]).max() <= tu and np.abs(rows["tau_r"][mine]).max() <= tr
        reached[usv_id] = (np.abs(rows["tau_u"][mine]).max() / tu, np.abs(rows["tau_r"][mine]).max() / tr)
    return reached


# The bound for the paper's scene, a centre RMS after 20 s of at most 25 m, scaled by
# each scene's length scale L (the scenes are the paper's scaled, the error a length).
@pytest.mark.parametrize("name, length_scale", [("hull4m_sim1_froude", L4), ("otter_sim1_hull_limits", 0.2)])
def test_a_new_hull_with_its_limits_and_derived_gains_flies_the_sim1_course(tmp_path, name, length_scale):
    scenario, metrics, rows = _run(name, tmp_path)
    assert metrics["complete"] and scenario.controller.gains is GainRule.FROM_HULL
    reached = _assert_within_own_limits(scenario, rows)
    # The limits bind: some USV is asked for its full yaw moment.
    assert max(r for _, r in reached.values()) == 1.0
    assert metrics["separation_violations"] == 0
    assert metrics["min_separation_m"] >= scenario.controller.usv_safe_radius_m
    assert metrics["clearance_violations"] == 0
    assert metrics["tracking_error_rms_after_20s_m"] <= 25.0 * length_scale


def test_a_weaker_4m_hull_keeps_its_limits_and_its_distance(tmp_path):
    scenario, metrics, rows = _run("hull4m_sim1_limits", tmp_path)
    reached = _assert_within_own_limits(scenario, rows)
    assert max(u for u, _ in reached.values()) == 1.0
    assert metrics["separation_violations"] == 0 and metrics["clearance_violations"] == 0
    assert metrics["min_separation_m"] >= scenario.controller.usv_safe_radius_m


def test_a_mixed_fleet_uses_each_hulls_own_limits(tmp_path):
    scenario, metrics, rows = _run("mixed_fleet_hull_limits", tmp_path)
    reached = _assert_within_own_limits(scenario, rows)
    otters = [u.id for u in scenario.usvs if u.hull == "otter"]
    # The Otters are held at their own yaw moment (52.7 N.m), far below the 13 m hull's 1e9 N.m.
    assert all(reached[i][1] == 1.0 for i in otters)
    assert metrics["separation_violations"] == 0 and metrics["clearance_violations"] == 0
    assert metrics["tracking_error_rms_after_20s_m"] < 2.0 * math.sqrt(scenario.operator.sigma_m2)
