"""Recorder node: writes the run's results folder as the run goes, with `usv_swarm.results.ResultsWriter`.

Step k is written once the STATE k of every plant node, the TAU k and the
operator's COMMAND and OBSTACLES are in, in step order, exactly as the
in-process run records it (e_h = X_s(p) - X_h, Eq. 6). A run that ends early
keeps every step written so far and is marked incomplete with the reason.

The recorder is off the run's critical path and shares its cores: it takes its
messages in batches (lockstep: every `_BATCH_PERIOD_S`, sent to it in block frames of
many steps, `runtime.feed`), decodes those of one key at once and writes whole
blocks of steps, so that its work per step is a few array operations rather than a few
hundred Python calls.

In realtime a step whose pieces come late is written with what there is or
skipped (`usv_swarm.nodes.assembly`); both are counted in metrics.json, with the
step jitter the recorder saw and the nodes' own timing.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import zenoh

from controller import SigmaNormalisation, swarm_task_state, task_error, warm_up
from usv_swarm.nodes.assembly import ReadySteps, StepAssembler
from runtime.checks import DATA_KINDS
from runtime.clocks import Clock, Stats
from runtime.node import OFF_CRITICAL_PATH_NICENESS, PROGRESS_EVERY, Node, exit_at_once_on_termination
from runtime.errors import InputTimeout, PeerLost, RunAborted, RunEnded, Terminated, vanished_node
from runtime.inbox import Item, Queued
from runtime.handshake import await_start
from usv_swarm.nodes.controller import expected_inputs
from usv_swarm.results import ResultsWriteError, ResultsWriter
from usv_swarm.results.mcap import foxglove_output
from usv_swarm.results.options import wants_parquet
from usv_swarm.scenario import scenario_to_dict
from runtime.wire import TauFlag

#: How much longer than the members' --input-timeout the recorder waits on silence [s]: the node
#: waiting on a silent producer times out first and names it, and its abort says so.
_SILENCE_MARGIN_S = 0.5
#: Fault injection for tests of a recorder that trails: "STEP:SECONDS,..." makes the recorder hold
#: its main thread SECONDS after its ``progress`` for STEP, as a slow disk would (`_ProgressHolds`).
HOLD_ENV = "USV_SWARM_RECORDER_HOLDS"
#: Realtime: how long after the producers' ``finished`` their last messages may still come in.
_LAST_CALL_S = 0.5
#: Lockstep: how long messages gather between two batches [s]. A batch is decoded, assembled
#: and written in a few array operations whatever its size, and the producers may run
#: `RECORDER_WINDOW` steps (about 1.5 s of sim 1) ahead, so they never wait for it.
_BATCH_PERIOD_S = 0.1
#: Each queued message holds the buffer its frame came in, of the link's batch size, until it is
#: taken; links negotiate the smaller of their two sizes, so the recorder's bounds what a pause
#: of its main thread pins (64 kB by default: 60 MB more peak memory on a loaded host for sim 1).
#: Larger messages (STATE of more than 130 USVs) travel in fragments.
_LINK_BATCH_BYTES = 8192
#: Lockstep: messages each input queues. The windows let at most `StepAssembler.LOCKSTEP_AHEAD`
#: steps be in flight, one message per step and sender (STATE: per plant node); a full queue
#: would hold Zenoh back, not lose a message.
_QUEUE_MESSAGES = 1 << 16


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


class _Jitters:
    """A realtime run's step jitter three ways: where the recorder saw each step whole (its own wake-ups
    included: it runs at nice 10), and by the senders' stamps, the last plant's STATE and the TAU."""

    def __init__(self, dt_s: float):
        self.arrival, self.state_sent, self.tau_sent = JitterMeter(dt_s), JitterMeter(dt_s), JitterMeter(dt_s)

    def add(self, block: ReadySteps):
        for k, arrival, state_ns, tau_ns in zip(block.steps.tolist(), block.arrival, block.state_sent_ns,
                                                block.tau_sent_ns):
            if arrival is not None:
                self.arrival.add(k, arrival)
            if state_ns is not None:
                self.state_sent.add(k, state_ns * 1e-9)
            if tau_ns is not None:
                self.tau_sent.add(k, tau_ns * 1e-9)


def _record(writer: ResultsWriter, usv_ids, dt: float, block: ReadySteps, spread: SigmaNormalisation):
    """Hand `block` to the writer as the in-process run records the same steps."""
    command, obstacles, tau = block.command, block.obstacles, block.tau
    X_h = np.column_stack([command["x"], command["y"], command["sigma"]])
    # Per step, as the controller computes e_h: its sums' order is part of the bits recorded.
    e_h = np.array([task_error(swarm_task_state(s[:, :2], normalisation=spread), x) for s, x in zip(block.states, X_h)])
    flags = tau["flags"]
    writer.record_steps(block.steps * dt, usv_ids, block.states, np.stack([tau["tau_u"], tau["tau_r"]], axis=-1),
                        tau["psi_err"], obstacles["obstacle"][0], np.stack([obstacles["x"], obstacles["y"]], axis=-1),
                        obstacles["radius_safe_m"], obstacles["radius_avoid_m"], e_h, X_h[:, :2],
                        (flags & TauFlag.SATURATED_U) != 0, (flags & TauFlag.SATURATED_R) != 0,
                        safety=((flags & TauFlag.SAFETY_ACTIVE) != 0, (flags & TauFlag.SAFETY_UNAVOIDABLE_USV) != 0,
                                (flags & TauFlag.SAFETY_UNAVOIDABLE_OBSTACLE) != 0, (flags & TauFlag.SAFETY_EVADING) != 0,
                                (flags & TauFlag.SAFETY_EVASION_LATE) != 0), sigma=X_h[:, 2])


def _store(node: Node, assembler: StepAssembler, items: list[Item], write) -> list[Item]:
    """Decode the data among `items` and give it to the assembler; return the other items.

    Messages of one key are decoded together. Realtime writes a step without its late pieces,
    so it stores them in their order of arrival and calls `write` after each.
    """
    for item in items:
        if item.kind not in DATA_KINDS:
            continue
        if item.payloads is None:  # decoded already: the handshake's backlog, a final drain
            chunks = [(np.array([item.msg.step]), item.msg.records[None], np.array([item.msg.wall_ns]))]
        else:
            chunks = node.decode_many(item.kind, item.key, item.payloads)
        for steps, records, wall_ns in chunks:
            for _, why in assembler.add(item.kind, item.source, steps, records, wall_ns):
                node.drop(item.key, why)
            if not assembler.strict:
                write()
    return [item for item in items if item.kind not in DATA_KINDS]


def main(conf: zenoh.Config, node_args: dict, out_dir: str | Path, *, stale_periods: int = 5,
         progress_lines: bool = False, parquet: str = "auto", mcap: str = "auto",
         foxglove_ws: str | None = None) -> int:
    scenario = node_args["scenario"]
    if json.loads(conf.get_json("transport/link/tx/batch_size")) > _LINK_BATCH_BYTES:
        conf.insert_json5("transport/link/tx/batch_size", str(_LINK_BATCH_BYTES))
    with zenoh.open(conf) as session:
        node = Node(session, role="recorder", **node_args)
        for key, kind in ((node.keys.state_all, "state"), (node.keys.tau, "tau"),
                          (node.keys.command, "command"), (node.keys.obstacles, "obstacles")):
            if node.mode == "lockstep":  # in blocks of steps (`runtime.feed`)
                Queued(node, node.keys.block(key), kind, _QUEUE_MESSAGES, framed=True)
            else:  # realtime writes a step without its late pieces: it needs their order of arrival
                node.subscribe(key, kind)
        warm_up()  # its e_h is the controller's compiled code, ready before the token
        node.declare_alive()
        try:
            plan = await_start(node, lambda plan: expected_inputs(plan) | {("tau", "tau")})
        except RunEnded as exc:
            node.log.error("%s", exc.reason)
            node.close()
            raise
        # Only now: niced from its start, a loaded host kept the recorder's imports and warm-up
        # beyond the controller's --start-timeout.
        os.nice(OFF_CRITICAL_PATH_NICENESS)
        strict = plan.mode == "lockstep"
        assembler = StepAssembler(scenario.usv_ids, plan.plants, plan.n_steps, strict=strict, grace=stale_periods,
                                  clock=None if strict else Clock(plan.t0_wall_ns, plan.step_s))
        try:
            rows = len(scenario.usv_ids) * (plan.n_steps + 1)
            with ResultsWriter(out_dir, scenario_to_dict(scenario), scenario.controller.usv_safe_radius_m,
                               parquet=wants_parquet(parquet, rows),
                               foxglove=foxglove_output(mcap, foxglove_ws, rows,
                                                        scenario.controller.sigma_normalisation)) as writer:
                try:
                    extra = _run(node, assembler, writer, progress_lines)
                except RunEnded as exc:
                    # The cause, the other nodes' departures and the data sent just before travel
                    # separately from the event that ended the run: gather them before closing.
                    items, aborts = node.gather_last_words(0.0 if isinstance(exc, Terminated)
                                                           else node.input_timeout_s)
                    _store(node, assembler, items, lambda: None)
                    aborted = _root_abort(aborts[0], aborts) if aborts else None
                    reason = exc.reason
                    if isinstance(exc, PeerLost):
                        reason = _all_lost_members(node, plan, exc, aborted)
                    elif isinstance(exc, RunAborted):
                        reason = _root_abort(exc, aborts).reason
                    elif isinstance(exc, InputTimeout) and aborted is not None:
                        # The recorder is downstream of everyone: when a producer falls silent, the
                        # node waiting on it times out at about the same moment and names it.
                        reason = aborted.reason
                    _write_ready(node, assembler, writer, None, progress_lines)
                    node.log.error("%s; results so far kept in %s (incomplete)", reason, out_dir)
                    if not isinstance(exc, Terminated):
                        node.event("abort", reason=reason)
                    writer.abort(f"{reason} (recorded {writer.recorded_steps} of {plan.n_steps + 1} steps)")
                    node.close()
                    raise
                metrics = writer.finish(**extra)
            node.event("finished", stats={"steps": metrics["steps"]})
            exit_at_once_on_termination()
            node.close()
        except ResultsWriteError as exc:
            # A full disk or a lost folder: the writer kept what it could; the others must stop.
            node.log.error("%s", exc)
            node.event("abort", reason=str(exc))
            node.close()
            raise
    return 0


def _root_abort(first: RunAborted, aborts: list[RunAborted]) -> RunAborted:
    """The abort that `first` relays, through every abort met: one whose cause is the loss of a node
    that itself ended the run ("plant-3 ended the run: operator vanished", the operator having ended
    it because the controller vanished) stands for that node's abort. Which of them reaches the
    recorder first is a race between events and liveliness, which travel separately."""
    by_source = {a.source: a for a in aborts if a.source is not None}
    seen, current = set(), first
    while current.cause is not None and current.source not in seen:
        seen.add(current.source)
        relayed = by_source.get(vanished_node(current.cause))
        if relayed is None:
            break
        current = relayed
    return current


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
    # Only realtime reports them; lockstep's step spacing is the run's speed, not a clock's.
    jitter = None if assembler.strict else _Jitters(plan.step_s)

    holds = _ProgressHolds(os.environ.get(HOLD_ENV, ""), node.log)

    def write():
        _write_ready(node, assembler, writer, jitter, progress_lines, holds)

    # Downstream of every producer: the node waiting on a silent one times out first and names it.
    silence_limit = node.input_timeout_s + _SILENCE_MARGIN_S
    last_call = None
    started = cpu_started = None
    while assembler.next_step <= plan.n_steps:
        wait = silence_limit if last_call is None else max(0.0, last_call - time.monotonic())
        items = node.next_batch(wait)
        if not items and last_call is not None:
            assembler.newest_complete = plan.n_steps + assembler.grace
        elif not items:
            raise InputTimeout(f"step {assembler.next_step}: nothing received for {silence_limit:g} s; "
                               f"waiting for {', '.join(assembler.missing())}")
        for item in _store(node, assembler, items, write):
            if (item.kind == "event" and not assembler.strict and item.data["event"] == "finished"
                    and last_call is None and all(n in node.finished for n in producers)):
                # Realtime: the plants and the controller are done. Their last messages may still be
                # behind this event in the inbox (other subscribers), so give them a moment.
                last_call = time.monotonic() + _LAST_CALL_S
        write()
        if started is None and assembler.next_step > 0:
            # From the first step written: a realtime run starts at its clock's t0, not at 'go'.
            started, cpu_started = time.perf_counter(), time.process_time()
        if assembler.strict and assembler.next_step <= plan.n_steps:
            time.sleep(_BATCH_PERIOD_S)
    loop_wall = time.perf_counter() - started
    loop_cpu = time.process_time() - cpu_started
    node.event("progress", step=assembler.next_step)
    node.wait_for_finish_of(others, node.input_timeout_s)
    nodes = {f"{plan.members[n]}/{n}": node.finished[n].get("stats", {})
             for n in others if n in node.finished}
    # Every thread of the process (Zenoh's receivers too) from the first step written to the last.
    nodes[f"recorder/{node.name}"] = {**node.own_stats(), "loop_cpu_s": round(loop_cpu, 2)}
    extra = {"mode": plan.mode, "plant_nodes": len(plan.plants), "loop_wall_time_s": loop_wall,
             "nodes": nodes, "dropped_messages": sum(s.get("dropped", 0) for s in nodes.values()),
             "peak_rss_mb_total": round(sum(s.get("peak_rss_mb", 0.0) for s in nodes.values()), 1)}
    if all("pss_mb" in s for s in nodes.values()):
        # The nodes' memory together, each shared page once: their PSS as each finished.
        extra["pss_mb_total"] = round(sum(s["pss_mb"] for s in nodes.values()), 1)
    if plan.mode == "realtime":
        plants = [nodes[f"plant/{n}"] for n in plan.names("plant") if f"plant/{n}" in nodes]
        # Step k of a realtime run is due at t0_wall_ns + k step_s: trajectory.csv's t on the wall
        # clock, to line the record up with logs made elsewhere (a boat's own telemetry).
        extra.update(t0_wall_ns=plan.t0_wall_ns, step_period_jitter=jitter.arrival.stats.as_dict(),
                     state_period_jitter=jitter.state_sent.stats.as_dict(),
                     tau_period_jitter=jitter.tau_sent.stats.as_dict(),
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


class _ProgressHolds:
    """The holds `HOLD_ENV` asks for: after the ``progress`` of each listed step, the recorder stops for
    its seconds. Members see exactly the progress before the hold and none during it, whatever the
    machine's speed and however the steps came in batches."""

    def __init__(self, text: str, log):
        self._log = log
        self._holds: dict[int, float] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            step, _, seconds = part.partition(":")
            try:
                self._holds[int(step)] = float(seconds)
            except ValueError:
                raise ValueError(f"{HOLD_ENV}={text!r}: {part!r} is not STEP:SECONDS") from None

    def after_progress(self, step: int):
        seconds = self._holds.pop(step, 0.0)
        if seconds > 0:
            time.sleep(seconds)
            self._log.warning("held %g s after the progress of step %d (%s)", seconds, step, HOLD_ENV)


def _write_ready(node: Node, assembler: StepAssembler, writer: ResultsWriter, jitter: _Jitters | None,
                 progress_lines: bool, holds: _ProgressHolds | None = None):
    for block in assembler.ready():
        _record(writer, assembler.usv_ids, node.plan.step_s, block, node.scenario.controller.sigma_normalisation)
        if jitter is not None:
            jitter.add(block)
        written = block.steps + 1
        for step in written[written % PROGRESS_EVERY == 0].tolist():
            node.event("progress", step=step)
            if progress_lines:
                print(f"progress {step}", flush=True)
            if holds is not None:
                holds.after_progress(step)
    if progress_lines and assembler.next_step > assembler.n_steps:
        print(f"progress {assembler.next_step}", flush=True)
