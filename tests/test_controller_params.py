"""ControllerParams and HullModel: paper defaults and validation naming the field."""

import dataclasses

import numpy as np
import pytest

from controller import (
    ControllerParams,
    ControllerParamsError,
    HullModel,
    HullModelError,
    InsideSafeRadius,
    VirtualControl,
    YawSwitching,
)


def test_defaults_are_the_papers_values():
    p = ControllerParams()
    assert (p.k1, p.k2, p.k3, p.k4, p.k6) == (20.0, 5.0, 0.1, 0.5, 2.0)
    assert (p.lam, p.zeta, p.omega) == (0.2, 10.0, 20.0)
    assert (p.obstacle_avoid_radius_m, p.obstacle_safe_radius_m) == (50.0, 25.0)
    assert (p.usv_avoid_radius_m, p.usv_safe_radius_m) == (20.0, 10.0)
    assert (p.tau_u_max_n, p.tau_r_max_nm) == (1e6, 1e9)
    assert p.k5 is None and p.k5_value == 0.5


def test_k5_follows_k4_unless_given():
    assert ControllerParams(k4=2.0).k5_value == pytest.approx(0.125)
    assert dataclasses.replace(ControllerParams(), k4=0.25).k5_value == pytest.approx(1.0)
    assert ControllerParams(k5=3.0).k5_value == 3.0


def test_option_strings_become_enums():
    p = ControllerParams(
        virtual_control="printed", yaw_switching="boundary_layer", inside_safe_radius="vanish"
    )
    assert p.virtual_control is VirtualControl.PRINTED
    assert p.yaw_switching is YawSwitching.BOUNDARY_LAYER
    assert p.inside_safe_radius is InsideSafeRadius.VANISH


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (dict(k1=0.0), r"ControllerParams\.k1 .* got 0\.0"),
        (dict(k4=-0.5), r"ControllerParams\.k4 .* got -0\.5"),
        (dict(k6=float("nan")), r"ControllerParams\.k6 .* got nan"),
        (dict(zeta=float("inf")), r"ControllerParams\.zeta .* got inf"),
        (dict(lam="0.2"), r"ControllerParams\.lam .* got '0\.2'"),
        (dict(omega=True), r"ControllerParams\.omega .* got True"),
        (dict(k5=0.0), r"ControllerParams\.k5 .* got 0\.0"),
        (dict(tau_u_max_n=-1.0), r"ControllerParams\.tau_u_max_n .* got -1\.0"),
        (dict(boundary_layer_width=0.0), r"ControllerParams\.boundary_layer_width .* got 0\.0"),
        (dict(usv_safe_radius_m=20.0), r"usv_safe_radius_m = 20\.0 must be smaller than usv_avoid"),
        (dict(obstacle_safe_radius_m=60.0), r"obstacle_safe_radius_m = 60\.0 must be smaller"),
        (dict(clamp_margin_m=10.0), r"clamp_margin_m = 10\.0 must be smaller than usv_avoid"),
        (dict(virtual_control="fast"), r"ControllerParams\.virtual_control must be one of .* got 'fast'"),
        (dict(yaw_switching="tanh"), r"ControllerParams\.yaw_switching must be one of .* got 'tanh'"),
        (dict(inside_safe_radius=None), r"ControllerParams\.inside_safe_radius must be one of .* got None"),
    ],
)
def test_bad_values_are_refused_by_name(kwargs, pattern):
    with pytest.raises(ControllerParamsError, match=pattern):
        ControllerParams(**kwargs)


def test_params_error_is_a_value_error():
    assert issubclass(ControllerParamsError, ValueError)


def test_from_mapping_refuses_unknown_keys():
    assert ControllerParams.from_mapping({"k1": 10, "yaw_switching": "sign"}).k1 == 10.0
    with pytest.raises(ControllerParamsError, match="unknown ControllerParams field.*k7"):
        ControllerParams.from_mapping({"k1": 10, "k7": 1.0})


def test_params_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        ControllerParams().k1 = 3.0


HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)


def test_uniform_hull_and_read_only_arrays():
    hull = HullModel.uniform(3, **HULL)
    assert hull.n == 3
    np.testing.assert_array_equal(hull.m33, [636e5] * 3)
    with pytest.raises(ValueError):
        hull.m11[0] = 1.0


@pytest.mark.parametrize(
    ("override", "pattern"),
    [
        (dict(dv=[147e3, -1.0]), r"HullModel\.dv must be positive and finite"),
        (dict(m22=[177.9e3, np.nan]), r"HullModel\.m22 must be positive and finite"),
        (dict(dr=[802e4, 802e4, 802e4]), r"HullModel\.dr has shape \(3,\), expected \(2,\)"),
        (dict(m11=[[1.0, 2.0]]), r"HullModel\.m11 must be a non-empty 1-D array"),
    ],
)
def test_bad_hull_is_refused_by_name(override, pattern):
    values = {k: [v, v] for k, v in HULL.items()} | override
    with pytest.raises(HullModelError, match=pattern):
        HullModel(**values)


def test_uniform_needs_a_positive_count():
    with pytest.raises(HullModelError, match="n must be a positive integer"):
        HullModel.uniform(0, **HULL)


def test_paper_printed_preset_is_the_printed_law_and_names_itself():
    p = ControllerParams.from_preset("paper-printed", k2=10.0)
    assert p.virtual_control is VirtualControl.PRINTED and p.yaw_switching is YawSwitching.SIGN
    assert p.inside_safe_radius is InsideSafeRadius.VANISH and p.task_speed_limit_mps is None
    assert p.k2 == 10.0 and p.preset == "paper-printed"
    assert ControllerParams().preset is None
    assert dataclasses.replace(p, task_speed_limit_mps=5.0).preset is None


def test_unknown_preset_is_refused_naming_it():
    with pytest.raises(ControllerParamsError, match=r"preset must be one of 'paper-printed', got 'paper'"):
        ControllerParams.from_preset("paper")
