"""The bridge against ArduPilot Rover's own SITL simulator (`motorboat`, `motorboat-skid`), measured on the vehicle.

Skipped, saying why, without the `ardurover` binary (see tests/sitl.py) or network
namespaces. Every figure is read from the boat's own telemetry on a second link
(`Observer`, SERIAL2), not from what the bridge reports. The boats boot with ArduPilot's
SITL defaults (WP_SPEED 5 m/s, RC1/RC3 1000..2000 us with 30 us deadzones) and no wind or
waves, so that the tracking figures are the autopilot's, not the weather's.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.connection import connect
from bridge.params import RoverMode
from bridge.signing import signing_timestamp_now
from bridge.tlog import read_tlog
from sitl import Home, Namespace, Observer, SitlBoat, ardurover_or_skip
from runtime.geo import GeoOrigin
from runtime.wire import TAU_DTYPE, Keys, MsgType, encode
from runtime.zenoh_config import make_config

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

KEYS = Keys("default")
#: No weather: the boat's response is the autopilot's own.
CALM = {"SIM_WIND_SPD": 0, "SIM_WAVE_ENABLE": 0}
#: Where the standalone-bridge boats boot.
ORIGIN = GeoOrigin(43.0, 5.0)
#: The paper's 13 m hull, through which the bridge maps tau (docs/mavlink.md): at rest
#: u_sp = tau_u / du and r_sp = tau_r / dr.
DU, DR = 215e2, 802e4


@pytest.fixture(scope="module")
def figures():
    """What the tests measure on the vehicles, written as JSON to $USV_SWARM_SITL_FIGURES (bench/bench_sitl.py)."""
    measured: dict[str, float] = {}
    yield measured
    if os.environ.get("USV_SWARM_SITL_FIGURES"):
        Path(os.environ["USV_SWARM_SITL_FIGURES"]).write_text(json.dumps(measured, indent=1))


@pytest.fixture(scope="module")
def ardurover() -> Path:
    return ardurover_or_skip()


@pytest.fixture(scope="module")
def namespace(ardurover):
    with Namespace(f"usvsitl{os.getpid() % 100000}") as ns:
        yield ns


@contextmanager
def observed_boat(namespace, ardurover, folder, **boat):
    with SitlBoat(namespace, ardurover, folder, params=CALM, **boat) as sitl, Observer(sitl) as observer:
        observer.wait_ready()
        yield sitl, observer


@pytest.fixture(scope="module")
def motorboat(namespace, ardurover, tmp_path_factory):
    with observed_boat(namespace, ardurover, tmp_path_factory.mktemp("motorboat"), instance=0,
                       home=Home(ORIGIN.lat_deg, ORIGIN.lon_deg, 0.0)) as boat:
        yield boat


@pytest.fixture(scope="module")
def skid_boat(namespace, ardurover, tmp_path_factory):
    with observed_boat(namespace, ardurover, tmp_path_factory.mktemp("skid"), model="motorboat-skid", instance=1,
                       home=Home(ORIGIN.lat_deg, ORIGIN.lon_deg + 0.01, 0.0)) as boat:
        yield boat


def bridge_file(folder: Path, url: str, profile: str, **settings) -> Path:
    """A file with only a [bridge] section: one link to system 1 at `url`."""
    autopilot = settings.pop("autopilot", {})
    settings = {"profile": profile, "arm": True, "command_ack_timeout_s": 0.5, "heartbeat_timeout_s": 10.0,
                **settings}
    text = "[bridge]\n" + "".join(f"{key} = {json.dumps(value)}\n" for key, value in settings.items())
    if autopilot:
        text += "[bridge.autopilot]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in autopilot.items())
    text += f'[[bridge.links]]\nusv = 1\nurl = "{url}"\ntarget_system = 1\n'
    path = folder / f"bridge-{uuid.uuid4().hex[:6]}.toml"
    path.write_text(text)
    return path


class TauSource:
    """The controller's part: TAU for USV 1 at 20 Hz over Zenoh, to the bridge node's Unix socket."""

    def __init__(self, socket_path: Path):
        self.tau = None  # (tau_u, tau_r), or None: send nothing
        self._session = zenoh.open(make_config([], [f"unixsock-stream/{socket_path}"], None))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        step = 0
        while not self._stop.wait(0.05):  # the controller's 20 Hz, not a synchronisation
            if self.tau is not None:
                records = np.array([(1, self.tau[0], self.tau[1], 0.0, 0)], dtype=TAU_DTYPE)
                self._session.put(KEYS.tau, encode(MsgType.TAU, records, epoch_ns=1, step=step, t_s=0.05 * step,
                                                   wall_ns=time.time_ns()))
                step += 1

    def close(self):
        self._stop.set()
        self._thread.join()
        self._session.close()


@contextmanager
def bridge_node(namespace, config: Path, out: Path):
    """`usv-swarm node bridge` in the namespace; yields (process, TauSource). Stopped with SIGTERM at exit."""
    socket_path = out / "zenoh.sock"
    out.mkdir(parents=True, exist_ok=True)
    stderr = open(out / "bridge.stderr", "w+")
    proc = subprocess.Popen(namespace.prefix + [sys.executable, "-m", "usv_swarm.cli.bridge", str(config), "--out", str(out),
                                                "--listen", f"unixsock-stream/{socket_path}"],
                            stdout=subprocess.DEVNULL, stderr=stderr)
    deadline = time.monotonic() + 30.0
    while not socket_path.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            stderr.close()
            pytest.fail(f"the bridge node never listened on {socket_path}: {stderr_of(out)}")
        time.sleep(0.05)
    tau = TauSource(socket_path)
    try:
        yield proc, tau
    finally:
        tau.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        stderr.close()


def stderr_of(out: Path) -> str:
    return (out / "bridge.stderr").read_text()


def first_heartbeat_where(observer, shows, what: str, since_s: float, timeout_s: float) -> float:
    """When the vehicle's HEARTBEAT first `shows` (a predicate) after `since_s` [monotonic s]."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for seen in observer.seen("HEARTBEAT", since_s):
            if shows(seen.msg):
                return seen.received_s
        time.sleep(0.05)
    pytest.fail(f"the vehicle never showed {what} within {timeout_s} s")


def first_heartbeat_in(observer, mode, since_s: float, timeout_s: float) -> float:
    """When the vehicle's HEARTBEAT first showed `mode` after `since_s` [monotonic s]."""
    return first_heartbeat_where(observer, lambda m: m.custom_mode == mode, RoverMode(mode).name, since_s,
                                 timeout_s)


def mean_of(observer, msg_type, field, since_s):
    values = [getattr(s.msg, field) for s in observer.seen(msg_type, since_s)]
    assert values, f"no {msg_type} since {since_s}"
    return float(np.mean(values))


def wait_still(observer, timeout_s=60.0):
    """Until the boat drifts at under 0.2 m/s (after an earlier test moved it)."""
    deadline = time.monotonic() + timeout_s
    while observer.latest("VFR_HUD") is None or observer.latest("VFR_HUD").groundspeed > 0.2:
        assert time.monotonic() < deadline, "the boat never came to rest"
        time.sleep(0.2)


def sent_setpoints(out: Path, msg_type: str, since_s: float):
    """The bridge's own setpoints of `msg_type` in its tlog after `since_s` [wall s]."""
    return [msg for t_us, msg in read_tlog(out / "mavlink" / "usv1.tlog")
            if msg.get_type() == msg_type and t_us * 1e-6 >= since_s]


def test_guided_tracks_speed_and_yaw_rate_and_holds_when_tau_stops(motorboat, namespace, tmp_path, figures):
    sitl, observer = motorboat
    out = tmp_path / "guided"
    config = bridge_file(tmp_path, sitl.url(0), "ardupilot-guided", staleness_timeout_s=1.0)
    with bridge_node(namespace, config, out) as (proc, tau):
        first_heartbeat_in(observer, RoverMode.GUIDED, 0.0, 30.0)
        tau.tau = (2.0 * DU, 0.0)  # 2.0 m/s straight
        time.sleep(20.0)
        assert proc.poll() is None, stderr_of(out)
        since, wall_since = time.monotonic() - 5.0, time.time() - 5.0
        figures["guided_speed_m_s (2.0 asked)"] = mean_of(observer, "VFR_HUD", "groundspeed", since)
        assert figures["guided_speed_m_s (2.0 asked)"] == pytest.approx(2.0, abs=0.05)
        # WP_SPEED read from the vehicle (5 m/s in SITL), not the bridge's default 2 m/s.
        thrusts = [m.thrust for m in sent_setpoints(out, "SET_ATTITUDE_TARGET", wall_since)]
        assert thrusts and np.mean(thrusts) == pytest.approx(2.0 / 5.0, abs=0.01)
        for sign in (1.0, -1.0):
            tau.tau = (2.0 * DU, sign * 0.2 * DR)
            time.sleep(12.0)
            since, wall_since = time.monotonic() - 5.0, time.time() - 5.0
            asked = np.mean([m.body_yaw_rate for m in sent_setpoints(out, "SET_ATTITUDE_TARGET", wall_since)])
            assert asked == pytest.approx(sign * 0.2, abs=0.02)
            figures[f"guided_yaw_rate_rad_s ({asked:+.3f} sent)"] = mean_of(observer, "ATTITUDE", "yawspeed", since)
            assert mean_of(observer, "ATTITUDE", "yawspeed", since) == pytest.approx(asked, abs=0.02)
        tau.tau = None
        stopped = time.monotonic()
        held = first_heartbeat_in(observer, RoverMode.HOLD, stopped, 10.0)
        # Stale after staleness_timeout_s = 1 s, HOLD confirmed by the next HEARTBEATs.
        figures["hold_after_last_tau_s (staleness 1 s)"] = held - stopped
        assert 0.9 < held - stopped < 4.0
        assert proc.poll() is None  # the node goes on, holding, until it is stopped
    assert proc.returncode == 0, stderr_of(out)


def test_sigterm_sends_the_boat_to_hold_and_exits_0(motorboat, namespace, tmp_path, figures):
    sitl, observer = motorboat
    out = tmp_path / "sigterm"
    with bridge_node(namespace, bridge_file(tmp_path, sitl.url(0), "ardupilot-guided"), out) as (proc, tau):
        first_heartbeat_in(observer, RoverMode.GUIDED, time.monotonic() - 1.0, 30.0)
        tau.tau = (1.0 * DU, 0.0)
        time.sleep(3.0)
        terminated = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, stderr_of(out)
    figures["hold_after_sigterm_s"] = first_heartbeat_in(observer, RoverMode.HOLD, terminated, 10.0) - terminated
    assert figures["hold_after_sigterm_s"] < 5.0
    # Then disarmed (disarm_at_end; the node confirmed it on its own link before it exited, and
    # this link hears the vehicle's next 1 Hz HEARTBEAT).
    first_heartbeat_where(observer, lambda m: not m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, "disarmed",
                          terminated, 5.0)


def test_a_nan_tau_gives_the_boat_the_zero_setpoint(motorboat, namespace, tmp_path):
    sitl, observer = motorboat
    wait_still(observer)
    out = tmp_path / "nan"
    with bridge_node(namespace, bridge_file(tmp_path, sitl.url(0), "ardupilot-guided"), out) as (proc, tau):
        first_heartbeat_in(observer, RoverMode.GUIDED, time.monotonic() - 1.0, 30.0)
        tau.tau = (float("nan"), 0.2 * DR)
        time.sleep(6.0)
        since = time.monotonic() - 5.0
        assert max(s.msg.groundspeed for s in observer.seen("VFR_HUD", since)) < 0.3
        assert max(abs(s.msg.yawspeed) for s in observer.seen("ATTITUDE", since)) < 0.05
        setpoints = sent_setpoints(out, "SET_ATTITUDE_TARGET", time.time() - 5.0)
        assert setpoints and all((m.thrust, m.body_yaw_rate) == (0.0, 0.0) for m in setpoints)
    assert proc.returncode == 0
    assert "zero setpoint sent instead" in stderr_of(out) and "not finite" in stderr_of(out)


def servo_means(observer, since):
    outputs = observer.seen("SERVO_OUTPUT_RAW", since)
    assert outputs, "no SERVO_OUTPUT_RAW"
    return (float(np.mean([s.msg.servo1_raw for s in outputs])), float(np.mean([s.msg.servo3_raw for s in outputs])))


def test_manual_sticks_give_the_outputs_asked_through_the_deadzones(motorboat, namespace, tmp_path, figures):
    """10 % steering and throttle (tau over its saturation): SERVO1 and SERVO3 at trim + 10 % of 500 us."""
    sitl, observer = motorboat
    out = tmp_path / "manual"
    with bridge_node(namespace, bridge_file(tmp_path, sitl.url(0), "ardupilot-manual"), out) as (proc, tau):
        first_heartbeat_in(observer, RoverMode.MANUAL, time.monotonic() - 1.0, 30.0)
        tau.tau = (0.1e6, 0.1e9)
        time.sleep(4.0)  # the throttle slews at MOT_SLEWRATE, 100 %/s
        steering_us, throttle_us = servo_means(observer, time.monotonic() - 2.0)
    # Without the deadzone in the mapping these were 1521 us (4.2 %).
    figures["manual_servo1_us (1550 asked)"], figures["manual_servo3_us (1550 asked)"] = steering_us, throttle_us
    assert steering_us == pytest.approx(1550.0, abs=3.0)
    assert throttle_us == pytest.approx(1550.0, abs=3.0)
    assert proc.returncode == 0, stderr_of(out)


def test_differential_thrust_gives_each_thruster_its_share(skid_boat, namespace, tmp_path, figures):
    """T_L = 30 kN, T_R = 10 kN of 50 kN each: left 0.6, right 0.2 (SERVO1 = throttle left, SERVO3 = right)."""
    sitl, observer = skid_boat
    out = tmp_path / "skid"
    config = bridge_file(tmp_path, sitl.url(0), "differential-thrust",
                         autopilot={"thruster_spacing_m": 2.0, "thruster_max_force_n": 5e4})
    with bridge_node(namespace, config, out) as (proc, tau):
        first_heartbeat_in(observer, RoverMode.MANUAL, time.monotonic() - 1.0, 30.0)
        tau.tau = (40e3, 20e3)  # tau_u = T_L + T_R, tau_r = (T_L - T_R) B / 2
        time.sleep(6.0)
        since = time.monotonic() - 2.0
        ahead = servo_means(observer, since)
        yaw_rate = mean_of(observer, "ATTITUDE", "yawspeed", since)
        tau.tau = (-40e3, 20e3)  # T_L = -10 kN, T_R = -30 kN: astern
        time.sleep(6.0)
        astern = servo_means(observer, time.monotonic() - 2.0)
    # Without the deadzone in the mapping these were 0.51 and 0.21.
    figures["skid_ahead_left_right (0.6, 0.2 asked)"] = [(us - 1500) / 500 for us in ahead]
    figures["skid_astern_left_right (-0.2, -0.6 asked)"] = [(us - 1500) / 500 for us in astern]
    figures["skid_yaw_rate_rad_s (ahead)"] = yaw_rate
    assert [(us - 1500) / 500 for us in ahead] == pytest.approx([0.6, 0.2], abs=0.01)
    assert yaw_rate > 0.02  # more thrust to port turns the bow to starboard
    # Rover turns the steering over in reverse (PILOT_STEER_TYPE 0): without the bridge's own
    # flip the thrusters swapped, -0.6 to port and -0.2 to starboard.
    assert [(us - 1500) / 500 for us in astern] == pytest.approx([-0.2, -0.6], abs=0.01)
    assert proc.returncode == 0, stderr_of(out)


def test_signed_links_right_key_works_wrong_or_no_key_is_refused(namespace, ardurover, tmp_path):
    key = os.urandom(32)
    with SitlBoat(namespace, ardurover, tmp_path / "signing", instance=2, params=CALM) as sitl, \
            Observer(sitl) as observer:
        observer.wait_ready()

        def set_key():  # on SERIAL0, which ArduPilot trusts unsigned
            conn = connect(sitl.url(0), source_system=255, source_component=190)
            conn.mav.send(mavlink2.MAVLink_setup_signing_message(1, 1, key, signing_timestamp_now()))
            time.sleep(1.0)
            conn.close()

        namespace.call(set_key)
        key_file, wrong_file = tmp_path / "key.bin", tmp_path / "wrong.bin"
        key_file.write_bytes(key)
        wrong_file.write_bytes(os.urandom(32))
        results = {}
        for name, key_path in (("right", key_file), ("wrong", wrong_file), ("none", None)):
            settings = {"heartbeat_timeout_s": 5.0, "command_attempts": 3}
            if key_path is not None:
                settings["signing_key_file"] = str(key_path)
            out = tmp_path / name
            with bridge_node(namespace, bridge_file(tmp_path, sitl.url(1), "ardupilot-guided", **settings),
                             out) as (proc, tau):
                if name == "right":
                    first_heartbeat_in(observer, RoverMode.GUIDED, time.monotonic() - 1.0, 30.0)
                else:
                    proc.wait(60)
            results[name] = (proc.returncode, stderr_of(out))
    assert results["right"][0] == 0, results["right"][1]
    code, said = results["wrong"]
    assert code == 3 and "signature" in said, said
    code, said = results["none"]
    assert code == 4 and "the vehicle signs its frames" in said and "signing key" in said, said


# -- hardware in the loop: three boats booted at their own homes, one geo-referenced scenario ------

HIL_ORIGIN = GeoOrigin(43.1, 5.1)
#: Ring of radius 10 m about the origin: the boats boot 17.3 m apart.
HIL_STARTS = {1: (10.0, 0.0), 2: (-5.0, 8.660254), 3: (-5.0, -8.660254)}


def hil_scenario(folder: Path, sitl_boats: dict[int, SitlBoat], starts: dict[int, tuple[float, float]]) -> Path:
    usvs = "".join(f'[[usv]]\nid = {u}\nx = {x}\ny = {y}\npsi = 0.0\nplant = "mavlink"\n'
                   for u, (x, y) in starts.items())
    links = "".join(f'[[bridge.links]]\nusv = {u}\nurl = "{b.url(0)}"\ntarget_system = {b.system}\n'
                    for u, b in sitl_boats.items())
    text = (f'[run]\nname = "sitl-hil"\nswarm = "sitlhil"\nstep_s = 0.1\nduration_s = 30.0\n\n'
            f"[geo]\norigin = [{HIL_ORIGIN.lat_deg}, {HIL_ORIGIN.lon_deg}]\n\n"
            '[operator]\nsigma_m2 = 100.0\ntarget = [[0.0, 0.0, 0.0], [30.0, 40.0, 0.0]]\n\n' + usvs
            + '[bridge]\nprofile = "ardupilot-guided"\narm = true\ncommand_ack_timeout_s = 0.5\n'
              'heartbeat_timeout_s = 20.0\n' + links)
    path = folder / f"hil-{uuid.uuid4().hex[:6]}.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def hil_boats(namespace, ardurover, tmp_path_factory):
    folder = tmp_path_factory.mktemp("hil")
    boats, observers = {}, {}
    try:
        for usv, (north, east) in HIL_STARTS.items():
            lat, lon = (float(c) for c in HIL_ORIGIN.geodetic_from_north_east(north, east))
            boats[usv] = SitlBoat(namespace, ardurover, folder / f"usv{usv}", instance=2 + usv,
                                  home=Home(lat, lon, 0.0), system=10 + usv, params=CALM)
        for usv, boat in boats.items():
            observers[usv] = Observer(boat)
        for observer in observers.values():
            observer.wait_ready()
        yield boats, observers
    finally:
        for observer in observers.values():
            observer.close()
        for boat in boats.values():
            boat.close()


def run_cli(namespace, *args, timeout_s=180):
    return subprocess.run(namespace.prefix + [sys.executable, "-m", "usv_swarm", *args], capture_output=True,
                          text=True, timeout=timeout_s)


def gps_fixes(messages, system: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time_boot_ms, (north, east) [m] in the HIL frame, arrival [wall s]) of a boat's GLOBAL_POSITION_INTs."""
    fixes = [(m.time_boot_ms, m.lat / 1e7, m.lon / 1e7, arrived) for arrived, m in messages
             if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == system]
    boot_ms, lat, lon, arrived = (np.array(column) for column in zip(*fixes))
    return boot_ms, HIL_ORIGIN.north_east(lat, lon), arrived


def test_hil_refuses_boats_away_from_their_starts(hil_boats, namespace, tmp_path):
    """Before the run below moves them: the boats are at their homes, but USV 2's start is 30 m off."""
    boats, _ = hil_boats
    starts = {**HIL_STARTS, 2: (HIL_STARTS[2][0] + 30.0, HIL_STARTS[2][1])}
    proc = run_cli(namespace, "run", str(hil_scenario(tmp_path, boats, starts)), "--mode", "realtime",
                   "--out", str(tmp_path / "far"), "--no-plots", "--quiet")
    assert proc.returncode != 0
    assert re.search(r"USV 2 is (29|30)\.\d m from its \[\[usv\]\] start", proc.stderr), proc.stderr
    assert "USV 1 is" not in proc.stderr and "USV 3 is" not in proc.stderr


def test_hil_boats_at_their_own_homes_are_placed_by_their_gps(hil_boats, namespace, tmp_path, figures):
    boats, observers = hil_boats
    out = tmp_path / "hil"
    proc = run_cli(namespace, "run", str(hil_scenario(tmp_path, boats, HIL_STARTS)), "--mode", "realtime",
                   "--out", str(out), "--no-plots", "--quiet")
    # 4: complete, but some realtime step came late (three SITL boats and five nodes on two cores).
    assert proc.returncode in (0, 4), proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"]
    with open(out / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    t0_s = metrics["t0_wall_ns"] * 1e-9
    recorded: dict[int, dict[float, np.ndarray]] = {u: {} for u in boats}
    worst = latest = 0.0
    offset_s = time.time() - time.monotonic()
    for usv, observer in observers.items():
        # Which fix each record holds: the one of the bridge's own link (its tlog) whose projection it
        # is; then where the observer's link, an independent one, put the boat at that vehicle time.
        held_ms, held_xy, held_at = gps_fixes(((t_us * 1e-6, m) for t_us, m in
                                               read_tlog(out / "mavlink" / f"usv{usv}.tlog")), boats[usv].system)
        seen_ms, seen_xy, _ = gps_fixes(((s.received_s + offset_s, s.msg) for s in
                                         observer.seen("GLOBAL_POSITION_INT")), boats[usv].system)
        for row in (r for r in rows if int(r["usv"]) == usv):
            t = float(row["t"])
            xy = np.array([float(row["x"]), float(row["y"])])
            # The latest such fix up to the tick (a boat at rest sends the same position many times;
            # a tick running late may hold one that came just after its deadline).
            there = np.flatnonzero((np.linalg.norm(held_xy - xy, axis=1) < 0.005) & (held_at <= t0_s + t + 0.3))
            assert there.size, f"USV {usv}, t = {t} s: no fix of the vehicle is there"
            j = int(there[-1])
            k = int(np.argmin(np.abs(seen_ms - held_ms[j])))
            assert abs(seen_ms[k] - held_ms[j]) <= 40  # the observer's fixes come at 25 Hz
            worst = max(worst, float(np.linalg.norm(seen_xy[k] - xy)))
            latest = max(latest, t0_s + t - held_at[j])
            recorded[usv][t] = seen_xy[k]
    figures["hil_worst_recorded_vs_gps_m"] = worst
    figures["hil_oldest_fix_held_s"] = latest
    assert worst < 0.5
    assert latest <= 1.0 + 0.1  # never older than staleness_timeout_s, plus one tick
    common = sorted(set.intersection(*(set(r) for r in recorded.values())))
    gps_min = min(np.linalg.norm(recorded[a][t] - recorded[b][t]) for t in common
                  for a, b in ((1, 2), (1, 3), (2, 3)))
    figures["hil_min_separation_m (recorded, gps)"] = [metrics["min_separation_m"], float(gps_min)]
    figures["hil_tracking_error_rms_m"] = metrics["tracking_error_rms_m"]
    assert metrics["min_separation_m"] == pytest.approx(gps_min, abs=0.5)
    assert metrics["min_separation_m"] > 5.0  # the boats are where their GPS says: 17.3 m apart at start
    # The first recorded positions are the boots' homes, each at its own place in one frame.
    for usv, (north, east) in HIL_STARTS.items():
        first = next(r for r in rows if int(r["usv"]) == usv)
        assert math.dist((float(first["x"]), float(first["y"])), (north, east)) < 1.0
