"""Round trip between two processes over Zenoh's Unix sockets, by how the receiver waits.

    python bench/bench_zenoh_pingpong.py                 # 4 rounds of 3000 round trips per way
    python bench/bench_zenoh_pingpong.py --rounds 2 --trips 1000
    python bench/bench_zenoh_pingpong.py --lowlatency     # Zenoh's low-latency transport

The floor under a lockstep step: two hops (STATE out, TAU back) between otherwise idle
processes, no work between them. Each way is a fresh pair of processes (peer mode, one Unix
socket, a 200-byte payload, the first 100 round trips not counted); the ways alternate
within each round, so that the machine's load falls on all alike. Ways:

- ``callback``: a Python callback puts each sample into a `queue.Queue` the main thread waits
  on with a timeout, as the nodes do (`runtime.inbox`);
- ``block``: the main thread blocks on the subscriber's `FifoChannel` (`recv`);
- ``spin``: the main thread polls the channel (`try_recv`) without sleeping.

Both sides run Zenoh's tasks on its application threads (`ZENOH_RUNTIME`), as the nodes do.
`--lowlatency` switches on Zenoh's low-latency transport (it has no fragmentation, so no
message may exceed a batch, 64 kB, and it needs QoS off); the nodes do not use it.
"""

from __future__ import annotations

import argparse
import os
import queue
import statistics
import subprocess
import sys
import tempfile
import time

import zenoh

from runtime.node import ZENOH_RUNTIME

WAYS = ("callback", "block", "spin")
_WARM_UP_TRIPS = 100
_PAYLOAD = b"x" * 200


def _config(listen: str | None = None, connect: str | None = None, lowlatency: bool = False) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if lowlatency:
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", f'["{listen}"]')
    if connect:
        conf.insert_json5("connect/endpoints", f'["{connect}"]')
    return conf


def _receiver(session: zenoh.Session, key: str, way: str):
    """A function that returns the next sample's bytes, waiting the `way` way."""
    if way == "callback":
        inbox: queue.Queue = queue.Queue()
        subscriber = session.declare_subscriber(key, lambda sample: inbox.put(sample.payload.to_bytes()))
        return subscriber, lambda: inbox.get(timeout=10.0)
    subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(1024))
    if way == "block":
        return subscriber, lambda: subscriber.recv().payload.to_bytes()

    def spin():
        while (sample := subscriber.try_recv()) is None:
            pass
        return sample.payload.to_bytes()
    return subscriber, spin


def _side(name: str, way: str, socket: str, trips: int, lowlatency: bool) -> None:
    endpoint = f"unixsock-stream/{socket}"
    session = zenoh.open(_config(listen=endpoint, lowlatency=lowlatency) if name == "pong"
                         else _config(connect=endpoint, lowlatency=lowlatency))
    inbound, outbound = ("pp/ping", "pp/pong") if name == "pong" else ("pp/pong", "pp/ping")
    subscriber, receive = _receiver(session, inbound, way)
    publisher = session.declare_publisher(outbound)
    if name == "pong":
        for _ in range(trips + _WARM_UP_TRIPS):
            receive()
            publisher.put(_PAYLOAD)
    else:
        time.sleep(1.0)  # the pong side subscribed
        times = []
        for k in range(trips + _WARM_UP_TRIPS):
            started = time.perf_counter()
            publisher.put(_PAYLOAD)
            receive()
            if k >= _WARM_UP_TRIPS:
                times.append((time.perf_counter() - started) * 1e6)
        times.sort()
        print(f"{times[len(times) // 2]:.1f} {times[int(len(times) * 0.99)]:.1f} {statistics.mean(times):.1f}")
    subscriber.undeclare()
    session.close()


def _measure(way: str, trips: int, lowlatency: bool) -> tuple[float, float, float]:
    env = {**os.environ, "ZENOH_RUNTIME": os.environ.get("ZENOH_RUNTIME", ZENOH_RUNTIME)}
    extra = ["--lowlatency"] if lowlatency else []
    with tempfile.TemporaryDirectory() as folder:
        socket = os.path.join(folder, "pingpong.sock")
        pong = subprocess.Popen([sys.executable, __file__, "--side", "pong", way, socket, str(trips), *extra], env=env)
        try:
            time.sleep(0.5)
            out = subprocess.run([sys.executable, __file__, "--side", "ping", way, socket, str(trips), *extra],
                                 capture_output=True, text=True, check=True, timeout=300, env=env).stdout
        finally:
            pong.wait(timeout=60)
    p50, p99, mean = (float(v) for v in out.split())
    return p50, p99, mean


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--trips", type=int, default=3000, help="round trips per way and round")
    parser.add_argument("--ways", nargs="+", choices=WAYS, default=list(WAYS))
    parser.add_argument("--lowlatency", action="store_true", help="Zenoh's low-latency transport on both sides")
    parser.add_argument("--side", nargs=4, metavar=("NAME", "WAY", "SOCKET", "TRIPS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.side:
        name, way, socket, trips = args.side
        _side(name, way, socket, int(trips), args.lowlatency)
        return 0
    results = {way: [] for way in args.ways}
    for _ in range(args.rounds):
        for way in args.ways:
            results[way].append(_measure(way, args.trips, args.lowlatency))
    print(f"bench_zenoh_pingpong on {time.strftime('%Y-%m-%d %H:%M')}, {len(os.sched_getaffinity(0))} cores, "
          f"{args.trips} round trips per way and round, {args.rounds} rounds"
          f"{', low-latency transport' if args.lowlatency else ''}")
    print("\n| way | p50 [us], each round | p99 [us], each round | mean [us], median of the rounds |")
    print("| --- | --- | --- | --- |")
    for way, rows in results.items():
        p50s = ", ".join(f"{r[0]:.0f}" for r in rows)
        p99s = ", ".join(f"{r[1]:.0f}" for r in rows)
        print(f"| {way} | {p50s} | {p99s} | {statistics.median(r[2] for r in rows):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
