"""Detection and reaction times of the distributed run's faults, measured on real node processes.

    python bench/bench_faults.py               # every fault, 5 repetitions
    python bench/bench_faults.py --repeat 3 --only controller-kill-realtime

Each case starts a short run of 4 USVs (dt = 0.01 s) with `usv-swarm run`'s own launcher,
waits for step 100, injects the fault and times, from the injection:

- detection: the first event that names it (a ``zero_thrust`` or ``abort`` event, seen by an
  insider session holding the run's secret), or the refusal itself;
- safe: every plant publishes ZERO_THRUST states (the vehicles are at zero thrust);
- closed: every node has exited and metrics.json says why.

The median and the worst of `--repeat` runs are printed as a Markdown table (docs/reliability.md).
Times include the machine's scheduling: on a loaded host they grow, and the table says how
loaded this one was (the 1-minute load average at the start).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from usv_swarm.distributed import Cluster, DistributedRunError, collect_results, start_run, supervise  # noqa: E402
from usv_swarm.scenario import load_scenario  # noqa: E402
from runtime.wire import PROBE_STEP, Keys, StateFlag, decode  # noqa: E402
from runtime.zenoh_config import make_config  # noqa: E402


def write_scenario(folder: Path, duration_s: float) -> Path:
    usvs = "".join(f"[[usv]]\nid = {i + 1}\nx = {45.0 - 12.5 * i}\ny = {160.0 + 8.0 * (i % 3)}\npsi = 0.9093\n"
                   for i in range(4))
    path = folder / "fault.toml"
    path.write_text(f'[run]\nname = "fault"\nswarm = "fault"\nstep_s = 0.01\nduration_s = {duration_s}\n\n'
                    "[operator]\nsigma_m2 = 80.0\ntarget = [[0.0, 40.0, 180.0], [30.0, 250.0, 450.0]]\n\n" + usvs,
                    encoding="utf-8")
    return path


class Watch:
    """An insider session: events and each plant's first ZERO_THRUST state, with arrival times."""

    def __init__(self, cluster: Cluster, swarm: str):
        keys = Keys(swarm, cluster.run_id)
        cluster.wait_listening()
        self.session = zenoh.open(make_config(connect=[n.endpoint for n in cluster.nodes],
                                              auth=cluster.local_run.auth))
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.zero_since: dict[int, float] = {}
        self.session.declare_subscriber(keys.events_all, lambda s: self.events.put(
            (time.monotonic(), json.loads(s.payload.to_bytes()))))
        self.session.declare_subscriber(keys.state_all, self._on_state)

    def _on_state(self, sample):
        msg = decode(sample.payload.to_bytes())
        if msg.step != PROBE_STEP and len(msg.records) and msg.records["flags"][0] & StateFlag.ZERO_THRUST:
            self.zero_since.setdefault(int(msg.records["usv"][0]), time.monotonic())

    def wait(self, predicate, timeout_s: float) -> tuple[float, dict]:
        deadline = time.monotonic() + timeout_s
        while True:
            at, doc = self.events.get(timeout=max(0.0, deadline - time.monotonic()))
            if predicate(doc):
                return at, doc


def _signal(node: str, sig: int):
    def inject(cluster: Cluster, watch: Watch):
        cluster.node(node).proc.send_signal(sig)
    return inject


def _member_abort(cluster: Cluster, watch: Watch):
    """What an operator that gives up sends: an abort on its own event key."""
    keys = Keys("fault", cluster.run_id)
    watch.session.put(keys.event("operator", "operator"),
                      json.dumps({"event": "abort", "node": "operator", "role": "operator", "reason": "bench"}))


#: name: (mode, plant nodes, inject, the node the fault takes away (its states are not awaited)).
CASES = {
    "controller-kill-lockstep": ("lockstep", 2, _signal("controller", signal.SIGKILL), None),
    "controller-kill-realtime": ("realtime", 2, _signal("controller", signal.SIGKILL), None),
    "controller-stop-realtime": ("realtime", 2, _signal("controller", signal.SIGSTOP), None),
    "plant-kill-lockstep": ("lockstep", 2, _signal("plant-1", signal.SIGKILL), 1),
    "recorder-kill-lockstep": ("lockstep", 2, _signal("recorder", signal.SIGKILL), None),
    "operator-abort-lockstep": ("lockstep", 2, _member_abort, None),
}
_DETECTIONS = ("zero_thrust", "abort", "stale_input")


def run_case(name: str, folder: Path) -> dict:
    mode, plant_nodes, inject, lost_plant = CASES[name]
    scenario = load_scenario(write_scenario(folder, 30.0 if mode == "lockstep" else 6.0))
    out = folder / "out"
    with Cluster(scenario.source, mode, out / "logs", out_dir=out) as cluster:
        recorder = start_run(cluster, scenario, out, plant_nodes=plant_nodes, progress=False)
        plants = {int(n.name.split("-")[1]) for n in cluster.nodes if n.role == "plant"} - {lost_plant}
        watch = Watch(cluster, scenario.run.swarm)
        try:
            watch.wait(lambda d: d["event"] == "progress" and d["step"] >= 100, 60)
            injected = time.monotonic()
            inject(cluster, watch)
            detected_at, doc = watch.wait(lambda d: d["event"] in _DETECTIONS, 30)
            deadline = time.monotonic() + 20
            while not plants <= set(watch.zero_since) and time.monotonic() < deadline:
                time.sleep(0.005)
            safe = max(watch.zero_since[p] for p in plants) - injected if plants <= set(watch.zero_since) else None
            if name == "controller-stop-realtime":
                cluster.node("controller").proc.send_signal(signal.SIGCONT)
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
            closed = time.monotonic() - injected
        finally:
            watch.session.close()
    try:
        metrics = collect_results(out, failed, quiet=True)  # what `usv-swarm run` reports
    except DistributedRunError as exc:
        metrics = {"complete": False, "incomplete_reason": str(exc)}
    return {"detected_s": detected_at - injected, "detected_by": f"{doc['event']} from {doc['node']}",
            "safe_s": safe, "closed_s": closed, "complete": metrics["complete"],
            "reason": metrics.get("incomplete_reason") or metrics.get("degraded")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--only", choices=sorted(CASES), action="append")
    args = parser.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", file=sys.stderr)
    rows = []
    for name in args.only or CASES:
        runs = []
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory(prefix="bench_faults_") as tmp:
                runs.append(run_case(name, Path(tmp)))
        rows.append((name, runs))
        print(json.dumps({"case": name, "runs": runs}, default=str), file=sys.stderr)

    def fmt(values):
        values = [v for v in values if v is not None]
        if not values:
            return "-"
        return f"{statistics.median(values) * 1e3:.0f} / {max(values) * 1e3:.0f}"

    print("| fault | detected by | detection, median / max [ms] | zero thrust on every plant [ms] "
          "| every node exited [ms] | result |")
    print("|---|---|---|---|---|---|")
    for name, runs in rows:
        result = "incomplete, reason recorded" if not runs[0]["complete"] else "complete, degraded"
        print(f"| {name} | {runs[0]['detected_by']} | {fmt([r['detected_s'] for r in runs])} | "
              f"{fmt([r['safe_s'] for r in runs])} | {fmt([r['closed_s'] for r in runs])} | {result} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
