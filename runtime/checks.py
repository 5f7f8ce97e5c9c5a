"""The checks of well-formed data messages: their f64 fields as one view, and what makes records unusable.

One definition serves the one-by-one decoding (`implausible_records`) and the batched one
(`plausible`), so both take exactly the same messages.
"""

from __future__ import annotations

import numpy as np

from plants import STATE_FIELDS
from runtime.wire import RECORD_DTYPES, STATE_DTYPE, Message, MsgType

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
