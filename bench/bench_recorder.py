"""CPU of the recorder node in a lockstep run of paper simulation 1, as a share of one core.

    python bench/bench_recorder.py                        # this checkout, 3 runs
    python bench/bench_recorder.py --baseline ../main     # and another checkout, runs alternating

The recorder is off the run's critical path but shares its cores (2 on the project's
machine), so what it burns the plants and the controller may miss. Each run is a fresh
`usv-swarm run --mode lockstep` of the checkout's own code; metrics.json gives the
recorder's CPU seconds (every thread, Zenoh's too) and the loop's wall time (first to last
step written). "loop CPU" is the recorder's CPU over that loop: metrics.json's
``loop_cpu_s`` where the checkout reports it, else its whole ``cpu_s`` less the start-up,
measured as the ``cpu_s`` of a run of 2 steps. The share is loop CPU / loop wall time.
The run with the median share is shown; runs of the checkouts alternate so that the
machine's load falls on both alike.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SIM1 = Path("scenarios") / "paper_sim1_static_obstacles.toml"

_RUN = """
import argparse, json, sys
from usv_swarm.distributed import run_distributed
from usv_swarm.scenario import load_scenario
m = run_distributed(load_scenario(sys.argv[1]), sys.argv[2], "lockstep", argparse.Namespace(quiet=True))
print(json.dumps(m))
"""


def _run(tree: Path, scenario: Path, folder: Path) -> dict:
    out = Path(tempfile.mkdtemp(prefix="run-", dir=folder))  # a fresh results folder each time
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, "-c", _RUN, str(scenario), str(out)], capture_output=True, text=True,
                          cwd=tree, env=env, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"run of {tree} failed:\n{done.stderr[-3000:]}")
    metrics = json.loads(done.stdout.strip().splitlines()[-1])
    if not metrics.get("complete"):
        raise RuntimeError(f"run of {tree} incomplete: {metrics.get('incomplete_reason')}")
    return metrics


def _two_steps(tree: Path, folder: Path) -> Path:
    """The tree's sim 1 cut to 2 steps: the recorder's start-up and shutdown without a loop."""
    text = (tree / SIM1).read_text(encoding="utf-8")
    lines = []
    for line in text.splitlines():
        if line.startswith("duration_s"):
            line = "duration_s = 0.01"
        elif line.startswith("snapshot_times_s"):
            continue
        lines.append(line)
    path = folder / f"{tree.name}_two_steps.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _recorder(metrics: dict) -> dict:
    return next(v for k, v in metrics["nodes"].items() if k.startswith("recorder/"))


def measure(trees: list[Path], repeat: int, folder: Path) -> dict[Path, list[dict]]:
    startup = {}
    for tree in trees:
        short = _two_steps(tree, folder)
        startup[tree] = statistics.median(_recorder(_run(tree, short, folder))["cpu_s"] for _ in range(repeat))
    rows: dict[Path, list[dict]] = {tree: [] for tree in trees}
    for i in range(repeat):
        for tree in trees:
            m = _run(tree, tree / SIM1, folder)
            rec = _recorder(m)
            loop_cpu = rec["loop_cpu_s"] if "loop_cpu_s" in rec else rec["cpu_s"] - startup[tree]
            rows[tree].append({"cpu_s": rec["cpu_s"], "startup_cpu_s": startup[tree], "loop_cpu_s": loop_cpu,
                               "reported": "loop_cpu_s" in rec, "loop_s": m["loop_wall_time_s"],
                               "share": loop_cpu / m["loop_wall_time_s"], "rss_mb": rec.get("peak_rss_mb"),
                               "steps": m["steps"]})
            print(f"{tree}: run {i + 1}: recorder {loop_cpu:.2f} CPU-s over a {m['loop_wall_time_s']:.2f} s loop",
                  file=sys.stderr)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, help="another checkout to measure alongside, e.g. main's")
    parser.add_argument("--repeat", type=int, default=3, help="runs per checkout (median shown)")
    args = parser.parse_args()
    trees = [ROOT] + ([args.baseline.resolve()] if args.baseline else [])
    with tempfile.TemporaryDirectory(prefix="bench_recorder_") as tmp:
        rows = measure(trees, args.repeat, Path(tmp))
    print(f"bench_recorder on {time.strftime('%Y-%m-%d %H:%M')}, {len(os.sched_getaffinity(0))} cores, "
          f"sim 1 lockstep ({rows[ROOT][0]['steps']} steps), median of {args.repeat}\n")
    print("| checkout | recorder cpu_s | start-up | loop CPU [s] | loop wall [s] | share of one core | "
          "peak RSS [MB] | shares over the runs |")
    print("|---|---|---|---|---|---|---|---|")
    for tree in trees:
        ordered = sorted(rows[tree], key=lambda r: r["share"])
        r = ordered[len(ordered) // 2]
        loop = f"{r['loop_cpu_s']:.2f}" + ("" if r["reported"] else " (cpu_s - start-up)")
        shares = ", ".join(f"{100 * x['share']:.1f}" for x in rows[tree])
        print(f"| {tree} | {r['cpu_s']:.2f} | {r['startup_cpu_s']:.2f} | {loop} | {r['loop_s']:.2f} | "
              f"{100 * r['share']:.1f} % | {r['rss_mb']} | {shares} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
