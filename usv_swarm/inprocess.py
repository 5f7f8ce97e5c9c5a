"""Plants, controller and scenario stepped in one process at the scenario's communication step."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from fmpy import read_model_description

from controller import NonFiniteState, warm_up
from plants import CompositePlant, FmuPlant, Plant, PlantError
from plants.environment import Environment
from plants.fmu_exporters import embedded_python
from plants.process import ProcessPlant
from usv_swarm.loop import SwarmController
from usv_swarm.results import ResultsWriter
from usv_swarm.results.mcap import FoxgloveOutput, foxglove_output
from usv_swarm.results.process import ResultsProcess, can_fork
from usv_swarm.results.steps import MetricsOnly
from usv_swarm.results.options import wants_parquet
from usv_swarm.scenario import HullSpec, Scenario, scenario_to_dict


def _fmu_plant(hull: HullSpec, ids: tuple[int, ...], environment: Environment | None) -> Plant:
    """The hull's plant, in `environment` where the FMU takes it; in a process of its own when its FMU
    embeds Python (`plants.process`: without the environment, `Scenario.environment.ignored_by` says so)."""
    path = hull.fmu_path()
    kwargs = dict(interface=hull.interface, parameter_values=hull.parameters, controller_model=hull.model,
                  tau_limits=(hull.tau_u_max_n, hull.tau_r_max_nm))
    reason = embedded_python(path, read_model_description(str(path), validate=False))
    if reason is not None:
        return ProcessPlant(path, ids, reason=f"the FMU embeds Python: {reason}", **kwargs)
    return FmuPlant(path, ids, environment=environment, **kwargs)


def _results_writer(out_dir, scenario_document: dict, usv_safe_radius_m: float, *, parquet: bool,
                    foxglove: FoxgloveOutput | None):
    """The run's results writer: in a process of its own where this process may fork one (`usv_swarm.results.process`;
    not in a study's worker), else on a thread; in the loop's own thread with a live server, which shows each step
    as it is recorded."""
    if foxglove is not None and foxglove.ws is not None:
        return ResultsWriter(out_dir, scenario_document, usv_safe_radius_m, parquet=parquet, foxglove=foxglove)
    if can_fork():
        return ResultsProcess(out_dir, scenario_document, usv_safe_radius_m, parquet=parquet, foxglove=foxglove)
    return ResultsWriter(out_dir, scenario_document, usv_safe_radius_m, parquet=parquet, foxglove=foxglove,
                         background=True)


def make_plant(scenario: Scenario, usv_ids=None) -> Plant:
    """The plant hosting `usv_ids` (default: every USV of the scenario), rows in that order.

    One `FmuPlant` per hull model among them (a `ProcessPlant` for an FMU that embeds
    Python, in this process's mode and in a plant node alike); several are joined in a
    `CompositePlant`.
    """
    ids = scenario.usv_ids if usv_ids is None else tuple(int(i) for i in usv_ids)
    # A calm [environment] leaves the inputs alone: Eq. 1 as printed, bit for bit.
    environment = (scenario.environment.uniform if scenario.environment is not None
                   and not scenario.environment.uniform.is_calm else None)
    groups: dict[str, list[int]] = {}
    for vid in ids:
        groups.setdefault(scenario.hull_of(vid).name, []).append(vid)
    if len(groups) == 1:
        (name, members), = groups.items()
        return _fmu_plant(scenario.hulls[name], tuple(members), environment)
    parts = []
    try:
        for name, members in groups.items():
            parts.append(_fmu_plant(scenario.hulls[name], tuple(members), environment))
    except BaseException:
        for part in parts:
            part.close()
        raise
    return CompositePlant(parts, ids)


def run_inprocess(scenario: Scenario, out_dir: str | Path | None, *, progress: bool = True,
                  plant: Plant | None = None, parquet: str = "auto", mcap: str = "auto",
                  foxglove_ws: str | None = None) -> dict:
    """Run `scenario` in this process, write its results folder, return the metrics document.

    With `out_dir` None nothing is written: only the metrics are computed. `parquet`
    (auto, on, off) says whether the Parquet files are written too (`usv_swarm.results.parquet`), `mcap`
    (auto, on, off) whether run.mcap is, `foxglove_ws` ([HOST:]PORT) where a live Foxglove server
    listens (`usv_swarm.results.mcap`).

    Step k: read the plant state at t_k, compute tau from it, record, then hold
    tau over [t_k, t_k+1). The final state t_N is recorded with the control it would get.
    """
    from tqdm import tqdm

    dt = scenario.run.step_s
    n_steps = scenario.run.n_steps
    own_plant = plant is None
    plant = make_plant(scenario) if own_plant else plant
    try:
        plant.setup(scenario.initial_states(), start_time_s=0.0)
        controller = SwarmController(scenario.controller, plant.hull_parameters(), dt,
                                     scenario.actuator_limits(plant.vehicle_ids))
        obstacle_ids = tuple(ob.id for ob in scenario.obstacles)
        warm_up()  # the loop's time is the loop's, not numba's (a minute on a cold cache)
        started = time.perf_counter()
        r_r = scenario.controller.usv_safe_radius_m
        rows = len(scenario.usv_ids) * (n_steps + 1)
        recorder = (MetricsOnly(r_r) if out_dir is None
                    else _results_writer(out_dir, scenario_to_dict(scenario), r_r, parquet=wants_parquet(parquet, rows),
                                         foxglove=foxglove_output(mcap, foxglove_ws, rows,
                                                                  scenario.controller.sigma_normalisation)))
        # The bar closes however the loop ends: an error printed after it starts a line of its own.
        with recorder as writer, tqdm(total=n_steps, unit="step", disable=not progress, desc=scenario.run.name,
                                      mininterval=0.5) as bar:
            for k in range(n_steps + 1):
                t = k * dt
                states = plant.state()
                X_h, X_h_dot = scenario.command(t)
                obs_pos, obs_vel, obs_safe, obs_avoid = scenario.obstacle_arrays(t)
                try:
                    out = controller.step(states, X_h, X_h_dot, obs_pos, obs_vel, obs_safe, obs_avoid)
                except NonFiniteState as exc:  # a plant of the user's that let one through: its fault
                    raise PlantError(str(exc), vehicle_id=plant.vehicle_ids[exc.rows[0]], time_s=t) from None
                tau = np.column_stack([out.tau_u, out.tau_r])
                writer.record(t, plant.vehicle_ids, states, tau, out.psi_err, obstacle_ids, obs_pos,
                              obs_safe, obs_avoid, out.e_h, X_h[:2], out.saturated_u, out.saturated_r,
                              safety=(out.safety_active, out.safety_unavoidable_usv,
                                      out.safety_unavoidable_obstacle, out.safety_evading,
                                      out.safety_evasion_late), sigma=X_h[2])
                if k < n_steps:
                    plant.step(tau, dt)
                    bar.update()
            bar.close()
            return writer.finish(mode="inprocess", loop_wall_time_s=time.perf_counter() - started)
    finally:
        if own_plant:
            plant.close()
