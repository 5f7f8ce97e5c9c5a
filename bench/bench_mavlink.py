"""MAVLink bridge costs: mapping, encoding, encode-and-send, and how many USVs one process serves at 10 Hz.

Run ``python bench/bench_mavlink.py``. Every link sends over UDP loopback to one bound,
never-read socket (the kernel drops what overflows), so the figures are the bridge's
own cost, not a peer's. Results go in docs/mavlink.md.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.clock import MonotonicClock
from bridge.config import BridgeConfig, LinkConfig
from bridge.hub import HeartbeatPump, ReceiveHub
from bridge.link import MavlinkLink
from bridge.params import PAPER_HULL_13M, AutopilotParams, VesselState
from bridge.profiles import PROFILES
from bridge.signing import SignatureGuard
from bridge.stream import Bridge
from bridge.tlog import TlogWriter
from runtime.wire import TAU_DTYPE, Message, MsgType

AUTOPILOT = AutopilotParams(wp_speed_m_s=4.0, thruster_spacing_m=4.0, thruster_max_force_n=5e4)
STATE = VesselState(u=1.5, v=0.1, r=0.02)
TARGETS = dict(target_system=1, target_component=1, time_boot_ms=1000)
KEY = bytes(range(32))
RATE_HZ = 10.0
#: One receiving thread for every link, as in the node.
HUB = ReceiveHub()


def per_call_us(fn, calls: int) -> float:
    """Best of 5 runs of `calls` calls, in microseconds per call (the best run is the least disturbed)."""
    best_s = float("inf")
    for _ in range(5):
        start_s = time.perf_counter()
        for _ in range(calls):
            fn()
        best_s = min(best_s, time.perf_counter() - start_s)
    return best_s / calls * 1e6


class _Discard:
    def write(self, data: bytes) -> None:
        pass


def bench_messages(calls: int) -> list[tuple[str, float, float, float]]:
    """(profile, map us, pack us, pack signed us) for each profile."""
    rows = []
    for name, profile in PROFILES.items():
        def build():
            return profile.setpoint(6e4, 4e4, STATE, PAPER_HULL_13M, AUTOPILOT, **TARGETS)

        msg = build()
        plain = mavlink2.MAVLink(_Discard(), srcSystem=255, srcComponent=190)
        signed = mavlink2.MAVLink(_Discard(), srcSystem=255, srcComponent=190)
        SignatureGuard(KEY).install(signed)
        rows.append((name, per_call_us(build, calls), per_call_us(lambda: msg.pack(plain), calls),
                     per_call_us(lambda: msg.pack(signed), calls)))
    return rows


def open_links(count: int, sink_port: int, out_dir: Path, *, signed: bool) -> list[MavlinkLink]:
    clock = MonotonicClock()
    hub = HUB
    links = []
    for usv in range(count):
        config = LinkConfig(usv=usv, url=f"udpout:127.0.0.1:{sink_port}", target_system=1 + usv % 250,
                            autopilot=AUTOPILOT)
        links.append(MavlinkLink.open(config, clock=clock, tlog=TlogWriter(out_dir / f"usv{usv}.tlog"),
                                      signing_key=KEY if signed else None, hub=hub))
    return links


def close_links(links: list[MavlinkLink]) -> None:
    for link in links:
        link.close()
        link._tlog.close()


def tau_for(count: int) -> Message:
    records = np.zeros(count, dtype=TAU_DTYPE)
    records["usv"] = np.arange(count)
    records["tau_u"], records["tau_r"] = 6e4, 4e4
    return Message(MsgType.TAU, epoch_ns=0, step=0, t_s=0.0, wall_ns=0, records=records)


def bench_send(sink_port: int, out_dir: Path, calls: int) -> list[tuple[str, float]]:
    """Encode-and-send through `MavlinkLink.send` (with its tlog), per message."""
    rows = []
    for signed in (False, True):
        (link,) = open_links(1, sink_port, out_dir, signed=signed)
        msg = PROFILES["ardupilot-guided"].setpoint(6e4, 4e4, STATE, PAPER_HULL_13M, AUTOPILOT, **TARGETS)
        rows.append((f"MavlinkLink.send, tlog{', signed' if signed else ''}",
                     per_call_us(lambda: link.send(msg), calls)))
        close_links([link])
    return rows


def bench_tick(count: int, sink_port: int, out_dir: Path, signed: bool, ticks: int) -> float:
    """Microseconds per USV of one `Bridge.step` in which every link is due (map, encode, send, log)."""
    links = open_links(count, sink_port, out_dir, signed=signed)
    config = BridgeConfig(profile="ardupilot-guided", links=tuple(link.config for link in links))
    bridge = Bridge(config, links, start_s=0.0)
    tau = tau_for(count)
    per_tick_s = []
    for tick in range(ticks):
        now_s = tick / RATE_HZ
        bridge.receive_tau(tau, received_s=now_s)
        start_s = time.perf_counter()
        bridge.step(now_s)
        per_tick_s.append(time.perf_counter() - start_s)
    close_links(links)
    return statistics.median(per_tick_s) / count * 1e6


def run_live(count: int, sink_port: int, out_dir: Path, seconds: float, signed: bool) -> dict:
    """Stream `count` USVs at 10 Hz in real time, with heartbeats and receiving threads.

    Reports ticks per second, how late the 99th-percentile tick ran, the share of time
    the streaming loop was busy, and the CPU the whole process used (all threads; 100 %
    is one core).
    """
    links = open_links(count, sink_port, out_dir, signed=signed)
    clock = MonotonicClock()
    pump = HeartbeatPump(links, clock).start()
    config = BridgeConfig(profile="ardupilot-guided", links=tuple(link.config for link in links))
    start_s = clock.now_s()
    bridge = Bridge(config, links, start_s=start_s)
    tau = tau_for(count)
    stop = threading.Event()
    lateness_s, busy_s = [], 0.0
    due_s = start_s
    cpu_start_s = time.process_time()
    while clock.now_s() - start_s < seconds:
        now_s = clock.now_s()
        lateness_s.append(now_s - due_s)
        bridge.receive_tau(tau, received_s=now_s)
        due_s = bridge.step(now_s)
        busy_s += clock.now_s() - now_s
        stop.wait(max(0.0, due_s - clock.now_s()))
    elapsed_s = clock.now_s() - start_s
    cpu_s = time.process_time() - cpu_start_s
    pump.stop()
    close_links(links)
    return {"ticks_per_s": len(lateness_s) / elapsed_s, "late_p99_ms": np.percentile(lateness_s, 99) * 1e3,
            "busy": busy_s / elapsed_s, "cpu": cpu_s / elapsed_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20000, help="calls per timing run")
    parser.add_argument("--seconds", type=float, default=3.0, help="length of each live run")
    parser.add_argument("--usvs", type=int, nargs="+", default=[10, 100, 500], help="swarm sizes")
    args = parser.parse_args()
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink_port = sink.getsockname()[1]
    HUB.start()
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(tmp)
        print("Per message [us]")
        print(f"{'profile':<22}{'map':>8}{'pack':>8}{'pack+sign':>11}")
        for name, map_us, pack_us, signed_us in bench_messages(args.calls):
            print(f"{name:<22}{map_us:>8.1f}{pack_us:>8.1f}{signed_us:>11.1f}")
        for name, send_us in bench_send(sink_port, out_dir, args.calls):
            print(f"{name:<38}{send_us:>8.1f}")

        print("\nOne tick, every link due (ardupilot-guided, tlog on) [us per USV]")
        print(f"{'USVs':>6}{'plain':>9}{'signed':>9}{'USVs at 10 Hz on one core (plain/signed)':>44}")
        for count in args.usvs:
            plain_us = bench_tick(count, sink_port, out_dir, signed=False, ticks=30)
            signed_us = bench_tick(count, sink_port, out_dir, signed=True, ticks=30)
            print(f"{count:>6}{plain_us:>9.1f}{signed_us:>9.1f}"
                  f"{int(1e5 / plain_us):>30d} / {int(1e5 / signed_us):d}")

        print(f"\nLive at 10 Hz for {args.seconds:g} s, heartbeats on, signed")
        print(f"{'USVs':>6}{'ticks/s':>9}{'late p99 [ms]':>15}{'loop busy':>11}{'process CPU':>13}")
        for count in args.usvs:
            live = run_live(count, sink_port, out_dir, args.seconds, signed=True)
            print(f"{count:>6}{live['ticks_per_s']:>9.2f}{live['late_p99_ms']:>15.2f}{live['busy']:>10.0%}"
                  f"{live['cpu']:>12.0%}")
    HUB.stop()
    sink.close()


if __name__ == "__main__":
    main()
