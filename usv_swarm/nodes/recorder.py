"""Recorder node: writes the run's results folder as the run goes, with `usv_swarm.results.ResultsWriter`.

Step k is written once the STATE k of every plant node, the TAU k and the
operator's COMMAND and OBSTACLES are in, in step order, exactly as the
in-process run records it (e_h = X_s(p) - X_h, Eq. 6). A run that ends early
keeps every step written so far and is marked incomplete with the reason.

In realtime a step whose pieces are not all in `grace` steps after a later
step's states are complete is written with what there is (TAU: the latest one
before it, the one the plants held) or skipped if states are missing; both are
counted in metrics.json, with the step jitter the recorder saw and the nodes'
own timing.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import zenoh

from controller import SigmaNormalisation, swarm_task_state, task_error, warm_up
from usv_swarm.nodes import EXIT_RUN_FAILED
from usv_swarm.nodes.common import (OFF_CRITICAL_PATH_NICENESS, OPERATOR_LEAD, PROGRESS_EVERY, Clock, InputTimeout,
                                    Node, PeerLost, RunAborted, RunEnded, Stats, Terminated, float_view)
from usv_swarm.nodes.handshake import await_start
from usv_swarm.nodes.controller import command_arrays, expected_inputs, obstacle_arrays
from usv_swarm.results import ResultsWriteError, ResultsWriter
from usv_swarm.scenario import scenario_to_dict
from usv_swarm.wire import Message, MsgType, TauFlag

#: Realtime: how long after the producers' ``finished`` their last messages may still come in.
_LAST_CALL_S = 0.5


class StepAssembler:
    """Collects the pieces of each step and hands out complete steps in order."""

    #: Lockstep: how far past the next step to write a message may be: the operator's lead on
    #: the recorder's ``progress``, which lags the writes by up to one progress interval.
    LOCKSTEP_AHEAD = OPERATOR_LEAD + PROGRESS_EVERY

    def __init__(self, usv_ids, plants: dict[str, list[int]], n_steps: int, strict: bool, grace: int,
                 clock: Clock | None = None):
        self.usv_ids = tuple(usv_ids)
        #: Realtime: the run's clock, which bounds the steps a message may be for.
        self.clock = clock
        row_of = {int(u): i for i, u in enumerate(usv_ids)}
        self.rows = {p: np.array([row_of[u] for u in ids]) for p, ids in plants.items()}
        self.ids = {p: np.array(ids, dtype=np.uint32) for p, ids in plants.items()}
        self.n_steps = n_steps
        self.strict = strict
        self.grace = grace
        self.next_step = 0
        self.states: dict[int, dict[str, Message]] = {}
        self.state_arrival: dict[int, float] = {}
        self.tau: dict[int, Message] = {}
        self.command: dict[int, Message] = {}
        self.obstacles: dict[int, Message] = {}
        self.newest_complete = -1
        self.held_tau: Message | None = None
        self.held = {"command": None, "obstacles": None}
        self.steps_with_held_tau = 0
        self.steps_skipped = 0

    def add(self, kind: str, source: str, msg: Message) -> str | None:
        """Store one message; return why it is refused, or None.

        A message for a step after `latest_step()` (the furthest any producer can be ahead) is
        refused, so the messages held stay bounded whatever their headers say.
        """
        if msg.step < self.next_step:
            return f"{kind} for step {msg.step}, already recorded"
        latest_step = self.latest_step()
        if msg.step > latest_step:
            return f"{kind} for step {msg.step}, beyond step {latest_step} (no producer can be there yet)"
        if kind == "state":
            if source not in self.ids or not np.array_equal(msg.records["usv"], self.ids[source]):
                return "STATE from a node or with USVs not in the run's plan"
            got = self.states.setdefault(msg.step, {})
            got[source] = msg
            if len(got) == len(self.ids):
                self.state_arrival[msg.step] = time.monotonic()
                self.newest_complete = max(self.newest_complete, msg.step)
        elif kind == "tau":
            if msg.records.size and msg.records["flags"][0] & TauFlag.SAFE_STOP:
                return "a safe-stop TAU is not a control result"
            if not np.array_equal(msg.records["usv"], np.asarray(self.usv_ids, dtype=np.uint32)):
                return "TAU whose USVs are not the scenario's"
            self.tau[msg.step] = msg
        else:
            getattr(self, kind)[msg.step] = msg
        return None

    def latest_step(self) -> int:
        """The last step a message may be for now (lockstep: by the window; realtime: by the clock)."""
        return self.clock.latest_acceptable_step() if self.clock else self.next_step + self.LOCKSTEP_AHEAD

    def ready(self):
        """Yield (k, states, tau msg, command msg, obstacles msg, state arrival time) of writable steps."""
        while self.next_step <= self.n_steps:
            k = self.next_step
            have_states = len(self.states.get(k, {})) == len(self.ids)
            complete = have_states and k in self.tau and k in self.command and k in self.obstacles
            expired = not self.strict and self.newest_complete >= k + self.grace
            if not complete and not expired:
                return
            for kind in ("command", "obstacles"):
                if k in getattr(self, kind):
                    self.held[kind] = getattr(self, kind)[k]
                getattr(self, kind).pop(k, None)
            tau = self.tau.pop(k, None)
            states = self.states.pop(k, None)
            arrival = self.state_arrival.pop(k, None)
            self.next_step += 1
            if tau is not None:
                self.held_tau = tau
            if not have_states or self.held_tau is None or None in self.held.values():
                self.steps_skipped += 1
                continue
            self.steps_with_held_tau += tau is None
            yield k, states, self.held_tau, self.held["command"], self.held["obstacles"], arrival

    def assemble_states(self, states: dict[str, Message]) -> np.ndarray:
        out = np.empty((len(self.usv_ids), 6))
        for plant, msg in states.items():
            out[self.rows[plant]] = float_view(MsgType.STATE, msg.records)
        return out

    def missing(self) -> list[str]:
        k = self.next_step
        got = self.states.get(k, {})
        out = [f"STATE from plant '{p}'" for p in self.ids if p not in got]
        out += [f"{kind} from the {who}" for kind, who, have in
                (("TAU", "controller", self.tau), ("COMMAND", "operator", self.command),
                 ("OBSTACLES", "operator", self.obstacles)) if k not in have]
        return out


class JitterMeter:
    """|interval between complete steps' arrivals - their spacing in steps x dt| [us]."""

    def __init__(self, dt_s: float):
        self.dt_s = dt_s
        self.stats = Stats()
        self._last: tuple[int, float] | None = None

    def add(self, k: int, arrival: float):
        if self._last is not None:
            k0, t0 = self._last
            self.stats.add(abs(arrival - t0 - (k - k0) * self.dt_s) * 1e6)
        self._last = (k, arrival)


def _record(writer: ResultsWriter, usv_ids, dt: float, k: int, states: np.ndarray, tau_msg: Message,
            command: Message, obstacles: Message, spread: SigmaNormalisation):
    t = k * dt
    X_h, _ = command_arrays(command)
    obs_pos, _, obs_safe, obs_avoid = obstacle_arrays(obstacles)
    tau_rec = tau_msg.records
    tau = np.column_stack([tau_rec["tau_u"], tau_rec["tau_r"]])
    e_h = task_error(swarm_task_state(states[:, :2], normalisation=spread), X_h)
    flags = tau_rec["flags"]
    writer.record(t, usv_ids, states, tau, tau_rec["psi_err"], obstacles.records["obstacle"], obs_pos,
                  obs_safe, obs_avoid, e_h, X_h[:2], (flags & TauFlag.SATURATED_U) != 0,
                  (flags & TauFlag.SATURATED_R) != 0,
                  safety=((flags & TauFlag.SAFETY_ACTIVE) != 0, (flags & TauFlag.SAFETY_UNAVOIDABLE_USV) != 0,
                          (flags & TauFlag.SAFETY_UNAVOIDABLE_OBSTACLE) != 0))


def main(conf: zenoh.Config, node_args: dict, out_dir: str | Path, *, stale_periods: int = 5,
         progress_lines: bool = False) -> int:
    scenario = node_args["scenario"]
    os.nice(OFF_CRITICAL_PATH_NICENESS)
    with zenoh.open(conf) as session:
        node = Node(session, role="recorder", **node_args)
        for key, kind in ((node.keys.state_all, "state"), (node.keys.tau, "tau"),
                          (node.keys.command, "command"), (node.keys.obstacles, "obstacles")):
            node.subscribe(key, kind)
        warm_up()  # its e_h is the controller's compiled code, ready before the token
        node.declare_alive()
        try:
            plan = await_start(node, lambda plan: expected_inputs(plan) | {("tau", "tau")})
        except RunEnded as exc:
            node.log.error("%s", exc.reason)
            node.close()
            raise
        strict = plan.mode == "lockstep"
        assembler = StepAssembler(scenario.usv_ids, plan.plants, plan.n_steps, strict=strict, grace=stale_periods,
                                  clock=None if strict else Clock(plan.t0_wall_ns, plan.step_s))
        try:
            with ResultsWriter(out_dir, scenario_to_dict(scenario), scenario.controller.usv_safe_radius_m) as writer:
                try:
                    extra = _run(node, assembler, writer, progress_lines)
                except RunEnded as exc:
                    if not isinstance(exc, Terminated):
                        # The cause, the other nodes' departures and the data sent just before travel
                        # separately from the event that ended the run: gather them before closing.
                        time.sleep(_END_GATHER_S)
                    items, aborted = node.drain()
                    for item in items:
                        if item.msg is not None:
                            assembler.add(item.kind, item.source, item.msg)
                    reason = exc.reason
                    if isinstance(exc, PeerLost):
                        reason = _all_lost_members(node, plan, exc, aborted)
                    elif isinstance(exc, InputTimeout) and aborted is not None:
                        # The recorder is downstream of everyone: when a producer falls silent, the
                        # node waiting on it times out at about the same moment and names it.
                        reason = aborted.reason
                    _write_ready(node, assembler, writer, JitterMeter(plan.step_s), progress_lines)
                    node.log.error("%s; results so far kept in %s (incomplete)", reason, out_dir)
                    if not isinstance(exc, Terminated):
                        node.event("abort", reason=reason)
                    writer.abort(f"{reason} (recorded {writer.metrics.steps} of {plan.n_steps + 1} steps)")
                    node.close()
                    raise
                metrics = writer.finish(**extra)
            node.event("finished", stats={"steps": metrics["steps"]})
            node.close()
        except ResultsWriteError as exc:
            # A full disk or a lost folder: the writer kept what it could; the others must stop.
            node.log.error("%s", exc)
            node.event("abort", reason=str(exc))
            node.close()
            return EXIT_RUN_FAILED
    return 0


#: After an abort or a lost member, how long the recorder gathers what was still in flight [s].
_END_GATHER_S = 0.5


def _all_lost_members(node: Node, plan, first: PeerLost, aborted: RunAborted | None) -> str:
    """Why the run ended, when `first` vanished: a member's ``abort`` met meanwhile, else every member
    gone shortly after `first`. When one node fails or dies, those that stop because of it can vanish
    from the recorder's view before its abort event or its own disappearance arrives (events and
    liveliness travel separately), and the record must name the node that failed."""
    # An abort that only relays `first`'s loss ("... ended the run: <first> vanished") is no cause.
    if aborted is not None and first.reason.split(" (", 1)[0] not in aborted.reason:
        return aborted.reason
    lost = [f"{role} node '{name}' vanished" for name, role in plan.members.items()
            if name not in node.present and name not in node.finished and name != node.name]
    if len(lost) <= 1:
        return first.reason
    return f"{'; '.join(lost)} (first noticed: {first.reason})"


def _run(node: Node, assembler: StepAssembler, writer: ResultsWriter, progress_lines: bool) -> dict:
    plan = node.plan
    others = [n for n in plan.members if n != node.name]
    producers = plan.names("plant") + [plan.controller]
    jitter = JitterMeter(plan.step_s)
    # Downstream of every producer: the node waiting on a silent one times out first and names it.
    silence_limit = node.input_timeout_s + _END_GATHER_S
    last_call = None
    started = None
    while assembler.next_step <= plan.n_steps:
        wait = silence_limit if last_call is None else max(0.0, last_call - time.monotonic())
        item = node.next(wait)
        if item is None and last_call is not None:
            assembler.newest_complete = plan.n_steps + assembler.grace
        elif item is None:
            raise InputTimeout(f"step {assembler.next_step}: nothing received for {silence_limit:g} s; "
                               f"waiting for {', '.join(assembler.missing())}")
        elif item.msg is not None:
            refused = assembler.add(item.kind, item.source, item.msg)
            if refused:
                node.drop(item.key, refused)
        elif (item.kind == "event" and not assembler.strict and item.data["event"] == "finished"
              and last_call is None and all(n in node.finished for n in producers)):
            # Realtime: the plants and the controller are done. Their last messages may still be
            # behind this event in the inbox (other subscribers), so give them a moment.
            last_call = time.monotonic() + _LAST_CALL_S
        _write_ready(node, assembler, writer, jitter, progress_lines)
        if started is None and assembler.next_step > 0:
            # From the first step written: a realtime run starts at its clock's t0, not at 'go'.
            started = time.perf_counter()
    loop_wall = time.perf_counter() - started
    node.event("progress", step=assembler.next_step)
    node.wait_for_finish_of(others, node.input_timeout_s)
    nodes = {f"{plan.members[n]}/{n}": node.finished[n].get("stats", {})
             for n in others if n in node.finished}
    nodes[f"recorder/{node.name}"] = node.own_stats()
    extra = {"mode": plan.mode, "plant_nodes": len(plan.plants), "loop_wall_time_s": loop_wall,
             "nodes": nodes, "dropped_messages": sum(s.get("dropped", 0) for s in nodes.values()),
             "peak_rss_mb_total": round(sum(s.get("peak_rss_mb", 0.0) for s in nodes.values()), 1)}
    if plan.mode == "realtime":
        plants = [nodes[f"plant/{n}"] for n in plan.names("plant") if f"plant/{n}" in nodes]
        # Step k of a realtime run is due at t0_wall_ns + k step_s: trajectory.csv's t on the wall
        # clock, to line the record up with logs made elsewhere (a boat's own telemetry).
        extra.update(t0_wall_ns=plan.t0_wall_ns, step_period_jitter=jitter.stats.as_dict(),
                     steps_skipped=assembler.steps_skipped,
                     steps_with_held_tau=assembler.steps_with_held_tau,
                     zero_thrust_steps=sum(s.get("zero_thrust_steps", 0) for s in nodes.values()),
                     plant_steps_unpublished=sum(s.get("ticks_skipped", 0) for s in plants),
                     plant_steps_with_held_tau=sum(s.get("held_tau_steps", 0) for s in plants))
        extra["degraded"] = degradation(extra)
    else:
        trips = [s["round_trip"] for s in nodes.values() if s.get("round_trip", {}).get("n")]
        if trips:
            extra["round_trip_mean_us"] = max(t["mean_us"] for t in trips)
    return extra


#: Realtime counts that make a run that went to its end a degraded one, and what each means.
DEGRADATIONS = {
    "steps_skipped": "steps not recorded (their states did not all arrive)",
    "steps_with_held_tau": "steps recorded with the previous TAU (the step's own came too late)",
    "zero_thrust_steps": "plant steps at zero thrust (TAU missing or older than --stale-periods)",
    "plant_steps_unpublished": "plant steps integrated in a catch-up after a late tick, state not published",
    "plant_steps_with_held_tau": "plant steps integrated with a TAU computed for an earlier step",
}


def degradation(metrics: dict) -> dict:
    """The non-zero `DEGRADATIONS` counts of a realtime run: empty for a clean run."""
    return {k: metrics[k] for k in DEGRADATIONS if metrics.get(k)}


def _write_ready(node: Node, assembler: StepAssembler, writer: ResultsWriter, jitter: JitterMeter,
                 progress_lines: bool):
    dt = node.plan.step_s
    for k, states, tau, command, obstacles, arrival in assembler.ready():
        _record(writer, assembler.usv_ids, dt, k, assembler.assemble_states(states), tau, command, obstacles,
                node.scenario.controller.sigma_normalisation)
        if arrival is not None:
            jitter.add(k, arrival)
        written = k + 1
        if written % PROGRESS_EVERY == 0:
            node.event("progress", step=written)
            if progress_lines:
                print(f"progress {written}", flush=True)
    if progress_lines and assembler.next_step > assembler.n_steps:
        print(f"progress {assembler.next_step}", flush=True)
