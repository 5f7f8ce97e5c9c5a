"""The console's view of a running swarm: a Zenoh session that watches what the recorder watches.

`LiveRun` subscribes to the run's STATE, TAU, COMMAND, OBSTACLES, events and liveliness
tokens and keeps the latest of each; `snapshot` is what the page draws, a few times a
second. Steering goes through the operator's queryables, exactly as `usv-swarm teleop`
does: `steer` sends a COMMAND to ``teleop``, `safe_stop` asks ``stop`` (the operator then
ends the run with an ``abort``, and every node makes its safe stop, docs/protocol.md).

Zenoh callbacks only copy under a lock: a slow callback would drop messages (STYLE.md).
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections import deque

import numpy as np
import zenoh

from controller import sigma_divisor
from usv_swarm.results.metrics import nearest_separation_m
from usv_swarm.scenario import Scenario
from usv_swarm.nodes.teleop_limits import check_teleop_command
from runtime.wire import (COMMAND_DTYPE, PROBE_STEP, Keys, MsgType, TauFlag, WireError, decode, encode)

#: The real-time factor is measured over the STATE messages of this last stretch of wall time [s].
RTF_WINDOW_S = 2.0
#: How long a steer or stop query waits for the operator's reply [s].
QUERY_TIMEOUT_S = 5.0
#: COMMAND and OBSTACLES kept by step: lockstep's operator publishes up to 1200 steps ahead of the
#: recorder (`OPERATOR_LEAD`), and the page shows those of the step the USVs are at.
KEPT_STEPS = 2048


class ConsoleRefused(RuntimeError):
    """The operator refused or did not answer a steer or stop; the message says why."""


class LiveRun:
    """One run of one swarm as the console sees it; `close` ends the session."""

    def __init__(self, conf: zenoh.Config, keys: Keys, scenario: Scenario, where: str):
        self.keys = keys
        self.where = where
        self._usv_ids = list(scenario.usv_ids)
        self._row = {u: i for i, u in enumerate(self._usv_ids)}
        self._r_r = scenario.controller.usv_safe_radius_m
        # sigma_d -> RMS radius of the spread the controller is asked for (docs/paper-reproduction.md).
        self._radius_per_sigma = sigma_divisor(len(self._usv_ids), scenario.controller.sigma_normalisation) \
            / len(self._usv_ids)
        self._lock = threading.Lock()
        n = len(self._usv_ids)
        self._pose = np.full((n, 3), np.nan)  # x, y, psi
        self._pose_step = np.full(n, -1, dtype=np.int64)
        self._usv_flags = np.zeros(n, dtype=np.int64)
        self._tau_flags = np.zeros(n, dtype=np.int64)
        self._commands: deque = deque(maxlen=KEPT_STEPS)  # (step, command)
        self._obstacles: deque = deque(maxlen=KEPT_STEPS)  # (step, [obstacle, ...])
        self._status = {"phase": "waiting for the run", "reason": None, "step": None, "n_steps": None,
                        "t_s": None, "mode": None, "recorded": 0, "dropped": 0, "zero_thrust_events": 0,
                        "stale_input_events": 0, "steps_missed": 0, "separation_violations": 0,
                        "clearance_violations": 0, "min_separation_m": None, "teleop": None, "nodes": {}}
        self._epoch: int | None = None
        self._last_step: dict[str, int] = {}
        self._rtf_samples: deque = deque()
        self._session = zenoh.open(conf)
        s = self._session
        self._decl = [s.declare_subscriber(keys.state_all, self._on_state),
                      s.declare_subscriber(keys.tau, self._on_tau),
                      s.declare_subscriber(keys.command, self._on_command),
                      s.declare_subscriber(keys.obstacles, self._on_obstacles),
                      s.declare_subscriber(keys.events_all, self._on_event),
                      s.liveliness().declare_subscriber(keys.alive_all, self._on_alive, history=True)]

    # -- what the page shows ---------------------------------------------------------

    def snapshot(self) -> dict:
        with self._lock:
            usvs = [{"id": u, "x": _num(p[0]), "y": _num(p[1]), "psi": _num(p[2]), "step": int(k),
                     "zero_thrust": bool(f & 1), "stopped": bool(f & 2), "safe_stop": bool(tf & TauFlag.SAFE_STOP),
                     "safety_active": bool(tf & TauFlag.SAFETY_ACTIVE)}
                    for u, p, k, f, tf in zip(self._usv_ids, self._pose, self._pose_step, self._usv_flags,
                                              self._tau_flags)]
            status = dict(self._status, nodes=dict(self._status["nodes"]))
            status["rtf"] = self._rtf()
            step = status["step"]
            return {"kind": "live", "swarm": self.keys.swarm, "run_id": self.keys.run_id, "where": self.where,
                    "r_r": self._r_r, "usv": usvs, "obstacles": _at_step(self._obstacles, step) or [],
                    "command": _at_step(self._commands, step), "status": status}

    def _rtf(self) -> float | None:
        """Simulation seconds per wall second over the last `RTF_WINDOW_S` of STATE messages."""
        if len(self._rtf_samples) < 2:
            return None
        (w0, t0), (w1, t1) = self._rtf_samples[0], self._rtf_samples[-1]
        return (t1 - t0) / (w1 - w0) if w1 > w0 else None

    # -- steering, as `usv-swarm teleop` -----------------------------------------------

    def steer(self, x_m: float, y_m: float, sigma_m2: float) -> dict:
        """Ask the operator to hold X_h = (x, y, sigma); its acknowledgement, or `ConsoleRefused`."""
        x_m, y_m, sigma_m2 = check_teleop_command(x_m, y_m, sigma_m2)
        record = np.zeros(1, dtype=COMMAND_DTYPE)
        record["x"], record["y"], record["sigma"] = x_m, y_m, sigma_m2
        ack = self._ask(self.keys.teleop, encode(MsgType.COMMAND, record, epoch_ns=0, step=PROBE_STEP, t_s=0.0,
                                                 wall_ns=time.time_ns()))
        with self._lock:
            self._status["teleop"] = ack
        return ack

    def safe_stop(self) -> dict:
        """Ask the operator to end the run with a safe stop; its acknowledgement, or `ConsoleRefused`."""
        return self._ask(self.keys.stop, b"usv-swarm console")

    def _ask(self, key: str, payload: bytes) -> dict:
        replies = queue.SimpleQueue()
        self._session.get(key, replies.put, payload=payload, timeout=QUERY_TIMEOUT_S)
        try:
            reply = replies.get(timeout=QUERY_TIMEOUT_S + 1.0)
        except queue.Empty:
            raise ConsoleRefused(f"the operator did not answer on {key} within {QUERY_TIMEOUT_S:g} s") from None
        if reply.ok is None:
            try:
                reason = json.loads(reply.err.payload.to_bytes())["reason"]
            except (ValueError, KeyError, TypeError):
                reason = reply.err.payload.to_string()
            raise ConsoleRefused(f"refused: {reason}")
        return json.loads(reply.ok.payload.to_bytes())

    # -- Zenoh callbacks: decode, copy, return -----------------------------------------

    def _decode(self, sample: zenoh.Sample, msg_type: MsgType):
        """The message, or None for a probe, another type, another run or garbage (counted as dropped)."""
        try:
            msg = decode(sample.payload.to_bytes())
        except WireError:
            msg = None
        if msg is not None and msg.step == PROBE_STEP:
            return None
        if msg is None or msg.type is not msg_type or (self._epoch is not None and msg.epoch_ns != self._epoch):
            with self._lock:
                self._status["dropped"] += 1
            return None
        return msg

    def _on_state(self, sample: zenoh.Sample):
        msg = self._decode(sample, MsgType.STATE)
        if msg is None:
            return
        rows = [self._row.get(int(u), -1) for u in msg.records["usv"]]
        if -1 in rows:
            with self._lock:
                self._status["dropped"] += 1
            return
        plant = str(sample.key_expr).rsplit("/", 1)[1]
        with self._lock:
            self._pose[rows, 0], self._pose[rows, 1] = msg.records["x"], msg.records["y"]
            self._pose[rows, 2] = msg.records["psi"]
            self._pose_step[rows] = msg.step
            self._usv_flags[rows] = msg.records["flags"]
            last = self._last_step.get(plant)
            if last is not None and msg.step > last + 1:
                self._status["steps_missed"] += msg.step - last - 1
            self._last_step[plant] = max(msg.step, last if last is not None else msg.step)
            status = self._status
            if status["phase"] in ("waiting for the run", "starting"):  # joined after 'go'
                status["phase"] = "running"
            if status["step"] is None or msg.step > status["step"]:
                status["step"], status["t_s"] = msg.step, msg.t_s
                now = time.monotonic()
                self._rtf_samples.append((now, msg.t_s))
                while self._rtf_samples and now - self._rtf_samples[0][0] > RTF_WINDOW_S:
                    self._rtf_samples.popleft()
            if (self._pose_step == msg.step).all():  # every USV's state of this step is in: check it
                self._check_step(msg.step)

    def _check_step(self, step: int):
        """Count a step with two USVs closer than r_r, or one inside an obstacle's r_o (as metrics.json)."""
        positions = self._pose[None, :, :2]
        status = self._status
        if len(self._usv_ids) >= 2:
            separation = float(nearest_separation_m(positions)[0])
            status["separation_violations"] += int(separation < self._r_r)
            least = status["min_separation_m"]
            status["min_separation_m"] = separation if least is None else min(least, separation)
        obstacles = _at_step(self._obstacles, step)
        if obstacles:
            centres = np.array([[o["x"], o["y"]] for o in obstacles])
            r_o = np.array([o["r_o"] for o in obstacles])
            d = np.linalg.norm(positions[0][:, None, :] - centres[None, :, :], axis=2)
            status["clearance_violations"] += int(((d - r_o) < 0).any())

    def _on_tau(self, sample: zenoh.Sample):
        msg = self._decode(sample, MsgType.TAU)
        if msg is None:
            return
        rows = [self._row.get(int(u), -1) for u in msg.records["usv"]]
        if -1 not in rows:
            with self._lock:
                self._tau_flags[rows] = msg.records["flags"]

    def _on_command(self, sample: zenoh.Sample):
        msg = self._decode(sample, MsgType.COMMAND)
        if msg is None or len(msg.records) != 1:
            return
        c = msg.records[0]
        sigma = float(c["sigma"])
        command = {"step": msg.step, "x": float(c["x"]), "y": float(c["y"]), "sigma": sigma,
                   "spread_m": math.sqrt(max(sigma, 0.0) * self._radius_per_sigma)}
        with self._lock:
            self._commands.append((msg.step, command))

    def _on_obstacles(self, sample: zenoh.Sample):
        msg = self._decode(sample, MsgType.OBSTACLES)
        if msg is None:
            return
        obstacles = [{"id": int(o["obstacle"]), "x": float(o["x"]), "y": float(o["y"]),
                      "r_o": float(o["radius_safe_m"]), "R_o": float(o["radius_avoid_m"])} for o in msg.records]
        with self._lock:
            self._obstacles.append((msg.step, obstacles))

    def _on_event(self, sample: zenoh.Sample):
        try:
            doc = json.loads(sample.payload.to_bytes())
            kind, node = str(doc["event"]), str(doc.get("node"))
        except (ValueError, KeyError, TypeError):
            with self._lock:
                self._status["dropped"] += 1
            return
        status = self._status
        with self._lock:
            if kind == "start" and doc.get("role") == "controller":
                self._epoch = doc.get("epoch_ns")
                status.update(phase="starting", n_steps=doc.get("n_steps"), mode=doc.get("mode"))
            elif kind == "go" and doc.get("role") == "controller":
                status["phase"] = "running"
            elif kind == "progress":
                status["recorded"] = doc.get("step", status["recorded"])
            elif kind == "zero_thrust":
                status["zero_thrust_events"] += 1
            elif kind == "stale_input":
                status["stale_input_events"] += 1
            elif kind == "abort" and status["phase"] != "stopped":  # the first abort names the cause
                status.update(phase="stopped", reason=f"{doc.get('role')} node '{node}': {doc.get('reason')}")
            elif kind == "finished":
                status["nodes"][node] = dict(doc.get("stats") or {}, finished=True)
                if doc.get("role") == "recorder" and status["phase"] != "stopped":
                    status["phase"] = "finished"

    def _on_alive(self, sample: zenoh.Sample):
        parsed = self.keys.role_and_name(str(sample.key_expr), "alive")
        if parsed is None:
            return
        role, name = parsed
        with self._lock:
            nodes = self._status["nodes"]
            if sample.kind == zenoh.SampleKind.PUT:
                nodes.setdefault(name, {})["role"] = role
                nodes[name]["alive"] = True
            elif name in nodes:
                nodes[name]["alive"] = False

    def close(self):
        for decl in reversed(self._decl):
            decl.undeclare()
        self._session.close()


def _at_step(kept: deque, step: int | None):
    """What `kept` holds for the latest step <= `step` (the oldest before any state); None if empty."""
    if not kept:
        return None
    if step is not None:
        for k, value in reversed(kept):
            if k <= step:
                return value
    return kept[0][1]


def _num(value: float) -> float | None:
    """A float for JSON: strict JSON has no NaN (a USV not heard from yet)."""
    return float(value) if math.isfinite(value) else None
