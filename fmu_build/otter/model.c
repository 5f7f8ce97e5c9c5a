/*
 * Fossen's Otter USV in surge, sway and yaw: Eq. 1 of the paper plus quadratic
 * sway and yaw damping, driven by two propellers whose thrust is clipped
 * (README.md beside this file). Inputs are held over a step, so the clipping is
 * the same at every RK4 stage.
 */
#include <math.h>

#include "model.h"
#include "sea.h"

static double clip(double value, double low, double high)
{
    return fmin(fmax(value, low), high);
}

void model_derivatives(const double w[], double der[])
{
    const double m11 = w[VR_mass_surge_kg], m22 = w[VR_mass_sway_kg], m33 = w[VR_inertia_yaw_kgm2]; /* M */
    const double du = w[VR_damping_surge_lin], dv = w[VR_damping_sway_lin], dr = w[VR_damping_yaw_lin]; /* D */
    const double dv2 = w[VR_damping_sway_quad], dr2 = w[VR_damping_yaw_quad];  /* quadratic damping */
    const double arm = w[VR_prop_arm_m], t_max = w[VR_prop_thrust_max_N], t_min = w[VR_prop_thrust_min_N];
    const double psi = w[VR_heading_rad];
    const double u = w[VR_surge_mps], v = w[VR_sway_mps], r = w[VR_yaw_rate_radps];
    const int current = w[VR_current_north] != 0.0 || w[VR_current_east] != 0.0;
    const int wind = w[VR_wind_speed] != 0.0;
    double u_c = 0.0, v_c = 0.0;                                      /* nu_c, body frame */
    double X = 0.0, Y = 0.0, N = 0.0;                                 /* tau_wind */

    /* Allocation: tau_u = T_port + T_stbd, tau_r = arm (T_port - T_stbd); each thrust clipped. */
    const double t_port = clip(0.5 * w[VR_thrust_surge_N] + 0.5 * w[VR_moment_yaw_Nm] / arm, t_min, t_max);
    const double t_stbd = clip(0.5 * w[VR_thrust_surge_N] - 0.5 * w[VR_moment_yaw_Nm] / arm, t_min, t_max);
    const double tau_u = t_port + t_stbd;
    const double tau_r = arm * (t_port - t_stbd);

    /* Current and wind from fmi2/sea.h (Fossen 2021, Ch. 10.3 and 10.1): the damping and the
       Coriolis terms act on the velocity relative to the water. */
    if (current) current_in_body(w[VR_current_north], w[VR_current_east], psi, &u_c, &v_c);
    const double u_r = u - u_c, v_r = v - v_c;
    if (wind)
        wind_load(w[VR_wind_speed], w[VR_wind_from], psi, u, v, w[VR_air_density_kgpm3], w[VR_wind_cx],
                  w[VR_wind_cy], w[VR_wind_cn], w[VR_wind_area_front_m2], w[VR_wind_area_side_m2],
                  w[VR_length_overall_m], &X, &Y, &N);

    double f_u = m22 * v_r * r - du * u_r + tau_u;                               /* Eq. 1, surge */
    double f_v = -m11 * u_r * r - dv * v_r - dv2 * fabs(v_r) * v_r;              /* Eq. 1, sway + |v|v */
    double f_r = (m11 - m22) * u_r * v_r - dr * r - dr2 * fabs(r) * r + tau_r;   /* Eq. 1, yaw + |r|r */
    if (wind) {
        f_u += X;
        f_v += Y;
        f_r += N;
    }
    der[VR_surge_mps] = f_u / m11;
    der[VR_sway_mps] = f_v / m22;
    der[VR_yaw_rate_radps] = f_r / m33;
    if (current) {
        der[VR_surge_mps] += r * v_c;
        der[VR_sway_mps] -= r * u_c;
    }
    der[VR_north_m] = u * cos(psi) - v * sin(psi);                                   /* Eq. 1, J(psi) nu */
    der[VR_east_m] = u * sin(psi) + v * cos(psi);                                    /* Eq. 1, J(psi) nu */
    der[VR_heading_rad] = r;                                                         /* Eq. 1, J(psi) nu */
}
