"""Property-based fuzzing (hypothesis) of every decoder of outside input.

- `runtime.wire.decode`: arbitrary bytes and mutated valid messages give a
  `Message` or a `WireError`, and `implausible_records` judges any decoded one;
- `runtime.wire.decode_block`: arbitrary bytes and mutated valid block frames give
  their messages or a `WireError`;
- JSON events, through `Node.next` (the public path to `Node._on_event`): arbitrary
  bytes, arbitrary JSON and event-shaped documents give an item, None (dropped) or a
  `RunEnded` (an ``abort`` ends the run by design), never another exception;
- the scenario loader: arbitrary bytes, arbitrary TOML documents and structured
  mutations of the real scenarios in scenarios/ give a `Scenario` or a `ScenarioError`.

Examples are derandomized (the same on every run) and few enough to keep the suite
quick on a loaded machine; no test measures time.
"""

import json
import logging
import math
import tomllib
import uuid

import numpy as np
import pytest
import tomli_w
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import SCENARIOS
from runtime.checks import implausible_records
from runtime.node import Node
from runtime.errors import RunEnded
from usv_swarm.scenario import Scenario, ScenarioError, load_scenario
from runtime.wire import (BLOCK_MAGIC, HEADER_SIZE, MAGIC, PROTOCOL_VERSION, RECORD_DTYPES, Keys, Message, MsgType,
                            WireError, decode, decode_block, encode, encode_block)
from runtime.zenoh_config import make_config

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
#: Loading a scenario checks its FMU (fmpy's validator): fewer examples.
FUZZ_SCENARIO = settings(FUZZ, max_examples=40)


# -- the binary wire protocol ------------------------------------------------------------

def _valid_message(draw_type: MsgType, count: int, data: bytes) -> bytes:
    dtype = RECORD_DTYPES[draw_type]
    raw = (data * (1 + count * dtype.itemsize // max(1, len(data))))[:count * dtype.itemsize]
    records = np.frombuffer(raw.ljust(count * dtype.itemsize, b"\0"), dtype=dtype, count=count)
    return encode(draw_type, records, epoch_ns=1, step=3, t_s=0.03, wall_ns=5)


@st.composite
def mutated_messages(draw) -> bytes:
    """A valid message, then bytes flipped, cut, appended or a header field replaced."""
    payload = bytearray(_valid_message(draw(st.sampled_from(list(MsgType))), draw(st.integers(0, 8)),
                                       draw(st.binary(min_size=1, max_size=64))))
    for _ in range(draw(st.integers(1, 4))):
        how = draw(st.sampled_from(["flip", "cut", "append", "header"]))
        if how == "flip" and payload:
            i = draw(st.integers(0, len(payload) - 1))
            payload[i] = draw(st.integers(0, 255))
        elif how == "cut":
            del payload[draw(st.integers(0, len(payload))):]
        elif how == "append":
            payload += draw(st.binary(max_size=64))
        elif len(payload) >= HEADER_SIZE:
            offset, size = draw(st.sampled_from([(0, 2), (2, 1), (3, 1), (4, 4), (16, 8), (24, 8)]))
            payload[offset:offset + size] = draw(st.binary(min_size=size, max_size=size))
    return bytes(payload)


def _decode_or_refuse(payload: bytes):
    try:
        msg = decode(payload)
    except WireError:
        return
    assert isinstance(msg, Message) and len(msg.records) * msg.records.itemsize == len(payload) - HEADER_SIZE
    reason = implausible_records(msg)
    assert reason is None or isinstance(reason, str)


@FUZZ
@given(st.binary(max_size=512))
def test_wire_decode_of_arbitrary_bytes_gives_a_message_or_a_wire_error(payload):
    _decode_or_refuse(payload)


@FUZZ
@given(mutated_messages())
def test_wire_decode_of_mutated_messages_gives_a_message_or_a_wire_error(payload):
    _decode_or_refuse(payload)


def test_the_mutation_strategy_reaches_valid_messages():
    payload = _valid_message(MsgType.STATE, 2, b"\x01")
    assert payload[:2] == MAGIC and payload[2] == PROTOCOL_VERSION and len(decode(payload).records) == 2


@st.composite
def mutated_blocks(draw) -> tuple[list[bytes], bytes]:
    """(messages, a block frame of them with bytes flipped, cut or appended: or none, half the time)."""
    messages = draw(st.lists(st.binary(max_size=40), max_size=5))
    frame = bytearray(encode_block(messages))
    if draw(st.booleans()):
        for _ in range(draw(st.integers(1, 3))):
            how = draw(st.sampled_from(["flip", "cut", "append"]))
            if how == "flip" and frame:
                i = draw(st.integers(0, len(frame) - 1))
                frame[i] = draw(st.integers(0, 255))
            elif how == "cut":
                del frame[draw(st.integers(0, len(frame))):]
            elif how == "append":
                frame += draw(st.binary(min_size=1, max_size=16))
    return messages, bytes(frame)


def _unframe_or_refuse(frame: bytes) -> list[bytes] | None:
    try:
        messages = decode_block(frame)
    except WireError:
        return None
    # Whatever it accepts is a partition of the frame after its header, each part after its length.
    assert 8 + sum(4 + len(m) for m in messages) == len(frame)
    return messages


@FUZZ
@given(st.binary(max_size=256))
def test_block_decode_of_arbitrary_bytes_gives_messages_or_a_wire_error(frame):
    _unframe_or_refuse(frame)


@FUZZ
@given(mutated_blocks())
def test_block_decode_of_mutated_frames_gives_messages_or_a_wire_error(case):
    messages, frame = case
    unframed = _unframe_or_refuse(frame)
    if frame == encode_block(messages):
        assert unframed == messages


def test_a_block_frame_of_another_version_is_refused_as_one():
    frame = bytearray(encode_block([b"x"]))
    assert frame[:2] == BLOCK_MAGIC and frame[2] == PROTOCOL_VERSION
    frame[2] = PROTOCOL_VERSION + 1
    with pytest.raises(WireError, match=f"protocol version {PROTOCOL_VERSION + 1}, this node speaks"):
        decode_block(bytes(frame))


# -- JSON events ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def node():
    """A recorder node on a real loopback session, fed through its inbox as the subscribers feed it."""
    scenario = load_scenario(SCENARIOS / "paper_sim1_static_obstacles.toml")
    with zenoh.open(make_config(["tcp/127.0.0.1:0"], [])) as session:
        n = Node(session=session, keys=Keys(f"fuzz{uuid.uuid4().hex[:8]}"), role="recorder", name="recorder",
                 mode="lockstep", scenario=scenario, digest="fuzz", log=logging.getLogger("fuzz"))
        yield n
        n.close()


def _feed_event(node: Node, payload: bytes):
    node.inbox.put(("event", node.keys.event("controller", "sender"), payload))
    try:
        item = node.next(0.0)
    except RunEnded as exc:
        assert isinstance(exc.reason, str)
        return
    assert item is None or item.kind == "event"


JSON_SCALARS = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) \
    | st.text(max_size=20)
JSON = st.recursive(JSON_SCALARS, lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(max_size=10), inner, max_size=4), max_leaves=20)
EVENT_NAMES = ["start", "go", "progress", "finished", "abort", "teleop", "zero_thrust", "unknown"]
EVENT_FIELDS = ["epoch_ns", "mode", "n_steps", "step_s", "scenario", "members", "plants", "node", "t0_wall_ns",
                "step", "reason", "role", "stats"]


@st.composite
def event_documents(draw) -> dict:
    doc = {"event": draw(st.sampled_from(EVENT_NAMES) | JSON)}
    for name in draw(st.lists(st.sampled_from(EVENT_FIELDS), max_size=8, unique=True)):
        doc[name] = draw(JSON)
    return doc


@FUZZ
@given(st.binary(max_size=256))
def test_events_of_arbitrary_bytes_are_dropped_or_taken(node, payload):
    _feed_event(node, payload)


@FUZZ
@given(JSON | event_documents())
def test_events_of_arbitrary_json_are_dropped_or_taken(node, doc):
    _feed_event(node, json.dumps(doc).encode())


# Crashes this fuzzing found in Node._on_event, now dropped like any other bad event.
def test_an_event_with_an_infinite_epoch_is_dropped(node):
    """int(1e400) raised OverflowError, which ended the node's loop."""
    before = sum(node.drops.values())
    _feed_event(node, b'{"event": "progress", "step": 1, "epoch_ns": 1e400}')
    assert sum(node.drops.values()) == before + 1


def test_a_deeply_nested_event_is_dropped(node):
    """json.loads of 100 000 nested lists raised RecursionError, which ended the node's loop."""
    before = sum(node.drops.values())
    _feed_event(node, b"[" * 100_000 + b"]" * 100_000)
    assert sum(node.drops.values()) == before + 1


# -- the scenario loader -------------------------------------------------------------------

def _load_or_refuse(tmp_path_factory, data: bytes):
    path = tmp_path_factory.mktemp("fuzz") / "scenario.toml"
    path.write_bytes(data)
    try:
        scenario = load_scenario(path)
    except ScenarioError as exc:
        assert exc.problems and str(path) in str(exc)
        return
    assert isinstance(scenario, Scenario) and scenario.run.n_steps >= 1


@FUZZ
@given(st.binary(max_size=512))
def test_scenario_of_arbitrary_bytes_is_refused_or_valid(tmp_path_factory, data):
    _load_or_refuse(tmp_path_factory, data)


TOML_SCALARS = st.booleans() | st.integers(-2**63, 2**63 - 1) | st.floats() | st.text(max_size=12)
TOML = st.recursive(TOML_SCALARS, lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(min_size=1, max_size=8), inner, max_size=4), max_leaves=16)
SCENARIO_KEYS = ["run", "geo", "usv", "operator", "hull", "hulls", "controller", "obstacle", "bridge"]


@FUZZ_SCENARIO
@given(st.dictionaries(st.sampled_from(SCENARIO_KEYS) | st.text(min_size=1, max_size=8), TOML, max_size=6))
def test_scenario_of_arbitrary_toml_documents_is_refused_or_valid(tmp_path_factory, doc):
    _load_or_refuse(tmp_path_factory, tomli_w.dumps(doc).encode())


REAL_SCENARIOS = sorted(SCENARIOS.glob("*.toml"))


def _paths(value, prefix=()):
    """Every key path into a TOML document (dict keys and list indices)."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, prefix + (i,))


EDGE_NUMBERS = st.sampled_from([0, -1, 1e-300, 1e300, math.inf, -math.inf, math.nan, 2**63 - 1, -2**63, 0.5])


@st.composite
def mutated_scenarios(draw) -> dict:
    doc = tomllib.loads(draw(st.sampled_from(REAL_SCENARIOS)).read_text(encoding="utf-8"))
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        path = draw(st.sampled_from(paths))
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        how = draw(st.sampled_from(["replace", "edge", "delete", "add"]))
        if how == "replace":
            parent[path[-1]] = draw(TOML)
        elif how == "edge":
            parent[path[-1]] = draw(EDGE_NUMBERS)
        elif how == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=8))] = draw(TOML)
    return doc


@FUZZ_SCENARIO
@given(mutated_scenarios())
def test_mutations_of_the_real_scenarios_are_refused_or_valid(tmp_path_factory, doc):
    _load_or_refuse(tmp_path_factory, tomli_w.dumps(doc).encode())


def test_a_step_count_beyond_float_range_is_a_scenario_error(tmp_path):
    doc = tomllib.loads((SCENARIOS / "paper_sim1_static_obstacles.toml").read_text(encoding="utf-8"))
    doc["run"].update(step_s=1e-300, duration_s=1e300)
    path = tmp_path / "s.toml"
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"run.step_s = 1e-300: 1e\+300 s / 1e-300 s is not a countable "
                                            "number of steps"):
        load_scenario(path)


# -- the MAVLink bridge's configuration (read-only: bridge/ is not edited here) -------------

BRIDGE_MINIMAL = {"profile": "ardupilot-guided",
                  "links": [{"usv": 0, "url": "udpout:127.0.0.1:14550", "target_system": 1}]}


@st.composite
def bridge_tables(draw):
    table = json.loads(json.dumps(BRIDGE_MINIMAL))
    for _ in range(draw(st.integers(0, 3))):
        path = draw(st.sampled_from([p for p in _paths(table) if p]))
        parent = table
        for k in path[:-1]:
            parent = parent[k]
        parent[path[-1]] = draw(TOML | EDGE_NUMBERS)
    return table


@FUZZ
@given(bridge_tables() | TOML)
def test_bridge_tables_are_refused_or_valid(tmp_path_factory, table):
    from bridge.config import BridgeConfig, BridgeConfigError, parse_bridge_config

    try:
        assert isinstance(parse_bridge_config(table, str(tmp_path_factory.getbasetemp() / "s.toml")), BridgeConfig)
    except BridgeConfigError as exc:
        assert "[bridge]" in str(exc)


@FUZZ
@given(st.text(max_size=256).map(lambda s: s.encode("utf-8")))
def test_bridge_files_of_arbitrary_text_are_refused_or_read(tmp_path_factory, data):
    from bridge.config import BridgeConfigError
    from usv_swarm.cli.bridge import read_bridge_table

    path = tmp_path_factory.mktemp("bridge") / "s.toml"
    path.write_bytes(data)
    try:
        read_bridge_table(path)
    except BridgeConfigError as exc:
        assert str(path) in str(exc)


def test_a_bridge_file_that_is_not_utf8_is_refused(tmp_path):
    """read_bridge_table raised UnicodeDecodeError, a traceback at the bridge node's start."""
    from bridge.config import BridgeConfigError
    from usv_swarm.cli.bridge import has_mavlink_plants, read_bridge_table

    path = tmp_path / "s.toml"
    path.write_bytes(b"\xff\xfe[bridge]\n")
    with pytest.raises(BridgeConfigError, match="not UTF-8"):
        read_bridge_table(path)
    assert has_mavlink_plants(path) is False
