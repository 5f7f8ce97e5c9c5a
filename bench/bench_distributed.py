"""Wall time and peak memory of a run in-process vs lockstep vs realtime (every node its own process).

    python bench/bench_distributed.py            # paper simulation 1 and a 100-USV swarm
    python bench/bench_distributed.py --only sim1

Each mode runs in fresh processes. In-process: the run's own process, peak RSS from
getrusage. Distributed: the nodes report their peak RSS (getrusage in each node) in
metrics.json; the table gives their sum. "wall" is the whole command (process start-up,
handshake, run, shutdown); "loop" the stepping alone (the recorder's first to last step).
Lockstep "per step" is loop / steps; "round trip" is the plant's STATE-out to TAU-in
time, of which "compute" is the controller's step; the rest is transport.
Memory flatness: the same lockstep run at a quarter of the duration has the same peak.
In-process and lockstep run `--repeat` times (default 3) and the run with the median loop
time is shown: on a shared 2-core machine single runs vary by 10-20 %.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SIM1 = ROOT / "scenarios" / "paper_sim1_static_obstacles.toml"

_INPROCESS = """
import json, resource, sys, time
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import load_scenario
started = time.perf_counter()
m = run_inprocess(load_scenario(sys.argv[1]), sys.argv[2], progress=False)
print(json.dumps({"wall_s": time.perf_counter() - started, "loop_s": m["loop_wall_time_s"],
                  "steps": m["steps"], "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

_DISTRIBUTED = """
import argparse, json, sys, time
from usv_swarm.distributed import run_distributed
from usv_swarm.scenario import load_scenario
started = time.perf_counter()
m = run_distributed(load_scenario(sys.argv[1]), sys.argv[2], sys.argv[3], argparse.Namespace(quiet=True))
print(json.dumps({"wall_s": time.perf_counter() - started, "metrics": m}))
"""


def swarm_scenario(n: int, duration_s: float, folder: Path) -> Path:
    """`n` USVs on a square grid 15 m apart, following a slow target between two obstacles."""
    side = math.ceil(math.sqrt(n))
    cells = [(40.0 + 15.0 * (i // side), 180.0 + 15.0 * (i % side)) for i in range(n)]
    cx = sum(x for x, _ in cells) / n
    cy = sum(y for _, y in cells) / n
    sigma = sum((x - cx) ** 2 + (y - cy) ** 2 for x, y in cells) / n**2
    usvs = "".join(f"[[usv]]\nid = {i + 1}\nx = {x}\ny = {y}\npsi = 0.9093\n" for i, (x, y) in enumerate(cells))
    text = (f'[run]\nname = "swarm{n}"\nswarm = "bench{n}"\nstep_s = 0.01\nduration_s = {duration_s}\n\n'
            f"[operator]\nsigma_m2 = {sigma:.3f}\ntarget = [[0.0, {cx:.3f}, {cy:.3f}], "
            f"[{duration_s}, {cx + 3.0 * duration_s:.3f}, {cy + 4.0 * duration_s:.3f}]]\n\n{usvs}"
            f"[[obstacle]]\nid = 1\nx = {cx + 300.0}\ny = {cy - 200.0}\n"
            f"[[obstacle]]\nid = 2\nx = {cx - 250.0}\ny = {cy + 300.0}\n")
    path = folder / f"swarm{n}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def shortened(path: Path, duration_s: float, folder: Path) -> Path:
    text = path.read_text(encoding="utf-8")
    lines = [f"duration_s = {duration_s}" if ln.startswith("duration_s") else ln for ln in text.splitlines()]
    lines = [ln for ln in lines if not ln.startswith("snapshot_times_s")]
    out = folder / f"{path.stem}_{duration_s:g}s.toml"
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out


def _python(code: str, *args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=3600)
    if done.returncode != 0:
        raise RuntimeError(f"benchmark run failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def inprocess(scenario: Path, out: Path) -> dict:
    r = _python(_INPROCESS, str(scenario), str(out))
    return {"mode": "inprocess", "wall_s": r["wall_s"], "loop_s": r["loop_s"], "steps": r["steps"],
            "rss_mb": r["rss_mb"]}


def distributed(scenario: Path, out: Path, mode: str) -> dict:
    r = _python(_DISTRIBUTED, str(scenario), str(out), mode)
    m = r["metrics"]
    nodes = m["nodes"]
    row = {"mode": mode, "wall_s": r["wall_s"], "loop_s": m["loop_wall_time_s"], "steps": m["steps"],
           "rss_mb": m["peak_rss_mb_total"], "complete": m["complete"],
           "rss_max_node_mb": max(n.get("peak_rss_mb", 0.0) for n in nodes.values())}
    if mode == "lockstep":
        trip = [n["round_trip"] for n in nodes.values() if "round_trip" in n][0]
        row.update(round_trip_us=trip["mean_us"], round_trip_p99_us=trip["p99_us"],
                   compute_us=nodes["controller/controller"]["compute"]["mean_us"])
    else:
        late = [n["tick_lateness"] for k, n in nodes.items() if k.startswith("plant/")][0]
        row.update(jitter_p99_us=m["step_period_jitter"]["p99_us"], jitter_max_us=m["step_period_jitter"]["max_us"],
                   state_jitter_p99_us=m["state_period_jitter"]["p99_us"],
                   state_jitter_max_us=m["state_period_jitter"]["max_us"],
                   tick_late_p99_us=late["p99_us"], zero_thrust_steps=m["zero_thrust_steps"],
                   steps_skipped=m["steps_skipped"],
                   ticks_skipped=sum(n.get("ticks_skipped", 0) for n in nodes.values()))
    return row


def _median(rows: list[dict]) -> dict:
    ordered = sorted(rows, key=lambda r: r["loop_s"])
    row = dict(ordered[len(ordered) // 2])
    row["loop_range"] = (ordered[0]["loop_s"], ordered[-1]["loop_s"])
    return row


def _table(name: str, duration_s: float, rows: list[dict]) -> str:
    base = rows[0]["loop_s"]
    out = [f"\n### {name} ({rows[0]['steps']} steps, {duration_s:g} s simulated)\n",
           "| mode | wall [s] | loop [s] | loop / in-process | x real time | per step [us] | peak RSS [MB] | notes |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        notes = ""
        if r["mode"] == "lockstep":
            notes = (f"round trip {r['round_trip_us']:.0f} us (p99 {r['round_trip_p99_us']:.0f}), "
                     f"controller compute {r['compute_us']:.0f} us")
        elif r["mode"] == "realtime":
            notes = (f"step jitter p99 by the plants' stamps {r['state_jitter_p99_us']:.0f} us (max "
                     f"{r['state_jitter_max_us']:.0f}), at the recorder {r['jitter_p99_us']:.0f} us (max "
                     f"{r['jitter_max_us']:.0f}), steps skipped {r['steps_skipped']}, "
                     f"plant tick lateness p99 {r['tick_late_p99_us']:.0f} us, ticks skipped "
                     f"{r['ticks_skipped']}, zero-thrust steps {r['zero_thrust_steps']}")
        rss = f"{r['rss_mb']:.0f}" + (f" (max node {r['rss_max_node_mb']:.0f})" if "rss_max_node_mb" in r else "")
        if "loop_range" in r:
            notes = "; ".join(filter(None, [f"loop {r['loop_range'][0]:.2f}-{r['loop_range'][1]:.2f} s over "
                                            "the runs", notes]))
        out.append(f"| {r['mode']} | {r['wall_s']:.2f} | {r['loop_s']:.2f} | {r['loop_s'] / base:.2f} | "
                   f"{duration_s / r['loop_s']:.1f} | {r['loop_s'] / r['steps'] * 1e6:.0f} | {rss} | {notes} |")
    return "\n".join(out)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("sim1", "swarm100"))
    parser.add_argument("--swarm-duration", type=float, default=10.0, help="simulated seconds of the 100-USV run")
    parser.add_argument("--repeat", type=int, default=3, help="runs of in-process and lockstep (median shown)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_distributed_") as tmp:
        tmp = Path(tmp)
        cases = []
        if args.only in (None, "sim1"):
            cases.append(("paper simulation 1 (6 USVs, 3 obstacles)", SIM1, 80.0))
        if args.only in (None, "swarm100"):
            cases.append(("100 USVs", swarm_scenario(100, args.swarm_duration, tmp), args.swarm_duration))
        tables = []
        for name, scenario, duration in cases:
            rows = [_median([inprocess(scenario, tmp / "inprocess") for _ in range(args.repeat)]),
                    _median([distributed(scenario, tmp / "lockstep", "lockstep") for _ in range(args.repeat)]),
                    distributed(scenario, tmp / "realtime", "realtime")]
            print(f"{name}: done", file=sys.stderr)
            tables.append(_table(name, duration, rows))
            quarter = distributed(shortened(scenario, duration / 4, tmp), tmp / "quarter", "lockstep")
            tables.append(f"\nMemory over the run's length (lockstep): {duration / 4:g} s run "
                          f"{quarter['rss_mb']:.0f} MB (max node {quarter['rss_max_node_mb']:.0f}), "
                          f"{duration:g} s run {rows[1]['rss_mb']:.0f} MB (max node {rows[1]['rss_max_node_mb']:.0f}).")
        print(f"bench_distributed on {time.strftime('%Y-%m-%d')}, {len(os.sched_getaffinity(0))} cores")
        print("\n".join(tables))
    return 0


if __name__ == "__main__":
    sys.exit(main())
