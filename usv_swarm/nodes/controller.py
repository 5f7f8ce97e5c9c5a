"""Controller node: the paper's controller (`usv_swarm.loop.SwarmController`, as in the in-process run).

It coordinates the start (see `runtime.handshake`) and builds its hull model
from the hull parameters the plant nodes report, never from constants.

lockstep: for step k wait for STATE k of every plant node and the operator's
COMMAND k and OBSTACLES k, compute, publish TAU k. It also keeps at most
`RECORDER_WINDOW` steps ahead of the recorder, so a slow disk bounds the run's
speed instead of growing queues.
realtime: tick half a period after the plants (states of step k have arrived by
then), compute from the latest state of every plant node and publish TAU tagged
with the oldest state's step. No new state means no TAU: the plants then fall
back to zero thrust on their own.
"""

from __future__ import annotations

import time

import numpy as np
import zenoh

from controller import warm_up
from plants import HULL_PARAMETER_ROLES
from usv_swarm.loop import SwarmController
from runtime.checks import float_view
from runtime.clocks import Clock, Stats
from runtime.node import OPERATOR_LEAD, RECORDER_WINDOW, Node, RunPlan
from runtime.inbox import Queued
from runtime.errors import InputTimeout, RunEnded, StartRefused
from runtime.feed import RecorderFeed
from runtime.handshake import coordinate_start
from runtime.wire import TAU_DTYPE, Message, MsgType, TauFlag, encode



class SwarmInputs:
    """Gathers the plant nodes' batched states into the scenario's USV order, and the hull model."""

    def __init__(self, usv_ids, plan: RunPlan, hulls: dict[str, dict]):
        row_of = {int(u): i for i, u in enumerate(usv_ids)}
        self.rows = {name: np.array([row_of[u] for u in ids]) for name, ids in plan.plants.items()}
        self.ids = {name: np.array(ids, dtype=np.uint32) for name, ids in plan.plants.items()}
        self.states = np.empty((len(usv_ids), 6))
        params = {}
        for name, reply in hulls.items():
            missing = [r for r in HULL_PARAMETER_ROLES if r not in reply["parameters"]]
            if missing:
                raise StartRefused(f"plant '{name}' reports no hull parameters {missing}")
            for role in HULL_PARAMETER_ROLES:
                params.setdefault(role, np.empty(len(usv_ids)))[self.rows[name]] = reply["parameters"][role]
        self.hull_parameters = params

    def accepts(self, plant: str, msg: Message) -> bool:
        return np.array_equal(msg.records["usv"], self.ids[plant])

    def put(self, plant: str, msg: Message):
        self.states[self.rows[plant]] = float_view(MsgType.STATE, msg.records)


def command_rows(records: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """X_h (N, 3) and X_h_dot (N, 3) from the records (N, 1) of N COMMAND messages."""
    c = records[:, 0]
    return (np.stack([c["x"], c["y"], c["sigma"]], axis=-1), np.stack([c["x_dot"], c["y_dot"], c["sigma_dot"]], axis=-1))


def obstacle_rows(records: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions (N, m, 2), velocities (N, m, 2), safe and avoidance radii (N, m) from N OBSTACLES messages.

    Row i holds the same four arrays, in the same order, as `Scenario.obstacle_arrays` gives the
    in-process run.
    """
    return (np.stack([records["x"], records["y"]], axis=-1), np.stack([records["vx"], records["vy"]], axis=-1),
            np.array(records["radius_safe_m"]), np.array(records["radius_avoid_m"]))


#: Lockstep: messages each of the operator's inputs queues; it leads by at most `OPERATOR_LEAD` steps.
_OPERATOR_QUEUE = 1 << 16
#: Lockstep: how often the step loop looks at the operator's queues when it waits for them alone [s].
_OPERATOR_POLL_S = 0.002


class OperatorInputs:
    """Lockstep: the operator's COMMAND and OBSTACLES as arrays by step, from queues Zenoh keeps itself.

    The operator runs ahead and publishes a hundred steps at once. Through the inbox each of its
    messages took the GIL on arrival, in the middle of the controller's step, and was decoded on its
    own; from Zenoh's FIFO channels a batch is decoded in a few array operations (`Node.decode_many`)
    when the step loop looks.
    """

    def __init__(self, node: Node):
        self._node = node
        self._queues = [Queued(node, node.keys.command, "command", _OPERATOR_QUEUE),
                        Queued(node, node.keys.obstacles, "obstacles", _OPERATOR_QUEUE)]
        self.steps = {"command": {}, "obstacles": {}}

    def take(self, k: int) -> bool:
        """Decode what came; whether anything did."""
        came = False
        for queued in self._queues:
            for item in queued.take():
                came = True
                for steps, records, _ in self._node.decode_many(item.kind, item.key, item.payloads):
                    self.add(item.kind, item.key, steps, records, k)
        return came

    def add(self, kind: str, key: str, steps: np.ndarray, records: np.ndarray, k: int):
        """Keep the messages for steps k to k + `OPERATOR_LEAD`; drop (and count) the others."""
        if not len(steps):  # none usable (`decode_many` dropped them, or they were probes)
            return
        arrays = command_rows(records) if kind == "command" else obstacle_rows(records)
        kept = self.steps[kind]
        for i, step in enumerate(steps.tolist()):
            if step < k:
                self._node.drop(key, f"{kind} for step {step}, already past it")
            elif step > k + OPERATOR_LEAD:
                self._node.drop(key, f"{kind} for step {step}, more than {OPERATOR_LEAD} steps ahead of step {k}")
            else:
                kept[step] = tuple(a[i] for a in arrays)

    def ready(self, k: int) -> bool:
        return k in self.steps["command"] and k in self.steps["obstacles"]

    def pop(self, k: int) -> tuple[tuple, tuple]:
        return self.steps["command"].pop(k), self.steps["obstacles"].pop(k)


#: Each flag's bit, in the order `tau_flags` stacks the `ControlOutput` fields.
_FLAG_BITS = np.array([TauFlag.SATURATED_U, TauFlag.SATURATED_R, TauFlag.SAFETY_ACTIVE, TauFlag.SAFETY_UNAVOIDABLE_USV,
                       TauFlag.SAFETY_UNAVOIDABLE_OBSTACLE, TauFlag.SAFETY_EVADING, TauFlag.SAFETY_EVASION_LATE],
                      dtype=np.int64)


def tau_flags(out) -> np.ndarray:
    """TAU.flags of each USV from a `ControlOutput`: saturation and what the safety layer did."""
    # One product over the stacked flags instead of fourteen small array operations per step.
    return _FLAG_BITS @ np.array([out.saturated_u, out.saturated_r, out.safety_active, out.safety_unavoidable_usv,
                                  out.safety_unavoidable_obstacle, out.safety_evading, out.safety_evasion_late],
                                 dtype=np.int64)


class _TauPublisher:
    """TAU to the plants every step; in lockstep the same messages to the recorder in blocks."""

    def __init__(self, node: Node, usv_ids: np.ndarray):
        self._node = node
        self._pub = node.publisher(node.keys.tau, MsgType.TAU, len(usv_ids))
        lockstep = node.mode == "lockstep"
        self._feed = RecorderFeed(node, node.keys.tau, MsgType.TAU, len(usv_ids)) if lockstep else None
        self._records = np.zeros(len(usv_ids), dtype=TAU_DTYPE)
        self._records["usv"] = usv_ids

    def publish(self, step: int, out):
        rec = self._records
        rec["tau_u"] = out.tau_u
        rec["tau_r"] = out.tau_r
        rec["psi_err"] = out.psi_err
        rec["flags"] = tau_flags(out)
        self._send(step)

    def safe_stop(self, step: int):
        for name in ("tau_u", "tau_r", "psi_err"):
            self._records[name] = 0.0
        self._records["flags"] = TauFlag.SAFE_STOP
        self._send(step)
        self.flush()

    def flush(self):
        """Send the recorder the TAU it has not had yet."""
        if self._feed is not None:
            self._feed.flush()

    def _send(self, step: int):
        plan = self._node.plan
        payload = encode(MsgType.TAU, self._records, epoch_ns=plan.epoch_ns, step=step,
                         t_s=step * plan.step_s, wall_ns=time.time_ns())
        self._pub.put(payload)
        if self._feed is not None:
            self._feed.add(payload)


def expected_inputs(plan: RunPlan) -> set[tuple[str, str]]:
    """The states of every plant node and the operator's command and obstacles."""
    return {("state", p) for p in plan.plants} | {("command", "command"), ("obstacles", "obstacles")}


def main(conf: zenoh.Config, node_args: dict, *, stale_periods: int = 5) -> int:
    scenario = node_args["scenario"]
    with zenoh.open(conf) as session:
        node = Node(session, role="controller", **node_args)
        if node.mode == "lockstep":
            node.subscribe(node.keys.state_all, "state")
            inputs = OperatorInputs(node)
        else:
            inputs = {"command": node.ring(node.keys.command, MsgType.COMMAND),
                      "obstacles": node.ring(node.keys.obstacles, MsgType.OBSTACLES)}

        def declare_state_rings(plan: RunPlan):
            # Declared before 'start', so the plants' probes prove these subscriptions too.
            if node.mode == "realtime":
                inputs["states"] = {p: node.ring(node.keys.state(p), MsgType.STATE) for p in plan.plants}

        tau = _TauPublisher(node, np.array(scenario.usv_ids, dtype=np.uint32))
        # Before the token: a first step that compiled (or even loaded from the cache) would eat the timeouts.
        warm_up()
        node.declare_alive()
        try:
            plan, hulls = coordinate_start(node, expected_inputs, declare_state_rings)
            swarm = SwarmInputs(scenario.usv_ids, plan, hulls)
            controller = SwarmController(scenario.controller, swarm.hull_parameters, scenario.run.step_s,
                                         scenario.actuator_limits())
            if node.mode == "lockstep":
                stats = _run_lockstep(node, swarm, controller, tau, inputs)
            else:
                stats = _run_realtime(node, swarm, controller, tau, inputs, stale_periods)
        except Exception as exc:
            reason = exc.reason if isinstance(exc, RunEnded) else f"controller failed at step {node.step}: {exc!r}"
            if isinstance(exc, RunEnded):
                node.log.error("%s", reason)
            if node.plan is not None:
                tau.safe_stop(node.step)
            node.event("abort", reason=reason)
            node.close()
            raise
        tau.flush()
        node.finish_run(stats)
    return 0


def _run_lockstep(node: Node, swarm: SwarmInputs, controller: SwarmController, tau: _TauPublisher,
                  operator: OperatorInputs) -> dict:
    plan = node.plan
    plants = list(plan.plants)
    recorder = plan.names("recorder")[0]
    states: dict[int, dict[str, Message]] = {}
    recorded = -1
    # compute: from the inputs to the TAU sent; control_law: the controller's step alone (the rest
    # is decoding and encoding, which the in-process run does not do).
    compute, law = Stats(), Stats()
    for k in range(plan.n_steps + 1):
        node.step = k
        silent_since = time.monotonic()
        while True:
            if operator.take(k):
                silent_since = time.monotonic()
            got = states.get(k, {})
            has_states = len(got) == len(plants) and k - recorded <= RECORDER_WINDOW
            if has_states and operator.ready(k):
                break
            remaining = silent_since + node.input_timeout_s - time.monotonic()
            item = node.next(min(remaining, _OPERATOR_POLL_S) if has_states else remaining)
            if item is None:
                if time.monotonic() - silent_since < node.input_timeout_s:
                    continue
                missing = [f"STATE from plant '{p}'" for p in plants if p not in got]
                missing += [f"{kind.upper()} from the operator" for kind, have in operator.steps.items()
                            if k not in have]
                if k - recorded > RECORDER_WINDOW:
                    missing.append(f"progress from recorder '{recorder}' (at step {recorded})")
                raise InputTimeout(f"step {k}: nothing received for {node.input_timeout_s:g} s; "
                                   f"waiting for {', '.join(missing)}")
            silent_since = time.monotonic()
            if item.kind == "event":
                if item.data["event"] == "progress" and item.source == recorder:
                    recorded = int(item.data["step"])
            elif item.kind != "state":  # the operator's, decoded during the handshake
                operator.add(item.kind, item.key, np.array([item.msg.step]), item.msg.records[None], k)
            elif item.msg.step != k:
                # A plant sends STATE k+1 only after TAU k: another one is forged or broken.
                node.drop(item.key, f"STATE for step {item.msg.step} while at step {k}")
            elif item.source not in swarm.ids or not swarm.accepts(item.source, item.msg):
                node.drop(item.key, "STATE from a node or with USVs not in the run's plan")
            else:
                states.setdefault(item.msg.step, {})[item.source] = item.msg
        started = time.perf_counter()
        for plant, msg in states.pop(k).items():
            swarm.put(plant, msg)
        (X_h, X_h_dot), (obs_pos, obs_vel, obs_safe, obs_avoid) = operator.pop(k)
        law_started = time.perf_counter()
        out = controller.step(swarm.states, X_h, X_h_dot, obs_pos, obs_vel, obs_safe, obs_avoid)
        law.add((time.perf_counter() - law_started) * 1e6)
        tau.publish(k, out)
        compute.add((time.perf_counter() - started) * 1e6)
    return {"compute": compute.as_dict(), "control_law": law.as_dict()}


def _run_realtime(node: Node, swarm: SwarmInputs, controller: SwarmController, tau: _TauPublisher,
                  inputs: dict, stale_periods: int) -> dict:
    plan = node.plan
    clock = Clock(plan.t0_wall_ns, plan.step_s, phase=0.5)
    compute = Stats()
    answered = -1
    no_new_state = 0
    stale_reported = False
    k = 0
    while k <= plan.n_steps:
        while (remaining := clock.deadline(k) - time.monotonic()) > 0:
            node.next(remaining)
        clock.lateness.add(-remaining * 1e6)
        horizon = clock.latest_acceptable_step()
        latest = {p: ring.pull(horizon) for p, ring in inputs["states"].items()}
        command, obstacles = inputs["command"].pull(horizon), inputs["obstacles"].pull(horizon)
        fresh = [m for m in latest.values() if m is not None]
        step = min(m.step for m in fresh) if len(fresh) == len(latest) else -1
        if step > answered and command is not None and obstacles is not None:
            started = time.perf_counter()
            for plant, msg in latest.items():
                if swarm.accepts(plant, msg):
                    swarm.put(plant, msg)
            X_h, X_h_dot = (a[0] for a in command_rows(command.records[None]))
            obs_pos, obs_vel, obs_safe, obs_avoid = (a[0] for a in obstacle_rows(obstacles.records[None]))
            out = controller.step(swarm.states, X_h, X_h_dot, obs_pos, obs_vel, obs_safe, obs_avoid)
            tau.publish(step, out)
            compute.add((time.perf_counter() - started) * 1e6)
            answered = node.step = step
            stale_reported = False
        else:
            no_new_state += 1
            if k - max(step, answered) > stale_periods and not stale_reported:
                lagging = [p for p, m in latest.items() if m is None or m.step <= answered]
                node.log.warning("tick %d: no new state from %s for %d periods", k,
                                 ", ".join(lagging) or "the operator", k - answered)
                node.event("stale_input", step=k, nodes=lagging)
                stale_reported = True
        skip = clock.late_ticks(k)
        clock.skipped += skip
        k += 1 + skip
    return {"tick_lateness": clock.lateness.as_dict(), "ticks_skipped": clock.skipped,
            "ticks_without_new_state": no_new_state, "compute": compute.as_dict()}
