"""Ship evasion (S9-S17, controller/evasion.py): each equation by hand, then the switch-in rule."""

import numpy as np
import pytest

from controller import ControllerParams
from controller.evasion import (ESCAPE_SETTLE_S, REACTION_S, closest_approach, corridor_offset, cross_track_stop,
                                escape_input, escape_lane_leader, escape_time, escape_velocity, evasion_direction,
                                ship_arrival_time, ship_evasion, ship_track_frame)

PARAMS = ControllerParams()
# r_o = 25 m: rho = 25 + 0.5 (margin) + 5 (buffer).
RHO = 30.5
NORTH_8 = np.array([[8.0, 0.0]])


def test_track_frame_by_hand():
    # A ship sailing north-east; a USV 30 m ahead of it along its track and 10 m to its right.
    a = np.array([1.0, 1.0]) / np.sqrt(2.0)
    c = np.array([-a[1], a[0]])
    ship = np.array([[100.0, 50.0]])
    usv = ship + 30.0 * a - 10.0 * c
    s, y = ship_track_frame(usv, ship, 6.0 * a[None, :])
    assert s[0, 0] == pytest.approx(30.0) and y[0, 0] == pytest.approx(-10.0)


def test_arrival_time_by_hand():
    s = np.array([[50.0, -31.0, 50.0, 10.0, 10.0, -30.0]])
    closing = np.array([[8.0, 8.0, -1.0, 8.0, -1.0, -1.0]])
    t = ship_arrival_time(s, closing, np.full((1, 6), RHO))
    assert t[0, 0] == pytest.approx((50.0 - RHO) / 8.0)
    assert np.isinf(t[0, 1]) and np.isinf(t[0, 2])  # passed; ahead and not closing
    # Abeam (-rho < s <= rho): the corridor front is already there, closing or not.
    np.testing.assert_array_equal(t[0, 3:], [0.0, 0.0, 0.0])


def test_escape_time_by_hand():
    assert escape_time(np.array([-10.0]), np.array([RHO]), 5.0, 5.0)[0] == pytest.approx(20.5 / 5.0 + 5.0)
    assert escape_time(np.array([40.0]), np.array([RHO]), 5.0, 2.0)[0] == 2.0


def test_cross_track_stop_by_hand():
    # 8 m/s towards the track from 26 m on its right, braking at 8 m/s^2 after the reaction time.
    y_stop = cross_track_stop(np.array([[-26.0]]), np.array([[8.0]]), np.array([8.0]))
    assert y_stop[0, 0] == pytest.approx(-26.0 + 8.0 * (REACTION_S + 8.0 / 16.0))


def test_evasion_direction_is_square_to_the_track_away_from_it():
    v = np.array([[0.0, -3.0]])  # sailing west: left normal c = (3, 0)/3 = north
    d = evasion_direction(np.array([[-4.0], [4.0], [0.0]]), v)
    np.testing.assert_allclose(d[:, 0], [[-1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    assert np.allclose(d[:, 0] @ (v[0] / 3.0), 0.0)


def test_escape_velocity_by_hand():
    # A ship sailing north (NED x) at 8 m/s; escapes east and west of its track.
    ship_v = np.array([[8.0, 0.0], [8.0, 0.0]])
    e = np.array([[0.0, 1.0], [0.0, -1.0]])
    v = escape_velocity(e, np.array([True, False]), ship_v, 5.0, np.array([46.0, 46.0]))
    # Ahead of the ship's centre it keeps pace with the ship; behind, it lets the ship pass.
    np.testing.assert_allclose(v, [[8.0, 5.0], [0.0, -5.0]])
    # A hull of 6.5 m/s top speed keeps what pace it can after the run out: sqrt(6.5^2 - 5^2).
    v = escape_velocity(e, np.array([True, True]), ship_v, 5.0, np.array([6.5, 4.0]))
    np.testing.assert_allclose(v, [[np.sqrt(6.5 ** 2 - 25.0), 5.0], [0.0, -5.0]])


def test_a_usv_just_ahead_of_the_bow_keeps_pace_with_the_ship_while_it_escapes():
    # Ship-crossing seeds 91 and 198: a USV 31 m ahead of a ship at 8 m/s, crossing its track at
    # 7.4 m/s along and 4.5 m/s across, would pass 30.3 m from its centre (inside rho = 30.5 m).
    # Square to the track at 5 m/s it lost its run ahead and the ship closed at 8 m/s (13.9 m
    # from the centre, inside r_o; the runs went 6.1 m inside). Keeping pace, in the ship's
    # frame it runs straight out and passes 31 m from the centre: its offset along the track.
    p, w = np.array([[31.0, -3.0]]), np.array([[7.4, 4.5]])
    ev = _evade(p, w=w)
    assert ev.active[0] and not ev.standing_on[0]
    np.testing.assert_allclose(ev.velocity[0], [8.0, 5.0])
    assert not ev.late[0]
    assert closest_approach(p, ev.velocity, NORTH_8)[0] == pytest.approx(31.0)
    assert closest_approach(p, np.array([[0.0, 5.0]]), NORTH_8)[0] < 25.0


def test_abeam_of_a_ship_a_usv_drifting_in_escapes_and_one_running_clear_is_left_to_the_barrier():
    # Seed 32: a USV 28 m to the side of a ship's centre, keeping pace with it (the ship does not
    # close along the track) and drifting in at 0.5 m/s. Waiting for the ship to close, it
    # drifted 21.9 m inside r_o. Abeam, the corridor's front is there (S10): it escapes, at pace.
    ev = _evade([[3.0, -28.0]], w=[[8.0, 0.5]])
    assert ev.active[0] and not ev.standing_on[0]
    np.testing.assert_allclose(ev.velocity[0], [8.0, -5.0])
    # Abeam behind the centre it lets the ship pass.
    np.testing.assert_allclose(_evade([[-10.0, -28.0]], w=[[8.0, 0.5]]).velocity[0], [0.0, -5.0])
    # Abeam on a course that clears the ship (37.5 m from its centre, keeping pace or drawing
    # off) it does not stand on (that held one alongside a ship for 48 s, and the swarm with
    # it): the braking barrier keeps it clear.
    assert not _evade([[25.0, -28.0]], w=[[8.0, 0.0]]).active[0]
    assert not _evade([[25.0, -28.0]], w=[[8.0, -0.5]]).active[0]
    assert not _evade([[3.0, -45.0]], w=[[8.0, 0.0]]).active[0]


def test_corridor_offset_by_hand():
    y = np.array([-20.0, -20.0, 12.0])
    y_stop = np.array([5.0, -35.0, 40.0])
    np.testing.assert_array_equal(corridor_offset(y, y_stop), [0.0, 20.0, 12.0])


def _evade(p, w=None, ships=np.array([[0.0, 0.0]]), ship_v=NORTH_8, accel=8.0, top_speed=46.0):
    p = np.atleast_2d(np.asarray(p, dtype=float))
    w = np.zeros_like(p) if w is None else np.atleast_2d(np.asarray(w, dtype=float))
    return ship_evasion(p, w, ships, ship_v, np.full(len(ships), 25.0), np.full(len(p), accel),
                        np.full(len(p), top_speed), PARAMS)


def test_closest_approach_by_hand():
    # Relative motion is straight: the least distance is |rel x w| / |w|, w = escape - ship velocity.
    rel = np.array([[60.0, 0.0], [-10.0, 0.0]])
    d = closest_approach(rel, np.array([[0.0, 5.0], [0.0, 5.0]]), np.array([[8.0, 0.0], [8.0, 0.0]]))
    assert d[0] == pytest.approx(60.0 * 5.0 / np.sqrt(89.0))
    assert d[1] == pytest.approx(10.0)  # already opening: now is the closest


def test_a_usv_at_rest_on_the_track_runs_out_sideways_at_the_evasion_speed():
    # 60 m ahead: the corridor front arrives in (60 - 30.5)/8 = 3.7 s, the run out takes 30.5/5 = 6.1 s.
    ev = _evade([[60.0, 0.0]])
    assert ev.active[0] and ev.ship[0] == 0
    np.testing.assert_allclose(ev.velocity[0], [0.0, PARAMS.safety_evasion_speed_mps])
    # Its escape passes 31.8 m from the ship's centre, beyond rho: it need not keep pace (S13).
    assert not ev.late[0]
    assert closest_approach(np.array([[60.0, 0.0]]), ev.velocity, NORTH_8)[0] == pytest.approx(31.8, abs=0.05)
    # From 40 m ahead straight out would pass 21.2 m from it: it keeps pace (8 m/s north) and so
    # passes 40 m from it; from 20 m ahead that is inside r_o + margin = 25.5 m: late.
    np.testing.assert_allclose(_evade([[40.0, 0.0]]).velocity[0], [8.0, PARAMS.safety_evasion_speed_mps])
    assert not _evade([[40.0, 0.0]]).late[0]
    assert _evade([[20.0, 0.0]]).late[0]
    # 400 m ahead it has time: the nominal controller keeps it.
    assert not _evade([[400.0, 0.0]]).active[0]


def test_switch_in_is_at_the_last_comfortable_moment():
    # At rest 10 m right of the track: out in 20.5/5 + 5 = 9.1 s. The ship arrives when s - rho = 8 t.
    t_esc = (RHO - 10.0) / PARAMS.safety_evasion_speed_mps + PARAMS.safety_ship_lead_s
    s_switch = RHO + 8.0 * t_esc
    assert _evade([[s_switch - 0.1, -10.0]]).active[0]
    assert not _evade([[s_switch + 0.1, -10.0]]).active[0]
    ev = _evade([[s_switch - 0.1, -10.0]])
    assert not ev.late[0] and ev.velocity[0, 1] < 0.0  # away from the track, on its own side


def test_running_into_the_corridor_counts_and_the_side_is_where_the_run_stops():
    # 40 m right of the track (outside rho), 8 m/s towards it: its stop lies inside the corridor.
    ev = _evade([[60.0, -40.0]], w=[[0.0, 8.0]])
    y_stop = -40.0 + 8.0 * (REACTION_S + 0.5)
    assert -RHO < y_stop < 0.0 and ev.active[0] and ev.velocity[0, 1] < 0.0
    # Moving away from the track, or a ship that has passed, or a static obstacle: nothing.
    assert not _evade([[60.0, -40.0]], w=[[0.0, -8.0]]).active[0]
    assert not _evade([[-40.0, 0.0]]).active[0]
    assert not _evade([[60.0, 0.0]], ship_v=np.zeros((1, 2))).active[0]


def test_the_first_arriving_ship_is_evaded():
    ships = np.array([[0.0, 0.0], [50.0, 100.0]])
    ship_v = np.array([[8.0, 0.0], [0.0, -8.0]])  # one northbound, one westbound, both towards (50, 0)
    ev = _evade([[50.0, 0.0]], ships=ships, ship_v=ship_v)
    # Arrivals: (50 - 30.5)/8 = 2.4 s and (100 - 30.5)/8 = 8.7 s.
    assert ev.active[0] and ev.ship[0] == 0


def test_escape_input_by_hand():
    m11, du, thrust = np.array([120e3, 120e3]), np.array([21.5e3, 21.5e3]), np.array([1e6, 1e6])
    # At rest, heading north: escape east (bow onto it) and south (stern first, the heading held),
    # both at full thrust: drag at 5 m/s plus 120e3 * 5 / 0.25 s is beyond 1 MN.
    tau, steer = escape_input(np.zeros(2), np.zeros((2, 2)), np.array([[0.0, 5.0], [-5.0, 0.0]]), m11, du, thrust)
    np.testing.assert_allclose(tau, [[0.0, 1e6], [-1e6, 0.0]], atol=1e-6)
    np.testing.assert_allclose(steer, [np.pi / 2, 0.0], atol=1e-12)
    # Running out at 4.9 m/s: it eases off, drag plus the last 0.1 m/s over ESCAPE_SETTLE_S.
    tau, _ = escape_input(np.zeros(1), np.array([[0.0, 4.9]]), np.array([[0.0, 5.0]]), m11[:1], du[:1], thrust[:1])
    np.testing.assert_allclose(tau, [[0.0, 21.5e3 * 5.0 + 120e3 * 0.1 / ESCAPE_SETTLE_S]], atol=1e-6)
    # Already running out at 8 m/s: the drag at 8 m/s, no slowing down to 5.
    tau, _ = escape_input(np.zeros(1), np.array([[0.0, 8.0]]), np.array([[0.0, 5.0]]), m11[:1], du[:1], thrust[:1])
    np.testing.assert_allclose(tau, [[0.0, 21.5e3 * 8.0]], atol=1e-6)


def test_escape_lane_by_hand():
    # USV 0 escapes east at 5 m/s. USV 1 is 12 m east of it (in its lane), USV 2 12 m east of
    # USV 1 (in USV 1's lane once it joins), USV 3 12 m north of USV 1 (beside the lanes: 12 >
    # r_r + margin = 10.5), USV 4 12 m west of USV 0 (behind it), USV 5 in the lane but standing
    # on (active already): it keeps its own course.
    p = np.array([[0.0, 0.0], [0.0, 12.0], [0.0, 24.0], [12.0, 12.0], [0.0, -12.0], [3.0, 5.0]])
    escapes = np.array([True, False, False, False, False, False])
    active = np.array([True, False, False, False, False, True])
    velocity = np.zeros((6, 2))
    velocity[0] = [0.0, 5.0]
    leader = escape_lane_leader(p, escapes, active, velocity, 20.0, 10.5)
    np.testing.assert_array_equal(leader, [-1, 0, 0, -1, -1, -1])
    # Beyond the lane's length (20 m) nobody joins.
    far = escape_lane_leader(p * [1.0, 2.0], escapes, active, velocity, 20.0, 10.5)
    np.testing.assert_array_equal(far, [-1, -1, -1, -1, -1, -1])


def test_a_usv_in_an_escapers_lane_escapes_with_it():
    # USV 0 at rest 15 m east of a northbound ship's track, 60 m ahead, escapes east (S13). USV
    # 1, 16 m east of it, is out of the corridor (31 m > rho = 30.5 m): alone it would not
    # evade, but it stands in USV 0's lane (16 m < R_a = 20 m), so it runs east with it.
    ev = _evade([[60.0, 15.0], [60.0, 31.0]])
    assert ev.active.all() and not ev.standing_on.any()
    np.testing.assert_allclose(ev.velocity, [[0.0, 5.0], [0.0, 5.0]])
    assert (ev.ship == 0).all()
    alone = _evade([[60.0, 31.0]])
    assert not alone.active[0]


def test_control_step_steers_an_evading_usv_and_leaves_the_others():
    from controller import HullModel, TaskCommand, control_step, initial_filter_state
    eta = np.array([[60.0, 0.0, 0.0], [60.0, 300.0, 0.0]])  # USV 1 on the ship's track, USV 2 far off it
    hull = HullModel.uniform(2, m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
    args = (eta, np.zeros((2, 3)), TaskCommand(X_h=[60.0, 150.0, 80.0]), np.array([[0.0, 0.0]]),
            np.array([25.0]), np.array([50.0]), hull)
    kw = dict(obstacle_velocities=NORTH_8)
    on, _ = control_step(*args, PARAMS, initial_filter_state(eta), 0.01, **kw)
    off_params = ControllerParams(safety_filter="off")
    off, _ = control_step(*args, off_params, initial_filter_state(eta), 0.01, **kw)
    np.testing.assert_array_equal(on.safety_evading, [True, False])
    assert not off.safety_evading.any()
    assert on.theta[0] == pytest.approx(np.pi / 2)  # east, square to the northbound ship's track
    assert on.theta[1] == off.theta[1] and on.tau_r[1] == off.tau_r[1]


def test_a_usv_clearing_the_bow_on_its_own_course_stands_on():
    # 15 m/s east, 20 m right of a northbound ship's track, 60 m ahead: its run crosses the
    # track (S14) in the ship's time, but on this course it passes 43.5 m from the ship (S15).
    ev = _evade([[60.0, -20.0]], w=[[0.0, 15.0]])
    rel, w_rel = np.array([60.0, -20.0]), np.array([-8.0, 15.0])
    closest = rel + w_rel * (-(rel @ w_rel) / (w_rel @ w_rel))
    assert np.hypot(*closest) == pytest.approx(43.5, abs=0.05)
    assert ev.active[0] and ev.standing_on[0] and ev.ship[0] == 0 and not ev.late[0]
    np.testing.assert_array_equal(ev.velocity[0], [0.0, 15.0])  # course and speed held
    # Slower, the same course meets the corridor: it escapes instead.
    slow = _evade([[60.0, -20.0]], w=[[0.0, 4.0]])
    assert slow.active[0] and not slow.standing_on[0]


def test_evasion_flags_travel_in_tau_flags():
    """The controller node's TAU flags carry evading and late (bits 6, 7), which the recorder counts."""
    from types import SimpleNamespace

    from usv_swarm.nodes.controller import tau_flags
    from runtime.wire import TauFlag
    no = np.zeros(3, dtype=bool)
    evading, late = np.array([True, True, False]), np.array([False, True, False])
    out = SimpleNamespace(saturated_u=no, saturated_r=no, safety_active=no, safety_unavoidable_usv=no,
                          safety_unavoidable_obstacle=no, safety_evading=evading, safety_evasion_late=late)
    flags = tau_flags(out)
    np.testing.assert_array_equal((flags & TauFlag.SAFETY_EVADING) != 0, evading)
    np.testing.assert_array_equal((flags & TauFlag.SAFETY_EVASION_LATE) != 0, late)
    assert not (flags & ~(TauFlag.SAFETY_EVADING | TauFlag.SAFETY_EVASION_LATE)).any()
