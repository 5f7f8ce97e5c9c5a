"""A local run admits only its own nodes; its bookkeeping cannot be bent by headers; realtime says what happened.

Real node processes over real Zenoh sessions. A stranger is a process without the run's
secret (it may know every key); an insider holds the secret and plays a broken or forged
member, which is what the step windows and the sender checks guard against.
"""

import argparse
import json
import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from test_distributed_faults import TELEOP_RUN_S, Observer, run_teleop
from test_distributed_lockstep import assert_same_results, write_scenario
from usv_swarm.distributed import Cluster, run_distributed, start_run, supervise
from usv_swarm.inprocess import run_inprocess
from runtime.localrun import LocalRun, RunAuth, find_run, LocalRunError
from usv_swarm.scenario import load_scenario
from runtime.wire import STATE_DTYPE, TAU_DTYPE, MsgType, encode, encode_block
from runtime.zenoh_config import make_config

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]
FAR_STEP = 10 ** 12


def _tau(n_usv: int, epoch: int, step: int, tau_u: float) -> bytes:
    rec = np.zeros(n_usv, dtype=TAU_DTYPE)
    rec["usv"] = np.arange(1, n_usv + 1)
    rec["tau_u"], rec["tau_r"] = tau_u, tau_u / 10
    return encode(MsgType.TAU, rec, epoch_ns=epoch, step=step, t_s=0.0, wall_ns=time.time_ns())


def _state(ids, epoch: int, step: int) -> bytes:
    rec = np.zeros(len(ids), dtype=STATE_DTYPE)
    rec["usv"] = ids
    rec["x"] = 1e4
    return encode(MsgType.STATE, rec, epoch_ns=epoch, step=step, t_s=0.0, wall_ns=time.time_ns())


def test_run_folder_is_private_and_removed(tmp_path):
    run = LocalRun("s1", "x.toml", tmp_path, "realtime")
    try:
        assert run.dir.stat().st_mode & 0o777 == 0o700
        assert run.dir.parent.stat().st_mode & 0o777 == 0o700
        auth = run.dir / "auth"
        assert auth.stat().st_mode & 0o777 == 0o600
        secret = RunAuth.from_run_dir(run.dir)
        assert secret.user == run.run_id and len(secret.password) == 64
        assert run.endpoint("plant-1").startswith("unixsock-stream/") and str(run.dir) in run.endpoint("plant-1")
        run.publish({"operator": run.endpoint("operator")})
        assert find_run(run.run_id).endpoints == {"operator": run.endpoint("operator")}
        assert json.loads((run.dir / "run.json").read_text())["mode"] == "realtime"
        assert find_run(run.run_id).describe().startswith(f"run {run.run_id} of swarm 's1' (realtime, x.toml")
        other = LocalRun("s1", "x.toml", tmp_path)
        try:
            assert other.run_id != run.run_id
            assert RunAuth.from_run_dir(other.dir).password != secret.password
        finally:
            other.close()
    finally:
        run.close()
    assert not run.dir.exists()
    with pytest.raises(LocalRunError, match=f"no live run on this host for run id '{run.run_id}'"):
        find_run(run.run_id)


def test_teleop_says_when_the_run_has_no_operator(tmp_path):
    run = LocalRun("s1", "x.toml", tmp_path)
    try:
        run.publish({"controller": run.endpoint("controller")})
        proc = run_teleop("--run-id", run.run_id, "--center", "90", "310", "--sigma", "60")
    finally:
        run.close()
    assert proc.returncode == 3 and f"run {run.run_id} of swarm 's1'" in proc.stderr
    assert "has no operator node" in proc.stderr and "Traceback" not in proc.stderr


def test_a_stranger_can_neither_join_nor_steer_nor_listen(tmp_path):
    """Without the secret: no link to any node, nothing received, the run equals the in-process one."""
    scenario = load_scenario(write_scenario(tmp_path, 3.0))
    out = tmp_path / "out"
    with Cluster(scenario.source, "lockstep", out / "logs", out_dir=out) as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        keys_root = f"usv/{scenario.run.swarm}/{cluster.run_id}"
        endpoints = [n.endpoint for n in cluster.nodes]
        received = []
        wrong = RunAuth(cluster.run_id, "0" * 64, cluster.local_run.auth.dictionary_file)
        strangers = [zenoh.open(make_config(connect=endpoints)),
                     zenoh.open(make_config(connect=endpoints, auth=wrong))]
        listener = zenoh.open(make_config(connect=endpoints))  # only listens: its own puts would loop back
        try:
            listener.declare_subscriber(f"{keys_root}/**", lambda sample: received.append(str(sample.key_expr)))
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:  # what the attacks of issue 9 sent, repeatedly
                for s in strangers:
                    s.put(f"{keys_root}/event/controller/controller",
                          json.dumps({"event": "abort", "node": "controller", "role": "controller",
                                      "reason": "stranger"}))
                    s.put(f"{keys_root}/tau", _tau(4, 0, 0, 5e5))
                    s.put(f"{keys_root}/state/plant-1", _state([1, 2, 3, 4], 0, FAR_STEP))
                time.sleep(0.02)
            linked = [len(list(s.info.peers_zid())) for s in strangers + [listener]]
        finally:
            for s in strangers + [listener]:
                s.close()
        failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert linked == [0, 0, 0], "a node accepted a link from a process without the run's secret"
    assert received == []
    assert failed == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] and metrics["dropped_messages"] == 0
    run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    assert_same_results(tmp_path / "inprocess", out)


def test_two_runs_of_one_scenario_at_once_never_mix(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 3.0))
    results: dict[str, dict] = {}

    def run(name):
        results[name] = run_distributed(scenario, tmp_path / name, "lockstep", argparse.Namespace(quiet=True))

    threads = [threading.Thread(target=run, args=(name,)) for name in ("a", "b")]
    for t in threads:
        t.start()
        time.sleep(0.3)
    for t in threads:
        t.join(150)
    assert set(results) == {"a", "b"}
    run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    for name in ("a", "b"):
        assert results[name]["complete"] and results[name]["dropped_messages"] == 0, name
        assert_same_results(tmp_path / "inprocess", tmp_path / name)


def test_teleop_steers_the_run_it_names_and_refuses_to_guess(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, TELEOP_RUN_S, obstacles=False))
    outs = [tmp_path / "a", tmp_path / "b"]
    with Cluster(scenario.source, "realtime", outs[0] / "logs", out_dir=outs[0]) as a, \
            Cluster(scenario.source, "realtime", outs[1] / "logs", out_dir=outs[1]) as b:
        recorders = [start_run(c, scenario, out, progress=False) for c, out in ((a, outs[0]), (b, outs[1]))]
        with Observer(a, scenario.run.swarm) as watch_a:
            watch_a.wait_progress(100)
            guess = run_teleop("--swarm", scenario.run.swarm, "--center", "90", "310", "--sigma", "60")
            assert guess.returncode == 3
            assert "2 live runs match" in guess.stderr and a.run_id in guess.stderr and b.run_id in guess.stderr
            assert find_run(a.run_id).mode == "realtime"
            named = run_teleop("--run-id", a.run_id, "--center", "90", "310", "--sigma", "60")
            assert named.returncode == 0, named.stderr
            assert f"run {a.run_id}: operator 'operator' takes X_h = [90.0, 310.0, 60.0]" in named.stdout
            watch_a.wait_event(lambda d: d["event"] == "teleop", 60)
        failed = [supervise(c, r, scenario.run.n_steps, progress=False) for c, r in zip((a, b), recorders)]
    assert failed == [[], []]
    targets = [np.genfromtxt(out / "task_errors.csv", delimiter=",", names=True)["target_x"] for out in outs]
    assert np.any(targets[0] == 90.0) and not np.any(targets[1] == 90.0)
    gone = run_teleop("--run-id", a.run_id, "--center", "90", "310", "--sigma", "60")
    assert gone.returncode == 3 and f"no live run on this host for run id '{a.run_id}'" in gone.stderr


def test_teleop_that_cannot_reach_the_operator_keeps_trying_then_says_so_in_one_line(tmp_path):
    """The operator's socket is in run.json but nothing answers on it (a host too loaded to accept, a
    node not up yet): teleop tries again for --timeout, then ends with exit 3 and one line."""
    run = LocalRun("s1", "x.toml", tmp_path)
    try:
        run.publish({"operator": run.endpoint("operator")})
        started = time.monotonic()
        teleop = run_teleop("--run-id", run.run_id, "--center", "90", "310", "--sigma", "60", "--timeout", "2")
        took_s = time.monotonic() - started
    finally:
        run.close()
    assert teleop.returncode == 3, teleop.stderr
    assert teleop.stderr.count("\n") == 1 and "Traceback" not in teleop.stderr, teleop.stderr
    assert teleop.stderr.startswith(f"usv-swarm teleop: could not reach the operator within 2 s (run {run.run_id}")
    assert took_s >= 2.0


def test_forged_steps_are_dropped_in_bounded_memory_lockstep(tmp_path):
    """An insider floods future-step STATEs and TAUs, one by one and in the recorder's block frames:
    every node drops them, the run equals in-process."""
    scenario = load_scenario(write_scenario(tmp_path, 20.0))
    out = tmp_path / "out"
    with Cluster(scenario.source, "lockstep", out / "logs", out_dir=out) as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            epoch = watch.wait_progress(100)["epoch_ns"]
            states = []
            for i in range(3000):
                states.append(_state([1, 2, 3, 4], epoch, FAR_STEP + i))
                watch.put("state/plant-1", states[-1])
                if i % 10 == 0:
                    tau = _tau(4, epoch, FAR_STEP + i, 5e5)
                    watch.put("tau", tau)
                    watch.put("block/tau", encode_block([tau]))
                    watch.put("block/state/plant-1", encode_block(states))
                    states = []
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert failed == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] and metrics["steps"] == scenario.run.n_steps + 1
    for name in ("controller/controller", "recorder/recorder", "plant/plant-1"):
        assert metrics["nodes"][name]["dropped"] >= 300, name
    logs = {n.name: n.log_path.read_text() for n in cluster.nodes}
    assert f"STATE for step {FAR_STEP}" in logs["controller"]
    assert "no producer can be there yet" in logs["recorder"]
    run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    assert_same_results(tmp_path / "inprocess", out)


def test_forged_steps_are_dropped_realtime(tmp_path):
    """A TAU for step 10^12 would never look stale; a STATE for it would make the recorder skip the run."""
    scenario = load_scenario(write_scenario(tmp_path, 3.0))
    out = tmp_path / "out"
    with Cluster(scenario.source, "realtime", out / "logs", out_dir=out) as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            epoch = watch.wait_progress(50)["epoch_ns"]
            for _ in range(20):
                watch.put("tau", _tau(4, epoch, FAR_STEP, 5e5))
                watch.put("state/plant-1", _state([1, 2, 3, 4], epoch, FAR_STEP))
                time.sleep(0.01)
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert failed == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] and metrics["steps"] >= 0.9 * (scenario.run.n_steps + 1)
    logs = {n.name: n.log_path.read_text() for n in cluster.nodes}
    assert f"tau for step {FAR_STEP}, beyond step" in logs["plant-1"]
    assert f"state for step {FAR_STEP}" in logs["controller"]
    traj = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    # A forged 5e5 N TAU held for many steps would have flung the hulls far off the course.
    assert np.abs(traj["x"]).max() < 1e3 and np.abs(traj["y"]).max() < 1e3


def test_run_control_comes_only_from_members_and_the_result_names_the_sender(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 20.0))
    out = tmp_path / "out"
    with Cluster(scenario.source, "lockstep", out / "logs", out_dir=out) as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            epoch = watch.wait_progress(100)["epoch_ns"]
            forged = {"event": "abort", "epoch_ns": epoch, "reason": "forged"}
            watch.put("event/controller/intruder", json.dumps({**forged, "node": "intruder", "role": "controller"}))
            watch.put("event/operator/operator", json.dumps({**forged, "node": "controller", "role": "controller"}))
            watch.put("event/plant/plant-1", json.dumps({"event": "go", "epoch_ns": epoch, "t0_wall_ns": 0}))
            watch.wait_progress(600)
            watch.put("event/operator/operator",
                      json.dumps({**forged, "node": "operator", "role": "operator", "reason": "operator gave up"}))
            supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    logs = {n.name: n.log_path.read_text() for n in cluster.nodes}
    assert "'abort' from controller 'intruder', not a member of this run" in logs["plant-1"]
    assert "event whose node or role is not its key's" in logs["plant-1"]
    assert "'go' from plant 'plant-1': only the controller starts a run" in logs["recorder"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False and metrics["steps"] >= 600
    assert "operator node 'operator' ended the run: operator gave up" in metrics["incomplete_reason"]


def test_a_stalled_plant_never_integrates_stale_tau_and_the_run_says_so(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 5.0))
    out = tmp_path / "out"
    stale_periods = 5
    with Cluster(scenario.source, "realtime", out / "logs", out_dir=out,
                 options=["--stale-periods", str(stale_periods), "--input-timeout", "10"]) as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            watch.wait_progress(100)
            plant = cluster.node("plant-1").proc
            plant.send_signal(signal.SIGSTOP)
            time.sleep(1.5)
            plant.send_signal(signal.SIGCONT)
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert failed == []
    metrics = json.loads((out / "metrics.json").read_text())
    stalled = 1.5 / scenario.run.step_s
    assert metrics["complete"]
    degraded = metrics["degraded"]
    # Of the ~150 steps caught up after SIGCONT, all but the first `stale_periods` are at zero thrust.
    assert degraded["plant_steps_unpublished"] >= 0.8 * stalled
    assert degraded["zero_thrust_steps"] >= 0.8 * stalled - stale_periods
    assert degraded["steps_skipped"] >= 0.8 * stalled
    # No bound on held_tau_steps: a TAU held for up to `stale_periods` is what the plant is meant to
    # do when the controller is late, and on a loaded machine it is late often (72 of 500 steps
    # with two study workers on the 2 cores).
