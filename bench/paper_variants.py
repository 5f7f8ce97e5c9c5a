"""What each of the default's additions to the paper's law changes, measured on the paper's scenes.

Each scene runs once (its own start poses, hull FMU, in process) under the printed law
(`[controller] preset = "paper-printed"`), under the default, and under the default with
one addition turned off at a time (that addition's key set to its printed value). Prints a
Markdown table headed by the date: the paper's claims (separation, clearance, the centre's
tracking after 20 s) and how often tau_r reverses, the chatter the boundary layer is for.

    python bench/paper_variants.py
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from controller import PRESETS

ROOT = Path(__file__).resolve().parent.parent
SCENES = ("paper_sim1_static_obstacles", "paper_sim2_moving_obstacles", "paper_sim1_obstacle_on_path")
PRINTED = PRESETS["paper-printed"]
#: The default's additions, each by the one key that turns it off.
ADDITIONS = {"feed-forward": "virtual_control", "boundary layer": "yaw_switching",
             "clamped barrier": "inside_safe_radius", "task speed limit": "task_speed_limit_mps",
             "safety layer": "safety_filter", "centre rows of J_s^+": "centre_feedback"}
#: In the preset but not an addition: the circulation C1 is off in the default too.
NOT_ADDED = {"obstacle_circulation"}
assert set(ADDITIONS.values()) == set(PRINTED) - NOT_ADDED, "every other key of the printed-law preset is one addition"
VARIANTS = {"printed law": dict(PRINTED), "default": {},
            **{f"default without {name}": {key: PRINTED[key]} for name, key in ADDITIONS.items()}}


def tau_r_reversals_per_s(trajectory_csv: Path, duration_s: float) -> float:
    """How often tau_r changes sign, per second and USV: the chatter that sgn(S) causes."""
    with open(trajectory_csv) as f:
        columns = f.readline().strip().split(",")
    usv, tau_r = np.loadtxt(trajectory_csv, delimiter=",", skiprows=1,
                            usecols=(columns.index("usv"), columns.index("tau_r")), unpack=True)
    ids = np.unique(usv)
    flips = sum(np.count_nonzero(np.diff(np.sign(tau_r[usv == i])) != 0) for i in ids)
    return flips / (duration_s * len(ids))


def one_run(job):
    scene, variant, fmu = job
    from usv_swarm.inprocess import run_inprocess
    from usv_swarm.scenario import load_scenario

    scenario = load_scenario(ROOT / "scenarios" / f"{scene}.toml")
    scenario = dataclasses.replace(
        scenario, controller=dataclasses.replace(scenario.controller, **VARIANTS[variant]),
        hulls={name: dataclasses.replace(hull, fmu=str(fmu)) for name, hull in scenario.hulls.items()})
    with tempfile.TemporaryDirectory() as out:
        metrics = run_inprocess(scenario, out, progress=False)
        metrics["tau_r_reversals_per_s"] = tau_r_reversals_per_s(Path(out) / "trajectory.csv",
                                                                 scenario.run.duration_s)
    return scene, variant, metrics


def table(rows) -> str:
    lines = ["| scene | variant | min separation [m] | steps inside r_r | min clearance beyond r_o [m] "
             "| steps inside r_o | centre RMS t>=20 s [m] | centre max t>=20 s [m] | tau_r sign changes [1/s per USV] |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for scene, variant, m in rows:
        lines.append(f"| {scene} | {variant} | {m['min_separation_m']:.2f} | {m['separation_violations']} "
                     f"| {m['min_obstacle_clearance_m']:.2f} | {m['clearance_violations']} "
                     f"| {m['tracking_error_rms_after_20s_m']:.1f} | {m['tracking_error_max_after_20s_m']:.1f} "
                     f"| {m['tau_r_reversals_per_s']:.1f} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), choices=list(SCENES))
    args = parser.parse_args(argv)
    from fmu_build import ensure_fmu

    fmu = ensure_fmu().resolve()
    jobs = [(scene, variant, fmu) for scene in args.scenes for variant in VARIANTS]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(one_run, jobs))
    print(f"bench/paper_variants.py, {datetime.date.today().isoformat()}\n")
    print(table(rows))


if __name__ == "__main__":
    main()
