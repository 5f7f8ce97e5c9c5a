/*
 * Current and wind on a 3-DOF surface hull, shared by every hull model of fmu_build (Fossen,
 * Handbook of Marine Craft Hydrodynamics and Motion Control, 2nd ed., 2021): the current's
 * velocity in the body frame (Ch. 10.3, a current constant in NED) and the wind load from the
 * relative wind (Ch. 10.1). usv3dof/README.md has the equations. A model calls them only when
 * the disturbance is there, so that without it its arithmetic is Eq. 1's, operation for operation.
 */
#ifndef SEA_H
#define SEA_H

#include <math.h>

/* nu_c = (u_c, v_c): the current (north, east) over ground seen in the body frame at heading psi. */
static void current_in_body(double north, double east, double psi, double *u_c, double *v_c)
{
    *u_c = north * cos(psi) + east * sin(psi);
    *v_c = -north * sin(psi) + east * cos(psi);
}

/* tau_wind = (X, Y, N) of the wind of `speed` coming from `from` on a hull at heading psi moving at
   (u, v): the relative wind, its angle of attack gamma_rw and dynamic pressure q = rho_a V_rw^2 / 2. */
static void wind_load(double speed, double from, double psi, double u, double v, double rho_a, double c_x,
                      double c_y, double c_n, double area_front, double area_side, double length,
                      double *X, double *Y, double *N)
{
    /* The wind blows towards from + pi: its body-frame velocity is -V_w (cos, sin)(from - psi). */
    const double u_rw = u + speed * cos(from - psi);
    const double v_rw = v + speed * sin(from - psi);
    const double gamma_rw = -atan2(v_rw, u_rw);
    const double q = 0.5 * rho_a * (u_rw * u_rw + v_rw * v_rw);
    *X = q * -c_x * cos(gamma_rw) * area_front;
    *Y = q * c_y * sin(gamma_rw) * area_side;
    *N = q * c_n * sin(2.0 * gamma_rw) * area_side * length;
}

#endif
