"""Realtime runs and faults, with real node processes and a Zenoh session of the test's own watching them.

Covered: a realtime run keeps its invariants and records jitter; killing the controller
makes the plants hold zero thrust and the recorder close the results incomplete; a
stuck controller (SIGSTOP) is caught by the age of its TAU; garbage and messages of
another protocol version are dropped and logged; teleop takes over X_h mid-run; in
lockstep the recorder's block frames carry exactly the messages sent one by one.
"""

import argparse
import json
import os
import queue
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from test_distributed_lockstep import write_scenario
from usv_swarm.distributed import Cluster, run_distributed, start_run, supervise
from usv_swarm.inprocess import run_inprocess
from runtime.node import OPERATOR_LEAD
from usv_swarm.nodes.recorder import HOLD_ENV
from usv_swarm.scenario import load_scenario
from runtime.wire import (COMMAND_DTYPE, PROBE_STEP, PROTOCOL_VERSION, TAU_DTYPE, Keys, MsgType, StateFlag, decode,
                            decode_block, encode, encode_block)
from runtime.zenoh_config import make_config

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]
PROJECT = Path(__file__).resolve().parent.parent


class Observer:
    """An insider holding the run's secret, connected to every node: collects STATE messages
    (probes left out) and events, and can inject what a broken member would send.

    Use as a context manager: a session left open keeps the test process from exiting.
    """

    def __init__(self, cluster: Cluster, swarm: str):
        self.keys = Keys(swarm, cluster.run_id)
        assert cluster.wait_listening(), "the nodes did not open their sockets"
        self.session = zenoh.open(make_config(connect=[n.endpoint for n in cluster.nodes],
                                              auth=cluster.local_run.auth))
        self.states: queue.SimpleQueue = queue.SimpleQueue()
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.session.declare_subscriber(self.keys.state_all, self._on_state)
        self.session.declare_subscriber(self.keys.events_all, lambda s: self.events.put(
            json.loads(s.payload.to_bytes())))

    def _on_state(self, sample: zenoh.Sample):
        msg = decode(sample.payload.to_bytes())
        if msg.step != PROBE_STEP:
            self.states.put((time.monotonic(), msg))

    def wait_event(self, predicate, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            doc = self.events.get(timeout=max(0.0, deadline - time.monotonic()))
            if predicate(doc):
                return doc

    def wait_progress(self, steps: int, timeout_s: float = 90.0) -> dict:
        return self.wait_event(lambda d: d["event"] == "progress" and d["step"] >= steps, timeout_s)

    def put(self, key: str, payload: bytes):
        self.session.put(f"{self.keys.root}/{key}", payload)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.session.close()


#: Duration of the realtime runs a teleop process steers [s].
TELEOP_RUN_S = 20.0


def run_teleop(*args: str) -> subprocess.CompletedProcess:
    """``usv-swarm teleop ARGS`` as a person runs it, in a process of its own."""
    return subprocess.run([sys.executable, "-m", "usv_swarm.cli.nodes", "teleop", *args], capture_output=True,
                          text=True, timeout=60, cwd=PROJECT, env={**os.environ, "PYTHONPATH": str(PROJECT)})


def test_realtime_run_keeps_invariants_and_records_jitter(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 2.0))
    metrics = run_distributed(scenario, tmp_path / "rt", "realtime", argparse.Namespace(plant_nodes=2, quiet=True))
    assert metrics["complete"] and metrics["mode"] == "realtime"
    assert metrics["steps"] + metrics["steps_skipped"] == scenario.run.n_steps + 1
    assert metrics["steps"] >= 0.95 * (scenario.run.n_steps + 1)
    assert metrics["separation_violations"] == 0 and metrics["clearance_violations"] == 0
    # A loaded machine may make a plant miss a few TAUs; the run must still be clean overall.
    assert metrics["zero_thrust_steps"] <= 0.05 * scenario.run.n_steps
    assert metrics["step_period_jitter"]["n"] > 0 and metrics["step_period_jitter"]["max_us"] >= 0
    # By the senders' stamps, one interval per pair of recorded steps (each step's TAU or a held one).
    assert metrics["state_period_jitter"]["n"] == metrics["steps"] - 1
    assert 0 < metrics["tau_period_jitter"]["n"] <= metrics["steps"] - 1
    for name in ("plant/plant-1", "plant/plant-3", "controller/controller", "operator/operator"):
        assert metrics["nodes"][name]["tick_lateness"]["n"] > 0, name
        scheduling = metrics["nodes"][name]["scheduling"]
        assert scheduling == "SCHED_FIFO 10" or scheduling.startswith("normal (SCHED_FIFO 10 refused"), name
    assert metrics["nodes"]["recorder/recorder"]["scheduling"] == "normal"  # nothing waits for it
    # Paced by the wall clock, never ahead of it (a loaded host can only make it end late: no upper bound).
    assert scenario.run.duration_s - 0.1 <= metrics["loop_wall_time_s"]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_killing_the_controller_holds_zero_thrust_and_keeps_results(tmp_path, mode):
    duration = 20.0 if mode == "lockstep" else 4.0
    scenario = load_scenario(write_scenario(tmp_path, duration))
    out = tmp_path / "out"
    with Cluster(scenario.source, mode, out / "logs") as cluster:
        recorder = start_run(cluster, scenario, out, plant_nodes=2, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            progress = watch.wait_progress(100)["step"]
            while not watch.events.empty():  # what came before the kill (a start on a loaded host)
                watch.events.get()
            cluster.node("controller").proc.send_signal(signal.SIGKILL)
            first_zero, last_flags = {}, {}  # by plant node, named by its first USV
            while len(first_zero) < 2 or not all(f & StateFlag.STOPPED for f in last_flags.values()):
                arrived, msg = watch.states.get(timeout=10)
                plant, flags = int(msg.records["usv"][0]), int(msg.records["flags"][0])
                if plant in first_zero:
                    assert flags & StateFlag.ZERO_THRUST, "thrust came back during the hold"
                elif flags & StateFlag.ZERO_THRUST:
                    first_zero[plant] = arrived
                last_flags[plant] = flags
            assert cluster.wait(20)
    # Each plant zeroed its thrust because the controller vanished, or (realtime) once its TAU was more
    # than --stale-periods (5) steps old by the plant's own clock, never later: judged by the steps, not by
    # the wall clock, which a loaded host stretches (reaction times: docs/reliability.md, bench/bench_faults.py).
    zero_events = []
    while not watch.events.empty():
        event = watch.events.get()
        if event["event"] == "zero_thrust":
            zero_events.append(event)
    assert {e["node"] for e in zero_events} == {"plant-1", "plant-3"}
    for event in zero_events:
        behind = re.search(r"(\d+) steps behind", event["reason"])
        assert ("controller node 'controller' vanished" in event["reason"]
                or (mode == "realtime" and behind and int(behind.group(1)) == 6)), event
    assert recorder.proc.returncode == 3
    assert all(n.proc.returncode == 3 for n in cluster.nodes if n.role != "controller")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False
    assert "controller node 'controller' vanished" in metrics["incomplete_reason"]
    assert metrics["steps"] >= progress
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + metrics["steps"] * len(scenario.usv_ids)
    if mode == "lockstep":
        run_inprocess(scenario, tmp_path / "inprocess", progress=False)
        reference = (tmp_path / "inprocess" / "trajectory.csv").read_text().splitlines()
        assert rows == reference[:len(rows)], "what was recorded before the kill differs from in-process"


def test_stuck_controller_is_caught_by_the_age_of_its_tau(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 3.0))
    out = tmp_path / "out"
    with Cluster(scenario.source, "realtime", out / "logs", options=["--stale-periods", "5"]) as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            watch.wait_progress(100)
            controller = cluster.node("controller").proc
            controller.send_signal(signal.SIGSTOP)
            try:
                zero = watch.wait_event(lambda d: d["event"] == "zero_thrust", 60)
                assert "steps behind" in zero["reason"]
            finally:
                controller.send_signal(signal.SIGCONT)
            restored = watch.wait_event(lambda d: d["event"] == "thrust_restored", 60)
            assert restored["step"] > zero["step"]
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert failed == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] and metrics["zero_thrust_steps"] > 0
    assert metrics["steps_with_held_tau"] > 0


def _garbage(swarm_epoch_ns: int) -> list[tuple[str, bytes]]:
    tau = np.zeros(1, dtype=TAU_DTYPE)
    other_version = bytearray(encode(MsgType.TAU, tau, epoch_ns=swarm_epoch_ns, step=1, t_s=0.0, wall_ns=0))
    other_version[2] = PROTOCOL_VERSION + 1
    command = encode(MsgType.COMMAND, np.zeros(1, dtype=COMMAND_DTYPE), epoch_ns=swarm_epoch_ns, step=5,
                     t_s=0.0, wall_ns=0)
    # Another version last on each key: a ring channel of size 1 only shows a node the newest one.
    return [("tau", b"\x00garbage"), ("tau", command), ("tau", bytes(other_version)),
            ("command", b"UV\x01\x03" + b"\xff" * 50), ("command", bytes(other_version)),
            ("obstacles", b""), ("state/plant-1", b"not a state"), ("state/plant-1", bytes(other_version)),
            ("event/operator/intruder", b"{not json"), ("block/tau", b"UB\x02\x00\x09"),
            ("block/tau", encode_block([bytes(other_version)])), ("block/state/plant-1", encode_block([b"short"]))]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_garbage_and_other_versions_are_dropped_and_logged(tmp_path, mode):
    scenario = load_scenario(write_scenario(tmp_path, 20.0 if mode == "lockstep" else 3.0))
    out = tmp_path / "out"
    with Cluster(scenario.source, mode, out / "logs") as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            epoch = watch.wait_progress(100)["epoch_ns"]
            garbage = _garbage(epoch)
            target = 1000 if mode == "lockstep" else 200
            while True:  # keep injecting until the run is well past it
                for key, payload in garbage:
                    watch.put(key, payload)
                try:
                    watch.wait_progress(target, timeout_s=0.05)
                    break
                except queue.Empty:
                    continue
            reply = list(watch.session.get(watch.keys.teleop, payload=b"junk", timeout=5))
            assert reply and reply[0].err is not None
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert failed == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"]
    for name in ("plant/plant-1", "controller/controller", "recorder/recorder"):
        assert metrics["nodes"][name]["dropped"] > 0, name
    logs = {n.name: n.log_path.read_text() for n in cluster.nodes}
    other = f"protocol version {PROTOCOL_VERSION + 1}, this node speaks {PROTOCOL_VERSION}"
    for name in ("plant-1", "controller", "recorder"):
        assert "dropped a message" in logs[name] and other in logs[name], name
    assert "malformed" in logs["controller"] and "not a JSON event" in logs["recorder"]
    assert f"dropped a message on usv/{scenario.run.swarm}/{cluster.run_id}/teleop" in logs["operator"]
    if mode == "lockstep":
        run_inprocess(scenario, tmp_path / "inprocess", progress=False)
        for name in ("trajectory.csv", "task_errors.csv"):
            assert (out / name).read_bytes() == (tmp_path / "inprocess" / name).read_bytes(), name


def test_lockstep_block_frames_carry_the_messages_sent_step_by_step(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 2.5))
    out = tmp_path / "out"
    with Cluster(scenario.source, "lockstep", out / "logs") as cluster:
        recorder = start_run(cluster, scenario, out, plant_nodes=2, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            sent: queue.SimpleQueue = queue.SimpleQueue()
            keys = watch.keys
            for key in (keys.state_all, keys.tau, keys.command, keys.obstacles):
                for each in (key, keys.block(key)):
                    watch.session.declare_subscriber(each, lambda s: sent.put((str(s.key_expr), s.payload.to_bytes())))
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert failed == []
    by_key: dict[str, list[bytes]] = {}
    while not sent.empty():
        key, payload = sent.get()
        by_key.setdefault(key, []).append(payload)
    root = watch.keys.root
    plants = [k.rsplit("/", 1)[1] for k in by_key if k.startswith(f"{root}/state/")]
    assert len(plants) == 2
    last = scenario.run.n_steps
    for key in [f"{root}/tau", f"{root}/command", f"{root}/obstacles", *(f"{root}/state/{p}" for p in plants)]:
        # The watcher joins as the nodes start: it may miss what they sent before it subscribed.
        one_by_one = {decode(p).step: p for p in by_key[key] if decode(p).step != PROBE_STEP}
        frames = [decode_block(f) for f in by_key[watch.keys.block(key)]]
        data_frames = [f for f in frames if decode(f[0]).step != PROBE_STEP]  # a probe's frame holds one probe
        framed = [m for f in data_frames for m in f]
        first = decode(framed[0]).step
        assert first % 100 == 0 and first < last - 100, key
        assert [decode(m).step for m in framed] == list(range(first, last + 1)), key
        assert framed == [one_by_one[k] for k in range(first, last + 1)], f"{key}: not the same bytes"
        assert [len(f) for f in data_frames[:-1]] == [100] * (len(data_frames) - 1), key
    assert json.loads((out / "metrics.json").read_text())["complete"]


def test_teleop_takes_over_the_target_mid_run(tmp_path):
    # Long enough for teleop's own process to start and reach the operator on a loaded host (a 3 s run
    # ended first there); the command's step comes from the operator's event, not from the clock.
    scenario = load_scenario(write_scenario(tmp_path, TELEOP_RUN_S, obstacles=False))
    out = tmp_path / "out"
    with Cluster(scenario.source, "realtime", out / "logs") as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            watch.wait_progress(100)
            teleop = run_teleop("--run-id", cluster.run_id, "--center", "90", "310", "--sigma", "60")
            assert teleop.returncode == 0, teleop.stderr
            assert "takes X_h = [90.0, 310.0, 60.0] from step" in teleop.stdout
            applied = watch.wait_event(lambda d: d["event"] == "teleop", 60)
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert failed == []
    errors = np.genfromtxt(out / "task_errors.csv", delimiter=",", names=True)
    after = errors["t"] >= applied["step"] * scenario.run.step_s - 1e-9
    assert after.any() and (~after).any()
    np.testing.assert_array_equal(errors["target_x"][after], 90.0)
    np.testing.assert_array_equal(errors["target_y"][after], 310.0)
    assert not np.any(errors["target_x"][~after] == 90.0)


def test_silent_controller_in_lockstep_times_out_naming_it(tmp_path):
    """A connected but silent member (SIGSTOP) is caught by --input-timeout; the plants stop safely."""
    scenario = load_scenario(write_scenario(tmp_path, 60.0))
    out = tmp_path / "out"
    with Cluster(scenario.source, "lockstep", out / "logs", options=["--input-timeout", "1"]) as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            watch.wait_progress(100)
            controller = cluster.node("controller").proc
            controller.send_signal(signal.SIGSTOP)
            stopped = time.monotonic()
            try:
                zero = watch.wait_event(lambda d: d["event"] == "zero_thrust", 60)
                waited = time.monotonic() - stopped
            finally:
                controller.send_signal(signal.SIGCONT)
            supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert waited >= 1.0
    assert "no TAU for step" in zero["reason"] and "connected but silent" in zero["reason"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False
    assert "from controller 'controller' within 1 s (connected but silent)" in metrics["incomplete_reason"]


def test_lockstep_members_wait_for_a_recorder_that_trails_but_keeps_writing(tmp_path, monkeypatch):
    """The operator finishes up to 1200 steps before the recorder (a lockstep run of 1000 USVs:
    40 s). Members wait while the recorder's progress comes, not a fixed --input-timeout from
    their own end: the run completes although the recorder's tail outlasts timeout and grace.

    The recorder holds after its progress for steps 900 to 1800, each time for less than the members'
    timeout (`HOLD_ENV`: at those events, whatever the machine's speed); the operator finished at 800,
    the controller and the plants at 1000."""
    scenario = load_scenario(write_scenario(tmp_path, 20.0))
    out = tmp_path / "out"
    input_timeout_s, hold_s = 5.0, 2.0
    hold_steps = (900, 1200, 1500, 1800)
    assert scenario.run.n_steps + 1 - OPERATOR_LEAD < hold_steps[0]  # the operator has finished by then
    monkeypatch.setenv(HOLD_ENV, ",".join(f"{k}:{hold_s}" for k in hold_steps))
    with Cluster(scenario.source, "lockstep", out / "logs",
                 options=["--input-timeout", str(input_timeout_s)]) as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False, grace_s=1.0)
    # Every hold was made: the recorder's tail outlasted the timeout and the grace by construction.
    log = (out / "logs" / "recorder.log").read_text(encoding="utf-8")
    assert [f"held {hold_s:g} s after the progress of step {k}" in log for k in hold_steps] == [True] * 4
    assert len(hold_steps) * hold_s > input_timeout_s + 1.0
    assert not failed, [(n.name, n.proc.returncode) for n in failed]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"], metrics.get("incomplete_reason")
    assert metrics["steps"] == scenario.run.n_steps + 1
