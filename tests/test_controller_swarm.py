"""control_step and ControlStep: composition of the layers, purity, options and input checks."""

import dataclasses

import numpy as np
import pytest

from controller import (
    CentreFeedback,
    ControllerParams,
    ControlStep,
    NonFiniteState,
    FilterState,
    HullModel,
    TaskCommand,
    VirtualControl,
    allocated_body_force,
    apply_task_jacobian_pinv,
    apply_task_jacobian_transpose,
    combined_auxiliary_field,
    control_step,
    force_angle,
    heading_filter_acceleration,
    heading_filter_step,
    initial_filter_state,
    preliminary_input,
    sliding_surface,
    swarm_task_state,
    switching_term,
    task_speed_limit_correction,
    velocity_error,
    virtual_control,
    wrap_angle,
    yaw_moment,
)
from controller._jit import NUMPY_MATH_IS_LIBM, numpy_arctan2, numpy_log1p
from controller.potentials import obstacle_circulation_field

PAPER_HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
DT = 0.01


def make_case(n=7, m=2, seed=0):
    rng = np.random.default_rng(seed)
    eta = np.column_stack((rng.uniform(0, 60, (n, 2)), rng.uniform(-np.pi, np.pi, n)))
    nu = np.column_stack((rng.normal(0, 2, n), rng.normal(0, 0.5, n), rng.normal(0, 0.05, n)))
    obstacles = rng.uniform(0, 60, (m, 2))
    r_o, R_o = np.full(m, 25.0), np.full(m, 50.0)
    hull = HullModel.uniform(n, **PAPER_HULL)
    command = TaskCommand(X_h=np.array([40.0, 20.0, 80.0]), X_h_dot=np.array([3.0, -2.0, 0.5]))
    state = FilterState(psi_a=wrap_angle(eta[:, 2] + rng.normal(0, 0.3, n)), psi_a_dot=rng.normal(0, 0.2, n))
    return eta, nu, command, obstacles, r_o, R_o, hull, state


@pytest.mark.parametrize("centre", list(CentreFeedback))
@pytest.mark.parametrize("limit", [None, 5.0])
@pytest.mark.parametrize("virtual", list(VirtualControl))
def test_control_step_composes_the_layer_functions(virtual, limit, centre):
    eta, nu, command, obstacles, r_o, R_o, hull, state = make_case()
    params = ControllerParams(virtual_control=virtual, task_speed_limit_mps=limit, obstacle_circulation=1.0,
                              centre_feedback=centre)
    pinv = centre is CentreFeedback.PSEUDO_INVERSE
    out, nxt = control_step(eta, nu, command, obstacles, r_o, R_o, hull, params, state, DT)

    p, psi = eta[:, :2], eta[:, 2]
    X_s = swarm_task_state(p)
    e_h = X_s - command.X_h
    aux = combined_auxiliary_field(p, obstacles, r_o, R_o, params)
    eta_dot_a = virtual_control(p, e_h, aux.phi, params.k4, centre_pinv=pinv)
    if limit is not None:
        eta_dot_a[:, :2] += task_speed_limit_correction(p, e_h, aux.phi_dispersion, params.k4, limit, centre_pinv=pinv)
    # The circulation round the (static) obstacles, C1, joins phi.
    eta_dot_a[:, :2] += params.k4 * params.k1 * obstacle_circulation_field(
        p, obstacles, r_o, R_o, params.barrier_clamp_margin_m, command.X_h[:2], np.ones(len(obstacles), dtype=bool),
        params.obstacle_circulation)
    if virtual is VirtualControl.FEEDFORWARD:
        eta_dot_a = eta_dot_a + apply_task_jacobian_pinv(p, command.X_h_dot)
    tau_p = preliminary_input(psi, nu, velocity_error(psi, nu, eta_dot_a), hull.m11, hull.m22, hull.du, hull.dv,
                              params.k5_value)
    ref = psi + force_angle(tau_p)
    acc = heading_filter_acceleration(state.psi_a, state.psi_a_dot, ref, params.zeta, params.omega)
    S = sliding_surface(psi, nu[:, 2], state.psi_a, state.psi_a_dot, params.lam)
    switching = switching_term(S, params.yaw_switching == "boundary_layer", params.boundary_layer_width)
    tau_r = yaw_moment(nu, state.psi_a_dot, acc, switching, hull.m11, hull.m22, hull.m33, hull.dr, params.lam, params.k6)
    tau, sat_u, sat_r = allocated_body_force(tau_p, tau_r, 1e6, 1e9)

    np.testing.assert_allclose(out.X_s, X_s, rtol=1e-15)
    np.testing.assert_allclose(out.e_h, e_h, rtol=1e-15)
    np.testing.assert_allclose(out.tau_u, tau[:, 0], rtol=1e-12)
    np.testing.assert_allclose(out.tau_r, tau[:, 2], rtol=1e-12)
    np.testing.assert_array_equal(out.saturated_u, sat_u)
    np.testing.assert_array_equal(out.saturated_r, sat_r)
    np.testing.assert_allclose(out.sliding_surface, S, rtol=1e-12)
    np.testing.assert_allclose(out.psi_err, wrap_angle(psi - state.psi_a), rtol=1e-15)
    expected = heading_filter_step(state.psi_a, state.psi_a_dot, ref, params.zeta, params.omega, DT)
    np.testing.assert_allclose(nxt.psi_a, expected[0], rtol=1e-14)
    np.testing.assert_allclose(nxt.psi_a_dot, expected[1], rtol=1e-14)


def test_feedforward_changes_the_output_only_through_the_command_rate():
    eta, nu, command, obstacles, r_o, R_o, hull, state = make_case()
    args = (eta, nu, command, obstacles, r_o, R_o, hull)
    printed, _ = control_step(*args, ControllerParams(virtual_control="printed"), state, DT)
    ff, _ = control_step(*args, ControllerParams(virtual_control="feedforward"), state, DT)
    assert not np.allclose(printed.theta, ff.theta)
    still = TaskCommand(X_h=command.X_h)
    args = (eta, nu, still, obstacles, r_o, R_o, hull)
    printed, _ = control_step(*args, ControllerParams(virtual_control="printed"), state, DT)
    ff, _ = control_step(*args, ControllerParams(virtual_control="feedforward"), state, DT)
    np.testing.assert_array_equal(printed.tau_u, ff.tau_u)
    np.testing.assert_array_equal(printed.tau_r, ff.tau_r)


def test_control_step_mutates_nothing():
    case = make_case()
    copies = [np.copy(a) if isinstance(a, np.ndarray) else dataclasses.replace(a) for a in case]
    control_step(*case[:7], ControllerParams(), case[7], DT)
    for before, after in zip(copies, case):
        if isinstance(after, np.ndarray):
            np.testing.assert_array_equal(after, before)
        else:
            for f in dataclasses.fields(after):
                np.testing.assert_array_equal(getattr(after, f.name), getattr(before, f.name))


def test_no_obstacles_and_two_usvs():
    eta = np.array([[0.0, 0.0, 0.0], [30.0, 0.0, 1.0]])
    out, nxt = control_step(
        eta, np.zeros((2, 3)), TaskCommand(X_h=np.array([15.0, 5.0, 80.0])),
        np.zeros((0, 2)), np.zeros(0), np.zeros(0),
        HullModel.uniform(2, **PAPER_HULL), ControllerParams(), initial_filter_state(eta), DT,
    )  # fmt: skip
    assert out.tau_u.shape == out.tau_r.shape == (2,)
    assert np.all(np.isfinite(out.tau_u)) and np.all(np.isfinite(out.tau_r))
    assert out.min_obstacle_distance_m == np.inf and out.obstacle_pairs_inside_safe == 0
    np.testing.assert_array_equal(out.psi_err, 0.0)
    assert nxt.psi_a.shape == (2,)


def test_initial_filter_state_rests_on_the_headings():
    state = initial_filter_state(np.array([[0.0, 0.0, 4.0], [1.0, 1.0, -0.5]]))
    np.testing.assert_allclose(state.psi_a, [4.0 - 2 * np.pi, -0.5])
    np.testing.assert_array_equal(state.psi_a_dot, 0.0)


def test_step_reports_violations_and_keeps_repelling_under_clamp():
    eta = np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 40.0, 0.0]])
    obstacles = np.array([[0.0, 60.0]])
    args = (np.zeros((3, 3)), TaskCommand(X_h=np.array([2.0, 13.0, 80.0])), obstacles, [25.0], [50.0])
    hull = HullModel.uniform(3, **PAPER_HULL)
    out, _ = control_step(eta, *args, hull, ControllerParams(), initial_filter_state(eta), DT)
    assert out.usv_pairs_inside_safe == 1 and out.obstacle_pairs_inside_safe == 1
    assert out.min_usv_distance_m == pytest.approx(6.0) and out.min_obstacle_distance_m == pytest.approx(20.0)
    # USV 0 faces north with USV 1 6 m north of it: clamped repulsion wants it astern.
    assert out.tau_u[0] < 0 and out.tau_u[1] > 0
    assert out.saturated_u[0] and out.saturated_u[1]


@pytest.mark.parametrize(
    ("change", "pattern"),
    [
        (dict(eta=np.zeros((1, 3))), r"eta must have shape \(n, 3\) with n >= 2"),
        (dict(nu=np.zeros((7, 2))), r"nu must have shape \(7, 3\)"),
        (dict(hull=HullModel.uniform(3, **PAPER_HULL)), "hull describes 3 USVs, eta has 7"),
        (dict(state=FilterState(np.zeros(3), np.zeros(3))), r"filter_state must hold \(7,\) arrays"),
        (dict(r_o=np.full(3, 25.0)), r"obstacle_positions must have shape \(m, 2\)"),
        (dict(R_o=np.array([50.0, 20.0])), "each obstacle needs 0 < safe radius < avoid radius"),
        (dict(dt=0.0), "dt must be a positive finite number"),
    ],
)
def test_bad_inputs_are_refused(change, pattern):
    eta, nu, command, obstacles, r_o, R_o, hull, state = make_case()
    values = dict(eta=eta, nu=nu, obstacles=obstacles, r_o=r_o, R_o=R_o, hull=hull, state=state, dt=DT)
    values |= change
    with pytest.raises(ValueError, match=pattern):
        control_step(
            values["eta"], values["nu"], command, values["obstacles"], values["r_o"], values["R_o"],
            values["hull"], ControllerParams(), values["state"], values["dt"],
        )  # fmt: skip


def test_swapped_arguments_are_refused_by_type():
    eta, nu, command, obstacles, r_o, R_o, hull, state = make_case()
    with pytest.raises(TypeError, match="params must be a ControllerParams, got FilterState"):
        control_step(eta, nu, command, obstacles, r_o, R_o, hull, state, ControllerParams(), DT)


def test_task_command_checks_its_vectors():
    with pytest.raises(ValueError, match=r"TaskCommand\.X_h must be 3 finite numbers"):
        TaskCommand(X_h=np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match=r"TaskCommand\.X_h_dot must be 3 finite numbers"):
        TaskCommand(X_h=np.zeros(3), X_h_dot=np.array([np.nan, 0, 0]))
    np.testing.assert_array_equal(TaskCommand(X_h=[1, 2, 3]).X_h_dot, np.zeros(3))


def test_task_speed_limit_caps_the_task_pull_and_keeps_the_barriers():
    """Eq. 19 addition: each task velocity is scaled to at most the limit, same direction;
    the barrier part k4 (k1 phi_o + k2 phi_r) of eta_dot^a is untouched."""
    eta, nu, command, obstacles, r_o, R_o, hull, state = make_case(n=9, seed=4)
    p = eta[:, :2] * 3.0  # spread out: the cubic sigma pull is far above the limit
    params = ControllerParams()
    aux = combined_auxiliary_field(p, obstacles, r_o, R_o, params)
    e_h = swarm_task_state(p) - command.X_h
    task = -params.k4 * (apply_task_jacobian_transpose(p, e_h)[:, :2] - aux.phi_dispersion)
    limited = task + task_speed_limit_correction(p, e_h, aux.phi_dispersion, params.k4, 5.0)
    speed = np.linalg.norm(task, axis=1)
    assert speed.max() > 5.0
    np.testing.assert_allclose(np.linalg.norm(limited, axis=1), np.minimum(speed, 5.0), rtol=1e-12)
    cross = task[:, 0] * limited[:, 1] - task[:, 1] * limited[:, 0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", task, limited) > 0)
    full = virtual_control(p, e_h, aux.phi, params.k4)[:, :2]
    barrier = full - task
    np.testing.assert_allclose(full + (limited - task) - limited, barrier, atol=1e-9)


def test_task_speed_limit_caps_the_pinv_centre_pull_and_the_spread_pull_each_on_its_own():
    """With the centre rows of J_s^+ the centre pull -k4 e_c and the spread pull are scaled to
    the limit apart (same directions); the barrier part of eta_dot^a is untouched."""
    eta, nu, command, obstacles, r_o, R_o, hull, state = make_case(n=9, seed=4)
    p = eta[:, :2] * 3.0
    params = ControllerParams()
    aux = combined_auxiliary_field(p, obstacles, r_o, R_o, params)
    e_h = swarm_task_state(p) - command.X_h
    centre = np.tile(-params.k4 * e_h[:2], (len(p), 1))
    spread = -params.k4 * (apply_task_jacobian_transpose(p, np.array([0.0, 0.0, e_h[2]]))[:, :2] - aux.phi_dispersion)
    assert np.linalg.norm(centre[0]) > 5.0 and np.linalg.norm(spread, axis=1).max() > 5.0

    def capped(v):
        speed = np.linalg.norm(v, axis=1)
        return v * np.minimum(1.0, 5.0 / speed)[:, None]

    correction = task_speed_limit_correction(p, e_h, aux.phi_dispersion, params.k4, 5.0, centre_pinv=True)
    np.testing.assert_allclose(centre + spread + correction, capped(centre) + capped(spread), rtol=1e-12, atol=1e-12)
    full = virtual_control(p, e_h, aux.phi, params.k4, centre_pinv=True)[:, :2]
    np.testing.assert_allclose(full - (centre + spread), params.k4 * (aux.phi - aux.phi_dispersion), rtol=1e-12,
                               atol=1e-9)


def test_task_speed_limit_leaves_slow_pulls_alone():
    eta, nu, command, obstacles, r_o, R_o, hull, state = make_case(seed=5)
    p = eta[:, :2]
    e_h = swarm_task_state(p) - command.X_h
    aux = combined_auxiliary_field(p, obstacles, r_o, R_o, ControllerParams())
    correction = task_speed_limit_correction(p, e_h, aux.phi_dispersion, 0.5, 1e6)
    np.testing.assert_array_equal(correction, 0.0)


def _outputs(out):
    return {f.name: getattr(out, f.name) for f in dataclasses.fields(out)}


def test_a_control_step_reused_over_a_run_equals_control_step_each_step():
    eta, nu, command, obstacles, r_o, R_o, _, state = make_case()
    rng = np.random.default_rng(3)
    hull = HullModel(**{k: np.full(7, v) * rng.uniform(0.8, 1.2, 7) for k, v in PAPER_HULL.items()},
                     tau_u_max_n=rng.uniform(1e5, 3e5, 7), tau_r_max_nm=rng.uniform(1e5, 5e5, 7))
    params = ControllerParams(gains="from_hull")
    step = ControlStep(hull, params, DT)
    velocities = np.array([[3.0, 0.0], [0.0, 0.0]])
    prepared, once = state, state
    for k in range(5):
        moving = velocities if k % 2 else None
        a, prepared = step(eta, nu, command, obstacles, r_o, R_o, prepared, obstacle_velocities=moving)
        b, once = control_step(eta, nu, command, obstacles, r_o, R_o, hull, params, once, DT,
                               obstacle_velocities=moving)
        for name, value in _outputs(b).items():
            np.testing.assert_array_equal(_outputs(a)[name], value, err_msg=name)
        np.testing.assert_array_equal(prepared.psi_a, once.psi_a)
        np.testing.assert_array_equal(prepared.psi_a_dot, once.psi_a_dot)
        eta = eta + np.column_stack((nu[:, :2], nu[:, 2])) * DT


def test_control_step_refuses_a_bad_fleet_when_it_is_made():
    eta, *_ = make_case()
    hull = HullModel.uniform(len(eta), **PAPER_HULL)
    with pytest.raises(TypeError, match="params must be a ControllerParams"):
        ControlStep(hull, {"k1": 1.0}, DT)
    with pytest.raises(ValueError, match="dt must be a positive finite number"):
        ControlStep(hull, ControllerParams(), float("nan"))


@pytest.mark.skipif(not NUMPY_MATH_IS_LIBM, reason="numpy's arctan2 and log1p are SVML's here: called as numpy")
def test_where_numpy_math_is_libm_the_compiled_arctan2_and_log1p_round_as_numpy():
    # The compiled step calls them natively on that condition: each bit must still be numpy's.
    rng = np.random.default_rng(11)
    for scale in (1e-6, 1.0, 1e3, 1e8):
        y, x = rng.normal(0.0, scale, 200_000), rng.normal(0.0, scale, 200_000)
        np.testing.assert_array_equal(numpy_arctan2(y, x), np.arctan2(y, x))
        np.testing.assert_array_equal(numpy_log1p(np.abs(x)), np.log1p(np.abs(x)))


@pytest.mark.parametrize("field, row, column", [("eta", 3, 0), ("eta", 0, 2), ("nu", 6, 1)])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_a_non_finite_state_is_a_fault_of_its_usv_never_a_nan_tau(field, row, column, value):
    eta, nu, command, obstacles, r_o, R_o, hull, state = make_case()
    {"eta": eta, "nu": nu}[field][row, column] = value
    step = ControlStep(hull, ControllerParams(), DT)
    for call in (lambda: control_step(eta, nu, command, obstacles, r_o, R_o, hull, ControllerParams(), state, DT),
                 lambda: step(eta, nu, command, obstacles, r_o, R_o, state)):
        with pytest.raises(NonFiniteState, match=rf"rows \[{row}\] is not finite") as err:
            call()
        assert err.value.rows == [row]
