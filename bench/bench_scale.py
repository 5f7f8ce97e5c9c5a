"""How a step's wall time grows with the swarm: in-process against lockstep over Zenoh, n = 6 to 1000.

    python bench/bench_scale.py                        # n = 6, 30, 100, 300, 1000, then realtime n = 200
    python bench/bench_scale.py --n 6 100 --realtime 0 --plot /tmp/scale.png

Scenes: paper simulation 1's course flown by n USVs (`usv_swarm.study.spread`), their start
cells inside an obstacle's avoidance radius left out; lockstep puts the hulls on two plant
nodes (one for n < 2). Each run is its own fresh processes; the in-process run and the
lockstep run of one n follow each other, so their ratio is measured under the same load.

Where a step's time goes (microseconds per step, means):

- in process: `plant` the FMUs' step, `controller` `SwarmController.step`, `rest` everything
  else of the loop (recording, the scenario's command and obstacles);
- lockstep: `plant` the slower plant node's FMU step (the nodes step in parallel),
  `controller` the same `SwarmController.step` in the controller node, `messages` the
  controller node's decoding and encoding around it, `transport` the rest of the step (the
  plants' encoding and decoding, Zenoh's hops, the processes' wake-ups); the recorder is off
  the critical path: its CPU per step, which it takes from the cores the others share.

Memory: the resident set of every process, sampled every 0.25 s; the table gives each
node's growth from 10 % into the stepping to its end (flat = the run's length costs nothing).

The realtime run: n = 200, paced by the clock, with its skipped ticks and step jitter: by the
senders' own stamps (the plants' STATE, the controller's TAU: when each step happened) and where
the recorder, at nice 10, saw each step whole (its own wake-ups included).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil
import tomli_w

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from usv_swarm.study.spread import paper_rms_radius_m, sim1_course_document  # noqa: E402

_INPROCESS = """
import json, resource, sys, time
import usv_swarm.inprocess as ip
from usv_swarm.scenario import load_scenario
spent = {"plant": 0.0, "controller": 0.0}

class Timed(ip.SwarmController):
    def step(self, *args):
        started = time.perf_counter()
        out = super().step(*args)
        spent["controller"] += time.perf_counter() - started
        return out

ip.SwarmController = Timed
scenario = load_scenario(sys.argv[1])
plant = ip.make_plant(scenario)
plant_step = plant.step

def timed_step(tau, dt):
    started = time.perf_counter()
    plant_step(tau, dt)
    spent["plant"] += time.perf_counter() - started

plant.step = timed_step
try:
    m = ip.run_inprocess(scenario, sys.argv[2], progress=False, plant=plant)
finally:
    plant.close()
print(json.dumps({"metrics": m, "spent": spent}))
"""

_DISTRIBUTED = """
import argparse, json, sys
from usv_swarm.distributed import run_distributed
from usv_swarm.scenario import load_scenario
m = run_distributed(load_scenario(sys.argv[1]), sys.argv[2], sys.argv[3],
                    argparse.Namespace(quiet=True, plant_nodes=int(sys.argv[4])))
print(json.dumps({"metrics": m}))
"""


def scale_scenario(n: int, duration_s: float, folder: Path, layer: bool = True) -> Path:
    """Simulation 1's course with n USVs, none starting within an obstacle's avoidance radius; `layer`
    False turns the safety layer off."""
    extra = 0
    while True:
        doc = sim1_course_document(n + extra, paper_rms_radius_m(n), duration_s=duration_s)
        reach = doc["controller"]["obstacle_avoid_radius_m"]
        usvs = [u for u in doc["usv"]
                if all(math.hypot(u["x"] - o["x"], u["y"] - o["y"]) > reach for o in doc["obstacle"])]
        if len(usvs) >= n:
            break
        extra += n - len(usvs)
    doc["usv"] = [{**u, "id": i + 1} for i, u in enumerate(usvs[:n])]
    name = f"scale_n{n}" + ("" if layer else "_layer_off")
    doc["run"].update(name=name, swarm=f"scale{n}")
    if not layer:
        doc["controller"]["safety_filter"] = "off"
    path = folder / f"{name}.toml"
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return path


class RssSampler:
    """The resident set [MB] of a process and its descendants, every `period_s`, by node name."""

    def __init__(self, pid: int, period_s: float = 0.25):
        self.samples: list[tuple[float, dict[str, float]]] = []
        self._root = psutil.Process(pid)
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _name(self, proc: psutil.Process) -> str:
        argv = proc.cmdline()
        if "node" in argv and "--name" in argv:
            return f"{argv[argv.index('node') + 1]}/{argv[argv.index('--name') + 1]}"
        # A child forked by the run itself (the in-process run's results writer) keeps its argv.
        return "launcher" if proc.pid == self._root.pid else "writer"

    def _run(self):
        while not self._stop.wait(self._period_s):
            sample = {}
            try:
                for proc in [self._root, *self._root.children(recursive=True)]:
                    sample[self._name(proc)] = proc.memory_info().rss / 2**20
            except psutil.Error:  # a process ended between listing and reading
                continue
            self.samples.append((time.monotonic(), sample))

    def stop(self):
        self._stop.set()
        self._thread.join()

    def growth(self, loop_s: float, node: str = "recorder/recorder") -> dict[str, tuple[float, float]]:
        """Each process's RSS 10 % into the stepping and at its end; the stepping ends with `node`."""
        with_node = [t for t, s in self.samples if node in s] or [t for t, _ in self.samples]
        end = with_node[-1]
        start = end - 0.9 * loop_s
        out = {}
        for name in {k for _, s in self.samples for k in s}:
            series = [(t, s[name]) for t, s in self.samples if name in s and t <= end]
            early = [rss for t, rss in series if t >= start]
            if early:
                out[name] = (early[0], series[-1][1])
        return out


def _run(code: str, *args: str) -> tuple[dict, RssSampler]:
    proc = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    sampler = RssSampler(proc.pid)
    out, err = proc.communicate(timeout=3600)
    sampler.stop()
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark run failed:\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1]), sampler


def inprocess(scenario: Path, out: Path) -> dict:
    r, rss = _run(_INPROCESS, str(scenario), str(out))
    m, steps = r["metrics"], r["metrics"]["steps"]
    loop = m["loop_wall_time_s"]
    plant, ctl = (r["spent"][k] / steps * 1e6 for k in ("plant", "controller"))
    return {"mode": "inprocess", "steps": steps, "loop_s": loop, "per_step_us": loop / steps * 1e6,
            "plant_us": plant, "controller_us": ctl, "rest_us": loop / steps * 1e6 - plant - ctl,
            "rss": rss.growth(loop, "launcher")}


def lockstep(scenario: Path, out: Path, plant_nodes: int) -> dict:
    r, rss = _run(_DISTRIBUTED, str(scenario), str(out), "lockstep", str(plant_nodes))
    m = r["metrics"]
    if not m["complete"]:
        raise RuntimeError(f"{scenario.name}: lockstep run incomplete: {m.get('incomplete_reason')}")
    nodes, steps, loop = m["nodes"], m["steps"], m["loop_wall_time_s"]
    per_step = loop / steps * 1e6
    ctl = nodes["controller/controller"]
    plant = max(v["plant_step"]["mean_us"] for k, v in nodes.items() if k.startswith("plant/"))
    law = ctl["control_law"]["mean_us"]
    messages = ctl["compute"]["mean_us"] - law
    rec = nodes["recorder/recorder"]
    return {"mode": "lockstep", "steps": steps, "loop_s": loop, "per_step_us": per_step, "plant_us": plant,
            "controller_us": law, "messages_us": messages, "transport_us": per_step - plant - law - messages,
            "recorder_cpu_us": rec["loop_cpu_s"] / steps * 1e6, "complete": m["complete"],
            "dropped": m["dropped_messages"], "rss": rss.growth(loop)}


def realtime(scenario: Path, out: Path, plant_nodes: int) -> dict:
    r, rss = _run(_DISTRIBUTED, str(scenario), str(out), "realtime", str(plant_nodes))
    m = r["metrics"]
    nodes = m["nodes"]
    return {"steps": m["steps"], "jitter": m["step_period_jitter"], "state_jitter": m["state_period_jitter"],
            "tau_jitter": m["tau_period_jitter"], "steps_skipped": m["steps_skipped"],
            "zero_thrust_steps": m["zero_thrust_steps"],
            "ticks_skipped": {k: v.get("ticks_skipped", 0) for k, v in nodes.items() if "ticks_skipped" in v},
            "tick_late_p99_us": {k: v["tick_lateness"]["p99_us"] for k, v in nodes.items() if "tick_lateness" in v},
            "compute_p99_us": nodes["controller/controller"]["compute"]["p99_us"],
            "degraded": m.get("degraded"), "rss": rss.growth(m["loop_wall_time_s"])}


def _rss_text(growth: dict) -> str:
    """Each process's growth; the launcher's only where no node runs (it then is the run)."""
    nodes = any("/" in name for name in growth)
    return ", ".join(f"{name.split('/')[-1]} {a:.0f}->{b:.0f}" for name, (a, b) in sorted(growth.items())
                     if name != "launcher" or not nodes)


def tables(rows: list[tuple[int, dict, dict]], dt_s: float) -> str:
    out = ["| n | mode | steps | us per step | x real time | plant | controller | messages | transport | "
           "rest / recorder CPU | lockstep / in-process |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, ip, ls in rows:
        n = n if isinstance(n, int) else f"{n[0]}, layer off"
        out.append(f"| {n} | in process | {ip['steps']} | {ip['per_step_us']:.0f} | "
                   f"{dt_s * 1e6 / ip['per_step_us']:.1f} | {ip['plant_us']:.0f} | {ip['controller_us']:.0f} | - | - | "
                   f"{ip['rest_us']:.0f} | |")
        out.append(f"| {n} | lockstep | {ls['steps']} | {ls['per_step_us']:.0f} | "
                   f"{dt_s * 1e6 / ls['per_step_us']:.1f} | {ls['plant_us']:.0f} | {ls['controller_us']:.0f} | "
                   f"{ls['messages_us']:.0f} | {ls['transport_us']:.0f} | {ls['recorder_cpu_us']:.0f} | "
                   f"{ls['per_step_us'] / ip['per_step_us']:.2f} |")
    out += ["", "Resident set [MB], 10 % into the stepping -> its end:", "",
            "| n | in process | lockstep (every node) |", "|---|---|---|"]
    out += [f"| {n if isinstance(n, int) else f'{n[0]}, layer off'} | {_rss_text(ip['rss'])} | {_rss_text(ls['rss'])} |"
            for n, ip, ls in rows]
    return "\n".join(out)


def plot(rows: list[tuple[int, dict, dict]], dt_s: float, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if isinstance(r[0], int)]
    n = [r[0] for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.loglog(n, [r[1]["per_step_us"] / 1e3 for r in rows], "o-", label="in process")
    ax.loglog(n, [r[2]["per_step_us"] / 1e3 for r in rows], "s-", label="lockstep (2 plant nodes)")
    ax.axhline(dt_s * 1e3, color="grey", ls="--", lw=1, label=f"real time (step {dt_s * 1e3:g} ms)")
    ax.set_xlabel("USVs")
    ax.set_ylabel("wall time per step [ms]")
    ax.set_title("Simulation 1's course with n USVs")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[6, 30, 100, 300, 1000])
    parser.add_argument("--steps", type=int, default=2000, help="steps of each run (memory: the longer, the clearer)")
    parser.add_argument("--layer-off", type=int, nargs="*", default=[1000],
                        help="n to run again with the safety layer off (the rest of the stack alone)")
    parser.add_argument("--realtime", type=int, default=200,
                        help="USVs of the realtime runs, with the layer and without (0: none)")
    parser.add_argument("--realtime-duration", type=float, default=20.0, help="simulated seconds of the realtime run")
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "figures" / "scale_step_time.png")
    args = parser.parse_args()
    print(f"bench_scale on {time.strftime('%Y-%m-%d %H:%M')}, {len(os.sched_getaffinity(0))} cores, "
          f"load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        tmp = Path(tmp)
        rows = []
        dt_s = 0.01
        for n, layer in [(n, True) for n in args.n] + [(n, False) for n in args.layer_off]:
            scenario = scale_scenario(n, args.steps * dt_s, tmp, layer)
            ip = inprocess(scenario, tmp / f"inprocess{scenario.stem}")
            try:
                ls = lockstep(scenario, tmp / f"lockstep{scenario.stem}", 2 if n >= 2 else 1)
            except RuntimeError as exc:  # say why and go on: the other rows still count
                print(exc, file=sys.stderr)
                continue
            rows.append((n if layer else (n,), ip, ls))
            print(f"n = {n}: in process {ip['per_step_us']:.0f} us/step, lockstep {ls['per_step_us']:.0f} "
                  f"(complete {ls['complete']}, dropped {ls['dropped']}), load {os.getloadavg()[0]:.2f}",
                  file=sys.stderr)
        print(tables(rows, dt_s))
        plot(rows, dt_s, args.plot)
        print(f"\nplot: {args.plot}")
        for layer in (True, False) if args.realtime else ():
            scenario = scale_scenario(args.realtime, args.realtime_duration, tmp, layer)
            rt = realtime(scenario, tmp / f"realtime{scenario.stem}", 2)
            j, js, jt = rt["jitter"], rt["state_jitter"], rt["tau_jitter"]
            print(f"\nrealtime, {args.realtime} USVs on 2 plant nodes, safety layer {'on' if layer else 'off'}, "
                  f"{rt['steps']} steps: step jitter p99 (max) by the senders' stamps: STATE {js['p99_us']:.0f} us "
                  f"({js['max_us']:.0f}), TAU {jt['p99_us']:.0f} ({jt['max_us']:.0f}); at the recorder "
                  f"{j['p99_us']:.0f} us ({j['max_us']:.0f}), steps skipped {rt['steps_skipped']}, ticks skipped "
                  f"{rt['ticks_skipped']}, zero-thrust steps {rt['zero_thrust_steps']}, tick lateness p99 "
                  f"{rt['tick_late_p99_us']}, controller compute p99 {rt['compute_p99_us']:.0f} us, degraded "
                  f"{rt['degraded']}; RSS {_rss_text(rt['rss'])}")
        print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
