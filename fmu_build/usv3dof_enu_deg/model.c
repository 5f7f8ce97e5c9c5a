/*
 * Eq. 1 of the paper in ENU earth axes, a body y axis to port (z up) and degrees
 * (README.md beside this file). Mirroring the body y axis maps Eq. 1 onto itself
 * (v, r, tau_v, tau_r change sign together), so the equations keep their form;
 * only the heading and yaw rate are converted between degrees and radians.
 */
#include <math.h>

#include "model.h"

/* C99 has no M_PI. */
static const double RAD_PER_DEG = 3.14159265358979323846 / 180.0;

void model_derivatives(const double w[], double der[])
{
    const double m11 = w[VR_mass_surge], m22 = w[VR_mass_sway], m33 = w[VR_inertia_yaw]; /* Eq. 1, M */
    const double du = w[VR_damping_surge], dv = w[VR_damping_sway], dr = w[VR_damping_yaw]; /* Eq. 1, D */
    const double psi = w[VR_heading_deg] * RAD_PER_DEG;                      /* heading from east [rad] */
    const double u = w[VR_speed_surge], v = w[VR_speed_sway_port];           /* Eq. 1, nu, y to port */
    const double r = w[VR_yaw_rate_dps] * RAD_PER_DEG;                       /* Eq. 1, nu, [rad/s] ccw */

    der[VR_speed_surge] = (m22 * v * r - du * u + w[VR_force_surge]) / m11;                /* Eq. 1, surge */
    der[VR_speed_sway_port] = (-m11 * u * r - dv * v + w[VR_force_sway_port]) / m22;       /* Eq. 1, sway */
    der[VR_yaw_rate_dps] = ((m11 - m22) * u * v - dr * r + w[VR_moment_yaw_ccw]) / m33 / RAD_PER_DEG; /* yaw */
    der[VR_east] = u * cos(psi) - v * sin(psi);   /* Eq. 1, J(psi) nu, east */
    der[VR_north] = u * sin(psi) + v * cos(psi);  /* Eq. 1, J(psi) nu, north */
    der[VR_heading_deg] = w[VR_yaw_rate_dps];     /* Eq. 1, J(psi) nu, heading [deg/s] */
}
