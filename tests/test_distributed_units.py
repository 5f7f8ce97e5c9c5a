"""The distributed run's pieces that need no process: statistics, splitting, step assembly, config."""

import json
import logging
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import PROJECT_ROOT
from usv_swarm.distributed import split_usvs
from runtime.checks import implausible_records
from runtime.clocks import Stats
from runtime.node import Node, RunPlan, parse_alive_key
from usv_swarm.nodes.assembly import StepAssembler
from runtime.feed import BLOCK_BYTES, steps_per_block
from runtime.wire import (COMMAND_DTYPE, OBSTACLE_DTYPE, STATE_DTYPE, TAU_DTYPE, Keys, MsgType, TauFlag,
                            decode, encode)
from runtime.zenoh_config import make_config
from runtime.errors import RunAborted, vanished_node, vanished_reason
from usv_swarm.nodes.recorder import _root_abort


def test_stats_percentiles_and_moments():
    s = Stats()
    for v in range(1, 101):
        s.add(float(v))
    d = s.as_dict()
    assert d["n"] == 100
    assert d["mean_us"] == pytest.approx(50.5)
    assert d["p50_us"] == 50 and d["p99_us"] == 99 and d["max_us"] == 100
    assert d["std_us"] == pytest.approx(np.std(np.arange(1, 101)), abs=0.1)
    assert Stats().as_dict() == {"n": 0}


def test_split_usvs_contiguous_and_checked():
    assert split_usvs([1, 2, 3, 4, 5], 2) == [[1, 2, 3], [4, 5]]
    assert split_usvs([7, 8], 1) == [[7, 8]]
    with pytest.raises(ValueError, match="between 1 and the number of USVs"):
        split_usvs([1, 2], 3)


def test_alive_keys_parse_only_known_roles_of_this_run():
    keys = Keys("s1", "r1")
    assert parse_alive_key(keys, "usv/s1/r1/alive/plant/plant-1") == ("plant", "plant-1")
    assert parse_alive_key(keys, "usv/s1/r1/alive/pilot/x") is None
    assert parse_alive_key(keys, "usv/s2/r1/alive/plant/x") is None
    assert parse_alive_key(keys, "usv/s1/r2/alive/plant/x") is None
    assert parse_alive_key(keys, "usv/s1/r1/alive/plant/x/y") is None


def test_every_key_carries_swarm_and_run_id():
    keys = Keys("s1", "r1")
    for key in (keys.tau, keys.command, keys.obstacles, keys.teleop, keys.state_all, keys.alive_all,
                keys.events_all, keys.state("p"), keys.event("plant", "p"), keys.hull("p")):
        assert key.startswith("usv/s1/r1/"), key
    assert keys.role_and_name(keys.event("controller", "c"), "event") == ("controller", "c")
    for bad in ("", "a/b", "a*", "$x", "a b", "é", "x" * 65):
        with pytest.raises(ValueError, match="must be 1-64"):
            Keys("s1", bad)
        with pytest.raises(ValueError, match="must be 1-64"):
            Keys(bad, "r1")


def _state(ids, step):
    rec = np.zeros(len(ids), dtype=STATE_DTYPE)
    rec["usv"] = ids
    rec["x"] = np.arange(len(ids)) * 20.0 + step
    return rec


def _tau(ids, step, flags=0):
    rec = np.zeros(len(ids), dtype=TAU_DTYPE)
    rec["usv"], rec["tau_u"], rec["flags"] = ids, step, flags
    return rec


def _add(asm, kind, source, step, records):
    """One message into the assembler; the reason it was refused, or None."""
    refused = asm.add(kind, source, np.array([step]), records[None])
    return refused[0][1] if refused else None


def _add_pieces(asm, step):
    _add(asm, "command", "command", step, np.zeros(1, dtype=COMMAND_DTYPE))
    _add(asm, "obstacles", "obstacles", step, np.zeros(0, dtype=OBSTACLE_DTYPE))


def test_strict_assembly_waits_for_every_piece_in_step_order():
    asm = StepAssembler([1, 2, 3], {"a": [1, 2], "b": [3]}, n_steps=2, strict=True, grace=1)
    assert _add(asm, "state", "a", 0, _state([1, 2], 0)) is None
    _add(asm, "tau", "tau", 0, _tau([1, 2, 3], 0))
    _add_pieces(asm, 0)
    assert asm.ready() == []
    assert asm.missing() == ["STATE from plant 'b'"]
    _add(asm, "state", "b", 0, _state([3], 0))
    block, = asm.ready()
    assert block.steps.tolist() == [0]
    np.testing.assert_array_equal(block.states[0, :, 0], [0.0, 20.0, 0.0])
    assert "already recorded" in _add(asm, "state", "a", 0, _state([1, 2], 0))
    assert "not in the run's plan" in _add(asm, "state", "a", 1, _state([1, 3], 1))
    assert "safe-stop" in _add(asm, "tau", "tau", 1, _tau([1, 2, 3], 1, TauFlag.SAFE_STOP))
    assert "USVs are not the scenario's" in _add(asm, "tau", "tau", 1, _tau([1, 2], 1))
    assert "beyond step" in _add(asm, "command", "command", 10**6, np.zeros(1, dtype=COMMAND_DTYPE))


def test_a_batch_refuses_its_bad_messages_and_keeps_the_others():
    asm = StepAssembler([1, 2], {"a": [1, 2]}, n_steps=5, strict=True, grace=1)
    batch = np.stack([_state([1, 2], 0), _state([2, 1], 1), _state([1, 2], 2)])
    assert asm.add("state", "a", np.array([0, 1, 2]), batch) == [(1, "STATE from a node or with USVs not in "
                                                                   "the run's plan")]
    assert sorted(asm.states) == [0, 2]


def test_lenient_assembly_holds_tau_and_skips_steps_without_states():
    asm = StepAssembler([1, 2], {"a": [1, 2]}, n_steps=5, strict=False, grace=2)
    for k in range(5):
        _add_pieces(asm, k)
        if k != 1:
            _add(asm, "state", "a", k, _state([1, 2], k))
        if k != 2:
            _add(asm, "tau", "tau", k, _tau([1, 2], k))
    written = [(k, tau_u) for block in asm.ready() for k, tau_u in zip(block.steps, block.tau["tau_u"][:, 0])]
    # step 1 has no states (skipped); step 2 has no TAU and is written with step 1's, which the plants held.
    assert written == [(0, 0), (2, 1), (3, 3), (4, 4)]
    assert (asm.steps_skipped, asm.steps_with_held_tau) == (1, 1)


def test_steps_carry_their_senders_stamps_for_the_realtime_jitter():
    """A step's stamp is its last plant's STATE (the step is out once every plant published it) and
    its own TAU's; a held TAU has none. The jitter meter reads them as the recorder's arrivals."""
    from usv_swarm.nodes.recorder import JitterMeter

    asm = StepAssembler([1, 2], {"a": [1], "b": [2]}, n_steps=3, strict=False, grace=1)
    t0, dt_ns = 10**18, 10**7
    late = {(2, "b"): 3 * 10**6}  # plant b's STATE 2 went out 3 ms late
    for k in range(4):
        _add_pieces(asm, k)
        for plant, usv in (("a", 1), ("b", 2)):
            sent = t0 + k * dt_ns + late.get((k, plant), 0) + (1000 if plant == "b" else 0)
            asm.add("state", plant, np.array([k]), _state([usv], k)[None], np.array([sent]))
        if k != 1:
            asm.add("tau", "tau", np.array([k]), _tau([1, 2], k)[None], np.array([t0 + k * dt_ns + 5 * 10**6]))
    block, = asm.ready()
    assert block.state_sent_ns == [t0 + 1000, t0 + dt_ns + 1000, t0 + 2 * dt_ns + 3 * 10**6 + 1000, t0 + 3 * dt_ns + 1000]
    assert block.tau_sent_ns == [t0 + 5 * 10**6, None, t0 + 2 * dt_ns + 5 * 10**6, t0 + 3 * dt_ns + 5 * 10**6]
    meter = JitterMeter(0.01)
    for k, ns in zip(block.steps.tolist(), block.state_sent_ns):
        meter.add(k, ns * 1e-9)
    assert meter.stats.n == 3 and abs(meter.stats.as_dict()["max_us"] - 3000.0) < 1.0


def test_blocks_split_where_the_obstacle_set_changes():
    asm = StepAssembler([1], {"a": [1]}, n_steps=3, strict=True, grace=1)
    for k in range(4):
        obstacles = np.zeros(1 if k < 2 else 2, dtype=OBSTACLE_DTYPE)
        obstacles["obstacle"] = [7, 8][:len(obstacles)]
        _add(asm, "state", "a", k, _state([1], k))
        _add(asm, "tau", "tau", k, _tau([1], k))
        _add(asm, "command", "command", k, np.zeros(1, dtype=COMMAND_DTYPE))
        _add(asm, "obstacles", "obstacles", k, obstacles)
    assert [b.steps.tolist() for b in asm.ready()] == [[0, 1], [2, 3]]


def test_plausibility_checks_every_float_and_allows_no_obstacles():
    ok = decode(encode(MsgType.OBSTACLES, np.zeros(0, dtype=OBSTACLE_DTYPE), epoch_ns=1, step=3, t_s=0.3, wall_ns=0))
    assert implausible_records(ok) is None
    rec = np.zeros(2, dtype=STATE_DTYPE)
    rec["r"][1] = np.nan
    bad = decode(encode(MsgType.STATE, rec, epoch_ns=1, step=3, t_s=0.3, wall_ns=0))
    assert implausible_records(bad) == "STATE with non-finite values"
    obstacle = np.zeros(1, dtype=OBSTACLE_DTYPE)
    obstacle["radius_safe_m"], obstacle["radius_avoid_m"] = 30.0, 20.0
    wrong = decode(encode(MsgType.OBSTACLES, obstacle, epoch_ns=1, step=3, t_s=0.3, wall_ns=0))
    assert "radius_safe_m < radius_avoid_m" in implausible_records(wrong)
    empty = decode(encode(MsgType.COMMAND, np.zeros(0, dtype=COMMAND_DTYPE), epoch_ns=1, step=3, t_s=0.3,
                          wall_ns=0))
    assert "one record" in implausible_records(empty)


def test_config_defaults_are_peer_without_multicast(tmp_path):
    conf = make_config(listen=["tcp/127.0.0.1:0"], connect=["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/192.0.2.1:7447"] } }')
    conf = make_config(config_file=path)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/192.0.2.1:7447"]
    with pytest.raises(ValueError, match="zenoh mode"):
        make_config(mode="bridge")


def _offline_node(epoch_ns: int) -> Node:
    """A Node's decoding without a session: what `decode_many` and `_decode` need."""
    node = object.__new__(Node)
    node.plan = RunPlan(epoch_ns=epoch_ns, mode="lockstep", n_steps=10, step_s=0.1, controller="c",
                        members={}, plants={})
    node.drops, node.heard, node.log = {}, set(), logging.getLogger("test")
    return node


@pytest.mark.parametrize("kind, msg_type, dtype, count", [
    ("state", MsgType.STATE, STATE_DTYPE, 3), ("tau", MsgType.TAU, TAU_DTYPE, 3),
    ("command", MsgType.COMMAND, COMMAND_DTYPE, 1), ("obstacles", MsgType.OBSTACLES, OBSTACLE_DTYPE, 2)])
def test_decode_many_takes_exactly_what_decode_takes(kind, msg_type, dtype, count):
    rng = np.random.default_rng(count)
    payloads = []
    for k in range(400):
        rec = np.zeros(count, dtype=dtype)
        for name in dtype.names:
            if dtype[name].kind == "f":
                rec[name] = rng.normal(size=count) * 10
        if msg_type is MsgType.OBSTACLES:
            rec["radius_safe_m"] = rng.uniform(-0.5, 5, count)
            rec["radius_avoid_m"] = rec["radius_safe_m"] + rng.uniform(-0.5, 5, count)
        if msg_type is MsgType.COMMAND:
            rec["sigma"] = rng.uniform(-0.5, 5)
        if k % 17 == 0:
            rec[[n for n in dtype.names if dtype[n].kind == "f"][0]] = np.nan
        step = -1 if k % 31 == 0 else k
        payload = bytearray(encode(msg_type, rec, epoch_ns=5 if k % 23 else 6, step=step, t_s=0.0, wall_ns=0))
        if k % 13 == 0:  # a flipped byte in the header: magic, version, type or count
            payload[rng.integers(0, 8)] ^= 0xFF
        payloads.append(bytes(payload if k % 29 else payload[:-3]))
    one_by_one = _offline_node(5)
    want = [(item.msg.step, item.msg.records.tobytes()) for item in
            (one_by_one._decode(kind, "usv/s/r/x", p) for p in payloads) if item is not None]
    at_once = _offline_node(5)
    got = [(int(s), r.tobytes()) for steps, records, _ in at_once.decode_many(kind, "usv/s/r/x", payloads)
           for s, r in zip(steps, records)]
    assert sorted(got) == sorted(want) and 100 < len(want) < 390
    assert at_once.drops == one_by_one.drops and at_once.heard == one_by_one.heard


def _scheduling_in_a_process(priority: int, unprivileged: bool) -> list[str]:
    """use_fifo_scheduling in a fresh process; `unprivileged`: in a user namespace, without CAP_SYS_NICE."""
    code = ("import os\n"
            "from runtime import clocks\n"
            f"print(clocks.use_fifo_scheduling({priority}))\n"
            "print(clocks.scheduling)\n"
            "print(os.sched_getscheduler(0) == os.SCHED_FIFO)\n")
    prefix = ["unshare", "--user", "--map-root-user"] if unprivileged else []
    done = subprocess.run([*prefix, sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          cwd=PROJECT_ROOT, env={**os.environ, "PYTHONPATH": str(PROJECT_ROOT)})
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()


@pytest.mark.skipif(not hasattr(os, "SCHED_FIFO"), reason="SCHED_FIFO is Linux's")
def test_realtime_scheduling_is_taken_where_allowed_and_refused_with_the_reason():
    """SCHED_FIFO where the process may (root or CAP_SYS_NICE); otherwise the normal scheduler, the
    reason in the warning and in the node's stats, and no failure. Priority 0 leaves the process alone."""
    if os.geteuid() == 0:
        assert _scheduling_in_a_process(10, unprivileged=False) == ["None", "SCHED_FIFO 10", "True"]
    if os.geteuid() == 0 and shutil.which("unshare") is None:
        pytest.skip("no unshare(1) to take CAP_SYS_NICE away")
    warning, recorded, fifo = _scheduling_in_a_process(10, unprivileged=os.geteuid() == 0)
    assert "refused SCHED_FIFO 10" in warning and "--realtime-priority 0" in warning
    assert recorded.startswith("normal (SCHED_FIFO 10 refused") and fifo == "False"
    assert _scheduling_in_a_process(0, unprivileged=False) == ["None", "normal", "False"]


def test_a_client_node_waits_for_a_router_that_starts_after_it(tmp_path):
    """Zenoh's client tries its router once by default; the nodes' configs retry for 10 s (unless the
    user's file sets connect/timeout_ms), so nodes and router may start in any order."""
    import socket
    import threading
    import time

    import zenoh

    from runtime.zenoh_config import make_config

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    own = tmp_path / "client.json5"
    own.write_text('{ mode: "client", connect: { timeout_ms: 0 } }')
    assert json.loads(make_config(connect=[endpoint], config_file=own).get_json("connect/timeout_ms")) == 0
    assert json.loads(make_config(connect=[endpoint]).get_json("connect/timeout_ms")) is None  # peers retry anyway
    router_conf = make_config(listen=[endpoint], mode="router")
    sessions = []
    starter = threading.Timer(1.0, lambda: sessions.append(zenoh.open(router_conf)))
    started = time.monotonic()
    starter.start()
    try:
        client = zenoh.open(make_config(connect=[endpoint], mode="client"))
        client.close()
    finally:
        starter.join()
        for s in sessions:
            s.close()
    assert time.monotonic() - started >= 1.0


def test_probes_have_their_publishers_real_size_and_are_ignored_as_data():
    """A publisher's first message of a size costs Zenoh about 10 ms (6 kB, 2026-12-23): the handshake's
    probes carry the records a publisher will send, all zero, so that cost is paid before t0; a node
    counts one as heard and takes no data from it."""
    import zenoh

    from runtime.wire import PROBE_STEP, decode

    with zenoh.open(make_config()) as session:
        key = "usv/s/r/state/plant-1"
        inbox = session.declare_subscriber(key, zenoh.handlers.FifoChannel(8))
        node = _offline_node(5)
        node.session, node._decl, node._probed = session, [], []
        node._congestion = zenoh.CongestionControl.DROP
        node.publisher(key, MsgType.STATE, 100)
        node.send_probes()
        payload = inbox.recv().payload.to_bytes()
    msg = decode(payload)
    assert msg.step == PROBE_STEP and len(msg.records) == 100 and not msg.records["x"].any()
    assert node._decode("state", key, payload) is None and ("state", "plant-1") in node.heard


def test_the_recorder_names_the_abort_at_the_root_of_a_cascade():
    # The controller is killed; the operator ends the run for it, and plant-3, seeing the operator go
    # before the controller, ends it "because the operator vanished": whichever abort comes first.
    def abort(source, cause):
        return RunAborted(f"plant node '{source}' ended the run: {cause}", source=source, cause=cause)

    controller_lost = vanished_reason("controller", "controller", "usv/x/alive/controller/controller")
    operator = abort("operator", controller_lost)
    plant_3 = abort("plant-3", vanished_reason("operator", "operator", "usv/x/alive/operator/operator"))
    plant_1 = abort("plant-1", controller_lost)
    for order in ([plant_3, operator, plant_1], [plant_3, plant_1, operator], [operator, plant_3]):
        assert _root_abort(order[0], order) in (operator, plant_1)
    assert _root_abort(plant_3, [plant_3]) is plant_3  # nothing it relays came in
    # Two nodes that each say the other vanished: no loop, one of them.
    a = abort("a", vanished_reason("plant", "b", "k"))
    b = abort("b", vanished_reason("plant", "a", "k"))
    assert _root_abort(a, [a, b]) in (a, b)
    assert vanished_node("operator node 'operator' vanished (its liveliness token k is gone)") == "operator"
    assert vanished_node("no TAU for step 3") is None


def test_a_block_frame_holds_a_hundred_steps_of_a_small_swarm_and_a_few_of_a_large_one():
    assert steps_per_block(MsgType.STATE, 6) == 100  # paper sim 1: 100 x 376 bytes
    assert steps_per_block(MsgType.STATE, 100) == BLOCK_BYTES // (40 + 100 * 56) == 11
    assert steps_per_block(MsgType.STATE, 500) == steps_per_block(MsgType.TAU, 1000) == 2  # 1000 USVs, 2 plants
    assert steps_per_block(MsgType.STATE, 2000) == 1  # a message over BLOCK_BYTES still goes, alone



def test_after_an_abort_the_recorder_takes_every_members_data_up_to_its_last_word(tmp_path):
    """A plant fails at step 51 of a lockstep run: its block of states and its abort, then the controller's
    block of TAU and its abort, come after the recorder met the first abort. The recorder keeps taking
    its block inputs until each present member said its last word (a fixed wait lost all 51 steps on a
    loaded host), and the aborts come back in order."""
    import threading

    import zenoh

    from runtime.inbox import Queued
    from usv_swarm.scenario import load_scenario
    from runtime.wire import encode_block

    keys = Keys("gather", "r1")
    epoch = 7
    scenario = load_scenario(PROJECT_ROOT / "scenarios" / "paper_sim1_static_obstacles.toml")
    endpoint = f"unixsock-stream/{tmp_path / 'recorder.sock'}"
    with zenoh.open(make_config([endpoint])) as recorder_session:
        node = Node(session=recorder_session, keys=keys, role="recorder", name="recorder", mode="lockstep",
                    scenario=scenario, digest="gather", log=logging.getLogger("test"))
        Queued(node, keys.block(keys.state_all), "state", 1024, framed=True)
        Queued(node, keys.block(keys.tau), "tau", 1024, framed=True)
        node.declare_alive()
        node.plan = RunPlan(epoch_ns=epoch, mode="lockstep", n_steps=200, step_s=0.01, controller="controller",
                            members={"recorder": "recorder", "plant-1": "plant", "controller": "controller"},
                            plants={"plant-1": [1, 2]})
        with zenoh.open(make_config(connect=[endpoint])) as members:
            tokens = [members.liveliness().declare_token(keys.alive(role, name))
                      for role, name in (("plant", "plant-1"), ("controller", "controller"))]
            while {"plant-1", "controller"} - set(node.present):
                node.next(0.05)
            node.watching = True

            def speak(role, name, key, msg_type, dtype):
                records = np.zeros(2, dtype=dtype)
                records["usv"] = [1, 2]
                block = [encode(msg_type, records, epoch_ns=epoch, step=k, t_s=k * 0.01, wall_ns=0)
                         for k in range(51)]
                members.put(keys.block(key), encode_block(block))
                members.put(keys.event(role, name), json.dumps({"event": "abort", "node": name, "role": role,
                                                                "epoch_ns": epoch, "reason": f"{name} stops"}))

            speak("plant", "plant-1", keys.state("plant-1"), MsgType.STATE, STATE_DTYPE)
            taken = []  # as the recorder's step loop takes them, up to the abort it raises
            with pytest.raises(RunAborted, match="plant-1 stops"):
                while True:
                    taken += node.next_batch(1.0)
            late = threading.Timer(1.0, speak, ("controller", "controller", keys.tau, MsgType.TAU, TAU_DTYPE))
            late.start()
            items, aborts = node.gather_last_words(60.0)
            items += taken
            late.join()
            del tokens
    steps = {kind: sorted(decode(p).step for item in items if item.kind == kind for p in item.payloads)
             for kind in ("state", "tau")}
    assert steps == {"state": list(range(51)), "tau": list(range(51))}
    assert [a.source for a in aborts] == ["controller"] and "controller stops" in aborts[0].reason


def test_a_nodes_memory_is_its_own_not_its_launchers():
    """A launcher that held 600 MB starts a process: ru_maxrss carries the 600 MB over exec (every node
    of a sim 1 run reported the launcher's 761.3 MB), the node's own peak does not."""
    child = ("import json, resource\nfrom runtime.node import process_memory_mb\n"
             "print(json.dumps({**process_memory_mb(), 'ru_maxrss_mb': resource.getrusage(resource.RUSAGE_SELF)"
             ".ru_maxrss / 1024}))")
    launcher = ("import subprocess, sys\nheld = bytearray(600 * 2**20)\n"
                "print(subprocess.run([sys.executable, '-c', sys.argv[1]], capture_output=True, text=True).stdout)")
    out = subprocess.run([sys.executable, "-c", launcher, child], capture_output=True, text=True, timeout=120,
                         cwd=PROJECT_ROOT)
    memory = json.loads(out.stdout)
    assert memory["ru_maxrss_mb"] > 600  # what getrusage says: the launcher's
    assert memory["peak_rss_mb"] < 300 and 0 < memory["pss_mb"] <= memory["peak_rss_mb"], memory


def test_a_malformed_recorder_hold_names_the_variable_and_the_part():
    from usv_swarm.nodes.recorder import HOLD_ENV, _ProgressHolds

    assert _ProgressHolds("900:2, 1200:0.5", logging.getLogger("test"))._holds == {900: 2.0, 1200: 0.5}
    with pytest.raises(ValueError, match=rf"{HOLD_ENV}='900:2,soon': 'soon' is not STEP:SECONDS"):
        _ProgressHolds("900:2,soon", logging.getLogger("test"))
