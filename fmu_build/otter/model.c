/*
 * Fossen's Otter USV in surge, sway and yaw: Eq. 1 of the paper plus quadratic
 * sway and yaw damping, driven by two propellers whose thrust is clipped
 * (README.md beside this file). Inputs are held over a step, so the clipping is
 * the same at every RK4 stage.
 */
#include <math.h>

#include "model.h"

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

    /* Allocation: tau_u = T_port + T_stbd, tau_r = arm (T_port - T_stbd); each thrust clipped. */
    const double t_port = clip(0.5 * w[VR_thrust_surge_N] + 0.5 * w[VR_moment_yaw_Nm] / arm, t_min, t_max);
    const double t_stbd = clip(0.5 * w[VR_thrust_surge_N] - 0.5 * w[VR_moment_yaw_Nm] / arm, t_min, t_max);
    const double tau_u = t_port + t_stbd;
    const double tau_r = arm * (t_port - t_stbd);

    der[VR_surge_mps] = (m22 * v * r - du * u + tau_u) / m11;                        /* Eq. 1, surge */
    der[VR_sway_mps] = (-m11 * u * r - dv * v - dv2 * fabs(v) * v) / m22;            /* Eq. 1, sway + |v|v */
    der[VR_yaw_rate_radps] = ((m11 - m22) * u * v - dr * r - dr2 * fabs(r) * r + tau_r) / m33; /* yaw + |r|r */
    der[VR_north_m] = u * cos(psi) - v * sin(psi);                                   /* Eq. 1, J(psi) nu */
    der[VR_east_m] = u * sin(psi) + v * cos(psi);                                    /* Eq. 1, J(psi) nu */
    der[VR_heading_rad] = r;                                                         /* Eq. 1, J(psi) nu */
}
