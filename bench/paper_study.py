"""Randomized study of the paper's claims: violation rates and tracking error per controller variant.

For each paper scenario and each seed, the six USVs start at rest at random poses
(uniform in a disc of `--radius` metres around the scenario's own start centroid,
headings uniform, at least R_r apart and outside every obstacle's avoidance radius);
target, obstacles, gains and step are the scenario's. Every run is a real in-process
run on the hull FMU. Prints a Markdown table per scenario and writes all per-run
metrics as JSON.

    python bench/paper_study.py --seeds 100 --jobs 2 --json docs/paper-study.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ("paper_sim1_static_obstacles", "paper_sim2_moving_obstacles")

#: The variants compared: the paper as printed (with the Eq. 30 derivation fix, which any
#: implementation needs), and the steps from it to the project's default.
VARIANTS = {
    "printed": dict(virtual_control="printed", yaw_switching="sign", inside_safe_radius="vanish",
                    task_speed_limit_mps=None),
    "feedforward": dict(virtual_control="feedforward", yaw_switching="sign", inside_safe_radius="clamp",
                        task_speed_limit_mps=None),
    "feedforward+boundary_layer": dict(virtual_control="feedforward", yaw_switching="boundary_layer",
                                       inside_safe_radius="clamp", task_speed_limit_mps=None),
    "default": {},
    "default, k2 = 10": dict(k2=10.0),
}
SETTLED_KEY = "tracking_error_rms_after_20s_m"


def random_start(scenario, seed: int, radius_m: float) -> np.ndarray:
    """Start states (n, 6) at rest, drawn by rejection so no barrier is active at t = 0."""
    rng = np.random.default_rng(seed)
    centre = scenario.initial_states()[:, :2].mean(axis=0)
    n = len(scenario.usvs)
    obstacles, _, _, avoid = scenario.obstacle_arrays(0.0)
    r_avoid_usv = scenario.controller.usv_avoid_radius_m
    for _ in range(10_000):
        rho = radius_m * np.sqrt(rng.uniform(size=n))
        ang = rng.uniform(-math.pi, math.pi, size=n)
        p = centre + np.column_stack([rho * np.cos(ang), rho * np.sin(ang)])
        d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(n) * 1e9
        far_from_obstacles = (not len(obstacles)
                              or np.all(np.linalg.norm(p[:, None] - obstacles[None], axis=2) > avoid))
        if d.min() > r_avoid_usv and far_from_obstacles:
            psi = rng.uniform(-math.pi, math.pi, size=n)
            return np.column_stack([p, psi, np.zeros((n, 3))])
    raise RuntimeError(f"seed {seed}: no admissible start found in a {radius_m} m disc")


def one_run(job):
    scenario_name, variant, seed, radius_m, fmu = job
    from usv_swarm.inprocess import run_inprocess
    from usv_swarm.scenario import load_scenario

    scenario = load_scenario(ROOT / "scenarios" / f"{scenario_name}.toml")
    if fmu is not None:
        scenario = dataclasses.replace(scenario, hulls={
            name: dataclasses.replace(hull, fmu=str(fmu)) for name, hull in scenario.hulls.items()})
    if seed is not None:
        start = random_start(scenario, seed, radius_m)
        usvs = tuple(dataclasses.replace(u, initial_state=tuple(float(v) for v in row))
                     for u, row in zip(scenario.usvs, start))
        scenario = dataclasses.replace(scenario, usvs=usvs)
    scenario = dataclasses.replace(scenario, controller=dataclasses.replace(scenario.controller,
                                                                            **VARIANTS[variant]))
    metrics = run_inprocess(scenario, None, progress=False)
    return {"scenario": scenario_name, "variant": variant, "seed": seed, **metrics}


def summarise(rows):
    lines = []
    for scenario_name in SCENARIOS:
        lines += [f"\n{scenario_name} ({sum(r['scenario'] == scenario_name for r in rows)} runs)\n",
                  "| variant | runs | runs with separation violation | runs with clearance violation "
                  "| min separation [m] (worst) | centre RMS error t>=20 s [m]: median / 90% / max |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for variant in VARIANTS:
            sel = [r for r in rows if r["scenario"] == scenario_name and r["variant"] == variant]
            if not sel:
                continue
            sep = sum(r["separation_violations"] > 0 for r in sel)
            clr = sum(r["clearance_violations"] > 0 for r in sel)
            err = np.array([r[SETTLED_KEY] for r in sel])
            worst = min(r["min_separation_m"] for r in sel)
            lines.append(f"| {variant} | {len(sel)} | {sep} ({100 * sep / len(sel):.0f} %) "
                         f"| {clr} ({100 * clr / len(sel):.0f} %) | {worst:.2f} "
                         f"| {np.median(err):.1f} / {np.percentile(err, 90):.1f} / {err.max():.1f} |")
    return "\n".join(lines)


def as_written_table(rows):
    lines = ["| scenario | variant | min separation [m] | separation violations [steps] "
             "| min clearance beyond r_o [m] | clearance violations [steps] | centre RMS t>=20 s [m] "
             "| centre max t>=20 s [m] | saturated tau_u / tau_r |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['variant']} | {r['min_separation_m']:.2f} "
                     f"| {r['separation_violations']} | {r['min_obstacle_clearance_m']:.2f} "
                     f"| {r['clearance_violations']} | {r[SETTLED_KEY]:.1f} "
                     f"| {r['tracking_error_max_after_20s_m']:.1f} "
                     f"| {100 * r['saturated_tau_u_fraction']:.0f} % / {100 * r['saturated_tau_r_fraction']:.0f} % |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--radius", type=float, default=60.0, help="start disc radius [m]")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--json", type=Path, help="write every run's metrics here")
    parser.add_argument("--fmu", type=Path,
                        help="hull FMU to use (default: build the project's own once, before the runs)")
    parser.add_argument("--as-written", action="store_true",
                        help="run each scenario once per variant from its own start poses instead")
    args = parser.parse_args(argv)
    from fmu_build import ensure_fmu

    fmu = (args.fmu or ensure_fmu()).resolve()
    seeds = [None] if args.as_written else range(args.seeds)
    jobs = [(s, v, seed, args.radius, fmu) for s in SCENARIOS for v in args.variants for seed in seeds]
    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for i, row in enumerate(pool.map(one_run, jobs, chunksize=4), 1):
            rows.append(row)
            if i % 20 == 0:
                print(f"{i}/{len(jobs)} runs", file=sys.stderr, flush=True)
    print(as_written_table(rows) if args.as_written else summarise(rows))
    if args.json:
        args.json.write_text(json.dumps({"radius_m": args.radius, "seeds": args.seeds, "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
