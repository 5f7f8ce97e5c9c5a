"""What run.mcap costs: paper simulation 1 written with and without it.

    python bench/bench_mcap.py            # 3 rounds
    python bench/bench_mcap.py --rounds 5

Two measures, each round alternating off and on so that the machine's load falls on both:

- writer: sim 1's recorded steps (from one in-process run) replayed through
  `ResultsWriter.record_steps` in the recorder's batches of 10 steps, CPU seconds of the
  process (the writer's own work: CSV, metrics, and with --mcap on the MCAP file);
- in process: the loop of `run_inprocess` (``loop_wall_time_s`` of metrics.json) and its CPU.

Prints a Markdown table (medians, min-max) and run.mcap's size beside the CSV files'.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from usv_swarm.inprocess import run_inprocess  # noqa: E402
from usv_swarm.results import ResultsWriter  # noqa: E402
from usv_swarm.results.mcap import foxglove_output  # noqa: E402
from usv_swarm.scenario import load_scenario, scenario_to_dict  # noqa: E402

SIM1 = ROOT / "scenarios" / "paper_sim1_static_obstacles.toml"
BATCH = 10


def _columns(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return {name: np.array([float(r[j]) for r in rows[1:]]) for j, name in enumerate(rows[0])}


def recorded_steps(folder: Path, n: int, m: int) -> dict[str, np.ndarray]:
    """The arrays `record_steps` takes, read back from a results folder of n USVs and m obstacles."""
    tr, ob, te = (_columns(folder / name) for name in ("trajectory.csv", "obstacles.csv", "task_errors.csv"))
    k = len(te["t"])
    state = np.stack([tr[c] for c in ("x", "y", "psi", "u", "v", "r")], axis=-1).reshape(k, n, 6)
    return {"t_s": te["t"], "usv_ids": tr["usv"][:n].astype(int), "states": state,
            "tau": np.stack([tr["tau_u"], tr["tau_r"]], axis=-1).reshape(k, n, 2),
            "psi_err": tr["psi_err"].reshape(k, n), "obstacle_ids": ob["obstacle"][:m].astype(int),
            "obstacle_positions": np.stack([ob["x"], ob["y"]], axis=-1).reshape(k, m, 2),
            "obstacle_safe_radius_m": ob["radius_safe_m"].reshape(k, m),
            "obstacle_avoid_radius_m": ob["radius_avoid_m"].reshape(k, m),
            "e_h": np.stack([te["e1"], te["e2"], te["e3"]], axis=-1), "target": np.stack([te["target_x"],
                                                                                         te["target_y"]], axis=-1)}


def replay(scenario, steps: dict, out: Path, mcap: str) -> float:
    """CPU seconds of writing `steps` to `out` through a `ResultsWriter`."""
    k, n = steps["states"].shape[:2]
    output = foxglove_output(mcap, None, k * n, scenario.controller.sigma_normalisation)
    no_flags = np.zeros((k, n), dtype=bool)
    sigma = np.full(k, scenario.operator.sigma_m2)
    started = time.process_time()
    with ResultsWriter(out, scenario_to_dict(scenario), scenario.controller.usv_safe_radius_m,
                       foxglove=output) as writer:
        for a in range(0, k, BATCH):
            b = slice(a, a + BATCH)
            writer.record_steps(steps["t_s"][b], steps["usv_ids"], steps["states"][b], steps["tau"][b],
                                steps["psi_err"][b], steps["obstacle_ids"], steps["obstacle_positions"][b],
                                steps["obstacle_safe_radius_m"][b], steps["obstacle_avoid_radius_m"][b],
                                steps["e_h"][b], steps["target"][b], no_flags[b], no_flags[b], sigma=sigma[b])
        writer.finish()
    return time.process_time() - started


def _cell(values: list[float], unit: str = "s") -> str:
    return f"{statistics.median(values):.2f} {unit} ({min(values):.2f}-{max(values):.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    scenario = load_scenario(SIM1)
    with tempfile.TemporaryDirectory(prefix="bench-mcap-") as tmp:
        tmp = Path(tmp)
        run_inprocess(scenario, tmp / "reference", progress=False, mcap="off")
        steps = recorded_steps(tmp / "reference", len(scenario.usv_ids), len(scenario.obstacles))
        writer = {"off": [], "on": []}
        loop = {"off": [], "on": []}
        loop_cpu = {"off": [], "on": []}
        for r in range(args.rounds):
            for mcap in ("off", "on"):
                writer[mcap].append(replay(scenario, steps, tmp / f"replay-{mcap}-{r}", mcap))
                cpu = time.process_time()
                metrics = run_inprocess(scenario, tmp / f"run-{mcap}-{r}", progress=False, mcap=mcap)
                loop_cpu[mcap].append(time.process_time() - cpu)
                loop[mcap].append(metrics["loop_wall_time_s"])
        folder = tmp / "run-on-0"
        csv_mb = sum((folder / name).stat().st_size for name in ("trajectory.csv", "obstacles.csv",
                                                                  "task_errors.csv")) / 1e6
        mcap_mb = (folder / "run.mcap").stat().st_size / 1e6
    steps_n = len(steps["t_s"])
    extra = [on - off for on, off in zip(writer["on"], writer["off"])]
    print(f"paper simulation 1: {steps_n} steps, {len(scenario.usv_ids)} USVs, {len(scenario.obstacles)} obstacles; "
          f"median (min-max) of {args.rounds} rounds\n")
    print("| --mcap | writer CPU | in-process loop | in-process CPU |")
    print("| --- | --- | --- | --- |")
    for mcap in ("off", "on"):
        print(f"| {mcap} | {_cell(writer[mcap])} | {_cell(loop[mcap])} | {_cell(loop_cpu[mcap])} |")
    print(f"\nrun.mcap: {_cell(extra)} of writer CPU, {statistics.median(extra) / steps_n * 1e6:.0f} us a step; "
          f"{mcap_mb:.1f} MB beside {csv_mb:.1f} MB of CSV")


if __name__ == "__main__":
    main()
