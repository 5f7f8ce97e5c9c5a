"""Three-layer swarm controller of the paper, as pure functions over arrays of the whole swarm.

Layers and modules:

- :mod:`controller.teleop`: tele-operated task layer, X_s, J_s, J_s^+, e_h (Eqs. 3-8);
- :mod:`controller.potentials`: autonomous task layer, barrier and dispersion
  potentials and fields combined per Remark 1 (Eqs. 9-16);
- :mod:`controller.allocation`: virtual control, preliminary input tau', heading
  filter, sliding-mode yaw moment and saturation (Eqs. 17-31);
- :mod:`controller.safety`: the safety layer, a braking-distance barrier on the surge
  force between the task layer and the allocation (S1-S8, docs/safety.md);
- :mod:`controller.law`: the compiled law, every layer in one call, and its arguments;
- :mod:`controller.swarm`: the controller's state, :func:`control_step`, and :class:`ControlStep`
  (the same with the fleet's arguments packed once for a run);
- :mod:`controller.evasion`: ship evasion, the safety layer's steering (S9-S16);
- :mod:`controller.gains`: the yaw-law gains of a hull other than the paper's (G1-G4);
- :mod:`controller.params`: hull model and validated parameters with the defaults;
- :mod:`controller.neighbours`: the pair searches (every pair for a small swarm, a grid beyond).

The equations are compiled with numba (controller._jit): the first call of a process loads
them from the on-disk cache, or compiles them when it is empty or stale.

Units are SI, frames NED (x north, y east, psi from north towards east). Arrays:
positions p (n, 2), poses eta (n, 3) = (x, y, psi), body velocities nu (n, 3) = (u, v, r).
"""

from .allocation import (
    allocated_body_force,
    earth_velocity,
    filter_transition,
    force_angle,
    heading_filter_acceleration,
    heading_filter_advance,
    heading_filter_step,
    preliminary_input,
    saturate,
    sliding_surface,
    switching_term,
    task_speed_limit_correction,
    velocity_error,
    virtual_control,
    wrap_angle,
    yaw_moment,
)
from .gains import YawGains, hull_time_ratios, yaw_gains
from .params import (
    CentreFeedback,
    ControllerParams,
    ControllerParamsError,
    GainRule,
    HullModel,
    HullModelError,
    InsideSafeRadius,
    PRESETS,
    SigmaNormalisation,
    SafetyFilter,
    VirtualControl,
    YawSwitching,
)
from .neighbours import NeighbourSearch, obstacle_pairs_within, usv_pairs_within
from .potentials import (
    AuxiliaryField,
    auxiliary_field,
    barrier_gradient_factor,
    barrier_potential,
    combined_auxiliary_field,
    combined_potential,
    dispersion_field,
    dispersion_potential,
    obstacle_field,
    obstacle_potential,
    usv_field,
    usv_potential,
)
from .safety import (
    SafetyResult,
    barrier_rate,
    braking_distance,
    braking_distance_slope,
    braking_reach,
    braking_reach_rate,
    candidate_pairs,
    candidate_usv_pairs,
    heading_components,
    pair_cutoff_m,
    pair_reach_m,
    safety_barrier,
    safety_constraints,
    safety_filter,
    safety_layer,
    surge_correction,
    usv_reach_terms,
)
from .law import control_law
from .swarm import (ControlOutput, ControlStep, FilterState, NonFiniteState, TaskCommand, control_step,
                    initial_filter_state, warm_up)
from .teleop import (
    SwarmCollapsedError,
    apply_task_jacobian_pinv,
    apply_task_jacobian_transpose,
    sigma_divisor,
    swarm_task_state,
    task_error,
    task_jacobian,
    task_jacobian_pinv,
    task_pull,
)

__all__ = [
    "AuxiliaryField",
    "CentreFeedback",
    "ControlOutput",
    "ControlStep",
    "ControllerParams",
    "ControllerParamsError",
    "FilterState",
    "GainRule",
    "HullModel",
    "HullModelError",
    "InsideSafeRadius",
    "NeighbourSearch",
    "NonFiniteState",
    "PRESETS",
    "SigmaNormalisation",
    "SafetyFilter",
    "SafetyResult",
    "SwarmCollapsedError",
    "TaskCommand",
    "VirtualControl",
    "YawGains",
    "YawSwitching",
    "allocated_body_force",
    "apply_task_jacobian_pinv",
    "apply_task_jacobian_transpose",
    "auxiliary_field",
    "barrier_gradient_factor",
    "barrier_potential",
    "barrier_rate",
    "braking_distance",
    "braking_distance_slope",
    "braking_reach",
    "braking_reach_rate",
    "candidate_pairs",
    "candidate_usv_pairs",
    "pair_cutoff_m",
    "pair_reach_m",
    "combined_auxiliary_field",
    "combined_potential",
    "control_law",
    "control_step",
    "dispersion_field",
    "dispersion_potential",
    "earth_velocity",
    "filter_transition",
    "force_angle",
    "heading_filter_acceleration",
    "heading_filter_advance",
    "heading_components",
    "heading_filter_step",
    "hull_time_ratios",
    "initial_filter_state",
    "obstacle_field",
    "obstacle_pairs_within",
    "obstacle_potential",
    "preliminary_input",
    "safety_barrier",
    "safety_constraints",
    "safety_filter",
    "safety_layer",
    "surge_correction",
    "saturate",
    "sigma_divisor",
    "sliding_surface",
    "swarm_task_state",
    "switching_term",
    "task_error",
    "task_jacobian",
    "task_jacobian_pinv",
    "task_pull",
    "usv_field",
    "usv_pairs_within",
    "usv_reach_terms",
    "usv_potential",
    "task_speed_limit_correction",
    "velocity_error",
    "virtual_control",
    "wrap_angle",
    "yaw_gains",
    "warm_up",
    "yaw_moment",]
