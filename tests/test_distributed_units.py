"""The distributed run's pieces that need no process: statistics, splitting, step assembly, config."""

import json

import numpy as np
import pytest

from usv_swarm.distributed import split_usvs
from usv_swarm.nodes.common import Stats, implausible_records, parse_alive_key
from usv_swarm.nodes.recorder import StepAssembler
from usv_swarm.wire import (COMMAND_DTYPE, OBSTACLE_DTYPE, STATE_DTYPE, TAU_DTYPE, Keys, Message,
                            MsgType, TauFlag, decode, encode)
from usv_swarm.zenoh_config import make_config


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


def _msg(msg_type, step, records):
    return Message(msg_type, 1, step, step * 0.1, 0, records)


def _state(ids, step):
    rec = np.zeros(len(ids), dtype=STATE_DTYPE)
    rec["usv"] = ids
    rec["x"] = np.arange(len(ids)) * 20.0 + step
    return _msg(MsgType.STATE, step, rec)


def _tau(ids, step, flags=0):
    rec = np.zeros(len(ids), dtype=TAU_DTYPE)
    rec["usv"], rec["tau_u"], rec["flags"] = ids, step, flags
    return _msg(MsgType.TAU, step, rec)


def _pieces(step):
    return (_msg(MsgType.COMMAND, step, np.zeros(1, dtype=COMMAND_DTYPE)),
            _msg(MsgType.OBSTACLES, step, np.zeros(0, dtype=OBSTACLE_DTYPE)))


def test_strict_assembly_waits_for_every_piece_in_step_order():
    asm = StepAssembler([1, 2, 3], {"a": [1, 2], "b": [3]}, n_steps=2, strict=True, grace=1)
    command, obstacles = _pieces(0)
    assert asm.add("state", "a", _state([1, 2], 0)) is None
    asm.add("tau", "tau", _tau([1, 2, 3], 0))
    asm.add("command", "command", command)
    asm.add("obstacles", "obstacles", obstacles)
    assert list(asm.ready()) == []
    assert asm.missing() == ["STATE from plant 'b'"]
    asm.add("state", "b", _state([3], 0))
    (k, states, *_), = asm.ready()
    assert k == 0
    np.testing.assert_array_equal(asm.assemble_states(states)[:, 0], [0.0, 20.0, 0.0])
    assert "already recorded" in asm.add("state", "a", _state([1, 2], 0))
    assert "not in the run's plan" in asm.add("state", "a", _state([1, 3], 1))
    assert "safe-stop" in asm.add("tau", "tau", _tau([1, 2, 3], 1, TauFlag.SAFE_STOP))


def test_lenient_assembly_holds_tau_and_skips_steps_without_states():
    asm = StepAssembler([1, 2], {"a": [1, 2]}, n_steps=5, strict=False, grace=2)
    for k in range(5):
        command, obstacles = _pieces(k)
        asm.add("command", "command", command)
        asm.add("obstacles", "obstacles", obstacles)
        if k != 1:
            asm.add("state", "a", _state([1, 2], k))
        if k != 2:
            asm.add("tau", "tau", _tau([1, 2], k))
    written = [(k, tau.step) for k, _, tau, *_ in asm.ready()]
    # step 1 has no states (skipped); step 2 has no TAU and is written with step 1's, which the plants held.
    assert written == [(0, 0), (2, 1), (3, 3), (4, 4)]
    assert (asm.steps_skipped, asm.steps_with_held_tau) == (1, 1)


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
