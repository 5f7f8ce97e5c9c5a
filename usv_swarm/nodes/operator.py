"""Operator node: plays the scenario's target and obstacles, or a person's live command.

`usv-swarm teleop --center X Y --sigma S` sends a COMMAND to this node's
queryable (`usv/<swarm>/<run>/teleop`); from then on X_h is that command with zero
rate. The reply says which step it applies from. A query on `usv/<swarm>/<run>/stop`
(the console's safe-stop button) ends the run: the operator publishes an ``abort``
naming who asked, and every node makes its safe stop (docs/protocol.md).

lockstep: COMMAND and OBSTACLES run `OPERATOR_LEAD` steps ahead of the recorder's
``progress``, which is more than the controller may run ahead of it, so the
controller never waits for them and the operator needs no message per step. A
teleop command applies from the first step not yet published (in lockstep up to
OPERATOR_LEAD steps later, which passes in well under a second of wall time).
realtime: COMMAND k and OBSTACLES k are published at tick k.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import zenoh

from runtime.clocks import Clock
from runtime.node import OFF_CRITICAL_PATH_NICENESS, OPERATOR_LEAD, Node
from runtime.errors import RunEnded, SafeStopAsked
from runtime.feed import RecorderFeed
from runtime.handshake import await_start
from usv_swarm.scenario import Scenario
from usv_swarm.nodes.teleop_limits import check_teleop_command
from runtime.wire import COMMAND_DTYPE, OBSTACLE_DTYPE, MsgType, WireError, decode, encode

class Teleop:
    """The latest command a person sent, set from the queryable's callback and read by the step loop."""

    def __init__(self, node: Node):
        self._node = node
        #: (X_h (3,), the step it applies from) once a person took over.
        self.command: tuple[np.ndarray, int] | None = None
        key = node.keys.teleop
        node._decl.append(node.session.declare_queryable(key, self._on_query))
        node._decl.append(node.session.declare_queryable(node.keys.stop, self._on_stop))

    def _on_query(self, query: zenoh.Query):
        try:
            if query.payload is None:
                raise WireError("no payload")
            msg = decode(query.payload.to_bytes())
            if msg.type is not MsgType.COMMAND or len(msg.records) != 1:
                raise WireError(f"expected one COMMAND record, got {len(msg.records)} {msg.type.name}")
            c = msg.records[0]
            X_h = np.array(check_teleop_command(float(c["x"]), float(c["y"]), float(c["sigma"])))
        except (WireError, ValueError) as exc:
            self._node.drop(self._node.keys.teleop, str(exc))
            query.reply_err(json.dumps({"accepted": False, "reason": str(exc)}))
            return
        applies_from = self._node.step + 1
        self.command = (X_h, applies_from)
        query.reply(self._node.keys.teleop,
                    json.dumps({"accepted": True, "node": self._node.name, "step": applies_from,
                                "X_h": X_h.tolist()}))


    def _on_stop(self, query: zenoh.Query):
        """Queue the safe stop for the step loop: only the main thread may end the run (`Node.next`)."""
        node = self._node
        who = query.payload.to_string()[:200] if query.payload is not None else ""
        if node.plan is None:
            query.reply_err(json.dumps({"accepted": False, "reason": "the run has not started yet"}))
            return
        if node.step >= node.plan.n_steps:
            # lockstep: every COMMAND is out, the controller and plants finish on their own.
            query.reply_err(json.dumps({"accepted": False, "reason": "the operator has published the run's last "
                                                                      "step; the run is ending by itself"}))
            return
        node.inbox.put(("stop", node.keys.stop, f"safe stop asked by {who or 'a person'} at step {node.step}"))
        query.reply(node.keys.stop, json.dumps({"accepted": True, "node": node.name, "step": node.step}))


class _Publisher:
    def __init__(self, node: Node, scenario: Scenario, teleop: Teleop):
        self._node = node
        self._scenario = scenario
        self._teleop = teleop
        self._cmd_pub = node.publisher(node.keys.command, MsgType.COMMAND, 1)
        self._obs_pub = node.publisher(node.keys.obstacles, MsgType.OBSTACLES, len(scenario.obstacles))
        # Lockstep: the recorder takes the same messages in blocks (`runtime.feed`).
        self._feeds = ([RecorderFeed(node, node.keys.command, MsgType.COMMAND, 1),
                        RecorderFeed(node, node.keys.obstacles, MsgType.OBSTACLES, len(scenario.obstacles))]
                       if node.mode == "lockstep" else [])
        self._command = np.zeros(1, dtype=COMMAND_DTYPE)
        self._obstacles = np.zeros(len(scenario.obstacles), dtype=OBSTACLE_DTYPE)
        self._obstacles["obstacle"] = [ob.id for ob in scenario.obstacles]
        self._reported = None

    def publish(self, k: int):
        plan = self._node.plan
        t = k * plan.step_s
        X_h, X_h_dot = self._scenario.command(t)
        person = self._teleop.command
        if person is not None and k >= person[1]:
            X_h, X_h_dot = person[0], np.zeros(3)
            if self._reported is not person:
                self._reported = person
                self._node.log.info("step %d: teleop X_h = %s", k, X_h.tolist())
                self._node.event("teleop", step=k, X_h=X_h.tolist())
        c = self._command
        c["x"], c["y"], c["sigma"] = X_h
        c["x_dot"], c["y_dot"], c["sigma_dot"] = X_h_dot
        pos, vel, r_safe, r_avoid = self._scenario.obstacle_arrays(t)
        o = self._obstacles
        o["x"], o["y"], o["vx"], o["vy"] = pos[:, 0], pos[:, 1], vel[:, 0], vel[:, 1]
        o["radius_safe_m"], o["radius_avoid_m"] = r_safe, r_avoid
        header = dict(epoch_ns=plan.epoch_ns, step=k, t_s=t, wall_ns=time.time_ns())
        messages = encode(MsgType.COMMAND, c, **header), encode(MsgType.OBSTACLES, o, **header)
        self._cmd_pub.put(messages[0])
        self._obs_pub.put(messages[1])
        for feed, message in zip(self._feeds, messages):
            feed.add(message)

    def flush(self):
        """Send the recorder the messages it has not had yet."""
        for feed in self._feeds:
            feed.flush()


def main(conf: zenoh.Config, node_args: dict) -> int:
    scenario = node_args["scenario"]
    with zenoh.open(conf) as session:
        node = Node(session, role="operator", **node_args)
        teleop = Teleop(node)
        publisher = _Publisher(node, scenario, teleop)
        node.declare_alive()
        try:
            await_start(node, lambda plan: set())
            if node.mode == "lockstep":  # after the start, which waits for every node (`recorder.main`)
                os.nice(OFF_CRITICAL_PATH_NICENESS)
            if node.mode == "lockstep":
                stats = _run_lockstep(node, publisher)
            else:
                stats = _run_realtime(node, publisher)
        except RunEnded as exc:
            node.log.error("%s", exc.reason)
            if node.plan is not None:
                publisher.flush()
                node.event("abort", reason=exc.reason)
                if isinstance(exc, SafeStopAsked):
                    # This node ends the run: it stays until the others have gone, so that each learns
                    # why from the abort and not from this node's token vanishing first.
                    node.wait_for_finish_of([n for n in node.plan.members if n != node.name], node.input_timeout_s)
            node.close()
            raise
        node.finish_run(stats)
    return 0


def _run_lockstep(node: Node, publisher: _Publisher) -> dict:
    n_steps = node.plan.n_steps
    recorder = node.plan.names("recorder")[0]
    node.step = -1
    recorded = 0
    while True:
        for k in range(node.step + 1, min(recorded + OPERATOR_LEAD, n_steps) + 1):
            publisher.publish(k)
            node.step = k
        publisher.flush()
        if node.step == n_steps:
            return {}
        # Silence is no fault here: whoever waits for a stuck node says so, and the abort comes here.
        item = node.next(node.input_timeout_s)
        if item is not None and item.kind == "event" and item.source == recorder \
                and item.data["event"] == "progress":
            recorded = item.data["step"]


def _run_realtime(node: Node, publisher: _Publisher) -> dict:
    plan = node.plan
    clock = Clock(plan.t0_wall_ns, plan.step_s)
    k = 0
    while k <= plan.n_steps:
        while (remaining := clock.deadline(k) - time.monotonic()) > 0:
            node.next(remaining)
        clock.lateness.add(-remaining * 1e6)
        node.step = k
        publisher.publish(k)
        skip = clock.late_ticks(k)
        clock.skipped += skip
        k += 1 + skip
    return {"tick_lateness": clock.lateness.as_dict(), "ticks_skipped": clock.skipped}
