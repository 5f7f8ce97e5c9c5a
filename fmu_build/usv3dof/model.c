/*
 * Eq. 1 of the paper in components (README.md beside this file):
 *   eta' = J(psi) nu,  M nu_r' = -C(nu_r) nu_r - D nu_r + tau + tau_wind,
 * with nu_r = nu - nu_c the velocity relative to the water (Fossen 2021, Ch. 10.3: for a
 * current constant in NED, nu_c' = (r v_c, -r u_c, 0)) and tau_wind the wind load of the
 * relative wind (Ch. 10.1). Without current and wind it is Eq. 1 as printed, operation for
 * operation: the disturbance terms are only added when they are there.
 * w[] holds every variable by value reference, with the RK4 stage's state in
 * the state slots; der[VR_s] receives ds/dt for each state s.
 */
#include <math.h>

#include "model.h"
#include "sea.h"

void model_derivatives(const double w[], double der[])
{
    const double m11 = w[VR_m11], m22 = w[VR_m22], m33 = w[VR_m33]; /* Eq. 1, M */
    const double du = w[VR_du], dv = w[VR_dv], dr = w[VR_dr];       /* Eq. 1, D */
    const double psi = w[VR_psi];                                     /* Eq. 1, eta */
    const double u = w[VR_u], v = w[VR_v], r = w[VR_r];               /* Eq. 1, nu */
    const int current = w[VR_current_north] != 0.0 || w[VR_current_east] != 0.0;
    const int wind = w[VR_wind_speed] != 0.0;
    double u_c = 0.0, v_c = 0.0;                                      /* nu_c, body frame */
    double X = 0.0, Y = 0.0, N = 0.0;                                 /* tau_wind */

    if (current) current_in_body(w[VR_current_north], w[VR_current_east], psi, &u_c, &v_c);
    const double u_r = u - u_c, v_r = v - v_c;                        /* nu_r */
    if (wind)
        wind_load(w[VR_wind_speed], w[VR_wind_from], psi, u, v, w[VR_air_density], w[VR_wind_cx], w[VR_wind_cy],
                  w[VR_wind_cn], w[VR_wind_area_front], w[VR_wind_area_side], w[VR_length_overall], &X, &Y, &N);

    double f_u = m22 * v_r * r - du * u_r + w[VR_tau_u];              /* Eq. 1, surge */
    double f_v = -m11 * u_r * r - dv * v_r + w[VR_tau_v];             /* Eq. 1, sway */
    double f_r = (m11 - m22) * u_r * v_r - dr * r + w[VR_tau_r];      /* Eq. 1, yaw */
    if (wind) {
        f_u += X;
        f_v += Y;
        f_r += N;
    }
    der[VR_u] = f_u / m11;
    der[VR_v] = f_v / m22;
    der[VR_r] = f_r / m33;
    if (current) {
        der[VR_u] += r * v_c;
        der[VR_v] -= r * u_c;
    }
    der[VR_x] = u * cos(psi) - v * sin(psi);                          /* Eq. 1, J(psi) nu, north */
    der[VR_y] = u * sin(psi) + v * cos(psi);                          /* Eq. 1, J(psi) nu, east */
    der[VR_psi] = r;                                                  /* Eq. 1, J(psi) nu, heading */
}
