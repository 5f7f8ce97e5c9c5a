"""Foxglove's protobuf messages for a block of steps at once, from templates the SDK encodes.

A run logs tens of thousands of messages whose shape never changes, only their numbers: a
USV's pose, the target, the obstacles. Building them as foxglove-sdk objects costs about
3 us per object tree, more than the SDK's own logging (about 1.4 us a message, measured
for bench/bench_mcap.py). So each shape is encoded once by the SDK with a distinct marker
in every double that varies (proto3 writes every non-zero field), the markers' offsets
are found, and a block's messages are that template with its doubles overwritten, one
numpy assignment per field. A double whose value is 0 is then written explicitly, which
protobuf reads as the same message.

The timestamp (``google.protobuf.Timestamp``, field 1 of PoseInFrame and FrameTransform)
is a pair of varints whose length changes with the time: it is encoded per step and put in
front of the template, which the SDK encoded without it (protobuf takes fields in any order).
"""

from __future__ import annotations

import functools

import numpy as np

#: Doubles no real message holds: their 8 bytes mark where a template's values go.
_MARKER_BASE = 1.2345678901234567e-300


def markers(k: int) -> list[float]:
    """k distinct marker doubles, for the k varying fields of a template."""
    return [_MARKER_BASE * (i + 2) for i in range(k)]


class Template:
    """The encoded message `encoded`, made with the values `markers(k)`, to fill with other values.

    Marker j is in one field, or in `repeated[j]` fields (a circle's diameter is its size in x and y).
    """

    def __init__(self, encoded: bytes, k: int, repeated: dict[int, int] | None = None):
        self._bytes = np.frombuffer(encoded, dtype=np.uint8)
        self._slots: list[tuple[int, int]] = []  # (value index, byte offset)
        for j, marker in enumerate(markers(k)):
            pattern = np.float64(marker).astype("<f8").tobytes()
            found, at = [], encoded.find(pattern)
            while at >= 0:
                found.append(at)
                at = encoded.find(pattern, at + 1)
            expected = (repeated or {}).get(j, 1)
            if len(found) != expected:
                raise ValueError(f"template: marker {j} found {len(found)} times, expected {expected}")
            self._slots += [(j, at) for at in found]

    def fill(self, values: np.ndarray) -> np.ndarray:
        """Messages with `values` (B, k) in the marked fields, one row of bytes per message: (B, size) uint8."""
        out = np.tile(self._bytes, (len(values), 1))
        raw = np.ascontiguousarray(values, dtype="<f8").view(np.uint8).reshape(len(values), -1, 8)
        for j, at in self._slots:
            out[:, at:at + 8] = raw[:, j]
        return out


@functools.lru_cache(maxsize=4096)
def _varint(value: int) -> bytes:
    # Cached: a run's steps repeat the same nanoseconds each second and the same seconds a hundred times.
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def timestamp_field(ns: int) -> bytes:
    """Field 1 (length-delimited) holding a google.protobuf.Timestamp of `ns` >= 0 nanoseconds."""
    seconds, nanos = divmod(ns, 10**9)
    body = (b"\x08" + _varint(seconds) if seconds else b"") + (b"\x10" + _varint(nanos) if nanos else b"")
    return b"\x0a" + _varint(len(body)) + body
