"""The stress cases of issue 11 under the controller as the issue found it ("off") and as it ships ("default").

    python3 bench/bench_safety.py                  # 30 jittered sim 1 runs + the fixed stress files
    python3 bench/bench_safety.py --jitter-runs 5  # fewer
    python3 bench/bench_safety.py --write-scenarios  # (re)write scenarios/stress_*.toml and exit

Stress cases (scenario files in scenarios/, written by `--write-scenarios` from the paper's with
`usv_swarm.study.families`):

- stress_sim1_jitter_seed<K>.toml: sim 1 with every start moved by U(-15, 15) m in x and y and a
  heading U(-pi, pi), numpy default_rng(K); the bench runs seeds 1..N through `jittered` (the study's
  `jittered_starts` family, usv_swarm/study/families.py);
- stress_sim2_ship_crossing_seed<K>.toml: sim 2 with its ships' tracks turned and shifted (the
  study's `ship_crossings` family), seeds 1, 3, 5: the ones whose ships ran USVs down before the
  layer steered out of their way;
- stress_sim2_fast_target.toml: sim 2 with the target 1.5x faster (its waypoint times / 1.5);
- stress_sim1_obstacle_on_path.toml: sim 1 plus an obstacle on the target's path (its position
  at 15 s, (145, 315) m).

Prints one line per case and mode: runs below r_r / inside r_o, worst separation and clearance,
median centre RMS after 20 s, the safety layer's interventions and unavoidable USV-steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import sys
from pathlib import Path

import numpy as np
import tomli_w

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from usv_swarm.inprocess import run_inprocess  # noqa: E402
from usv_swarm.scenario import load_scenario, scenario_to_dict  # noqa: E402

from usv_swarm.scenario import parse_scenario  # noqa: E402
from usv_swarm.study.families import (SCENARIOS, family_document, target_position,  # noqa: E402
                                      with_faster_target, with_obstacle_on_path)

FAST = 1.5
ON_PATH_TIME_S = 15.0
#: Seeds of `ship_crossings` whose ships ran USVs down before the layer steered (issue 11).
SHIP_SEEDS = (1, 3, 5)
STRESS_HEADER = "# Stress case of issue 11 for the safety layer, written by bench/bench_safety.py --write-scenarios.\n"


def jittered(seed: int):
    """The study's `jittered_starts` family (sim 1), named as the stress files are."""
    doc = family_document("jittered_starts", seed)
    doc["run"]["name"] = f"stress_sim1_jitter_seed{seed}"
    return parse_scenario(doc, f"jittered sim 1, seed {seed}", SCENARIOS)


def _doc(scenario) -> dict:
    doc = scenario_to_dict(scenario)
    # The stress files leave the safety layer at its default, so they run with it on.
    for key in [k for k in doc["controller"] if k.startswith("safety_")]:
        doc["controller"].pop(key)
    return doc


def ship_crossing(seed: int) -> dict:
    """The study's `ship_crossings` family (sim 2, ships turned and shifted), named as the stress files are."""
    doc = family_document("ship_crossings", seed)
    doc["run"]["name"] = f"stress_sim2_ship_crossing_seed{seed}"
    return _doc(parse_scenario(doc, f"ship crossings, seed {seed}", SCENARIOS))


def write_scenarios(seeds=(1, 2, 3)):
    sim1 = load_scenario(SCENARIOS / "paper_sim1_static_obstacles.toml")
    sim2 = load_scenario(SCENARIOS / "paper_sim2_moving_obstacles.toml")
    files = {}
    for seed in seeds:
        files[f"stress_sim1_jitter_seed{seed}.toml"] = _doc(jittered(seed))
    for seed in SHIP_SEEDS:
        files[f"stress_sim2_ship_crossing_seed{seed}.toml"] = ship_crossing(seed)
    fast = with_faster_target(_doc(sim2), FAST)
    fast["run"]["name"] = "stress_sim2_fast_target"
    files["stress_sim2_fast_target.toml"] = fast
    sim1_doc = _doc(sim1)
    path = with_obstacle_on_path(sim1_doc, target_position(sim1_doc, ON_PATH_TIME_S))
    path["run"]["name"] = "stress_sim1_obstacle_on_path"
    files["stress_sim1_obstacle_on_path.toml"] = path
    for name, doc in files.items():
        (SCENARIOS / name).write_text(STRESS_HEADER + tomli_w.dumps(doc), encoding="utf-8")
        print("wrote", SCENARIOS / name)


#: "off": the controller as issue 11 found it (no layer, the centre rows of J_s^T); "default": as it ships.
MODES = {"off": {"safety_filter": "off", "centre_feedback": "transpose"}, "default": {}}


def with_mode(scenario, mode: str):
    return dataclasses.replace(scenario, controller=dataclasses.replace(scenario.controller, **MODES[mode]))


def summary(name: str, mode: str, runs: list[dict], r_r: float):
    below = sum(m["separation_violations"] > 0 for m in runs)
    inside = sum(m["clearance_violations"] > 0 for m in runs)
    sep = min(m["min_separation_m"] for m in runs)
    clear = min(m["min_obstacle_clearance_m"] for m in runs)
    rms = float(np.median([m["tracking_error_rms_after_20s_m"] for m in runs]))
    inter = sum(m.get("safety_interventions", 0) for m in runs)
    unav = sum(m.get("safety_unavoidable", 0) for m in runs)
    evasions = sum(m.get("safety_evasions", 0) for m in runs)
    steps = sum(m["separation_violations"] for m in runs)
    print(f"{name:34s} {mode:16s} runs {len(runs):2d}  below r_r {below:2d} ({steps:4d} steps)  "
          f"inside r_o {inside:2d}  min sep {sep:6.2f} m  min clearance {clear:6.2f} m  "
          f"median RMS>20s {rms:6.1f} m  interventions {inter:6d}  unavoidable {unav:5d}  evasions {evasions:5d}",
          flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jitter-runs", type=int, default=30)
    ap.add_argument("--write-scenarios", action="store_true")
    args = ap.parse_args(argv)
    if args.write_scenarios:
        write_scenarios()
        return 0
    print(f"bench_safety.py, {datetime.date.today().isoformat()}")
    sim1 = load_scenario(SCENARIOS / "paper_sim1_static_obstacles.toml")
    r_r = sim1.controller.usv_safe_radius_m
    fixed = ["paper_sim1_static_obstacles", "paper_sim2_moving_obstacles", "stress_sim2_fast_target",
             "stress_sim1_obstacle_on_path"] + [f"stress_sim2_ship_crossing_seed{seed}" for seed in SHIP_SEEDS]
    for mode in MODES:
        for name in fixed:
            m = run_inprocess(with_mode(load_scenario(SCENARIOS / f"{name}.toml"), mode), None, progress=False)
            summary(name, mode, [m], r_r)
        runs = [run_inprocess(with_mode(jittered(seed), mode), None, progress=False)
                for seed in range(1, args.jitter_runs + 1)]
        summary(f"sim1 jittered, seeds 1-{args.jitter_runs}", mode, runs, r_r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
