"""A results writer's file work on a thread of its own, in order, off the run loop's thread.

The in-process run formats CSV text, Parquet and run.mcap a block at a time. Where the platform
forks, a process of its own does it (`usv_swarm.results.process`); elsewhere this thread does.
Arrow, the Parquet writer and the MCAP SDK release the GIL while they work, so on a second core
part of that work overlaps the stepping; the Python around them still holds it (sim 1: a loop of
2.1-2.3 s against 1.1 s with the process, docs/performance.md).
"""

from __future__ import annotations

import queue
import threading

#: Blocks waiting for the thread (about 200 kB each): a slow disk then holds the run back
#: instead of the queue growing.
_QUEUED_BLOCKS = 8


class BackgroundWork:
    """Calls run one after the other on one thread; the first that raises stops the rest and is kept.

    The caller asks `failure` after handing on work and raises it on its own thread, where the run's
    loop can see it: a write that fails is reported at most one block later than without the thread.
    """

    def __init__(self, name: str):
        self._queue: queue.Queue = queue.Queue(maxsize=_QUEUED_BLOCKS)
        self.failure: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, work, *args):
        """Run work(*args) after what was put before (nothing once one has failed)."""
        if self.failure is None:
            self._queue.put((work, args))

    def finish(self):
        """Wait for everything put so far; the thread ends."""
        self._queue.put(None)
        self._thread.join()

    def _run(self):
        while (item := self._queue.get()) is not None:
            work, args = item
            if self.failure is None:
                try:
                    work(*args)
                except BaseException as exc:  # handed to the caller's thread, which raises it
                    self.failure = exc
