"""run.mcap, read back with the mcap library as Foxglove reads it, and the live Foxglove WebSocket server.

Every channel is checked against the CSV files of the same run: one message per step, log
time = simulation time, the values those of the CSV rows (the CSV text is repr's digits, so
a double reads back equal).
"""

import argparse
import asyncio
import base64
import csv
import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from test_cli import PROJECT_ROOT, run_cli
from test_distributed_lockstep import write_scenario
from test_results_failures import small_disk  # noqa: F401 (a fixture)
from usv_swarm.distributed import run_distributed
from usv_swarm.inprocess import run_inprocess
from usv_swarm.results import ResultsWriter, close_abandoned
from usv_swarm.results.mcap import MCAP_NAME, MCAP_TMP_NAME, FoxgloveLog, FoxgloveOutput, foxglove_output
from usv_swarm.results.options import AUTO_MAX_TRAJECTORY_ROWS, FoxgloveOptionError, parse_ws_address, wants_mcap
from usv_swarm.scenario import load_scenario

pytestmark = pytest.mark.timeout(180)

USVS = (1, 2, 3, 4)
SCHEMAS = {"/tf": "foxglove.FrameTransform", "/tau": "usv_swarm.Tau", "/task_error": "usv_swarm.TaskError",
           "/scene/obstacles": "foxglove.SceneUpdate", "/scene/target": "foxglove.SceneUpdate",
           **{f"/usv/{i}/pose": "foxglove.PoseInFrame" for i in USVS}}


def read_mcap(path: Path) -> tuple[dict, dict[str, list]]:
    """The summary's topic -> (schema name, message count), and each topic's (log time, decoded message)."""
    messages: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {ch.topic: (summary.schemas[ch.schema_id].name, summary.statistics.channel_message_counts[cid])
                  for cid, ch in summary.channels.items()}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            messages.setdefault(channel.topic, []).append(message)
        f.seek(0)
        decoded = {}
        for schema, channel, message, value in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[t for t, (name, _) in topics.items() if name.startswith("foxglove.")], log_time_order=False):
            decoded.setdefault(channel.topic, []).append((message.log_time, value))
    for topic, (name, _) in topics.items():
        if not name.startswith("foxglove."):
            decoded[topic] = [(m.log_time, json.loads(m.data)) for m in messages[topic]]
    return topics, decoded


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def inprocess_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mcap")
    scenario = load_scenario(write_scenario(folder, 2.0, n_usv=len(USVS)))
    metrics = run_inprocess(scenario, folder / "inprocess", progress=False, mcap="on")
    return scenario, folder, metrics


def test_every_channel_holds_the_csv_values_of_every_step(inprocess_run):
    _, folder, metrics = inprocess_run
    out = folder / "inprocess"
    assert not (out / MCAP_TMP_NAME).exists()
    topics, decoded = read_mcap(out / MCAP_NAME)
    steps = metrics["steps"]
    assert steps == 201
    assert topics == {topic: (name, steps) for topic, name in SCHEMAS.items()}
    errors = read_csv(out / "task_errors.csv")
    times_ns = [round(float(row["t"]) * 1e9) for row in errors]
    for topic, values in decoded.items():
        assert [t for t, _ in values] == times_ns, topic

    trajectory = read_csv(out / "trajectory.csv")
    for usv in USVS:
        rows = [r for r in trajectory if int(r["usv"]) == usv]
        for row, (log_ns, pose) in zip(rows, decoded[f"/usv/{usv}/pose"], strict=True):
            assert pose.frame_id == "ned"
            assert pose.timestamp.seconds * 10**9 + pose.timestamp.nanos == log_ns
            p, q = pose.pose.position, pose.pose.orientation
            assert (p.x, p.y, p.z) == (float(row["x"]), float(row["y"]), 0.0)
            assert q.x == q.y == 0.0 and math.isclose(q.z ** 2 + q.w ** 2, 1.0, rel_tol=1e-15)
            assert math.isclose(math.remainder(2 * math.atan2(q.z, q.w) - float(row["psi"]), 2 * math.pi), 0.0,
                                abs_tol=1e-12)
    for j, (_, tau) in enumerate(decoded["/tau"]):
        rows = trajectory[j * len(USVS):(j + 1) * len(USVS)]
        assert tau["usvs"] == [{"usv": int(r["usv"]), "tau_u": float(r["tau_u"]), "tau_r": float(r["tau_r"]),
                                "psi_err": float(r["psi_err"])} for r in rows]

    for row, (_, task) in zip(errors, decoded["/task_error"], strict=True):
        assert {k: task[k] for k in ("e1", "e2", "e3", "target_x", "target_y")} == {
            k: float(row[k]) for k in ("e1", "e2", "e3", "target_x", "target_y")}
        assert task["sigma_m2"] == 80.0
    for row, (_, update) in zip(errors, decoded["/scene/target"], strict=True):
        (entity,) = update.entities
        assert entity.id == "target" and entity.frame_id == "ned" and entity.frame_locked
        (sphere,), (spread,) = entity.spheres, entity.cylinders
        target = (float(row["target_x"]), float(row["target_y"]))
        assert (sphere.pose.position.x, sphere.pose.position.y) == target
        assert (spread.pose.position.x, spread.pose.position.y) == target
        # sigma_d = 80 m^2 as printed (N_n = n^2): the commanded RMS radius is sqrt(n sigma_d).
        assert spread.size.x == spread.size.y == pytest.approx(2 * math.sqrt(len(USVS) * 80.0), rel=1e-15)

    obstacles = read_csv(out / "obstacles.csv")
    for j, (_, update) in enumerate(decoded["/scene/obstacles"]):
        assert [d.type for d in update.deletions] == [1]  # ALL: obstacles that left disappear
        rows = obstacles[j * 2:(j + 1) * 2]
        assert [e.id for e in update.entities] == [f"obstacle/{r['obstacle']}" for r in rows]
        for entity, row in zip(update.entities, rows):
            avoid, safe = entity.cylinders
            for disc, radius in ((avoid, "radius_avoid_m"), (safe, "radius_safe_m")):
                assert (disc.pose.position.x, disc.pose.position.y) == (float(row["x"]), float(row["y"]))
                assert disc.size.x == disc.size.y == 2 * float(row[radius])
    assert len({(e.cylinders[0].pose.position.x) for _, u in decoded["/scene/obstacles"] for e in u.entities
                if e.id == "obstacle/2"}) > 100, "the moving obstacle moves"

    for _, tf in decoded["/tf"]:
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "ned")
        r = tf.rotation
        # ned's x (north) is world's y, its y (east) world's x, its z (down) world's -z.
        assert (r.x, r.y, r.z, r.w) == pytest.approx((math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0), abs=1e-15)


def _raw_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return sorted((channel.topic, m.log_time, m.data) for _, channel, m in make_reader(f).iter_messages())


@pytest.mark.slow
def test_lockstep_writes_the_same_messages_as_in_process(inprocess_run):
    scenario, folder, _ = inprocess_run
    out = folder / "lockstep"
    metrics = run_distributed(scenario, out, "lockstep", argparse.Namespace(quiet=True, mcap="on"))
    assert metrics["complete"], metrics.get("incomplete_reason")
    for name in ("trajectory.csv", "obstacles.csv", "task_errors.csv"):
        assert (out / name).read_bytes() == (folder / "inprocess" / name).read_bytes(), name
    assert _raw_messages(out / MCAP_NAME) == _raw_messages(folder / "inprocess" / MCAP_NAME)


def test_off_writes_no_mcap_and_auto_stops_at_its_threshold(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 0.2, n_usv=2))
    run_inprocess(scenario, tmp_path / "off", progress=False, mcap="off")
    assert not list((tmp_path / "off").glob("run.mcap*"))
    assert wants_mcap("auto", AUTO_MAX_TRAJECTORY_ROWS) and not wants_mcap("auto", AUTO_MAX_TRAJECTORY_ROWS + 1)
    assert wants_mcap("on", 10**12) and not wants_mcap("off", 1)
    assert foxglove_output("off", None, 10, scenario.controller.sigma_normalisation) is None
    with pytest.raises(FoxgloveOptionError, match="--mcap 'sometimes': expected one of auto, on, off"):
        wants_mcap("sometimes", 1)


@pytest.mark.parametrize("text, address", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                           ("[::1]:0", ("::1", 0))])
def test_ws_address_defaults_to_localhost(text, address):
    assert parse_ws_address(text) == address


@pytest.mark.parametrize("value", ["http", "localhost:", "70000", ":80"])
def test_a_bad_ws_address_is_refused_naming_the_option_and_value(tmp_path, value):
    scenario = write_scenario(tmp_path, 0.2, n_usv=2)
    proc = run_cli("run", str(scenario), "--mode", "inprocess", "--out", str(tmp_path / "out"),
                   "--foxglove-ws", value)
    assert proc.returncode == 2
    assert f"argument --foxglove-ws: {value!r}: expected [HOST:]PORT" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()


def test_a_port_in_use_fails_the_run_naming_the_address(tmp_path):
    scenario = write_scenario(tmp_path, 0.2, n_usv=2)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = run_cli("run", str(scenario), "--mode", "inprocess", "--out", str(tmp_path / "out"),
                       "--foxglove-ws", str(port), "--no-plots")
    assert proc.returncode == 3, proc.stderr
    assert f"--foxglove-ws 127.0.0.1:{port}: cannot listen there" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_full_disk_leaves_no_mcap(tmp_path, small_disk):  # noqa: F811
    scenario = write_scenario(tmp_path, 20.0, n_usv=4)
    out = small_disk / "out"
    proc = run_cli("run", str(scenario), "--mode", "inprocess", "--out", str(out), "--no-plots", "--mcap", "on")
    assert proc.returncode == 3, proc.stderr
    assert "No space left on device" in proc.stderr and "error logging message" not in proc.stderr
    assert (out / "metrics.json").is_file() and not list(out.glob("run.mcap*"))


def test_a_writer_that_died_leaves_no_half_written_mcap(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, 0.2, n_usv=2))
    writer = ResultsWriter(tmp_path / "out", {"run": {"name": "x"}}, 10.0,
                           foxglove=foxglove_output("on", None, 10, scenario.controller.sigma_normalisation))
    writer.record(0.0, [1, 2], np.zeros((2, 6)), np.zeros((2, 2)), np.zeros(2), [], np.zeros((0, 2)), np.zeros(0),
                  np.zeros(0), np.zeros(3), np.zeros(2), np.zeros(2, bool), np.zeros(2, bool), sigma=80.0)
    writer.flush()
    assert (tmp_path / "out" / MCAP_TMP_NAME).is_file() and not (tmp_path / "out" / MCAP_NAME).exists()
    close_abandoned(tmp_path / "out", "recorder killed")
    assert not list((tmp_path / "out").glob("run.mcap*"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pose_class(channel: dict):
    """The protobuf class of a channel the server advertised, from the schema it sent (a FileDescriptorSet)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _connect(port: int, deadline: float):
    """A WebSocket client of the live server on `port`, retrying until it is up or `deadline` passes."""
    while True:
        try:
            # foxglove-sdk 0.30 speaks the Foxglove WebSocket protocol as "foxglove.sdk.v1" and refuses
            # the older name foxglove.websocket.v1 (HTTP 400).
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


async def _receive_poses(port: int, wanted: int, deadline: float) -> tuple[list, dict]:
    """Connect, subscribe to /usv/1/pose, take `wanted` messages."""
    async with await _connect(port, deadline) as ws:
        channel = None
        while channel is None:
            frame = json.loads(await asyncio.wait_for(ws.recv(), deadline - time.monotonic()))
            if frame["op"] == "advertise":
                channel = next((c for c in frame["channels"] if c["topic"] == "/usv/1/pose"), None)
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        poses = []
        while len(poses) < wanted:
            frame = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
            if isinstance(frame, bytes) and frame[0] == 1:  # message data: opcode, subscription, log time
                subscription, log_ns = int.from_bytes(frame[1:5], "little"), int.from_bytes(frame[5:13], "little")
                assert subscription == 7
                poses.append((log_ns, frame[13:]))
        return poses, channel


@pytest.mark.slow
def test_the_live_server_sends_the_poses_during_a_realtime_run(tmp_path):
    scenario = write_scenario(tmp_path, 8.0, n_usv=2)
    port = _free_port()
    run = subprocess.Popen([sys.executable, "-m", "usv_swarm", "run", str(scenario), "--mode", "realtime",
                            "--out", str(tmp_path / "out"), "--quiet", "--no-plots", "--mcap", "off",
                            "--foxglove-ws", f"127.0.0.1:{port}"], cwd=PROJECT_ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        poses, channel = asyncio.run(_receive_poses(port, 50, time.monotonic() + 60))
        assert run.poll() is None, "the run ended before the poses came: they were not live"
    finally:
        stdout, stderr = run.communicate(timeout=120)
    assert run.returncode in (0, 4), stderr  # 4: a realtime run on a loaded machine may be degraded
    assert channel["schemaName"] == "foxglove.PoseInFrame" and channel["encoding"] == "protobuf"
    pose_class = _pose_class(channel)
    trajectory = {round(float(r["t"]) * 1e9): r for r in read_csv(tmp_path / "out" / "trajectory.csv")
                  if r["usv"] == "1"}
    times = [t for t, _ in poses]
    assert times == sorted(times) and len(set(times)) == len(times)
    for log_ns, payload in poses:
        pose = pose_class.FromString(payload)
        row = trajectory[log_ns]
        assert (pose.pose.position.x, pose.pose.position.y) == (float(row["x"]), float(row["y"]))


async def _first_advertisement(port: int, deadline: float) -> list[str]:
    async with await _connect(port, deadline) as ws:
        while True:
            frame = json.loads(await asyncio.wait_for(ws.recv(), deadline - time.monotonic()))
            if frame["op"] == "advertise":
                return sorted(c["topic"] for c in frame["channels"])


def test_a_live_client_has_every_pose_channel_before_the_first_step(tmp_path):
    # A channel made while a client is connected reaches it before the server knows it, and a subscription
    # sent at once is refused: every USV's channel must exist when the server starts.
    port = _free_port()
    log = FoxgloveLog(tmp_path, FoxgloveOutput(False, ("127.0.0.1", port), "printed"), usv_ids=(1, 2, 3))
    try:
        topics = asyncio.run(_first_advertisement(port, time.monotonic() + 30))
    finally:
        log.close()
    assert {"/usv/1/pose", "/usv/2/pose", "/usv/3/pose"} <= set(topics)
