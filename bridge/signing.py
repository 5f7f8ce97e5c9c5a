"""MAVLink 2 signing: outgoing frames signed, incoming unsigned, forged or replayed frames refused.

pymavlink 2.4.50's `MAVLink.check_signature` stores a stream's timestamp *before* it
compares the signature. One forged frame claiming the vehicle's (link, system,
component) with a timestamp far in the future then makes every genuine frame look
like a replay, locking the real vehicle out. `SignatureGuard` replaces that check on
its `MAVLink` object with one that verifies the signature first and only then moves
the stream's timestamp forward, and it counts each kind of refusal.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import time
from dataclasses import dataclass
from pathlib import Path

SIGNING_KEY_BYTES = 32
#: pymavlink's and ArduPilot's rule: a new stream may start at most 60 s behind our
#: own timestamp (units of 10 us).
NEW_STREAM_MAX_LAG = 60 * 100_000
_TIMESTAMP = struct.Struct("<IH")
#: Signing timestamps count 10 us units from 2015-01-01T00:00:00Z.
SIGNING_EPOCH_S = 1_420_070_400


def signing_timestamp_now() -> int:
    """The current time as a MAVLink 2 signing timestamp [10 us since 2015-01-01]."""
    return max(0, int((time.time() - SIGNING_EPOCH_S) * 100_000))


class SigningKeyError(ValueError):
    """A signing key file that is missing or not exactly 32 bytes."""


def load_signing_key(path: Path | str) -> bytes:
    """The 32 raw bytes of `path` (e.g. made with ``head -c 32 /dev/urandom > key``)."""
    try:
        key = Path(path).read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: {exc.strerror}") from None
    if len(key) != SIGNING_KEY_BYTES:
        raise SigningKeyError(f"signing key {path}: {len(key)} bytes, a MAVLink 2 key is "
                              f"{SIGNING_KEY_BYTES} raw bytes")
    return key


@dataclass
class SigningCounts:
    """Frames refused since the guard was installed, by reason."""

    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0

    @property
    def refused(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed


class SignatureGuard:
    """Signs a `MAVLink` object's frames with `key` and accepts only frames validly signed with it.

    Call `install` once, before the first frame is parsed; afterwards pymavlink calls
    the guard from its parser, so from one thread only (the link's receiving thread).
    """

    def __init__(self, key: bytes):
        if len(key) != SIGNING_KEY_BYTES:
            raise SigningKeyError(f"a MAVLink 2 key is {SIGNING_KEY_BYTES} bytes, got {len(key)}")
        self.key = key
        self.counts = SigningCounts()
        # pymavlink asks `_allow_unsigned` both for unsigned frames and for frames the
        # signature check refused; this tells the two apart.
        self._refused_signed_frame = False

    def install(self, mav, *, link_id: int = 0, initial_timestamp: int | None = None) -> None:
        """Turn signing on for `mav` (a pymavlink `MAVLink`), with this guard's checks."""
        mav.signing.secret_key = self.key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.allow_unsigned_callback = self._allow_unsigned
        mav.signing.timestamp = signing_timestamp_now() if initial_timestamp is None else initial_timestamp
        mav.check_signature = lambda msgbuf, src_system, src_component: self._check(
            mav, msgbuf, src_system, src_component)

    def _check(self, mav, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        expected = hashlib.sha256(self.key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return self._refuse("bad_signature")
        low, high = _TIMESTAMP.unpack(msgbuf[-12:-6])
        timestamp = low | (high << 32)
        stream = (msgbuf[-13], src_system, src_component)
        last = mav.signing.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return self._refuse("replayed")
        if last is None and timestamp + NEW_STREAM_MAX_LAG < mav.signing.timestamp:
            return self._refuse("replayed")
        mav.signing.stream_timestamps[stream] = timestamp
        # MAVLink: never sign with a timestamp below one already seen on the link.
        mav.signing.timestamp = max(mav.signing.timestamp, timestamp)
        return True

    def _refuse(self, reason: str) -> bool:
        setattr(self.counts, reason, getattr(self.counts, reason) + 1)
        self._refused_signed_frame = True
        return False

    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        if self._refused_signed_frame:
            self._refused_signed_frame = False
        else:
            self.counts.unsigned += 1
        return False
