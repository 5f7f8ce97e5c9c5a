"""The two threads every link shares: one receiving on all their sockets, one sending their HEARTBEATs.

`ReceiveHub` calls `MavlinkLink.receive_available` when a link's socket is readable;
`HeartbeatPump` calls `MavlinkLink.send_heartbeat` on every link at 1 Hz, so neither
the setpoint stream nor a command waiting for its ACK can delay them.
"""

from __future__ import annotations

import selectors
import socket
import threading
from typing import Iterable, Protocol

from bridge.clock import Clock, PeriodicTimer


class Link(Protocol):
    """What the hub uses of a link (`bridge.link.MavlinkLink`, which imports this module): its socket's
    descriptor, why it was lost (None while it is up), and its receive and heartbeat calls."""

    fd: int
    lost: str | None

    def receive_available(self) -> None: ...

    def send_heartbeat(self) -> None: ...


HEARTBEAT_PERIOD_S = 1.0


class ReceiveHub:
    """One thread receiving on many links: it sleeps until one of their sockets is readable.

    With a thread per link, a swarm of a thousand links would wake a thousand threads
    to poll; here nothing runs while nothing arrives, and stopping is immediate.
    mavutil's own select() is not used: it refuses descriptors >= FD_SETSIZE (1024),
    which a bridge of a few hundred links (a socket and a log each) passes.
    """

    def __init__(self):
        self._selector = selectors.DefaultSelector()
        self._wake_receive, self._wake_send = socket.socketpair()
        self._wake_receive.setblocking(False)
        self._selector.register(self._wake_receive, selectors.EVENT_READ)
        self._lock = threading.Lock()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="mavlink-receive", daemon=True)

    def start(self) -> ReceiveHub:
        self._thread.start()
        return self

    def add(self, link: Link) -> None:
        with self._lock:
            self._selector.register(link.fd, selectors.EVENT_READ, link)

    def remove(self, link: Link) -> None:
        """Stop receiving on `link`; returns once the hub is no longer handling it."""
        with self._lock:
            try:
                self._selector.unregister(link.fd)
            except KeyError:  # a lost link is unregistered as soon as it is found lost
                pass

    def _run(self) -> None:
        while True:
            events = self._selector.select()
            with self._lock:
                if self._stopping:
                    return
                links = [key.data for key, _ in events if key.data is not None
                         and key.fd in self._selector.get_map()]
                for link in links:
                    link.receive_available()
                    if link.lost is not None:
                        self._selector.unregister(link.fd)
                try:
                    self._wake_receive.recv(4096)
                except BlockingIOError:
                    pass

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
        self._wake_send.send(b"\0")
        self._thread.join()
        self._selector.close()
        self._wake_receive.close()
        self._wake_send.close()


class HeartbeatPump:
    """Sends a HEARTBEAT on every link at 1 Hz from its own thread.

    `pump(now_s)` does one round and returns when the next is due; the thread only
    calls it, so the schedule can be driven by hand with any clock.
    """

    def __init__(self, links: Iterable[Link], clock: Clock, period_s: float = HEARTBEAT_PERIOD_S):
        self._links = tuple(links)
        self._clock = clock
        self._timer = PeriodicTimer(period_s, clock.now_s())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="heartbeats", daemon=True)

    def pump(self, now_s: float) -> float:
        if self._timer.poll(now_s):
            for link in self._links:
                if link.lost is None:
                    link.send_heartbeat()
        return self._timer.next_due_s

    def _run(self) -> None:
        while True:
            next_due_s = self.pump(self._clock.now_s())
            if self._stop.wait(max(0.0, next_due_s - self._clock.now_s())):
                return

    def start(self) -> HeartbeatPump:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
