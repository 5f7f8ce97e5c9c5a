"""What every node shares: its inbox, the liveliness view, events, drop accounting, clocks and step windows.

A node's Zenoh callbacks only copy the payload into one FIFO inbox (or a ring
channel of size 1 for latest-value inputs in realtime); the node's main thread
takes items from the inbox with a timeout, so it waits on data without polling
and still notices a lost peer or a silent one. Malformed payloads, messages of
another protocol version, of another run (epoch) or of the wrong type for their
key are logged and dropped; they never end a node.

The start handshake is in `usv_swarm.nodes.handshake`.
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import math
import queue
import resource
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from usv_swarm.scenario import Scenario, scenario_to_dict
from plants import STATE_FIELDS
from usv_swarm.wire import (MAGIC, PROBE_STEP, PROTOCOL_VERSION, RECORD_DTYPES, STATE_DTYPE, Keys,
                            Message, MsgType, WireError, WireVersionError, decode, decode_many, encode)

ROLES = ("plant", "controller", "operator", "recorder")
MODES = ("lockstep", "realtime")

#: Drops of one key logged individually before they are only counted (and logged at powers of ten).
_DROPS_LOGGED = 3
#: Recorded-step interval of the recorder's ``progress`` event.
PROGRESS_EVERY = 100
#: Lockstep: steps the controller may run ahead of the recorder's last ``progress``, so a slow
#: disk bounds the run's speed instead of growing queues.
RECORDER_WINDOW = 1000
#: Lockstep: steps the operator's messages run ahead of the recorder's ``progress``; also how far
#: ahead of its own step any lockstep node accepts a message (further ones are dropped, so a
#: forged or broken header cannot make a node store without bound).
OPERATOR_LEAD = RECORDER_WINDOW + 2 * PROGRESS_EVERY
#: Realtime: how far ahead of its own clock a node accepts a message [s]; covers the clock
#: offsets of hosts kept in step by NTP. Later steps are dropped and counted.
REALTIME_AHEAD_S = 0.5
#: How often `Node.next_batch` looks at `Queued` inputs while nothing has come [s].
_QUEUED_POLL_S = 0.02
#: Scheduling niceness of nodes no step waits for (the recorder; the operator in lockstep). On a
#: host with few cores they then yield to the plants and the controller, whose alternation is
#: the run's critical path (sim 1 lockstep on 2 cores: about 15 % faster).
OFF_CRITICAL_PATH_NICENESS = 10


class RunEnded(Exception):
    """The run cannot go on; `reason` says why in words a user can act on."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class StartTimeout(RunEnded):
    """The nodes a run needs did not all appear in time."""


class StartRefused(RunEnded):
    """The run's set-up is inconsistent (other scenario, mode or a USV hosted twice)."""


class PeerLost(RunEnded):
    """A member's liveliness token vanished before it finished."""


class InputTimeout(RunEnded):
    """A connected member stopped sending what this node needs."""


class RunAborted(RunEnded):
    """Another member ended the run and said why."""


class Terminated(RunEnded):
    """This node was asked to stop (SIGTERM or Ctrl-C)."""


class SafeStopAsked(RunEnded):
    """A person asked the operator for a safe stop (`usv-swarm console`): the run ends as on any abort."""


def scenario_digest(scenario: Scenario) -> str:
    """A short hash of the resolved scenario; FMU paths are left out as they differ between hosts."""
    doc = scenario_to_dict(scenario)
    hulls = [doc["hull"], *doc.get("hulls", {}).values()]
    for hull in hulls:
        hull.pop("fmu", None)
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def parse_alive_key(keys: Keys, key: str) -> tuple[str, str] | None:
    """(role, name) of a liveliness key <root>/alive/<role>/<name> of this run, None if it is not one."""
    parsed = keys.role_and_name(key, "alive")
    return parsed if parsed is not None and parsed[0] in ROLES else None


def last_chunk(key: str) -> str:
    return key.rsplit("/", 1)[-1]


class Stats:
    """Streaming statistics of a duration in microseconds: mean, std, percentiles from 1 us bins, max."""

    _BINS = 100_000

    def __init__(self):
        self.n = 0
        self._sum = 0.0
        self._sq = 0.0
        self.max = 0.0
        self._hist = np.zeros(self._BINS + 1, dtype=np.int64)

    def add(self, value_us: float):
        self.n += 1
        self._sum += value_us
        self._sq += value_us * value_us
        self.max = max(self.max, value_us)
        self._hist[min(max(int(value_us), 0), self._BINS)] += 1

    def percentile(self, q: float) -> float:
        rank = math.ceil(q / 100.0 * self.n)
        return float(np.searchsorted(np.cumsum(self._hist), rank))

    def as_dict(self) -> dict:
        if not self.n:
            return {"n": 0}
        mean = self._sum / self.n
        return {"n": self.n, "mean_us": round(mean, 1),
                "std_us": round(math.sqrt(max(self._sq / self.n - mean * mean, 0.0)), 1),
                "p50_us": self.percentile(50), "p99_us": self.percentile(99),
                "max_us": round(self.max, 1)}


class Clock:
    """Ticks at t0 + (k + phase) dt on the monotonic clock, started from a wall-clock instant.

    The wall-clock start lets nodes on several hosts (with synchronised clocks) tick
    together; a tick found late by more than one period is skipped, not caught up.
    """

    def __init__(self, t0_wall_ns: int, dt_s: float, phase: float = 0.0):
        self.t0 = time.monotonic() + (t0_wall_ns - time.time_ns()) * 1e-9
        self.dt = dt_s
        self.phase = phase
        self.lateness = Stats()
        self.skipped = 0

    def deadline(self, k: int) -> float:
        return self.t0 + (k + self.phase) * self.dt

    def latest_acceptable_step(self) -> int:
        """The last step a message may carry now: this tick, plus `REALTIME_AHEAD_S` and one step."""
        return int((time.monotonic() - self.t0) / self.dt) + 1 + math.ceil(REALTIME_AHEAD_S / self.dt)

    def late_ticks(self, k: int) -> int:
        """Ticks after k whose deadline has passed too; the caller skips them."""
        behind = (time.monotonic() - self.deadline(k)) / self.dt
        return max(0, int(behind))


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


@dataclass
class Item:
    """One thing taken from the inbox: a decoded message, an event or a hull reply."""

    kind: str
    #: The sending node (plant name for states, the key's last chunk otherwise).
    source: str
    key: str = ""
    msg: Message | None = None
    data: dict | None = None
    #: Data messages of one key not decoded yet, in arrival order (`Node.next_batch`;
    #: `Node.decode_many` decodes them at once).
    payloads: list[bytes] | None = None
    #: The sender's role, from its event key (events only).
    role: str = ""


#: Fields the handshake and flow control read from events, and their JSON types.
_EVENT_FIELDS = {
    "start": (("epoch_ns", int), ("mode", str), ("n_steps", int), ("step_s", (int, float)),
              ("scenario", str), ("members", dict), ("plants", dict), ("node", str)),
    "go": (("epoch_ns", int), ("t0_wall_ns", int)),
    "progress": (("step", int),),
}


#: Inbox kinds of data subscriptions and the message type each key must carry.
DATA_KINDS = {"state": MsgType.STATE, "tau": MsgType.TAU, "command": MsgType.COMMAND,
              "obstacles": MsgType.OBSTACLES}


def _float_block(dtype: np.dtype) -> tuple[int, int]:
    """(byte offset, count) of a record's f64 fields, which every message type keeps contiguous."""
    offsets = [dtype.fields[n][1] for n in dtype.names if dtype[n].kind == "f"]
    if offsets != list(range(offsets[0], offsets[0] + 8 * len(offsets), 8)):
        raise TypeError(f"the f64 fields of {dtype} are not contiguous")
    return offsets[0], len(offsets)


_FLOAT_BLOCKS = {t: _float_block(RECORD_DTYPES[t]) for t in MsgType}
if STATE_DTYPE.names[1:7] != STATE_FIELDS:
    raise TypeError("STATE's float fields must be the plants' state columns, in order")


def float_view(msg_type: MsgType, records: np.ndarray) -> np.ndarray:
    """The f64 fields of C-contiguous records as one array view with the fields on a last axis, in
    field order (for STATE: `STATE_FIELDS`): (n, k) for one message's records, (N, n, k) for N messages'.

    One strided view instead of a copy per field: a whole batch is checked or moved in one call.
    """
    first, count = _FLOAT_BLOCKS[msg_type]
    if not records.size:
        return np.zeros(records.shape + (count,))
    return np.ndarray(records.shape + (count,), dtype="<f8", buffer=records, offset=first,
                      strides=records.strides + (8,))


def _plausibility(msg_type: MsgType, records: np.ndarray):
    """The checks of well-formed records, over any leading message axes: (passes, why not) each."""
    yield np.isfinite(float_view(msg_type, records)).all(axis=(-2, -1)), f"{msg_type.name} with non-finite values"
    count = records.shape[-1]
    if msg_type is MsgType.COMMAND:
        one_positive = records["sigma"][..., 0] > 0 if count == 1 else np.zeros(records.shape[:-1], dtype=bool)
        yield one_positive, f"COMMAND needs one record with sigma > 0, got {count} record(s)"
    elif msg_type is MsgType.OBSTACLES:
        safe = records["radius_safe_m"]
        yield ((safe > 0) & (safe < records["radius_avoid_m"])).all(axis=-1), \
            "OBSTACLES need 0 < radius_safe_m < radius_avoid_m"


def implausible_records(msg: Message) -> str | None:
    """Why a well-formed message cannot be used (non-finite values, impossible radii), or None."""
    for passes, why in _plausibility(msg.type, msg.records):
        if not passes:
            return why
    return None


def plausible(msg_type: MsgType, records: np.ndarray) -> np.ndarray:
    """Which of N messages' records (N, n) pass every check of `implausible_records`, bool (N,)."""
    ok = np.ones(records.shape[0], dtype=bool)
    for passes, _ in _plausibility(msg_type, records):
        ok &= passes
    return ok


@dataclass
class Node:
    """A node's session-side state; the node's main thread is the only reader of `inbox`."""

    session: zenoh.Session
    keys: Keys
    role: str
    name: str
    mode: str
    scenario: Scenario
    log: logging.Logger
    start_timeout_s: float = 10.0
    input_timeout_s: float = 5.0
    inbox: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)
    #: Liveliness view: name -> role of every token present.
    present: dict[str, str] = field(default_factory=dict)
    plan: RunPlan | None = None
    #: Members that announced ``finished``: their later disappearance is the normal end.
    finished: dict[str, dict] = field(default_factory=dict)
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
        self.digest = scenario_digest(self.scenario)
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

    def publisher(self, key: str, msg_type: MsgType) -> zenoh.Publisher:
        """A data publisher, probed during the handshake.

        Lockstep data must never be dropped (block); realtime data is the latest or nothing (drop).
        """
        pub = self.session.declare_publisher(key, congestion_control=self._congestion)
        self._decl.append(pub)
        self._probed.append((pub, msg_type))
        return pub

    def send_probes(self):
        for pub, msg_type in self._probed:
            pub.put(encode(msg_type, np.zeros(0, dtype=RECORD_DTYPES[msg_type]), epoch_ns=self.plan.epoch_ns,
                           step=PROBE_STEP, t_s=0.0, wall_ns=time.time_ns()))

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
        """What every node reports about itself: messages dropped, peak memory, CPU time so far."""
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return {"dropped": sum(self.drops.values()), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
                "cpu_s": round(usage.ru_utime + usage.ru_stime, 2)}

    def announce_finished(self, stats: dict):
        """Tell the others this node's part is done (its disappearance is then no failure)."""
        self.event("finished", stats={**stats, **self.own_stats()})

    def finish_run(self, stats: dict):
        """End a member's part of a run that went through: announce it, let the recorder finish, close.

        The wait keeps this node's data paths open until the recorder has written the last step.
        """
        self.announce_finished(stats)
        self.wait_for_finish_of(self.plan.names("recorder"), self.input_timeout_s)
        self.close()

    # -- the inbox -------------------------------------------------------------------

    def drop(self, key: str, why: str):
        n = self.drops.get(key, 0) + 1
        self.drops[key] = n
        if n <= _DROPS_LOGGED or math.log10(n).is_integer():
            self.log.warning("dropped a message on %s (%d so far): %s", key, n, why)

    def next(self, timeout_s: float) -> Item | None:
        """The next data item or event; None when `timeout_s` passes without one.

        Liveliness changes are applied here; a member vanishing while `watching`
        raises `PeerLost`, an ``abort`` from a member raises `RunAborted`.
        """
        self._raise_deferred()
        if self.backlog:
            return self.backlog.popleft()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                kind, key, payload = self.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                return None
            if kind == "alive":
                self._on_alive(key, payload)
                continue
            if kind == "stop":  # queued by the operator's stop queryable (`usv_swarm.nodes.operator`)
                raise SafeStopAsked(payload)
            if kind == "event":
                item = self._on_event(key, payload)
            elif kind == "hull":
                item = Item("hull", key, key=key, data=payload)
            else:
                item = self._decode(kind, key, payload)
            if item is not None:
                return item

    def next_batch(self, timeout_s: float) -> list[Item]:
        """`next` for a node that takes its inputs in batches: once one item is there (waiting up to
        `timeout_s`), every item waiting, oldest first (per input); data undecoded (`Item.payloads`).

        A lost member or an abort raises as in `next`, after the items that came before it: they
        are returned, and the following call raises.
        """
        self._raise_deferred()
        items = list(self.backlog)
        self.backlog.clear()
        deadline = time.monotonic() + timeout_s
        while True:
            for source in self.queued:
                items += source.take()
            try:
                # With queued inputs the inbox has only events and liveliness: poll it with them.
                self._take_inbox(items, None if items or self.queued else deadline)
            except RunEnded as exc:
                if not items:
                    raise
                self._deferred = exc
                return items
            remaining = deadline - time.monotonic()
            if items or remaining <= 0:
                return items
            time.sleep(min(remaining, _QUEUED_POLL_S))

    def _take_inbox(self, items: list[Item], wait_until: float | None):
        """Append the inbox's items to `items`; until `wait_until` (monotonic) wait for the first."""
        try:
            while True:
                if wait_until is None or items:
                    kind, key, payload = self.inbox.get_nowait()
                else:
                    kind, key, payload = self.inbox.get(timeout=max(0.0, wait_until - time.monotonic()))
                if kind in DATA_KINDS:
                    items.append(Item(kind, last_chunk(key), key=key, payloads=[payload]))
                elif kind == "alive":
                    self._on_alive(key, payload)
                elif kind == "event":
                    item = self._on_event(key, payload)
                    if item is not None:
                        items.append(item)
                else:
                    items.append(Item("hull", key, key=key, data=payload))
        except queue.Empty:
            return

    def _raise_deferred(self):
        if self._deferred is not None:
            exc, self._deferred = self._deferred, None
            raise exc

    def decode_many(self, kind: str, key: str, payloads: list[bytes]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The usable ones of messages of one key, at once: (steps (N,), records (N, n)) per message size.

        Takes exactly what `_decode` takes, in a few array operations per size; the others go
        through `_decode` one by one, which drops them with the reason (or counts a probe).
        """
        sizes: dict[int, list[bytes]] = {}
        for payload in payloads:
            sizes.setdefault(len(payload), []).append(payload)
        return [self._decode_one_size(kind, key, same) for same in sizes.values()]

    def _decode_one_size(self, kind: str, key: str, payloads: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
        msg_type = DATA_KINDS[kind]
        batch = decode_many(payloads, msg_type) if self.plan is not None else None
        if batch is None:
            for payload in payloads:
                self._decode(kind, key, payload)
            return np.zeros(0, dtype=np.int64), np.zeros((0, 0), dtype=RECORD_DTYPES[msg_type])
        headers, records = batch
        ok = ((headers["magic"] == MAGIC) & (headers["version"] == PROTOCOL_VERSION)
              & (headers["type"] == msg_type) & (headers["count"] == records.shape[1])
              & (headers["epoch_ns"] == self.plan.epoch_ns) & (headers["step"] != PROBE_STEP)
              & plausible(msg_type, records))
        for i in np.flatnonzero(~ok):
            self._decode(kind, key, payloads[i])
        return headers["step"][ok], records[ok]

    def drain(self) -> tuple[list[Item], RunAborted | None]:
        """Items already in the inbox, without waiting and without raising for lost peers or aborts.

        Also returns the first ``abort`` met: when one node fails, the others can vanish before
        its abort arrives (events and liveliness travel separately), and the abort names the cause.
        """
        items, aborted, self.watching = [], None, False
        while True:
            try:
                item = self.next(0.0)
            except RunAborted as exc:
                aborted = aborted or exc
                continue
            except RunEnded:
                continue
            if item is None:
                return items, aborted
            items.append(item)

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
            raise PeerLost(f"{role} node '{name}' vanished (its liveliness token "
                           f"{self.keys.alive(role, name)} is gone)")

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
            raise RunAborted(f"{role} node '{source}' ended the run: {doc.get('reason', '(no reason given)')}")
        return Item("event", source, key=key, data=doc, role=role)

    def _decode(self, kind: str, key: str, payload: bytes) -> Item | None:
        try:
            msg = decode(payload)
        except WireVersionError as exc:
            self.drop(key, str(exc))
            return None
        except WireError as exc:
            self.drop(key, f"malformed: {exc}")
            return None
        if msg.type is not DATA_KINDS[kind]:
            self.drop(key, f"{msg.type.name} message on a {DATA_KINDS[kind].name} key")
            return None
        same_run = self.plan is not None and msg.epoch_ns == self.plan.epoch_ns
        if msg.step == PROBE_STEP:
            # A probe can overtake the 'start' it belongs to; the next one will count.
            if same_run:
                self.heard.add((kind, last_chunk(key)))
            return None
        if not same_run:
            self.drop(key, f"message of another run (epoch {msg.epoch_ns})")
            return None
        implausible = implausible_records(msg)
        if implausible:
            self.drop(key, implausible)
            return None
        return Item(kind, last_chunk(key), key=key, msg=msg)

    def wait_for_finish_of(self, names, timeout_s: float):
        """Wait (without raising) until each of `names` said ``finished`` or vanished."""
        self.watching = False
        deadline = time.monotonic() + timeout_s
        while any(n in self.present and n not in self.finished for n in names):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            try:
                self.next(remaining)
            except RunEnded:
                continue

    def close(self):
        for decl in reversed(self._decl):
            decl.undeclare()
        self._decl.clear()


class Queued:
    """A data input queued by Zenoh itself (a FIFO channel of `capacity` messages), for `Node.next_batch`.

    No Python runs on Zenoh's receiving threads per message, as a callback does (it takes the GIL
    each time). A full channel holds Zenoh's link back, and so its senders: only for lockstep,
    whose windows keep the senders within `capacity` messages of the taker.
    """

    def __init__(self, node: Node, key: str, kind: str, capacity: int):
        self._node = node
        self._kind = kind
        self._sub = node.session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        node._decl.append(self._sub)
        node.rings.append(self)
        node.queued.append(self)

    def take(self) -> list[Item]:
        """The messages waiting, undecoded: one item per key."""
        runs: dict[str, list[bytes]] = {}
        while (sample := self._sub.try_recv()) is not None:
            runs.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())
        return [Item(self._kind, last_chunk(key), key=key, payloads=p) for key, p in runs.items()]

    def pull(self):
        """During the handshake: decode what came, so probes count; keep the data for the step loop."""
        for item in self.take():
            for payload in item.payloads:
                decoded = self._node._decode(item.kind, item.key, payload)
                if decoded is not None:
                    self._node.held.append(decoded)


class Latest:
    """A latest-value input: a Zenoh ring channel of size 1, pulled in the step loop.

    `pull` returns the newest valid message so far (kept when the ring is empty
    or holds a message that is dropped), or None before the first one.
    """

    def __init__(self, node: Node, key: str, msg_type: MsgType):
        self._node = node
        self._key = key
        self._type = msg_type
        self._sub = node.session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        node._decl.append(self._sub)
        node.rings.append(self)
        self.value: Message | None = None

    def pull(self, latest_step: int | None = None) -> Message | None:
        """The newest valid message; one for a step after `latest_step` is dropped (and counted)."""
        sample = self._sub.try_recv()
        if sample is not None:
            kind = next(k for k, t in DATA_KINDS.items() if t is self._type)
            key = str(sample.key_expr)
            item = self._node._decode(kind, key, sample.payload.to_bytes())
            if item is not None and latest_step is not None and item.msg.step > latest_step:
                self._node.drop(key, f"{kind} for step {item.msg.step}, beyond step {latest_step} "
                                     "(ahead of this node's clock)")
            elif item is not None:
                self.value = item.msg
        return self.value
