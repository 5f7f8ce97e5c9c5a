"""The usv3dof hull FMU in a current and in wind, against independent solutions.

Fossen, Handbook of Marine Craft Hydrodynamics and Motion Control (2nd ed., 2021): Eq. 1 holds
in the velocity relative to the water nu_r = nu - nu_c for a current constant in NED (Ch. 10.3);
the wind load comes from the relative wind, the projected areas and the wind coefficients
(Ch. 10.1). Checked through the compiled FMU on fmpy: a hull without thrust in a uniform current
drifts with it (exactly from rest relative to the water, exponentially from rest over ground);
a hull holding its heading into a steady wind settles where thrust, damping and wind balance;
with every disturbance zero the FMU is Eq. 1 bit for bit.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from test_fmu_usv3dof import (HULL, INPUTS, STATES, WIND, fmu_path, fmu_unzipdir, initialise,  # noqa: F401 (fixtures)
                              model_description, new_slave, vr)

DT = 0.01


def drive(slave, vr, initial_state, duration_s, *, tau=(0.0, 0.0, 0.0), **sea):
    """Step the FMU for `duration_s` with constant tau and sea inputs; the states at every step."""
    initialise(slave, vr, initial_state)
    slave.setReal([vr[n] for n in INPUTS], list(tau))
    if sea:
        slave.setReal([vr[n] for n in sea], list(sea.values()))
    out_vr = [vr[n] for n in STATES]
    states = [slave.getReal(out_vr)]
    for k in range(round(duration_s / DT)):
        slave.doStep(currentCommunicationPoint=k * DT, communicationStepSize=DT)
        states.append(slave.getReal(out_vr))
    return np.array(states)


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.1])
def test_a_hull_at_rest_in_the_water_drifts_with_the_current(new_slave, vr, psi):
    slave, _ = new_slave()
    c_n, c_e = 0.8, -0.5
    # At rest relative to the water: its velocity over ground is the current, in the body frame.
    u0 = c_n * math.cos(psi) + c_e * math.sin(psi)
    v0 = -c_n * math.sin(psi) + c_e * math.cos(psi)
    states = drive(slave, vr, (10.0, -4.0, psi, u0, v0, 0.0), 60.0, current_north=c_n, current_east=c_e)
    t = np.arange(len(states)) * DT
    np.testing.assert_allclose(states[:, 0], 10.0 + c_n * t, atol=1e-9)
    np.testing.assert_allclose(states[:, 1], -4.0 + c_e * t, atol=1e-9)
    np.testing.assert_allclose(states[:, 2], psi, atol=1e-12)
    np.testing.assert_allclose(states[:, 5], 0.0, atol=1e-12)


def test_a_hull_at_rest_over_ground_is_taken_up_by_the_current_at_the_damping_rate(new_slave, vr):
    """Heading north, a current from the south: only surge moves, u_r' = -du/m11 u_r (Eq. 1 in nu_r),
    so u(t) = c (1 - exp(-t du/m11)) and x(t) = c (t - m11/du (1 - exp(-t du/m11)))."""
    slave, _ = new_slave()
    c = 1.0
    states = drive(slave, vr, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 30.0, current_north=c)
    t = np.arange(len(states)) * DT
    tau = HULL["m11"] / HULL["du"]
    np.testing.assert_allclose(states[:, 3], c * (1 - np.exp(-t / tau)), atol=1e-9)
    np.testing.assert_allclose(states[:, 0], c * (t - tau * (1 - np.exp(-t / tau))), atol=1e-7)
    np.testing.assert_allclose(states[:, [1, 2, 4, 5]], 0.0, atol=1e-12)


def test_heading_into_a_steady_wind_the_hull_settles_where_thrust_damping_and_wind_balance(new_slave, vr):
    """Bow to the wind (wind_from = psi): gamma_rw = 0, the wind load is pure surge drag
    X = -1/2 rho_a c_x A_FW (u + V_w)^2, and the steady speed solves tau_u = du u + that drag."""
    slave, _ = new_slave()
    psi, wind_speed, tau_u = 0.4, 15.0, 50e3
    states = drive(slave, vr, (0.0, 0.0, psi, 0.0, 0.0, 0.0), 120.0, tau=(tau_u, 0.0, 0.0),
                   wind_speed=wind_speed, wind_from=psi)
    k = 0.5 * WIND["air_density"] * WIND["wind_cx"] * WIND["wind_area_front"]
    # k (u + V)^2 + du u - tau_u = 0, the positive root.
    a, b, c = k, 2 * k * wind_speed + HULL["du"], k * wind_speed ** 2 - tau_u
    steady = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    assert steady < tau_u / HULL["du"]  # the wind holds it back
    np.testing.assert_allclose(states[-1, 3], steady, rtol=1e-6)
    np.testing.assert_allclose(states[-1, [4, 5]], 0.0, atol=1e-12)
    np.testing.assert_allclose(states[-1, 2], psi, atol=1e-12)


def test_a_beam_wind_pushes_and_turns_the_hull_as_the_wind_load_model_says(new_slave, vr):
    """A wind from starboard beam on a hull at rest: the FMU's first seconds against DOP853 on
    Eq. 1 with Fossen's wind load written out here."""
    slave, _ = new_slave()
    psi, wind_speed, wind_from = 0.3, 12.0, 0.3 + 1.2  # from 69 degrees off the starboard bow
    states = drive(slave, vr, (0.0, 0.0, psi, 0.0, 0.0, 0.0), 10.0, wind_speed=wind_speed, wind_from=wind_from)
    p = {**HULL, **WIND}

    def rhs(t, s):
        x, y, h, u, v, r = s
        u_rw = u + wind_speed * math.cos(wind_from - h)
        v_rw = v + wind_speed * math.sin(wind_from - h)
        g = -math.atan2(v_rw, u_rw)
        q = 0.5 * p["air_density"] * (u_rw ** 2 + v_rw ** 2)
        X = -q * p["wind_cx"] * math.cos(g) * p["wind_area_front"]
        Y = q * p["wind_cy"] * math.sin(g) * p["wind_area_side"]
        N = q * p["wind_cn"] * math.sin(2 * g) * p["wind_area_side"] * p["length_overall"]
        return [u * math.cos(h) - v * math.sin(h), u * math.sin(h) + v * math.cos(h), r,
                (p["m22"] * v * r - p["du"] * u + X) / p["m11"],
                (-p["m11"] * u * r - p["dv"] * v + Y) / p["m22"],
                ((p["m11"] - p["m22"]) * u * v - p["dr"] * r + N) / p["m33"]]

    ref = solve_ivp(rhs, (0.0, 10.0), [0.0, 0.0, psi, 0.0, 0.0, 0.0], method="DOP853", rtol=1e-12, atol=1e-12,
                    t_eval=np.arange(len(states)) * DT)
    np.testing.assert_allclose(states, ref.y.T, rtol=1e-6, atol=1e-9)
    assert states[-1, 4] < 0 and states[-1, 1] < 0  # pushed to port, downwind: the wind comes from starboard


def test_with_every_disturbance_zero_the_fmu_is_eq1_bit_for_bit(new_slave, vr):
    """Zero current and wind set explicitly give the same bits as the inputs left at their start."""
    tau = (2e5, 0.0, 3e6)
    first, _ = new_slave()
    plain = drive(first, vr, (1.0, 2.0, 0.5, 3.0, 0.1, 0.01), 20.0, tau=tau)
    second, _ = new_slave()
    zero = drive(second, vr, (1.0, 2.0, 0.5, 3.0, 0.1, 0.01), 20.0, tau=tau, current_north=0.0, current_east=0.0,
                 wind_speed=0.0, wind_from=1.0)
    assert plain.tobytes() == zero.tobytes()
