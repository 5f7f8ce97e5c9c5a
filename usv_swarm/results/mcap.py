"""``run.mcap``: the run for Foxglove, and the same channels live on a Foxglove WebSocket server.

Written with foxglove-sdk: its well-known message types (``foxglove.PoseInFrame``,
``foxglove.SceneUpdate``, ``foxglove.FrameTransform``, protobuf-encoded in its compiled core)
and named JSON schemas go through one `foxglove.Context` to its MCAP writer and, with
``--foxglove-ws``, to its WebSocket server, so the file and the live view carry the same
messages. Log time and every message's timestamp are simulation time, t_k = k dt (0 at
the run's start).

Channels (frame ``ned``: x north, y east, z down [m]; headings from north towards east):

- ``/tf``, ``foxglove.FrameTransform``: ``world`` (Foxglove's z-up frame: x east, y north,
  z up) to ``ned``, a half turn about the bisector of x and y, once per step;
- ``/usv/<id>/pose``, ``foxglove.PoseInFrame`` in ``ned``: position (x, y, 0), orientation
  the yaw psi about ned's z (down): quaternion (0, 0, sin psi/2, cos psi/2);
- ``/tau``, JSON ``usv_swarm.Tau``: ``usvs``, one object per USV in the scenario's order, with
  usv (its id), tau_u [N], tau_r [N.m], psi_err [rad] (one message for the swarm: a message
  costs the SDK about 2 us, more than its content);
- ``/task_error``, JSON ``usv_swarm.TaskError``: e1, e2 [m], e3 [m^2] (Eq. 6), target_x,
  target_y [m], sigma_m2 (the commanded sigma_d);
- ``/scene/obstacles``, ``foxglove.SceneUpdate``: one entity ``obstacle/<id>`` each, two flat
  cylinders of radius r_o (safe) and R_o (avoidance);
- ``/scene/target``, ``foxglove.SceneUpdate``: entity ``target``, a sphere at the target and
  a flat cylinder of the commanded RMS radius (the spread).

One message per channel and recorded step. The file is written as ``run.mcap.tmp`` as the
run goes (zstd chunks of 1 MB) and renamed ``run.mcap`` when closed, finished or aborted: a
``run.mcap`` is always a whole file. After a failed write or a killed writer the temporary
file is removed.

`--mcap auto` (the default) writes it up to `AUTO_MAX_TRAJECTORY_ROWS` rows of
trajectory.csv (USVs x steps); its cost, about 6 us of CPU a row (docs/performance.md), would
reach a minute by 10^7 rows.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import foxglove
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from foxglove.messages import (Color, CylinderPrimitive, FrameTransform, Pose, PoseInFrame, Quaternion, SceneEntity,
                               SceneEntityDeletion, SceneEntityDeletionType, SceneUpdate, SpherePrimitive, Vector3)

from controller import SigmaNormalisation, sigma_divisor
from usv_swarm.results.foxglove_encoding import Template, markers, timestamp_field
from usv_swarm.results.block import StepBlock, repr_texts
from usv_swarm.results.options import parse_ws_address, wants_mcap

MCAP_NAME = "run.mcap"
MCAP_TMP_NAME = MCAP_NAME + ".tmp"
FRAME = "ned"
WORLD = "world"
#: world (x east, y north, z up) -> ned (x north, y east, z down): a half turn about (1, 1, 0)/sqrt 2.
_NED_IN_WORLD = Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0, w=0.0)
_SAFE_COLOR = Color(r=0.85, g=0.1, b=0.1, a=0.6)
_AVOID_COLOR = Color(r=1.0, g=0.55, b=0.0, a=0.2)
_TARGET_COLOR = Color(r=0.1, g=0.7, b=0.2, a=0.9)
_SPREAD_COLOR = Color(r=0.2, g=0.4, b=1.0, a=0.15)
#: Thickness of the flat cylinders drawing circles on the water [m]; the avoidance disc is
#: thinner so the safe one shows through it.
_DISC_M = 0.2
_TARGET_DIAMETER_M = 4.0


def _number_schema(name: str, fields: dict[str, str]) -> foxglove.Schema:
    """A JSON schema `name` of an object of required numbers, each described by its unit."""
    doc = {"title": name, "type": "object", "required": list(fields),
           "properties": {f: {"type": "number", "description": d} for f, d in fields.items()}}
    return foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(doc).encode())


_TAU_OF_USV = {"usv": "vehicle id", "tau_u": "surge force [N]", "tau_r": "yaw moment [N.m]",
               "psi_err": "heading error psi - psi^a [rad]"}
TAU_SCHEMA = foxglove.Schema(name="usv_swarm.Tau", encoding="jsonschema", data=json.dumps({
    "title": "usv_swarm.Tau", "type": "object", "required": ["usvs"],
    "properties": {"usvs": {"type": "array", "description": "one entry per USV, in the scenario's order",
                            "items": {"type": "object", "required": list(_TAU_OF_USV), "properties": {
                                f: {"type": "number", "description": d} for f, d in _TAU_OF_USV.items()}}}}}).encode())
TASK_ERROR_SCHEMA = _number_schema("usv_swarm.TaskError", {
    "e1": "centre error, north [m]", "e2": "centre error, east [m]", "e3": "sigma error [m^2]",
    "target_x": "target north [m]", "target_y": "target east [m]", "sigma_m2": "commanded sigma_d [m^2]"})


class LiveServerError(OSError):
    """The live server cannot listen at its `--foxglove-ws` address (in use, not this host's)."""


@dataclass(frozen=True)
class FoxgloveOutput:
    """What a run sends to Foxglove: run.mcap (`mcap`), a live server at `ws` (host, port), or both.

    `sigma_normalisation` is the controller's: the commanded RMS radius is sqrt(sigma_d N_n / n)
    (`controller.sigma_divisor`).
    """

    mcap: bool
    ws: tuple[str, int] | None
    sigma_normalisation: SigmaNormalisation


def foxglove_output(mcap: str, foxglove_ws: str | None, trajectory_rows: int,
                    sigma_normalisation: SigmaNormalisation) -> FoxgloveOutput | None:
    """The `FoxgloveOutput` of the options `--mcap` and `--foxglove-ws`; None when they ask for nothing.

    Raises `FoxgloveOptionError` for a value out of range.
    """
    write = wants_mcap(mcap, trajectory_rows)
    ws = None if foxglove_ws is None else parse_ws_address(foxglove_ws)
    if not write and ws is None:
        return None
    return FoxgloveOutput(write, ws, sigma_normalisation)



def _disc(x: float, y: float, diameter_m: float, thickness_m: float, color: Color) -> CylinderPrimitive:
    """A flat cylinder on the water: a circle of `diameter_m` seen from above."""
    return CylinderPrimitive(pose=Pose(position=Vector3(x=x, y=y), orientation=Quaternion(w=1.0)),
                             size=Vector3(x=diameter_m, y=diameter_m, z=thickness_m),
                             bottom_scale=1.0, top_scale=1.0, color=color)


def _pose_template() -> Template:
    """PoseInFrame without its timestamp; fields x, y, qz, qw."""
    x, y, qz, qw = markers(4)
    return Template(PoseInFrame(frame_id=FRAME, pose=Pose(position=Vector3(x=x, y=y),
                                                          orientation=Quaternion(z=qz, w=qw))).encode(), 4)


def _target_template() -> Template:
    """SceneUpdate of the target; fields x, y of the sphere, x, y, diameter of the spread disc."""
    m = markers(5)
    sphere = SpherePrimitive(pose=Pose(position=Vector3(x=m[0], y=m[1]), orientation=Quaternion(w=1.0)),
                             size=Vector3(x=_TARGET_DIAMETER_M, y=_TARGET_DIAMETER_M, z=_TARGET_DIAMETER_M),
                             color=_TARGET_COLOR)
    spread = CylinderPrimitive(pose=Pose(position=Vector3(x=m[2], y=m[3]), orientation=Quaternion(w=1.0)),
                               size=Vector3(x=m[4], y=m[4], z=_DISC_M / 2), bottom_scale=1.0, top_scale=1.0,
                               color=_SPREAD_COLOR)
    entity = SceneEntity(frame_id=FRAME, id="target", frame_locked=True, spheres=[sphere], cylinders=[spread])
    return Template(SceneUpdate(entities=[entity]).encode(), 5, repeated={4: 2})


def _obstacles_template(obstacle_ids: list[int]) -> Template:
    """SceneUpdate replacing every entity by the obstacles'; fields x, y, 2 R_o, x, y, 2 r_o of each."""
    m = iter(markers(6 * len(obstacle_ids)))
    entities = []
    for oid in obstacle_ids:
        discs = []
        for thickness, color in ((_DISC_M / 2, _AVOID_COLOR), (_DISC_M, _SAFE_COLOR)):
            x, y, diameter = next(m), next(m), next(m)
            discs.append(CylinderPrimitive(pose=Pose(position=Vector3(x=x, y=y), orientation=Quaternion(w=1.0)),
                                           size=Vector3(x=diameter, y=diameter, z=thickness), bottom_scale=1.0,
                                           top_scale=1.0, color=color))
        entities.append(SceneEntity(frame_id=FRAME, id=f"obstacle/{oid}", frame_locked=True, cylinders=discs))
    update = SceneUpdate(deletions=[SceneEntityDeletion(type=SceneEntityDeletionType.All)], entities=entities)
    return Template(update.encode(), 6 * len(obstacle_ids),
                    repeated={3 * i + 2: 2 for i in range(2 * len(obstacle_ids))})


def _json_objects(*objects: dict[str, np.ndarray]) -> list[list[bytes]]:
    """For each of `objects` (key -> equal-length arrays), one JSON object per row, the keys in their order.

    Integers as integers, floats as repr writes them (the shortest digits that read back the same), NaN and infinities
    as null (JSON has none); all are formatted in one call into Arrow (a call costs as much as a
    few hundred values).
    """
    values = np.concatenate([v for fields in objects for v in fields.values() if v.dtype.kind == "f"])
    texts = repr_texts(values)
    finite = np.isfinite(values)
    if not finite.all():
        texts = pc.if_else(pa.array(finite), texts, "null")
    out, at = [], 0
    for fields in objects:
        parts = []
        for i, (name, column) in enumerate(fields.items()):
            if column.dtype.kind == "f":
                text, at = texts.slice(at, len(column)), at + len(column)
            else:  # ids
                text = pc.cast(pa.array(column), pa.string())
            parts += [("{" if i == 0 else ",") + json.dumps(name) + ":", text]
        out.append(pc.binary_join_element_wise(*parts, "}", "").cast(pa.binary()).to_pylist())
    return out


class _FileOfTheWriter:
    """run.mcap.tmp as the SDK's MCAP writer sees it: the first OSError is kept in `error`, not given back.

    The SDK reports a failed write only when the file is closed, and meanwhile prints a line for
    every message logged (millions on a full disk). Here every write seems done, those from the
    first failure on are dropped (the position the writer checks goes on as if they were not),
    and `FoxgloveLog.add` raises the error after the block.
    """

    def __init__(self, path: Path):
        self._file = open(path, "wb")
        self.error: OSError | None = None
        self._position = self._end = 0

    def _do(self, operation, *args):
        if self.error is None:
            try:
                operation(*args)
            except OSError as exc:
                self.error = exc

    def write(self, data) -> int:
        self._do(self._file.write, data)
        self._position += len(data)
        self._end = max(self._end, self._position)
        return len(data)

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        self._position = offset + {os.SEEK_SET: 0, os.SEEK_CUR: self._position, os.SEEK_END: self._end}[whence]
        self._do(self._file.seek, self._position)
        return self._position

    def flush(self):
        self._do(self._file.flush)

    def close(self):
        self.flush()
        try:
            self._file.close()
        except OSError as exc:
            self.error = self.error or exc
        if self.error is not None:
            raise self.error


def _protobuf_channel(topic: str, message_type, context: foxglove.Context) -> foxglove.Channel:
    """A channel of a Foxglove well-known type, logged as bytes `usv_swarm.results.foxglove_encoding` makes."""
    return foxglove.Channel(topic, schema=message_type.get_schema(), message_encoding="protobuf", context=context)


class FoxgloveLog:
    """The channels of `usv_swarm.results.mcap` on run.mcap in `out_dir` and/or a live server.

    `add` logs steps of a `StepBlock`; `close` finishes the file (renamed run.mcap) and stops
    the server; `discard` stops both and removes the file. Raises OSError when the file
    cannot be made, `LiveServerError` when the server's address cannot be bound.
    """

    def __init__(self, out_dir: Path, output: FoxgloveOutput, usv_ids=()):
        """`usv_ids`: the run's USVs, whose pose channels are made before the live server starts."""
        context = self._context = foxglove.Context()
        self._tmp = out_dir / MCAP_TMP_NAME if output.mcap else None
        self.path = out_dir / MCAP_NAME if output.mcap else None
        self._sigma_normalisation = output.sigma_normalisation
        self._writer = self._server = self._file = None
        self._poses: dict[int, foxglove.Channel] = {}
        self._tf = _protobuf_channel("/tf", FrameTransform, context)
        # world -> ned never changes: only its timestamp goes in front.
        self._tf_body = FrameTransform(parent_frame_id=WORLD, child_frame_id=FRAME, translation=Vector3(),
                                       rotation=_NED_IN_WORLD).encode()
        self._tau = foxglove.Channel("/tau", schema=TAU_SCHEMA, message_encoding="json", context=context)
        self._task = foxglove.Channel("/task_error", schema=TASK_ERROR_SCHEMA, message_encoding="json", context=context)
        self._obstacles = _protobuf_channel("/scene/obstacles", SceneUpdate, context)
        self._target = _protobuf_channel("/scene/target", SceneUpdate, context)
        # Every channel before the server: a client then has them all in its first advertisement. One made
        # while a client is connected is advertised to it before the server knows it, and a subscription
        # sent at once is refused ("unknown channel": tests/test_results_mcap.py failed so once in CI).
        for usv in usv_ids:
            self._pose_channel(int(usv))
        self._pose_template, self._target_template = _pose_template(), _target_template()
        self._obstacle_templates: dict[tuple[int, ...], Template] = {}
        try:
            if self._tmp is not None:
                self._file = _FileOfTheWriter(self._tmp)
                self._writer = foxglove.open_mcap(self._file, context=context)
            if output.ws is not None:
                host, port = output.ws
                try:
                    self._server = foxglove.start_server(name="usv-swarm", host=host, port=port, context=context)
                except RuntimeError as exc:  # the SDK's error for an address it cannot bind
                    raise LiveServerError(f"--foxglove-ws {host}:{port}: cannot listen there: {exc}") from None
                print(f"usv-swarm: Foxglove live view on ws://{host}:{self._server.port}", file=sys.stderr, flush=True)
        except BaseException:
            self.discard()
            raise

    def add(self, block: StepBlock, start: int, stop: int):
        """Log steps `start` to `stop` (exclusive) of `block` on every channel, in step order."""
        steps = slice(start, stop)
        k, n = stop - start, len(block.usv_ids)
        channels = [self._pose_channel(int(v)) for v in block.usv_ids]
        half = block.states[steps, :, 2] / 2
        poses = self._pose_template.fill(np.stack([block.states[steps, :, 0], block.states[steps, :, 1],
                                                   np.sin(half), np.cos(half)], axis=-1).reshape(k * n, 4))
        sigma = block.sigma[steps]
        tau, task = _json_objects(
            {"usv": np.tile(block.usv_ids, k), "tau_u": block.tau[steps, :, 0].ravel(), "tau_r": block.tau[steps, :, 1].ravel(),
             "psi_err": block.psi_err[steps].ravel()},
            {"e1": block.e_h[steps, 0], "e2": block.e_h[steps, 1], "e3": block.e_h[steps, 2],
             "target_x": block.target[steps, 0], "target_y": block.target[steps, 1], "sigma_m2": sigma})
        spread_m = 2 * np.sqrt(np.maximum(sigma, 0.0) * (sigma_divisor(n, self._sigma_normalisation) / n))
        target = block.target[steps]
        targets = self._target_template.fill(np.column_stack([target, target, np.nan_to_num(spread_m)]))
        obstacles = self._obstacles_template(block.obstacle_ids).fill(np.stack([
            block.obstacle_positions[steps, :, 0], block.obstacle_positions[steps, :, 1],
            2 * block.obstacle_avoid_radius_m[steps], block.obstacle_positions[steps, :, 0],
            block.obstacle_positions[steps, :, 1], 2 * block.obstacle_safe_radius_m[steps]], axis=-1).reshape(k, -1))
        # The messages are bytes already: `Channel.base.log` takes them without the Python checks of
        # `Channel.log`, which cost as much as the logging itself.
        tf, tau_log, task_log = self._tf.base.log, self._tau.base.log, self._task.base.log
        obstacles_log, target_log = self._obstacles.base.log, self._target.base.log
        pose_logs = [pose.base.log for pose in channels]
        # Slices of one bytes object per kind: a row of a uint8 array and its tobytes() cost four times as much.
        pose_bytes, pose_size = poses.tobytes(), poses.shape[1]
        obstacle_bytes, obstacle_size = obstacles.tobytes(), obstacles.shape[1]
        target_bytes, target_size = targets.tobytes(), targets.shape[1]
        for j, t_s in enumerate(block.t_s[steps].tolist()):
            ns = round(t_s * 1e9)
            stamp = timestamp_field(ns)
            tf(stamp + self._tf_body, ns)
            at = j * n * pose_size
            for pose_log in pose_logs:
                pose_log(stamp + pose_bytes[at:at + pose_size], ns)
                at += pose_size
            tau_log(b'{"usvs":[' + b",".join(tau[j * n:(j + 1) * n]) + b"]}", ns)
            task_log(task[j], ns)
            obstacles_log(obstacle_bytes[j * obstacle_size:(j + 1) * obstacle_size], ns)
            target_log(target_bytes[j * target_size:(j + 1) * target_size], ns)
        if self._file is not None and self._file.error is not None:
            raise self._file.error

    def close(self):
        """Finish run.mcap (it now holds every step logged) and stop the live server; OSError if it cannot be."""
        self._stop_server()
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()
            file, self._file = self._file, None
            file.close()
            os.replace(self._tmp, self.path)

    def discard(self):
        """Stop without finishing the file, and remove it (after a failed write)."""
        self._stop_server()
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()  # into a file that drops writes after a failure: it cannot fail
        if self._file is not None:
            file, self._file = self._file, None
            try:
                file.close()
            except OSError:
                pass  # the file goes anyway
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)

    def _stop_server(self):
        if self._server is not None:
            server, self._server = self._server, None
            server.stop()

    def _pose_channel(self, usv: int) -> foxglove.Channel:
        """A USV's pose channel, made when it is first recorded if it was not among `usv_ids`."""
        if usv not in self._poses:
            self._poses[usv] = _protobuf_channel(f"/usv/{usv}/pose", PoseInFrame, self._context)
        return self._poses[usv]

    def _obstacles_template(self, obstacle_ids: np.ndarray) -> Template:
        key = tuple(obstacle_ids.tolist())
        if key not in self._obstacle_templates:
            self._obstacle_templates[key] = _obstacles_template(list(key))
        return self._obstacle_templates[key]
