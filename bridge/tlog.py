"""Telemetry logs (.tlog): each frame preceded by its 8-byte big-endian timestamp [us since the Unix epoch].

This is the format MAVProxy and Mission Planner write and pymavlink reads
(``mavutil.mavlink_connection(path)``, mavlogdump.py). pymavlink takes the two low
bits of the timestamp as a link number, so they are cleared (link 0).
"""

from __future__ import annotations

import os
import struct
import threading
from pathlib import Path

_TIMESTAMP = struct.Struct(">Q")
_LINK_BITS = 0x3


def tlog_path(out_dir: Path | str, usv: int) -> Path:
    """Where a run's log of USV `usv` goes: ``DIR/mavlink/usv<N>.tlog``."""
    return Path(out_dir) / "mavlink" / f"usv{usv}.tlog"


class TlogWriter:
    """Appends timestamped frames to one .tlog file; safe to call from several threads."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._lock = threading.Lock()

    def write(self, timestamp_us: int, frame: bytes) -> None:
        with self._lock:
            self._file.write(_TIMESTAMP.pack(timestamp_us & ~_LINK_BITS) + frame)

    def flush(self) -> None:
        with self._lock:
            self._file.flush()

    def close(self) -> None:
        with self._lock:
            self._file.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_tlog(path: Path | str) -> list[tuple[int, object]]:
    """Every message of a .tlog with its timestamp [us], decoded by pymavlink's own log reader.

    mavutil switches its process-wide dialect and MAVLINK20 setting when it meets a
    MAVLink 2 frame; both are put back afterwards so other users of mavutil are unaffected.
    """
    from pymavlink import mavutil

    saved = (os.environ.get("MAVLINK20"), mavutil.mavlink, mavutil.current_dialect)
    try:
        log = mavutil.mavlink_connection(str(path))
        messages = []
        while (msg := log.recv_match()) is not None:
            if msg.get_type() != "BAD_DATA":
                messages.append((round(msg._timestamp * 1e6), msg))
        log.close()
        return messages
    finally:
        mavlink20, mavutil.mavlink, mavutil.current_dialect = saved
        if mavlink20 is None:
            os.environ.pop("MAVLINK20", None)
        else:
            os.environ["MAVLINK20"] = mavlink20
