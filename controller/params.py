"""Hull model and controller parameters, validated once at construction.

The hull constants are never copied into the controller: the caller builds a
:class:`HullModel` from the plant's own hull parameters. The controller's gains,
distances and options live in :class:`ControllerParams`, whose field defaults are
the single place where the defaults (the paper's values and the options picked for
the open points) are chosen.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

__all__ = [
    "CentreFeedback",
    "ControllerParams",
    "ControllerParamsError",
    "HullModel",
    "HullModelError",
    "InsideSafeRadius",
    "PRESETS",
    "SigmaNormalisation",
    "SafetyFilter",
    "GainRule",
    "VirtualControl",
    "YawSwitching",
]


class HullModelError(ValueError):
    """A hull coefficient array is missing, mis-shaped, non-finite or not positive."""


class ControllerParamsError(ValueError):
    """A controller parameter is out of range; the message names the field and value."""


class VirtualControl(enum.StrEnum):
    """Which virtual velocity eta_dot^a drives the swarm (Eq. 19)."""

    PRINTED = "printed"
    """Eq. 19 as printed: -k4 (J_s^T e_h - phi); trails a moving target by about n v / k4."""
    FEEDFORWARD = "feedforward"
    """Eq. 19 plus J_s^+ dX_h/dt, which cancels the -e_h^T dX_h/dt term of Eq. 18."""


class CentreFeedback(enum.StrEnum):
    """Which rows of Eq. 19 pull the swarm's centre towards the operator's (the spread row is J_s^T's in both)."""

    TRANSPOSE = "transpose"
    """-k4 J_s^T e_h as printed: each USV is pulled by e_c / n, so the centre error decays at
    k4 / n and a swarm of n trails a moving target by about n v / k4 (12 s of lag at n = 6)."""
    PSEUDO_INVERSE = "pseudo_inverse"
    """The centre rows of J_s^+ (as the feed-forward's): each USV is pulled by the whole e_c, so
    it decays at k4 whatever n; under a task speed limit the centre pull and the spread pull
    are capped each on its own (the stiff spread row would otherwise take the whole cap)."""


class YawSwitching(enum.StrEnum):
    """Switching term of the sliding-mode yaw law (Eq. 28)."""

    SIGN = "sign"
    """sgn(S) as printed; chatters at the step rate."""
    BOUNDARY_LAYER = "boundary_layer"
    """sat(S / boundary_layer_width): linear inside the layer, sgn(S) outside."""


class InsideSafeRadius(enum.StrEnum):
    """What the barriers of Eqs. 9 and 12 do once a distance drops to the safe radius r."""

    VANISH = "vanish"
    """As printed: min(0, .) is 0 for d <= r, so the repulsion disappears inside r."""
    CLAMP = "clamp"
    """For d < r + clamp_margin_m the barrier gradient is the one at r + clamp_margin_m
    (same direction), so a step that crosses r keeps the largest repulsion."""


class SigmaNormalisation(enum.StrEnum):
    """Which normalisation the spread task variable sigma uses (Eq. 5), hence what sigma_d means."""

    PRINTED = "printed"
    """sigma = (1/n^2) sum |p_i - pbar|^2 as printed: sigma_d = R^2 / n for an RMS radius R, and
    the dispersion field shifts the settled sigma by k3 n^3 / 2, so the spread grows with n."""
    MEAN_SQUARE = "mean_square"
    """sigma = (1/n) sum |p_i - pbar|^2, the squared RMS radius: sigma_d = R^2 for any n, and the
    settled offset k3 n^2 / 2 stays small beside R^2."""


class SafetyFilter(enum.StrEnum):
    """The safety layer between the task layer and the allocation (controller.safety, docs/safety.md)."""

    BRAKING_BARRIER = "braking_barrier"
    """The braking-distance barrier (S1-S7) caps each USV's surge force so that every pair and
    every USV-obstacle pair keeps dh/dt >= -safety_alpha h; full reverse thrust where it cannot."""
    OFF = "off"
    """No safety layer: the paper's controller (and the project's results before the layer)."""


class GainRule(enum.StrEnum):
    """Where the yaw-law gains (lam, k6, boundary layer, zeta, omega) of each USV come from."""

    GIVEN = "given"
    """The fields as given, one set for the fleet (the paper's values by default)."""
    FROM_HULL = "from_hull"
    """The fields are the gains for the paper's 13 m hull; each USV's are derived from them by
    its hull's time constants m33/dr and m11/du (controller.gains, G1-G4). The paper's hull
    gets the fields exactly (for a step up to 25 ms)."""


#: Named sets of field values: `ControllerParams.from_preset` starts from one, a scenario
#: selects one with ``[controller] preset = NAME``. Fields not named keep their defaults.
PRESETS: Mapping[str, Mapping[str, Any]] = MappingProxyType({
    # The law exactly as printed (with the Eq. 30 derivation fix, which any working
    # implementation needs): none of the project's six additions.
    "paper-printed": MappingProxyType({
        "virtual_control": VirtualControl.PRINTED,
        "yaw_switching": YawSwitching.SIGN,
        "inside_safe_radius": InsideSafeRadius.VANISH,
        "task_speed_limit_mps": None,
        "safety_filter": SafetyFilter.OFF,
        "obstacle_circulation": 0.0,
        "centre_feedback": CentreFeedback.TRANSPOSE,
    }),
})


def _positive_array(name: str, value: Any) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.ndim != 1 or arr.size == 0:
        raise HullModelError(
            f"HullModel.{name} must be a non-empty 1-D array, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)) or not np.all(arr > 0.0):
        raise HullModelError(f"HullModel.{name} must be positive and finite, got {arr.tolist()}")
    arr.flags.writeable = False
    return arr


@dataclasses.dataclass(frozen=True)
class HullModel:
    """Diagonal inertia and linear damping of each USV (Eq. 1), one entry per USV.

    Attributes
    ----------
    m11, m22 : ndarray, shape (n,)
        Surge and sway mass including added mass [kg].
    m33 : ndarray, shape (n,)
        Yaw moment of inertia including added inertia [kg m^2].
    du, dv : ndarray, shape (n,)
        Linear surge and sway damping [kg/s].
    dr : ndarray, shape (n,)
        Linear yaw damping [kg m^2/s].
    tau_u_max_n, tau_r_max_nm : ndarray, shape (n,), or None
        Each USV's own saturation of surge force [N] and yaw moment [N m]; None means
        the fleet's ControllerParams values. Read them through `surge_limit` and `yaw_limit`.
    """

    m11: np.ndarray
    m22: np.ndarray
    m33: np.ndarray
    du: np.ndarray
    dv: np.ndarray
    dr: np.ndarray
    tau_u_max_n: np.ndarray | None = None
    tau_r_max_nm: np.ndarray | None = None

    def __post_init__(self) -> None:
        shape = None
        for field in dataclasses.fields(self):
            if getattr(self, field.name) is None and field.default is None:
                continue
            arr = _positive_array(field.name, getattr(self, field.name))
            if shape is None:
                shape = arr.shape
            elif arr.shape != shape:
                raise HullModelError(
                    f"HullModel.{field.name} has shape {arr.shape}, expected {shape} like m11"
                )
            object.__setattr__(self, field.name, arr)

    @property
    def n(self) -> int:
        """Number of USVs described."""
        return self.m11.shape[0]

    def surge_limit(self, params: ControllerParams) -> np.ndarray:
        """|tau_u| bound of each USV [N]: its own, else the fleet's `params.tau_u_max_n`."""
        return np.full(self.n, params.tau_u_max_n) if self.tau_u_max_n is None else self.tau_u_max_n

    def yaw_limit(self, params: ControllerParams) -> np.ndarray:
        """|tau_r| bound of each USV [N m]: its own, else the fleet's `params.tau_r_max_nm`."""
        return np.full(self.n, params.tau_r_max_nm) if self.tau_r_max_nm is None else self.tau_r_max_nm

    @classmethod
    def uniform(
        cls, n: int, *, m11: float, m22: float, m33: float, du: float, dv: float, dr: float
    ) -> HullModel:
        """Hull model of n identical USVs."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise HullModelError(f"HullModel.uniform: n must be a positive integer, got {n!r}")
        values = dict(m11=m11, m22=m22, m33=m33, du=du, dv=dv, dr=dr)
        return cls(**{k: np.full(n, v, dtype=float) for k, v in values.items()})


_POSITIVE_FIELDS = (
    "k1", "k2", "k3", "k4", "k6", "lam", "zeta", "omega",
    "obstacle_avoid_radius_m", "obstacle_safe_radius_m", "usv_avoid_radius_m", "usv_safe_radius_m",
    "tau_u_max_n", "tau_r_max_nm", "boundary_layer_width", "clamp_margin_m",
    "safety_alpha", "safety_margin_m", "safety_ship_lead_s", "safety_ship_buffer_m", "safety_evasion_speed_mps",
)  # fmt: skip
_OPTION_FIELDS = {
    "virtual_control": VirtualControl,
    "yaw_switching": YawSwitching,
    "inside_safe_radius": InsideSafeRadius,
    "sigma_normalisation": SigmaNormalisation,
    "centre_feedback": CentreFeedback,
    "safety_filter": SafetyFilter,
    "gains": GainRule,
}


def _is_real(value: Any) -> bool:
    real = isinstance(value, (int, float, np.integer, np.floating))
    return real and not isinstance(value, (bool, np.bool_))


@dataclasses.dataclass(frozen=True)
class ControllerParams:
    """Gains, distances, actuator limits and options of the swarm controller.

    Defaults are the paper's simulation values; the options default to the choices made
    for the points the paper leaves open (see the option enums). This class is the only
    place those defaults are set.

    Attributes
    ----------
    k1, k2, k3 : float
        Weights of the obstacle, inner-USV and dispersion fields (Remark 1).
    k4 : float
        Virtual-control gain (Eq. 19) [1/s per unit of the task error].
    k5 : float or None
        Velocity-error gain (Eq. 21) [1/s]; None means 1/(4 k4), the value that
        completes the square in Eq. 22. Read it through :attr:`k5_value`.
    k6 : float
        Switching gain of the yaw law (Eq. 28) [rad/s^2].
    lam : float
        Slope of the sliding surface (Eq. 26) [1/s].
    zeta, omega : float
        Heading filter gains (Eq. 31) [1/s, 1/s^2].
    obstacle_avoid_radius_m, obstacle_safe_radius_m : float
        Default R_o and r_o (Eq. 9) [m], for obstacles whose radii are not given.
    usv_avoid_radius_m, usv_safe_radius_m : float
        R_r and r_r (Eq. 12) [m].
    tau_u_max_n, tau_r_max_nm : float
        Saturation of surge force [N] and yaw moment [N m].
    virtual_control, yaw_switching, inside_safe_radius : enum or its string value
        Options for the open points; strings are converted to the enum.
    boundary_layer_width : float
        Width of the boundary layer on S [rad/s]; used by YawSwitching.BOUNDARY_LAYER.
    clamp_margin_m : float
        Distance above r at which the CLAMP barrier gradient is frozen [m]; must stay
        below R - r of both barriers.
    task_speed_limit_mps : float or None
        Cap on each USV's task velocity -k4 (J_s^T e_h - k3 phi_d), the part of Eq. 19
        that pulls towards the operator's task [m/s] (under CentreFeedback.PSEUDO_INVERSE on its
        centre pull and on its spread pull, each on its own); the barrier terms are never capped,
        so avoidance keeps its priority. None is the printed law (no cap). A project
        addition: far from the task the printed pull grows with the cube of the spread and
        drives USVs into each other faster than the barriers can stop them.
    sigma_normalisation : SigmaNormalisation or its string value
        1/n^2 (the print) or 1/n in the spread task variable sigma and its row of J_s.
    centre_feedback : CentreFeedback or its string value
        The centre rows of Eq. 19's task pull: J_s^T's (the print, decaying at k4 / n) or
        J_s^+'s (decaying at k4 for any n), a project addition (docs/paper-reproduction.md).
    safety_filter : SafetyFilter or its string value
        The safety layer (docs/safety.md); "off" gives the controller without it, exactly.
    safety_alpha : float
        Class-K gain of the barrier condition dh/dt >= -safety_alpha h [1/s] (S6).
    safety_margin_m : float
        Distance added to r_r and r_o inside the barrier h (S4) [m]; separations and
        clearances are still judged against r_r and r_o themselves.
    safety_ship_lead_s : float
        Time added to a USV's run out of a moving ship's corridor before it starts (S11): the
        turn onto the escape heading and the speed-up [s].
    safety_ship_buffer_m : float
        Width added to r_o + safety_margin_m on each side of a ship's corridor (S9): the
        sway and overshoot of the escape [m].
    safety_evasion_speed_mps : float
        Speed of the escape velocity square to a ship's track (S12) [m/s]; within the hull's reach.
    obstacle_circulation : float
        Gain of the circulation round static obstacles (C1, controller.potentials), >= 0:
        each pair's repulsion turned by 90 deg towards the target's side, times this. 0 (the
        default) is the printed gradient field, which holds a swarm behind an obstacle that
        stands between it and its target. An option, not a default: at 1.0 it frees that
        swarm but spoils mixed_fleet (docs/paper-reproduction.md).
    gains : GainRule or its string value
        "given": lam, k6, boundary_layer_width, zeta, omega as they are, for every USV;
        "from_hull": those are the paper's hull's, and each USV's follow from its M and D.
    """

    k1: float = 20.0
    k2: float = 5.0
    k3: float = 0.1
    k4: float = 0.5
    k5: float | None = None
    k6: float = 2.0
    lam: float = 0.2
    zeta: float = 10.0
    omega: float = 20.0
    obstacle_avoid_radius_m: float = 50.0
    obstacle_safe_radius_m: float = 25.0
    usv_avoid_radius_m: float = 20.0
    usv_safe_radius_m: float = 10.0
    tau_u_max_n: float = 1.0e6
    tau_r_max_nm: float = 1.0e9
    # Open points, to be tuned by the lead: change the defaults here and nowhere else.
    virtual_control: VirtualControl = VirtualControl.FEEDFORWARD
    yaw_switching: YawSwitching = YawSwitching.BOUNDARY_LAYER
    boundary_layer_width: float = 0.1
    inside_safe_radius: InsideSafeRadius = InsideSafeRadius.CLAMP
    clamp_margin_m: float = 0.5
    task_speed_limit_mps: float | None = 5.0
    sigma_normalisation: SigmaNormalisation = SigmaNormalisation.PRINTED
    centre_feedback: CentreFeedback = CentreFeedback.PSEUDO_INVERSE
    safety_filter: SafetyFilter = SafetyFilter.BRAKING_BARRIER
    safety_alpha: float = 1.0
    safety_margin_m: float = 0.5
    safety_ship_lead_s: float = 5.0
    safety_ship_buffer_m: float = 5.0
    safety_evasion_speed_mps: float = 5.0
    obstacle_circulation: float = 0.0
    gains: GainRule = GainRule.GIVEN

    def __post_init__(self) -> None:
        for name in _POSITIVE_FIELDS:
            value = getattr(self, name)
            if not _is_real(value) or not math.isfinite(value) or value <= 0:
                raise ControllerParamsError(
                    f"ControllerParams.{name} must be a positive finite number, got {value!r}"
                )
            object.__setattr__(self, name, float(value))
        if self.task_speed_limit_mps is not None:
            value = self.task_speed_limit_mps
            if not _is_real(value) or not math.isfinite(value) or value <= 0:
                raise ControllerParamsError(
                    f"ControllerParams.task_speed_limit_mps must be None or a positive finite number, got {value!r}"
                )
            object.__setattr__(self, "task_speed_limit_mps", float(value))
        value = self.obstacle_circulation
        if not _is_real(value) or not math.isfinite(value) or value < 0:
            raise ControllerParamsError(
                f"ControllerParams.obstacle_circulation must be a finite number >= 0, got {value!r}"
            )
        object.__setattr__(self, "obstacle_circulation", float(value))
        if self.k5 is not None:
            if not _is_real(self.k5) or not math.isfinite(self.k5) or self.k5 <= 0:
                raise ControllerParamsError(
                    f"ControllerParams.k5 must be None or a positive finite number, got {self.k5!r}"
                )
            object.__setattr__(self, "k5", float(self.k5))
        for name, kind in _OPTION_FIELDS.items():
            value = getattr(self, name)
            try:
                object.__setattr__(self, name, kind(value))
            except ValueError:
                allowed = ", ".join(repr(m.value) for m in kind)
                raise ControllerParamsError(
                    f"ControllerParams.{name} must be one of {allowed}, got {value!r}"
                ) from None
        for safe, avoid in (
            ("obstacle_safe_radius_m", "obstacle_avoid_radius_m"),
            ("usv_safe_radius_m", "usv_avoid_radius_m"),
        ):
            r, big_r = getattr(self, safe), getattr(self, avoid)
            if r >= big_r:
                raise ControllerParamsError(
                    f"ControllerParams.{safe} = {r!r} must be smaller than {avoid} = {big_r!r}"
                )
            if r + self.clamp_margin_m >= big_r:
                raise ControllerParamsError(
                    f"ControllerParams.clamp_margin_m = {self.clamp_margin_m!r} must be smaller than "
                    f"{avoid} - {safe} = {big_r - r!r}"
                )

    @property
    def barrier_clamp_margin_m(self) -> float:
        """The margin the barriers take (controller.potentials): clamp_margin_m under CLAMP, 0 under
        VANISH, whose printed barrier and gradient are already 0 at d = r."""
        return self.clamp_margin_m if self.inside_safe_radius is InsideSafeRadius.CLAMP else 0.0

    @property
    def k5_value(self) -> float:
        """k5 in use: the given value, or 1/(4 k4) when k5 is None."""
        return 1.0 / (4.0 * self.k4) if self.k5 is None else self.k5

    @classmethod
    def from_preset(cls, preset: str, **values: Any) -> ControllerParams:
        """The fields of `PRESETS[preset]`, overridden by `values`."""
        if preset not in PRESETS:
            known = ", ".join(repr(name) for name in PRESETS)
            raise ControllerParamsError(f"ControllerParams preset must be one of {known}, got {preset!r}")
        return cls(**{**PRESETS[preset], **values})

    @property
    def preset(self) -> str | None:
        """The preset whose every field this controller has, None if none."""
        for name, fields in PRESETS.items():
            if all(getattr(self, key) == value for key, value in fields.items()):
                return name
        return None

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> ControllerParams:
        """Build from a mapping (e.g. a scenario's table), refusing unknown keys by name."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ControllerParamsError(f"unknown ControllerParams field(s): {', '.join(unknown)}")
        return cls(**values)
