"""A node's inbox: what its Zenoh callbacks put there, and how its main thread takes it.

A node's Zenoh callbacks only copy the payload into one FIFO inbox (or Zenoh's own
channels: a ring of size 1 for latest-value inputs in realtime, a FIFO for batched
inputs); the node's main thread takes items with a timeout, so it waits on data without
polling and still notices a lost peer or a silent one. Malformed payloads, messages of
another protocol version, of another run (epoch) or of the wrong type for their key are
logged and dropped; they never end a node.
"""

from __future__ import annotations

import math
import queue
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from runtime.checks import DATA_KINDS, implausible_records, plausible
from runtime.errors import RunAborted, RunEnded, SafeStopAsked
from runtime.wire import (MAGIC, PROBE_STEP, PROTOCOL_VERSION, RECORD_DTYPES, Message, MsgType, WireError,
                            WireVersionError, decode, decode_block, decode_many)

#: Drops of one key logged individually before they are only counted (and logged at powers of ten).
_DROPS_LOGGED = 3
#: How often `Inbox.next_batch` looks at `Queued` inputs while nothing has come [s].
_QUEUED_POLL_S = 0.02


def last_chunk(key: str) -> str:
    return key.rsplit("/", 1)[-1]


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


class Inbox:
    """The reading side of `runtime.node.Node`, which holds the fields used here.

    Only the node's main thread calls these. Liveliness and events are handled by the
    node's `_on_alive` and `_on_event`.
    """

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

    def decode_many(self, kind: str, key: str,
                    payloads: list[bytes]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The usable ones of messages of one key, at once: (steps (N,), records (N, n), the senders'
        wall_ns (N,)) per message size.

        Takes exactly what `_decode` takes, in a few array operations per size; the others go
        through `_decode` one by one, which drops them with the reason (or counts a probe).
        """
        sizes: dict[int, list[bytes]] = {}
        for payload in payloads:
            sizes.setdefault(len(payload), []).append(payload)
        return [self._decode_one_size(kind, key, same) for same in sizes.values()]

    def _decode_one_size(self, kind: str, key: str,
                         payloads: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        msg_type = DATA_KINDS[kind]
        batch = decode_many(payloads, msg_type) if self.plan is not None else None
        if batch is None:
            for payload in payloads:
                self._decode(kind, key, payload)
            return (np.zeros(0, dtype=np.int64), np.zeros((0, 0), dtype=RECORD_DTYPES[msg_type]),
                    np.zeros(0, dtype=np.int64))
        headers, records = batch
        ok = ((headers["magic"] == MAGIC) & (headers["version"] == PROTOCOL_VERSION)
              & (headers["type"] == msg_type) & (headers["count"] == records.shape[1])
              & (headers["epoch_ns"] == self.plan.epoch_ns) & (headers["step"] != PROBE_STEP)
              & plausible(msg_type, records))
        for i in np.flatnonzero(~ok):
            self._decode(kind, key, payloads[i])
        return headers["step"][ok], records[ok], headers["wall_ns"][ok]

    def gather_last_words(self, timeout_s: float) -> tuple[list[Item], list[RunAborted]]:
        """Once the run has ended for this node: every item still coming, until each other member has
        said its last word (``abort`` or ``finished``) or vanished, or `timeout_s` passed; with the
        ``abort`` events met, in order (they name the cause: when one node fails, the others can
        vanish before its abort arrives, as events and liveliness travel separately).

        Every node sends what it holds before its last word, and one sender's messages arrive in the
        order sent: once a member's last word is here, so is its data. No fixed wait can promise that
        on a loaded host (a lockstep run whose plant failed lost all 51 steps it had made so).
        """
        self.watching = False
        items, aborts = [], []
        deadline = time.monotonic() + timeout_s
        while True:
            pending = self._yet_to_speak()
            remaining = deadline - time.monotonic()
            try:
                # After the last word: one more pass without waiting, for what came with it.
                items += self.next_batch(min(_QUEUED_POLL_S, remaining) if pending and remaining > 0 else 0.0)
            except RunAborted as exc:
                aborts.append(exc)
                self.last_word.add(exc.source)
                continue
            except RunEnded:
                continue
            if not pending or remaining <= 0:
                return items, aborts

    def _yet_to_speak(self) -> list[str]:
        """The other members still present that have not said their last word."""
        if self.plan is None:
            return []
        return [n for n in self.plan.members
                if n != self.name and n in self.present and n not in self.finished and n not in self.last_word]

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


class Queued:
    """A data input queued by Zenoh itself (a FIFO channel of `capacity` messages), for `Node.next_batch`.

    No Python runs on Zenoh's receiving threads per message, as a callback does (it takes the GIL
    each time). A full channel holds Zenoh's link back, and so its senders: only for lockstep,
    whose windows keep the senders within `capacity` messages of the taker.

    `framed`: the key carries block frames (`runtime.wire.encode_block`); their messages are
    taken as if they had come one by one, and a frame that is not one is dropped.
    """

    def __init__(self, node: "Inbox", key: str, kind: str, capacity: int, *, framed: bool = False):
        self._node = node
        self._kind = kind
        self._framed = framed
        self._sub = node.session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        node._decl.append(self._sub)
        node.rings.append(self)
        node.queued.append(self)

    def take(self) -> list[Item]:
        """The messages waiting, undecoded: one item per key."""
        runs: dict[str, list[bytes]] = {}
        while (sample := self._sub.try_recv()) is not None:
            key = str(sample.key_expr)
            if not self._framed:
                runs.setdefault(key, []).append(sample.payload.to_bytes())
                continue
            try:
                runs.setdefault(key, []).extend(decode_block(sample.payload.to_bytes()))
            except WireVersionError as exc:
                self._node.drop(key, str(exc))
            except WireError as exc:
                self._node.drop(key, f"malformed: {exc}")
        return [Item(self._kind, last_chunk(key), key=key, payloads=p) for key, p in runs.items() if p]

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

    def __init__(self, node: "Inbox", key: str, msg_type: MsgType):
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
