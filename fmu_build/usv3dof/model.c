/*
 * Eq. 1 of the paper in components (README.md beside this file):
 *   eta' = J(psi) nu,  M nu' = -C(nu) nu - D nu + tau.
 * w[] holds every variable by value reference, with the RK4 stage's state in
 * the state slots; der[VR_s] receives ds/dt for each state s.
 */
#include <math.h>

#include "model.h"

void model_derivatives(const double w[], double der[])
{
    const double m11 = w[VR_m11], m22 = w[VR_m22], m33 = w[VR_m33]; /* Eq. 1, M */
    const double du = w[VR_du], dv = w[VR_dv], dr = w[VR_dr];       /* Eq. 1, D */
    const double psi = w[VR_psi];                                     /* Eq. 1, eta */
    const double u = w[VR_u], v = w[VR_v], r = w[VR_r];               /* Eq. 1, nu */

    der[VR_u] = (m22 * v * r - du * u + w[VR_tau_u]) / m11;          /* Eq. 1, surge */
    der[VR_v] = (-m11 * u * r - dv * v + w[VR_tau_v]) / m22;         /* Eq. 1, sway */
    der[VR_r] = ((m11 - m22) * u * v - dr * r + w[VR_tau_r]) / m33;  /* Eq. 1, yaw */
    der[VR_x] = u * cos(psi) - v * sin(psi);                          /* Eq. 1, J(psi) nu, north */
    der[VR_y] = u * sin(psi) + v * cos(psi);                          /* Eq. 1, J(psi) nu, east */
    der[VR_psi] = r;                                                  /* Eq. 1, J(psi) nu, heading */
}
