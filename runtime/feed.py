"""Lockstep: a node's messages for the recorder, sent in block frames of many steps.

The messages of a step go to the node that waits for them (the controller, the plants) one
by one, as before. The recorder trails the run: a message per step and sender (STATE, TAU,
COMMAND, OBSTACLES: 32,000 for sim 1) cost it more CPU in Zenoh's receiving threads than
writing the files, and each put went to two links, one of them off the run's critical path.
It now gets the same messages, byte for byte, in frames of up to `PROGRESS_EVERY` steps
(`runtime.wire.encode_block`).

What a node held but had not sent when it is killed is lost to the record: at most one block
(the steps before it are in the results); a node that ends otherwise sends what it holds first.
"""

from __future__ import annotations

from runtime.node import PROGRESS_EVERY, RECORDER_WINDOW, Node
from runtime.wire import HEADER_SIZE, RECORD_DTYPES, MsgType, encode_block

#: Bytes of messages a block holds at most. Large swarms gain little from blocks (a STATE of 500 USVs
#: is 28 kB already), and a large frame, sent in one put on the critical path, waits for the niced
#: recorder to read it: with 1000 USVs a block is 2 steps (64 kB), as much as a step's STATE and TAU.
BLOCK_BYTES = 1 << 16
if 2 * PROGRESS_EVERY >= RECORDER_WINDOW:
    # The controller waits for the recorder's progress, which waits for the blocks.
    raise ValueError("a block and a progress interval must fit in the recorder's window")


def steps_per_block(msg_type: MsgType, records: int) -> int:
    """Messages of `records` records a block frame holds: up to `PROGRESS_EVERY`, within `BLOCK_BYTES`, at least one."""
    size = HEADER_SIZE + records * RECORD_DTYPES[msg_type].itemsize
    return max(1, min(PROGRESS_EVERY, BLOCK_BYTES // size))


class RecorderFeed:
    """Gathers one publisher's messages and sends them to the recorder's block key every few steps."""

    def __init__(self, node: Node, key: str, msg_type: MsgType, records: int):
        self._pub = node.publisher(node.keys.block(key), msg_type, records, framed=True)
        self._steps = steps_per_block(msg_type, records)
        self._held: list[bytes] = []

    def add(self, payload: bytes):
        self._held.append(payload)
        if len(self._held) >= self._steps:
            self.flush()

    def flush(self):
        """Send what is held (nothing when nothing is)."""
        if self._held:
            self._pub.put(encode_block(self._held))
            self._held = []
