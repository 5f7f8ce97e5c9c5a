"""What every node shares: its identity, the liveliness view, events, step windows and the run's plan.

Its inbox is `runtime.inbox`, its clocks `runtime.clocks`, the start
handshake `runtime.handshake`.
"""

from __future__ import annotations

import collections
import ctypes
import json
import logging
import os
import queue
import resource
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import zenoh

from runtime import clocks
from runtime.errors import PeerLost, RunAborted, RunEnded, vanished_reason
from runtime.inbox import Inbox, Item, Latest
from runtime.wire import PROBE_STEP, RECORD_DTYPES, Keys, MsgType, encode, encode_block

ROLES = ("plant", "controller", "operator", "recorder")
#: prctl(2)'s option: a signal for this process when its parent dies.
_PR_SET_PDEATHSIG = 1


class RunScenario(Protocol):
    """What the runtime and the bridge read of a run's scenario (`usv_swarm.scenario.Scenario` is one):
    its USVs (`usv_ids`, `usvs`, `mavlink_usv_ids`) and `run` (`n_steps`, `step_s`, `swarm`)."""

    usv_ids: tuple[int, ...]
    run: object
MODES = ("lockstep", "realtime")

#: Default --start-timeout [s]: how long the controller waits for every node at the start. A node
#: that is up but not there yet is no fault (10 s was too short for a niced recorder's imports on a
#: loaded host); one that died is seen at once by whoever launched it.
START_TIMEOUT_S = 60.0
#: Recorded-step interval of the recorder's ``progress`` event.
PROGRESS_EVERY = 100
#: Lockstep: steps the controller may run ahead of the recorder's last ``progress``, so a slow
#: disk bounds the run's speed instead of growing queues.
RECORDER_WINDOW = 1000
#: Lockstep: steps the operator's messages run ahead of the recorder's ``progress``; also how far
#: ahead of its own step any lockstep node accepts a message (further ones are dropped, so a
#: forged or broken header cannot make a node store without bound).
OPERATOR_LEAD = RECORDER_WINDOW + 2 * PROGRESS_EVERY
#: Scheduling niceness of nodes no step waits for (the recorder; the operator in lockstep). On a
#: host with few cores they then yield to the plants and the controller, whose alternation is
#: the run's critical path (sim 1 lockstep on 2 cores: about 15 % faster).
OFF_CRITICAL_PATH_NICENESS = 10
#: Zenoh's receiving, accepting and network tasks run on its application threads: a message then
#: wakes one thread, not two handing over to each other. In the recorder: about a third less CPU
#: for sim 1; in the plants and the controller: one wake-up less per message on the lockstep's
#: critical path. Set for every node before its session starts Zenoh's runtime (`node_runtime`).
ZENOH_RUNTIME = "(rx: (handover: app), acc: (handover: app), net: (handover: app))"


def node_runtime():
    """Make this process's Zenoh runtime the nodes' (`ZENOH_RUNTIME`); a user's own setting stays."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)


def process_memory_mb() -> dict:
    """This process's own memory [MB]: ``peak_rss_mb``, its resident set's high-water mark, and where
    Linux tells, ``pss_mb`` now, its proportional set (each page shared by k processes counts 1/k).

    The peak is /proc/self/status's VmHWM, the high-water mark of this process's own memory map:
    getrusage's ru_maxrss outlives exec, so a node started by a 761 MB launcher reported 761 MB
    whatever it used. The PSS of the nodes of a run add up without counting a shared page twice.
    """
    memory = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                memory["peak_rss_mb"] = round(int(line.split()[1]) / 1024, 1)
        for line in Path("/proc/self/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                memory["pss_mb"] = round(int(line.split()[1]) / 1024, 1)
    except OSError:  # not Linux: the rusage figure, which is the process's own where exec resets it
        pass
    if "peak_rss_mb" not in memory:
        memory["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return memory


def exit_with_parent(pid: int, code: int):
    """Die (SIGTERM) with the launching process `pid`, even one killed without a chance to clean up;
    exit with `code` at once if it is gone already."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != pid:
        sys.exit(code)


def exit_at_once_on_termination():
    """From now on SIGTERM ends this process at once with exit code 0: its part of the run is done and
    announced, and the run's teardown (`usv_swarm.distributed.Cluster.stop`) that stops a node slow to
    exit on a loaded host must not make it look like a crash."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: os._exit(0))


def parse_alive_key(keys: Keys, key: str) -> tuple[str, str] | None:
    """(role, name) of a liveliness key <root>/alive/<role>/<name> of this run, None if it is not one."""
    parsed = keys.role_and_name(key, "alive")
    return parsed if parsed is not None and parsed[0] in ROLES else None


@dataclass
class RunPlan:
    """What the controller's ``start`` fixed for everyone: the run's identity and members."""

    epoch_ns: int
    mode: str
    n_steps: int
    step_s: float
    controller: str
    #: Every member: name -> role (names are unique within a swarm).
    members: dict[str, str]
    #: Plant node name -> the USV ids it hosts, in the order of its STATE records.
    plants: dict[str, list[int]]
    t0_wall_ns: int = 0

    def names(self, role: str) -> list[str]:
        return [n for n, r in self.members.items() if r == role]

    def as_event(self, scenario_hash: str) -> dict:
        return {"event": "start", "epoch_ns": self.epoch_ns, "mode": self.mode, "n_steps": self.n_steps,
                "step_s": self.step_s, "scenario": scenario_hash, "members": self.members,
                "plants": self.plants}


#: Fields the handshake and flow control read from events, and their JSON types.
_EVENT_FIELDS = {
    "start": (("epoch_ns", int), ("mode", str), ("n_steps", int), ("step_s", (int, float)),
              ("scenario", str), ("members", dict), ("plants", dict), ("node", str)),
    "go": (("epoch_ns", int), ("t0_wall_ns", int)),
    "progress": (("step", int),),
}



@dataclass
class Node(Inbox):
    """A node's session-side state; the node's main thread is the only reader of `inbox`."""

    session: zenoh.Session
    keys: Keys
    role: str
    name: str
    mode: str
    scenario: RunScenario
    #: The scenario's digest (`usv_swarm.nodes.scenario_digest`): every member must run the same one.
    digest: str
    log: logging.Logger
    start_timeout_s: float = START_TIMEOUT_S
    input_timeout_s: float = 5.0
    inbox: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)
    #: Liveliness view: name -> role of every token present.
    present: dict[str, str] = field(default_factory=dict)
    plan: RunPlan | None = None
    #: Members that announced ``finished``: their later disappearance is the normal end.
    finished: dict[str, dict] = field(default_factory=dict)
    #: Members whose ``abort`` came: like `finished`, nothing more of theirs is on its way.
    last_word: set = field(default_factory=set)
    #: While True a member's vanishing raises `PeerLost`; cleared once this node's part is done.
    watching: bool = False
    drops: dict[str, int] = field(default_factory=dict)
    #: The step this node is at (the last one it published), for its safe stop.
    step: int = 0
    #: (kind, source) of the inputs a probe arrived on: the data paths proven to work.
    heard: set = field(default_factory=set)
    #: Inputs Zenoh queues itself (`Latest`, `Queued`), pulled during the handshake so their probes count.
    rings: list = field(default_factory=list)
    #: The `Queued` inputs, which `next_batch` takes from.
    queued: list = field(default_factory=list)
    #: Data items that arrived during the handshake (other subscribers can overtake ``go``).
    backlog: collections.deque = field(default_factory=collections.deque)
    held: list = field(default_factory=list)
    #: A lost member or an abort met by `next_batch` after other items: raised by the next call.
    _deferred: RunEnded | None = None
    _probed: list = field(default_factory=list)
    _decl: list = field(default_factory=list)

    def __post_init__(self):
        congestion = zenoh.CongestionControl.BLOCK if self.mode == "lockstep" else zenoh.CongestionControl.DROP
        self._congestion = congestion
        self._event_pub = self.session.declare_publisher(
            self.keys.event(self.role, self.name), congestion_control=zenoh.CongestionControl.BLOCK)
        self.subscribe(self.keys.events_all, "event")

    # -- declarations ----------------------------------------------------------------

    def subscribe(self, key: str, kind: str):
        """Copy every sample on `key` into the inbox as `kind`; decoding happens in the main thread."""
        put = self.inbox.put

        def on_sample(sample: zenoh.Sample):
            put((kind, str(sample.key_expr), sample.payload.to_bytes()))

        self._decl.append(self.session.declare_subscriber(key, on_sample))

    def publisher(self, key: str, msg_type: MsgType, records: int, *, framed: bool = False) -> zenoh.Publisher:
        """A data publisher of messages of `records` records, probed during the handshake; `framed`:
        of block frames of them (`runtime.feed`), probed with a frame of one probe.

        Lockstep data must never be dropped (block); realtime data is the latest or nothing (drop).
        """
        pub = self.session.declare_publisher(key, congestion_control=self._congestion)
        self._decl.append(pub)
        self._probed.append((pub, msg_type, records, framed))
        return pub

    def send_probes(self):
        # Full-size probes: a publisher's first message of a size costs Zenoh about 10 ms (200 USVs,
        # 2026-12-23), which made a realtime run's first STATE and TAU miss their ticks.
        for pub, msg_type, records, framed in self._probed:
            probe = encode(msg_type, np.zeros(records, dtype=RECORD_DTYPES[msg_type]),
                           epoch_ns=self.plan.epoch_ns, step=PROBE_STEP, t_s=0.0, wall_ns=time.time_ns())
            pub.put(encode_block([probe]) if framed else probe)

    def ring(self, key: str, msg_type: MsgType) -> "Latest":
        return Latest(self, key, msg_type)

    def declare_alive(self):
        """Declare this node's token last, once its subscribers exist, so a peer seeing it can send to it."""
        put = self.inbox.put

        def on_alive(sample: zenoh.Sample):
            put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        self._decl.append(self.session.liveliness().declare_subscriber(
            self.keys.alive_all, on_alive, history=True))
        self._decl.append(self.session.liveliness().declare_token(self.keys.alive(self.role, self.name)))

    # -- events ----------------------------------------------------------------------

    def event(self, kind: str, **fields):
        doc = {"event": kind, "node": self.name, "role": self.role,
               "epoch_ns": self.plan.epoch_ns if self.plan else 0, **fields}
        self._event_pub.put(json.dumps(doc))

    def own_stats(self) -> dict:
        """What every node reports about itself: messages dropped, memory (`process_memory_mb`), CPU time so far."""
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return {"dropped": sum(self.drops.values()), **process_memory_mb(),
                "cpu_s": round(usage.ru_utime + usage.ru_stime, 2), "scheduling": clocks.scheduling}

    def announce_finished(self, stats: dict):
        """Tell the others this node's part is done (its disappearance is then no failure)."""
        self.event("finished", stats={**stats, **self.own_stats()})
        exit_at_once_on_termination()

    def finish_run(self, stats: dict):
        """End a member's part of a run that went through: announce it, let the recorder finish, close.

        The wait keeps this node's data paths open until the recorder has written the last step.
        """
        self.announce_finished(stats)
        self.wait_for_finish_of(self.plan.names("recorder"), self.input_timeout_s)
        self.close()


    def _on_alive(self, key: str, is_put: bool):
        parsed = parse_alive_key(self.keys, key)
        if parsed is None:
            return
        role, name = parsed
        if is_put:
            self.present[name] = role
            return
        self.present.pop(name, None)
        if (self.watching and self.plan is not None and name in self.plan.members
                and name not in self.finished and name != self.name):
            raise PeerLost(vanished_reason(role, name, self.keys.alive(role, name)))

    def _on_event(self, key: str, payload: bytes) -> Item | None:
        """Decode an event; the sender is the node its key names, which only that node may publish on.

        ``start`` and ``go`` count only from a controller, ``abort`` and ``finished`` only
        from a member of the run (before the plan: an ``abort`` from a controller).
        """
        sender = self.keys.role_and_name(key, "event")
        if sender is None:
            self.drop(key, "event on a key that names no role and node")
            return None
        role, source = sender
        try:
            doc = json.loads(payload)
            kind = doc["event"]
            epoch = int(doc.get("epoch_ns", 0))
            for name, json_type in _EVENT_FIELDS.get(kind, ()):
                if not isinstance(doc[name], json_type):
                    raise TypeError(f"{name} = {doc[name]!r}")
        except (ValueError, KeyError, TypeError, OverflowError, RecursionError) as exc:
            self.drop(key, f"not a JSON event: {type(exc).__name__}: {str(exc)[:200]}")
            return None
        if doc.get("node", source) != source or doc.get("role", role) != role:
            self.drop(key, f"event whose node or role is not its key's ({role} '{source}')")
            return None
        if source == self.name and role == self.role:
            return None
        if self.plan is not None and kind != "start" and epoch not in (0, self.plan.epoch_ns):
            self.drop(key, f"event of another run (epoch {epoch})")
            return None
        if kind in ("start", "go") and role != "controller":
            self.drop(key, f"'{kind}' from {role} '{source}': only the controller starts a run")
            return None
        member = self.plan is not None and self.plan.members.get(source) == role
        if kind in ("abort", "finished") and not member:
            if kind == "abort" and self.plan is None and role == "controller":
                raise RunAborted(f"controller node '{source}' ended the run: {doc.get('reason')}")
            self.drop(key, f"'{kind}' from {role} '{source}', not a member of this run")
            return None
        if kind == "finished":
            self.finished[source] = doc
        elif kind == "abort":
            self.last_word.add(source)
            cause = doc.get("reason", "(no reason given)")
            raise RunAborted(f"{role} node '{source}' ended the run: {cause}", source=source, cause=str(cause))
        return Item("event", source, key=key, data=doc, role=role)

    def wait_for_finish_of(self, names, timeout_s: float):
        """Wait (without raising) until each of `names` said ``finished`` or vanished, or none of them
        was heard from for `timeout_s`.

        A lockstep recorder may trail the others by its whole window (1000 steps: 40 s at 1000
        USVs); while its ``progress`` events come, the wait goes on, as any input's timeout does.
        """
        self.watching = False
        deadline = time.monotonic() + timeout_s
        while any(n in self.present and n not in self.finished for n in names):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            try:
                item = self.next(remaining)
            except RunEnded:
                continue
            if item is not None and item.source in names:
                deadline = time.monotonic() + timeout_s

    def close(self):
        for decl in reversed(self._decl):
            decl.undeclare()
        self._decl.clear()
