"""Plant node: hosts some of the swarm's hulls and publishes their state every step.

lockstep: publish STATE k, wait for the controller's TAU k, step, publish STATE k+1.
realtime: at each tick of the wall clock step with the latest TAU; a TAU more than
`stale_periods` steps behind the step it would be applied to means zero thrust,
reported by the STATE flag ZERO_THRUST and a ``zero_thrust`` event.

When the run ends early (a member lost or silent, an abort) the node holds zero
thrust for `hold_s` seconds at the step rate, publishing flagged states, then a
last state flagged STOPPED: the safe stop a real vessel's node would make.
"""

from __future__ import annotations

import json
import time

import numpy as np
import zenoh

from plants import Plant, PlantError
from runtime.checks import float_view
from runtime.clocks import Clock, Stats
from runtime.node import Node
from runtime.errors import InputTimeout, RunAborted, RunEnded, Terminated
from runtime.feed import RecorderFeed
from runtime.handshake import await_start
from runtime.wire import STATE_DTYPE, MsgType, StateFlag, TauFlag, encode



class _StatePublisher:
    """STATE to the controller every step; in lockstep the same messages to the recorder in blocks."""

    def __init__(self, node: Node, plant: Plant):
        self._node = node
        key, n = node.keys.state(node.name), len(plant.vehicle_ids)
        self._pub = node.publisher(key, MsgType.STATE, n)
        self._feed = RecorderFeed(node, key, MsgType.STATE, n) if node.mode == "lockstep" else None
        self._records = np.zeros(len(plant.vehicle_ids), dtype=STATE_DTYPE)
        self._records["usv"] = plant.vehicle_ids
        self._states = float_view(MsgType.STATE, self._records)
        self._plant = plant

    def publish(self, step: int, flags: int = 0):
        self._states[:] = self._plant.state()
        self._records["flags"] = flags
        plan = self._node.plan
        payload = encode(MsgType.STATE, self._records, epoch_ns=plan.epoch_ns, step=step,
                         t_s=step * plan.step_s, wall_ns=time.time_ns())
        self._pub.put(payload)
        if self._feed is not None:
            self._feed.add(payload)

    def flush(self):
        """Send the recorder the states it has not had yet."""
        if self._feed is not None:
            self._feed.flush()


class _TauRows:
    """This node's rows of the swarm's batched TAU, located once and checked on every message."""

    def __init__(self, vehicle_ids):
        self._ids = np.array(vehicle_ids, dtype=np.uint32)
        self._rows = None
        self._tau = np.zeros((len(vehicle_ids), 2))

    def __call__(self, records: np.ndarray) -> np.ndarray | None:
        if self._rows is None or len(records) <= self._rows.max() \
                or not np.array_equal(records["usv"][self._rows], self._ids):
            index = {int(u): i for i, u in enumerate(records["usv"])}
            if not all(int(u) in index for u in self._ids):
                return None
            self._rows = np.array([index[int(u)] for u in self._ids])
        self._tau[:, 0] = records["tau_u"][self._rows]
        self._tau[:, 1] = records["tau_r"][self._rows]
        return self._tau


def main(conf: zenoh.Config, node_args: dict, plant: Plant, *, stale_periods: int = 5,
         hold_s: float = 1.0) -> int:
    """Run one plant node until the run ends; `plant` is set up and closed by the caller."""
    with zenoh.open(conf) as session:
        node = Node(session, role="plant", **node_args)
        hull = plant.hull_parameters()
        reply = json.dumps({"node": node.name, "usv": list(plant.vehicle_ids),
                            "parameters": {role: [float(v) for v in vals] for role, vals in hull.items()}})
        hull_key = node.keys.hull(node.name)
        node._decl.append(session.declare_queryable(hull_key, lambda q: q.reply(hull_key, reply)))
        if node.mode == "lockstep":
            node.subscribe(node.keys.tau, "tau")
            tau_input = None
        else:
            tau_input = node.ring(node.keys.tau, MsgType.TAU)
        states = _StatePublisher(node, plant)
        node.declare_alive()
        try:
            await_start(node, lambda plan: {("tau", "tau")})
            if node.mode == "lockstep":
                stats = _run_lockstep(node, plant, states)
            else:
                stats = _run_realtime(node, plant, states, tau_input, stale_periods)
        except RunEnded as exc:
            node.log.error("%s", exc.reason)
            states.flush()
            if node.plan is not None and not isinstance(exc, Terminated):
                node.event("abort", reason=exc.reason)
            if node.plan is not None and node.plan.t0_wall_ns:
                _hold_zero_thrust(node, plant, states, exc, 0.0 if isinstance(exc, Terminated) else hold_s)
            node.close()
            raise
        except PlantError as exc:
            # The model cannot step any more: this is the last state, and the abort says why (after
            # the data: a node's abort is its last word, `Inbox.gather_last_words`).
            states.publish(node.step, StateFlag.ZERO_THRUST | StateFlag.STOPPED)
            states.flush()
            node.event("abort", reason=f"plant '{node.name}' failed: {exc}")
            # Links stay open until the recorder, which leaves once it has the abort, is gone:
            # closing at once can lose the event, and the result would blame a vanished node.
            if node.plan is not None:
                node.wait_for_finish_of(node.plan.names("recorder"), node.input_timeout_s)
            node.close()
            raise
        states.flush()
        node.finish_run(stats)
    return 0


def _run_lockstep(node: Node, plant: Plant, states: _StatePublisher) -> dict:
    plan = node.plan
    rows = _TauRows(plant.vehicle_ids)
    round_trip, stepping = Stats(), Stats()
    dt = plan.step_s
    controller = plan.controller
    states.publish(0)
    k = 0
    sent = time.perf_counter()
    while True:
        item = node.next(node.input_timeout_s)
        if item is None:
            raise InputTimeout(f"no TAU for step {k} from controller '{controller}' within "
                               f"{node.input_timeout_s:g} s (connected but silent)")
        if item.kind != "tau":
            continue
        if item.msg.records.size and item.msg.records["flags"][0] & TauFlag.SAFE_STOP:
            raise RunAborted(f"controller '{controller}' commanded a safe stop at step {item.msg.step}")
        if item.msg.step != k:
            node.drop(node.keys.tau, f"TAU for step {item.msg.step} while at step {k}")
            continue
        tau = rows(item.msg.records)
        if tau is None:
            node.drop(node.keys.tau, f"TAU without rows for USVs {list(plant.vehicle_ids)}")
            continue
        received = time.perf_counter()
        round_trip.add((received - sent) * 1e6)
        if k == plan.n_steps:
            return {"round_trip": round_trip.as_dict(), "plant_step": stepping.as_dict()}
        plant.step(tau, dt)
        stepping.add((time.perf_counter() - received) * 1e6)
        k += 1
        node.step = k
        sent = time.perf_counter()
        states.publish(k)


def _run_realtime(node: Node, plant: Plant, states: _StatePublisher, tau_input, stale_periods: int) -> dict:
    plan = node.plan
    clock = Clock(plan.t0_wall_ns, plan.step_s)
    rows = _TauRows(plant.vehicle_ids)
    zero = np.zeros((len(plant.vehicle_ids), 2))
    zero_steps = held_steps = 0
    zeroed = False
    _sleep_until(node, clock.deadline(0))
    states.publish(0)
    k = 0
    while k < plan.n_steps:
        _sleep_until(node, clock.deadline(k + 1))
        clock.lateness.add((time.monotonic() - clock.deadline(k + 1)) * 1e6)
        latest = tau_input.pull(clock.latest_acceptable_step())
        # Physics keeps pace with the wall clock: ticks missed by a late wake-up (a stall, a
        # loaded host) are stepped too, and only the state they end in is published. Each of
        # them is judged by the TAU's age at its own step, so after a stall the hull never
        # integrates with a TAU older than `stale_periods`.
        n_sub = 1 + min(clock.late_ticks(k + 1), plan.n_steps - k - 1)
        for j in range(n_sub):
            age = k + j - latest.step if latest is not None else k + j + 1
            if age > stale_periods:
                tau = None
            elif latest is None:
                tau = zero  # the first TAU is not due yet: not a fault
            else:
                tau = rows(latest.records)
            if (tau is None) != zeroed:
                zeroed = tau is None
                _report_thrust_change(node, k + j, latest, age, zeroed)
            plant.step(zero if zeroed else tau, plan.step_s)
            zero_steps += zeroed
            held_steps += not zeroed and latest is not None and age > 0
        clock.skipped += n_sub - 1
        k += n_sub
        node.step = k
        states.publish(k, StateFlag.ZERO_THRUST if zeroed else 0)
    return {"tick_lateness": clock.lateness.as_dict(), "ticks_skipped": clock.skipped,
            "zero_thrust_steps": zero_steps, "held_tau_steps": held_steps}


def _report_thrust_change(node: Node, k: int, latest, age: int, zeroed: bool):
    if zeroed:
        why = ("no TAU received yet" if latest is None
               else f"latest TAU is for step {latest.step}, {age} steps behind step {k}")
        node.log.warning("zero thrust from step %d: %s", k, why)
        node.event("zero_thrust", step=k, reason=why)
    else:
        node.log.info("thrust restored at step %d", k)
        node.event("thrust_restored", step=k)


def _sleep_until(node: Node, deadline: float):
    """Wait for the tick while handling control events (a lost peer raises at once)."""
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return
        node.next(remaining)


def _hold_zero_thrust(node: Node, plant: Plant, states: _StatePublisher, cause: RunEnded, hold_s: float):
    """The safe stop: zero thrust at the step rate for `hold_s`, then a last state flagged STOPPED."""
    plan = node.plan
    k = node.step
    zero = np.zeros((len(plant.vehicle_ids), 2))
    node.event("zero_thrust", step=k, reason=f"safe stop: {cause.reason}")
    node.watching = False
    end = time.monotonic() + hold_s
    next_tick = time.monotonic()
    try:
        while time.monotonic() < end:
            plant.step(zero, plan.step_s)
            k += 1
            states.publish(k, StateFlag.ZERO_THRUST)
            next_tick += plan.step_s
            while (remaining := next_tick - time.monotonic()) > 0:
                try:
                    node.next(remaining)
                except Terminated:
                    raise
                except RunEnded:
                    pass
    finally:
        states.publish(k, StateFlag.ZERO_THRUST | StateFlag.STOPPED)
        states.flush()
