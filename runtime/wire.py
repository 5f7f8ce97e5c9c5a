"""The wire protocol shared by every node: key expressions and the binary encoding.

Every payload is one message: a fixed 40-byte little-endian header followed by
``count`` records of the message type's numpy structured dtype (little-endian,
packed). Records of several vehicles travel in one message, so a node sends one
payload per step however many vehicles it hosts. In lockstep the recorder takes every data
message in blocks of steps instead: a block frame (`encode_block`) holds whole messages as
they were sent one by one. See docs/protocol.md.

Header (struct ``<2sBBIqqdq``):

====== ======= ===========================================================
bytes  type    field
====== ======= ===========================================================
0-1    2s      magic ``b"UV"``
2      u8      protocol version (`PROTOCOL_VERSION`)
3      u8      message type (`MsgType`)
4-7    u32     record count
8-15   i64     run epoch [ns since the Unix epoch], identifies the run
16-23  i64     step number k (the state at t = k dt, or the tau held over step k)
24-31  f64     simulation time t_k [s]
32-39  i64     sender's wall clock at sending [ns since the Unix epoch]
====== ======= ===========================================================
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

#: 2 (2026-12-24): in lockstep the recorder takes its data in block frames (`encode_block`).
PROTOCOL_VERSION = 2
#: The step number of a probe: a message with no records that only proves a data path at start.
PROBE_STEP = -1
MAGIC = b"UV"
_HEADER = struct.Struct("<2sBBIqqdq")
HEADER_SIZE = _HEADER.size
#: The header as a numpy record, to read the headers of many messages at once (`decode_many`).
HEADER_DTYPE = np.dtype([("magic", "S2"), ("version", "u1"), ("type", "u1"), ("count", "<u4"),
                         ("epoch_ns", "<i8"), ("step", "<i8"), ("t_s", "<f8"), ("wall_ns", "<i8")])
if HEADER_DTYPE.itemsize != HEADER_SIZE:
    raise TypeError("HEADER_DTYPE must lay out the header as _HEADER does")


class MsgType(IntEnum):
    """The message types; each has one record layout in `RECORD_DTYPES`."""

    STATE = 1
    TAU = 2
    COMMAND = 3
    OBSTACLES = 4


#: Vehicle state, NED: x north, y east [m], psi from north towards east [rad],
#: body-frame surge u and sway v [m/s], yaw rate r [rad/s].
STATE_DTYPE = np.dtype([("usv", "<u4"), ("x", "<f8"), ("y", "<f8"), ("psi", "<f8"),
                        ("u", "<f8"), ("v", "<f8"), ("r", "<f8"), ("flags", "<u4")])
#: Control for one vehicle: body-frame surge force [N], yaw moment [N.m], and the
#: heading error psi - psi^a [rad] that produced it (for logging and plots).
TAU_DTYPE = np.dtype([("usv", "<u4"), ("tau_u", "<f8"), ("tau_r", "<f8"), ("psi_err", "<f8"),
                      ("flags", "<u4")])
#: The operator's task X_h = (centre north, centre east [m], distance variance [m^2]) and its rate.
COMMAND_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("sigma", "<f8"),
                          ("x_dot", "<f8"), ("y_dot", "<f8"), ("sigma_dot", "<f8")])
#: An obstacle: NED position [m], NED velocity [m/s], safe radius r_o and avoidance radius R_o [m].
OBSTACLE_DTYPE = np.dtype([("obstacle", "<u4"), ("x", "<f8"), ("y", "<f8"), ("vx", "<f8"),
                           ("vy", "<f8"), ("radius_safe_m", "<f8"), ("radius_avoid_m", "<f8")])

RECORD_DTYPES = {
    MsgType.STATE: STATE_DTYPE,
    MsgType.TAU: TAU_DTYPE,
    MsgType.COMMAND: COMMAND_DTYPE,
    MsgType.OBSTACLES: OBSTACLE_DTYPE,
}


class StateFlag:
    """Bits of STATE.flags."""

    #: The plant is applying zero thrust because its tau is missing or stale.
    ZERO_THRUST = 1 << 0
    #: The plant has stopped (fault or end of run); this is its last state.
    STOPPED = 1 << 1


class TauFlag:
    """Bits of TAU.flags."""

    #: tau_u was clipped at its saturation limit.
    SATURATED_U = 1 << 0
    #: tau_r was clipped at its saturation limit.
    SATURATED_R = 1 << 1
    #: The controller commands a safe stop (zero thrust); it is shutting down or lost its inputs.
    SAFE_STOP = 1 << 2
    #: The safety layer changed tau_u (docs/safety.md).
    SAFETY_ACTIVE = 1 << 3
    #: The safety layer's barrier with another USV fails even at full braking (tau_u is full reverse).
    SAFETY_UNAVOIDABLE_USV = 1 << 4
    #: The same with an obstacle.
    SAFETY_UNAVOIDABLE_OBSTACLE = 1 << 5
    #: The safety layer steers the USV out of a moving ship's corridor (docs/safety.md, S9-S14).
    SAFETY_EVADING = 1 << 6
    #: That escape started later than the hull's reach needs to promise clearance.
    SAFETY_EVASION_LATE = 1 << 7


class WireError(ValueError):
    """A payload that is not a valid message of this protocol version."""


class WireVersionError(WireError):
    """A well-formed message of another protocol version."""


@dataclass(frozen=True)
class Message:
    """One decoded message: header fields and a structured array of records."""

    type: MsgType
    epoch_ns: int
    step: int
    t_s: float
    wall_ns: int
    records: np.ndarray


def encode(msg_type: MsgType, records: np.ndarray, *, epoch_ns: int, step: int, t_s: float,
           wall_ns: int) -> bytes:
    """Serialise records of `msg_type` with a header; the records' dtype must be the type's."""
    dtype = RECORD_DTYPES[msg_type]
    if records.dtype != dtype:
        records = records.astype(dtype)
    return _HEADER.pack(MAGIC, PROTOCOL_VERSION, int(msg_type), len(records), epoch_ns, step,
                        t_s, wall_ns) + records.tobytes()


def decode(payload: bytes | bytearray | memoryview) -> Message:
    """Parse one payload; raise `WireError` (or `WireVersionError`) when it is not a valid message."""
    payload = bytes(payload)
    if len(payload) < HEADER_SIZE:
        raise WireError(f"payload of {len(payload)} bytes is shorter than the {HEADER_SIZE}-byte header")
    magic, version, type_code, count, epoch_ns, step, t_s, wall_ns = _HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise WireError(f"bad magic {magic!r}, expected {MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise WireVersionError(f"protocol version {version}, this node speaks {PROTOCOL_VERSION}")
    try:
        msg_type = MsgType(type_code)
    except ValueError:
        raise WireError(f"unknown message type {type_code}") from None
    dtype = RECORD_DTYPES[msg_type]
    expected = HEADER_SIZE + count * dtype.itemsize
    if len(payload) != expected:
        raise WireError(f"{msg_type.name} with {count} records needs {expected} bytes, got {len(payload)}")
    records = np.frombuffer(payload, dtype=dtype, count=count, offset=HEADER_SIZE)
    return Message(msg_type, epoch_ns, step, t_s, wall_ns, records)


def decode_many(payloads: list[bytes], msg_type: MsgType) -> tuple[np.ndarray, np.ndarray] | None:
    """Split payloads of one size into (headers (N,) of `HEADER_DTYPE`, records (N, n) of `msg_type`).

    None when that size is no header plus a whole number of `msg_type` records. Nothing else is
    checked: the caller compares the header fields with what `decode` requires.
    """
    size = len(payloads[0])
    count, spare = divmod(size - HEADER_SIZE, RECORD_DTYPES[msg_type].itemsize)
    if size < HEADER_SIZE or spare or any(len(p) != size for p in payloads):
        return None
    layout = np.dtype([("header", HEADER_DTYPE), ("records", RECORD_DTYPES[msg_type], (count,))])
    whole = np.frombuffer(b"".join(payloads), dtype=layout)
    return whole["header"], np.ascontiguousarray(whole["records"])


#: A block frame: magic ``b"UB"``, the protocol version (u8), a zero byte and the message count (u32),
#: then each message as a u32 byte length and its bytes.
BLOCK_MAGIC = b"UB"
_BLOCK_HEADER = struct.Struct("<2sBBI")
_BLOCK_LENGTH = struct.Struct("<I")


def encode_block(messages: list[bytes]) -> bytes:
    """One block frame holding `messages` (each an `encode` payload), in their order."""
    parts = [_BLOCK_HEADER.pack(BLOCK_MAGIC, PROTOCOL_VERSION, 0, len(messages))]
    for message in messages:
        parts += (_BLOCK_LENGTH.pack(len(message)), message)
    return b"".join(parts)


def decode_block(payload: bytes | bytearray | memoryview) -> list[bytes]:
    """The messages of a block frame, undecoded; `WireError` (or `WireVersionError`) when it is not one."""
    payload = bytes(payload)
    if len(payload) < _BLOCK_HEADER.size:
        raise WireError(f"block of {len(payload)} bytes is shorter than its {_BLOCK_HEADER.size}-byte header")
    magic, version, _, count = _BLOCK_HEADER.unpack_from(payload)
    if magic != BLOCK_MAGIC:
        raise WireError(f"bad block magic {magic!r}, expected {BLOCK_MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise WireVersionError(f"protocol version {version}, this node speaks {PROTOCOL_VERSION}")
    messages, at = [], _BLOCK_HEADER.size
    for i in range(count):
        if at + _BLOCK_LENGTH.size > len(payload):
            raise WireError(f"block of {count} messages ends after {i}")
        (length,), at = _BLOCK_LENGTH.unpack_from(payload, at), at + _BLOCK_LENGTH.size
        if at + length > len(payload):
            raise WireError(f"message {i} of the block needs {length} bytes, {len(payload) - at} are left")
        messages.append(payload[at:at + length])
        at += length
    if at != len(payload):
        raise WireError(f"{len(payload) - at} bytes after the block's {count} messages")
    return messages


#: The run id of nodes started without one (``--run-id``); `usv-swarm run` makes a fresh one per run.
DEFAULT_RUN_ID = "default"


def check_key_chunk(what: str, text: str) -> str:
    """`text` if it is one key chunk of letters, digits, '-' and '_' (1-64 characters); else ValueError."""
    if not (0 < len(text) <= 64 and text.replace("-", "").replace("_", "").isalnum() and text.isascii()):
        raise ValueError(f"{what} {text!r} must be 1-64 ASCII letters, digits, '-' or '_'")
    return text


class Keys:
    """Zenoh key expressions of one run of one swarm: every key starts ``usv/<swarm>/<run id>/``.

    The run id keeps two runs of one swarm apart even on one router: a node only
    declares and subscribes under its own run's prefix. Keys that name a node carry
    its role first (``event/<role>/<name>``), so access control can grant each role
    only its own keys (docs/security.md).
    """

    def __init__(self, swarm: str, run_id: str = DEFAULT_RUN_ID):
        self.swarm = check_key_chunk("swarm name", swarm)
        self.run_id = check_key_chunk("run id", run_id)
        root = self.root = f"usv/{swarm}/{run_id}"
        #: Batched STATE from plant node <node>; subscribe to `state_all` for every plant node.
        self.state_all = f"{root}/state/*"
        #: Batched TAU for the whole swarm, from the controller.
        self.tau = f"{root}/tau"
        #: The operator's COMMAND (X_h and its rate).
        self.command = f"{root}/command"
        #: OBSTACLES as the operator sees them.
        self.obstacles = f"{root}/obstacles"
        #: Liveliness tokens: <root>/alive/<role>/<name>.
        self.alive_all = f"{root}/alive/**"
        #: Human-readable events (JSON): <root>/event/<role>/<name>.
        self.events_all = f"{root}/event/**"
        #: Queryable on the operator: a person's COMMAND; the reply (JSON) acknowledges it.
        self.teleop = f"{root}/teleop"
        #: Queryable on the operator: a person's safe stop; the operator ends the run with an ``abort``.
        self.stop = f"{root}/stop"

    def state(self, node: str) -> str:
        return f"{self.root}/state/{node}"

    def block(self, key: str) -> str:
        """The key of `key`'s messages in block frames: ``<root>/block/`` and the rest of `key`."""
        return f"{self.root}/block/{key[len(self.root) + 1:]}"

    def alive(self, role: str, name: str) -> str:
        return f"{self.root}/alive/{role}/{name}"

    def event(self, role: str, name: str) -> str:
        return f"{self.root}/event/{role}/{name}"

    def hull(self, node: str) -> str:
        """Queryable on each plant node: its USVs and their hull parameters, JSON."""
        return f"{self.root}/hull/{node}"

    def role_and_name(self, key: str, kind: str) -> tuple[str, str] | None:
        """(role, name) of a key ``<root>/<kind>/<role>/<name>`` of this run, None if it is not one."""
        prefix = f"{self.root}/{kind}/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix):].split("/")
        return (parts[0], parts[1]) if len(parts) == 2 else None
