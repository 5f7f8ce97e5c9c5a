"""Yaw-law gains for a hull other than the paper's (G1-G4), derived from its M and D.

The yaw law (Eqs. 26-31) inverts the hull's yaw row exactly, so its closed loop does not
depend on the hull; what does is how much moment that loop asks for. A hull whose
natural time constants are a fraction s of the paper's hull's is asked for the paper's
manoeuvre played s times faster by rates scaled by 1/s and accelerations by 1/s^2: under
Froude similarity (lengths x L, times x sqrt(L)) that is the paper's run scaled, and the
moments asked scale like the hull's (x L^4), so the paper's saturation margin carries over.
The reasoning and its limits: docs/scenarios.md, "Limits and gains for a new hull".

- (G1) time ratios s_r = (m33/dr) / (m33/dr)_paper, s_u = (m11/du) / (m11/du)_paper.
- (G2) step floor s_min = rho dt / RHO_DT_MAX, rho the fastest rate of the given gains: no
  scaled rate is faster than RHO_DT_MAX per step, where the zero-order hold stays benign.
- (G3) the sliding surface and switching (lam, k6, boundary layer) follow the yaw ratio
  max(s_r, s_min); the heading filter (zeta, omega) the slower of yaw and surge,
  max(s_r, s_u, s_min), since the heading it smooths turns with the surge force's direction.
- (G4) rates x 1/s, accelerations x 1/s^2: lam, boundary layer, zeta by 1/s; k6, omega by 1/s^2.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .params import ControllerParams, GainRule, HullModel

__all__ = ["PAPER_HULL", "RHO_DT_MAX", "YawGains", "fastest_rate", "hull_time_ratios", "step_floor",
           "yaw_gains"]

#: The paper's 13 m hull (Sec. 5), the one the given gains were tuned for [kg, kg m^2, kg/s, kg m^2/s].
PAPER_HULL = {"m11": 120.0e3, "m33": 636.0e5, "du": 215.0e2, "dr": 802.0e4}
#: Largest rate x step of a derived gain: half the explicit-Euler limit of 2, so S decays
#: without alternating sign from one step to the next.
RHO_DT_MAX = 0.5


@dataclasses.dataclass(frozen=True)
class YawGains:
    """The gains of Eqs. 26-31 in use: floats (one set for the fleet) or arrays of shape (n,)."""

    lam: np.ndarray | float
    k6: np.ndarray | float
    boundary_layer_width: np.ndarray | float
    zeta: np.ndarray | float
    omega: np.ndarray | float


def hull_time_ratios(hull: HullModel) -> tuple[np.ndarray, np.ndarray]:
    """(G1) s_r = (m33/dr)/(m33/dr)_paper and s_u = (m11/du)/(m11/du)_paper of each USV."""
    yaw = (hull.m33 / hull.dr) / (PAPER_HULL["m33"] / PAPER_HULL["dr"])
    surge = (hull.m11 / hull.du) / (PAPER_HULL["m11"] / PAPER_HULL["du"])
    return yaw, surge


def fastest_rate(params: ControllerParams) -> float:
    """The fastest rate of the given yaw gains [1/s]: lam, k6/boundary layer, the filter's fastest pole."""
    disc = params.zeta ** 2 - 4.0 * params.omega
    pole = (params.zeta + math.sqrt(disc)) / 2.0 if disc >= 0.0 else math.sqrt(params.omega)
    return max(params.lam, params.k6 / params.boundary_layer_width, pole)


def step_floor(params: ControllerParams, dt: float) -> float:
    """(G2) s_min = rho dt / RHO_DT_MAX: the time ratio below which a scaled rate passes RHO_DT_MAX per step."""
    return fastest_rate(params) * dt / RHO_DT_MAX


def yaw_gains(hull: HullModel, params: ControllerParams, dt: float) -> YawGains:
    """(G3, G4) The yaw-law gains: `params`' own, or for "from_hull" scaled by each USV's time ratio."""
    if params.gains is GainRule.GIVEN:
        return YawGains(params.lam, params.k6, params.boundary_layer_width, params.zeta, params.omega)
    s_r, s_u = hull_time_ratios(hull)
    s_min = step_floor(params, dt)
    s_yaw = np.maximum(s_r, s_min)
    s_filter = np.maximum(np.maximum(s_r, s_u), s_min)
    return YawGains(lam=params.lam / s_yaw, k6=params.k6 / s_yaw ** 2,
                    boundary_layer_width=params.boundary_layer_width / s_yaw,
                    zeta=params.zeta / s_filter, omega=params.omega / s_filter ** 2)
