"""A results writer in a process of its own, for the in-process run: the GIL stays the loop's.

The CSV text, run.mcap, Parquet and metrics of a run are Python work as much as Arrow's and the
SDK's. On a thread (`usv_swarm.results.background`) they still take the GIL for milliseconds at
a time: paper simulation 1's loop took 2.1-2.3 s with them, 1.0 s with metrics only
(docs/performance.md). Here the loop only copies each step into a block (`BlockRecorder`) and
sends whole blocks down a pipe, at least once a second; a child process forked for the run
holds a `ResultsWriter` and writes them. The files are that writer's, byte for byte.

Faults. The child ignores SIGINT: the run's process decides whether a run finished or was
aborted, and says so. If the pipe closes without either (the run's process was killed), the
child aborts the run ("the run's process ended before the run did"), so the folder is marked
incomplete as when the writer itself is left without `finish`. A write that fails in the child
comes back as its `ResultsWriteError`, raised by the next call that sends a block or by
`finish`. A child that dies is a `ResultsWriteError` naming its exit code, its folder cut back
to the steps its last metrics.json counts (`usv_swarm.results.close_abandoned`).
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
import time
from pathlib import Path

from usv_swarm.results.writer import ResultsWriteError, ResultsWriter, close_abandoned
from usv_swarm.results.mcap import FoxgloveOutput
from usv_swarm.results.steps import BlockRecorder

__all__ = ["ResultsProcess", "can_fork"]

#: Longest time steps wait in the run's process before they go to the writer [s]; the writer
#: flushes them within its own period after that.
_SEND_PERIOD_S = 1.0
#: How long `finish` and `abort` wait for the writer between two checks that it still lives [s].
_POLL_S = 0.2


def can_fork() -> bool:
    """Whether this process may fork the writer: on Linux (cheap and safe there), and not itself a daemonic
    worker (a study's, which multiprocessing lets have no children)."""
    return (sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()
            and not multiprocessing.current_process().daemon)


class ResultsProcess(BlockRecorder):
    """`ResultsWriter`'s `record`, `finish` and `abort`, the writing done by a child process.

    Use as a context manager, like the writer: leaving it without `finish` aborts the run with
    the reason. Raises what the writer raises when it cannot start (nothing written then).
    """

    def __init__(self, out_dir: str | Path, scenario_document: dict, usv_safe_radius_m: float, *,
                 parquet: bool = False, foxglove: FoxgloveOutput | None = None):
        super().__init__(usv_safe_radius_m)
        self.out_dir = Path(out_dir)
        self._steps_sent = 0
        self._done = False
        context = multiprocessing.get_context("fork")
        self._conn, child_end = context.Pipe()
        self._process = context.Process(
            target=_serve, name=f"results {Path(out_dir).name}", daemon=True,
            args=(child_end, self._conn, Path(out_dir), scenario_document, usv_safe_radius_m, parquet, foxglove))
        self._process.start()
        child_end.close()
        self._sent_at = time.perf_counter()
        try:
            self._reply()
        except BaseException:
            self._done = True
            self._process.join()
            raise

    @property
    def recorded_steps(self) -> int:
        """Steps sent to the writer and those in the block."""
        return self._steps_sent + (self._block.size if self._block is not None else 0)

    def finish(self, **extra) -> dict:
        """Write every step, close the files, return the final metrics with `extra` entries."""
        self._write_block()
        return self._end("finish", extra)

    def abort(self, reason: str):
        """Write every step and mark the run incomplete with `reason`."""
        if self._done:
            return
        try:
            self._write_block()
        finally:
            self._end("abort", reason)

    def _write_block(self):
        block = self._block
        if self._done or block is None or not block.size:
            return
        k = block.size
        arrays = (block.t_s[:k], tuple(block.usv_ids.tolist()), block.states[:k], block.tau[:k], block.psi_err[:k],
                  tuple(block.obstacle_ids.tolist()), block.obstacle_positions[:k], block.obstacle_safe_radius_m[:k],
                  block.obstacle_avoid_radius_m[:k], block.e_h[:k], block.target[:k], block.saturated[0, :k],
                  block.saturated[1, :k])
        self._send(("steps", arrays, {"safety": tuple(block.safety[:, :k]), "sigma": block.sigma[:k]}))
        self._steps_sent += k
        block.size = 0
        self._sent_at = time.perf_counter()
        if self._conn.poll():  # the writer only speaks unasked when it failed
            self._reply()

    def _recorded(self):
        if self._block.size == self._block.capacity or time.perf_counter() - self._sent_at > _SEND_PERIOD_S:
            self._write_block()

    def _send(self, message):
        try:
            self._conn.send(message)
        except (BrokenPipeError, ConnectionResetError):
            if self._conn.poll():
                self._reply()  # the writer said why before it went
            self._lost()

    def _end(self, kind: str, argument):
        if self._done:  # the writer failed, and said so
            return None
        self._send((kind, argument))
        try:
            return self._reply()
        finally:
            self._done = True
            self._conn.close()
            self._process.join()

    def _reply(self):
        """The writer's answer, or what it raised, raised here."""
        while not self._conn.poll(_POLL_S):
            if not self._process.is_alive():
                self._lost()
        try:
            status, value = self._conn.recv()
        except EOFError:
            self._lost()
        if status == "error":
            self._done = True
            raise value
        return value

    def _lost(self):
        """The writer died without a word: its folder is cut back to its last metrics.json, which says so."""
        self._done = True
        self._process.join()
        reason = f"the results writer process ended (exit code {self._process.exitcode})"
        try:
            close_abandoned(self.out_dir, reason)
        except OSError as exc:
            reason += f"; marking the results incomplete failed: {exc}"
        raise ResultsWriteError(f"{self.out_dir}: {reason}") from None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if not self._done:
            self.abort(f"{exc_type.__name__}: {exc}" if exc_type else "closed before the run finished")


def _serve(conn, parent_end, out_dir: Path, scenario_document: dict, usv_safe_radius_m: float, parquet: bool,
           foxglove: FoxgloveOutput | None):
    """The child: a `ResultsWriter` fed from `conn` until finish, abort or the pipe's end."""
    parent_end.close()  # else the pipe never ends when the run's process dies
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        writer = ResultsWriter(out_dir, scenario_document, usv_safe_radius_m, parquet=parquet, foxglove=foxglove)
    except Exception as exc:
        conn.send(("error", exc))
        return
    conn.send(("ok", None))
    with writer:
        while True:
            try:
                kind, *arguments = conn.recv()
            except EOFError:
                writer.abort("the run's process ended before the run did")
                return
            try:
                if kind == "steps":
                    steps, keywords = arguments
                    writer.record_steps(*steps, **keywords)
                elif kind == "finish":
                    conn.send(("ok", writer.finish(**arguments[0])))
                    return
                else:
                    writer.abort(arguments[0])
                    conn.send(("ok", None))
                    return
            except ResultsWriteError as exc:
                conn.send(("error", exc))
                return
