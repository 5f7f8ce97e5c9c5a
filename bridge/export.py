"""Offline export: a finished run's trajectory.csv as the .tlog files the bridge would have written.

Time is simulated time: t = 0 is `EXPORT_EPOCH_US` (2020-01-01T00:00:00Z), so exports
of the same run are byte-identical. For each USV, in one ``DIR/mavlink/usv<N>.tlog``:

- from the bridge (its own system id): HEARTBEAT at 1 Hz (t = 0, 1, 2, ... s), and the
  profile's setpoint at the stream rate (t = k / rate), from the last row at or before
  that time (the latest tau, as the live bridge holds it); after the last row a zero
  setpoint and a MAV_CMD_DO_SET_MODE HOLD, as at the end of a live run;
- from the vehicle (the link's target system id): HEARTBEAT at 1 Hz in the profile's
  mode (HOLD after the end), and LOCAL_POSITION_NED + ATTITUDE from the simulated state
  at the stream rate, so that a log viewer can plot the track; with a geo-referenced
  scenario (`[geo] origin` in the run's scenario.toml, or `origin` given) also
  GLOBAL_POSITION_INT, so that a ground station's map shows each boat where it was.

Signing is not applied: the export is a record, not something to replay to a vehicle.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.config import BridgeConfig, LinkConfig
from bridge.hub import HEARTBEAT_PERIOD_S
from bridge.params import PAPER_HULL_13M, RoverMode, VesselState
from bridge.profiles import Profile, get_profile
from bridge.telemetry import telemetry_messages, vehicle_heartbeat
from bridge.tlog import TlogWriter, tlog_path
from runtime.geo import GeoOrigin

logger = logging.getLogger(__name__)

#: Wall-clock time given to t = 0 of an exported run [us since the Unix epoch]: 2020-01-01T00:00:00Z.
EXPORT_EPOCH_US = 1_577_836_800_000_000
TRAJECTORY_COLUMNS = ("t", "usv", "x", "y", "psi", "u", "v", "r", "tau_u", "tau_r")
#: Rows up to this much after a stream tick still count as "at" it (the CSV's time is printed in decimal).
_TIME_TOLERANCE_S = 1e-9


class ExportError(ValueError):
    """The results directory cannot be exported; the message names the file."""


class _Frames:
    """Packs messages as one system would and keeps (time, frame) pairs."""

    def __init__(self, system: int, component: int, frames: list[tuple[int, int, bytes]]):
        self._mav = mavlink2.MAVLink(self, srcSystem=system, srcComponent=component)
        self._frames = frames

    def write(self, data: bytes) -> None:
        """Where pymavlink puts the packed frame; kept by `add`."""
        self._last = bytes(data)

    def add(self, time_us: int, msg: mavlink2.MAVLink_message) -> None:
        self._mav.send(msg)
        # The running index keeps frames of equal time in the order they were made.
        self._frames.append((time_us, len(self._frames), self._last))


def read_trajectory(path: Path) -> dict[int, np.ndarray]:
    """The rows of each USV, sorted by time, as a (n, 10) array in `TRAJECTORY_COLUMNS` order."""
    try:
        with open(path) as f:
            header = [name.strip() for name in f.readline().split(",")]
    except OSError as exc:
        raise ExportError(f"{path}: {exc.strerror}") from None
    missing = [name for name in TRAJECTORY_COLUMNS if name not in header]
    if missing:
        raise ExportError(f"{path}: missing columns {', '.join(missing)}; the header is {','.join(header)}")
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2,
                           usecols=[header.index(name) for name in TRAJECTORY_COLUMNS])
    except ValueError as exc:
        raise ExportError(f"{path}: {exc}") from None
    rows_by_usv = {}
    for usv in np.unique(table[:, 1]).astype(int):
        rows = table[table[:, 1] == usv]
        rows_by_usv[int(usv)] = rows[np.argsort(rows[:, 0], kind="stable")]
    return rows_by_usv


def _default_link(usv: int) -> LinkConfig:
    if not 0 <= usv < 255:
        raise ExportError(f"USV {usv} has no default MAVLink system id (usv + 1 must be in 1..255); "
                          f"give a [bridge] config with its link")
    return LinkConfig(usv=usv, url="", target_system=usv + 1)


def _export_usv(rows: np.ndarray, link: LinkConfig, profile: Profile, config: BridgeConfig,
                out: TlogWriter, origin: GeoOrigin | None) -> int:
    """Write one USV's tlog; return how many setpoints were replaced by the zero setpoint."""
    frames: list[tuple[int, int, bytes]] = []
    bridge = _Frames(link.own_system, link.own_component, frames)
    vehicle = _Frames(link.target_system, link.target_component, frames)
    targets = dict(target_system=link.target_system, target_component=link.target_component)
    rate_hz = link.stream_rate_hz
    last_tick = math.floor(float(rows[-1, 0]) * rate_hz + _TIME_TOLERANCE_S)
    stop_us = round((last_tick + 1) * 1e6 / rate_hz)
    heartbeat_us = round(HEARTBEAT_PERIOD_S * 1e6)
    # Made first, so that at equal times a heartbeat precedes the setpoint; the last
    # is the first after the HOLD request, showing HOLD.
    for time_us in range(0, stop_us + heartbeat_us + 1, heartbeat_us):
        bridge.add(time_us, mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3))
        mode = profile.vehicle_mode if time_us <= stop_us else RoverMode.HOLD
        vehicle.add(time_us, vehicle_heartbeat(mode, armed=True))
    times_s = rows[:, 0]
    refused = 0
    for tick in range(last_tick + 1):
        t_s = tick / rate_hz
        time_us = round(tick * 1e6 / rate_hz)
        row = rows[max(0, np.searchsorted(times_s, t_s + _TIME_TOLERANCE_S, side="right") - 1)]
        state = VesselState(*(float(value) for value in row[2:8]))
        for msg in telemetry_messages(state, time_boot_ms=round(t_s * 1000), origin=origin):
            vehicle.add(time_us, msg)
        setpoint, refusal = profile.checked_setpoint(float(row[8]), float(row[9]), state, config.hull,
                                                     link.autopilot, time_boot_ms=round(t_s * 1000), **targets)
        bridge.add(time_us, setpoint)
        refused += refusal is not None
        if refusal is not None and refused <= 3:
            logger.warning("USV %d, t = %.3f s: zero setpoint exported instead: %s", link.usv, t_s, refusal)
    bridge.add(stop_us, profile.zero_setpoint(config.hull, link.autopilot,
                                              time_boot_ms=round(stop_us / 1000), **targets))
    bridge.add(stop_us, mavlink2.MAVLink_command_long_message(
        link.target_system, link.target_component, mavlink2.MAV_CMD_DO_SET_MODE, 0,
        mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, RoverMode.HOLD, 0, 0, 0, 0, 0))
    for time_us, _, frame in sorted(frames):
        out.write(EXPORT_EPOCH_US + time_us, frame)
    if refused:
        logger.warning("USV %d: %d exported setpoint(s) replaced by the zero setpoint", link.usv, refused)
    return refused


def export_tlogs(results_dir: Path | str, profile: str, config: BridgeConfig | None = None,
                 origin: GeoOrigin | None = None) -> list[Path]:
    """Write ``results_dir/mavlink/usv<N>.tlog`` for every USV of ``results_dir/trajectory.csv``.

    `profile` overrides the config's. Without a config each USV n gets the defaults of
    `LinkConfig` (bridge system 255, stream 10 Hz, ArduPilot's default autopilot
    parameters) with vehicle system id n + 1, and the paper's 13 m hull. `origin` is the run's
    `[geo] origin` (`usv_swarm.cli.bridge.results_origin`), None for none. Returns the files written; raises
    `ExportError` (or `UnknownProfileError`) naming what is wrong.
    """
    results_dir = Path(results_dir)
    if origin is None:
        logger.info("%s: no [geo] origin in the run's scenario.toml: the tlogs carry no GLOBAL_POSITION_INT",
                    results_dir)
    chosen = get_profile(profile)
    if config is None:
        config = BridgeConfig(profile=profile, links=(), hull=PAPER_HULL_13M, source="<defaults>")
    config = replace(config, profile=profile)
    rows_by_usv = read_trajectory(results_dir / "trajectory.csv")
    links = {link.usv: link for link in config.links}
    plan = []
    for usv, rows in rows_by_usv.items():
        if config.links and usv not in links:
            raise ExportError(f"{config.source}: USV {usv} of {results_dir / 'trajectory.csv'} has no link "
                              f"in the [bridge] section")
        link = links.get(usv) or _default_link(usv)
        missing = [name for name in chosen.requires if getattr(link.autopilot, name) is None]
        if missing:
            raise ExportError(f"profile {profile!r} needs {', '.join(missing)} for USV {usv}; "
                              f"give them in [bridge.autopilot]")
        plan.append((usv, rows, link))
    written = []
    for usv, rows, link in plan:
        path = tlog_path(results_dir, usv)
        with TlogWriter(path) as out:
            _export_usv(rows, link, chosen, config, out, origin)
        written.append(path)
    return written
