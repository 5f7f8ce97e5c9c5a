"""The results folder of a run, written as the run goes.

One recorder serves the in-process run and the recorder node, so both write the
same files. Steps are gathered in blocks of about `BLOCK_ROWS` rows
(`usv_swarm.results.block`; memory stays flat over a run's length) and each block
is written and flushed whole, at least once a second. `metrics.json` is written
first with ``"complete": false, "incomplete_reason": "running"`` and rewritten
about once a second with ``file_bytes``, the size of each CSV file at the last
block written before. So a run that dies leaves a consistent result: its CSV
files cut to ``file_bytes`` hold exactly the ``steps`` of metrics.json
(`close_abandoned` does the cut and names the reason). Closing the writer
(finished or aborted) writes every step recorded.

A write that fails (a full disk, a quota, an I/O error) ends the run with
`ResultsWriteError`: the CSV files are cut back to the last block written and metrics.json
says so in ``incomplete_reason``. A reserve file (``.reserve``, `RESERVE_BYTES`),
written first and deleted before the last metrics.json is written, leaves room
for that on a full disk. metrics.json is strict JSON (RFC 8259): a figure that is
not finite is ``null``, and its key is listed in ``non_finite``.

Files (SI units, NED, rad):

- ``trajectory.csv``: ``t, usv, x, y, psi, u, v, r, tau_u, tau_r, psi_err``, one row
  per recorded step per USV; tau is the control computed from that state and held
  over the following step;
- ``obstacles.csv``: ``t, obstacle, x, y, radius_safe_m, radius_avoid_m``;
- ``task_errors.csv``: ``t, e1, e2, e3`` (Eq. 6) plus the target ``target_x, target_y``;
- ``metrics.json`` (`usv_swarm.results.metrics`; `MetricsOnly`, `usv_swarm.results.steps`, computes it
  without files), ``scenario.toml``; ``plots/`` is drawn from these files;
- with ``parquet``, ``trajectory.parquet``, ``obstacles.parquet``, ``task_errors.parquet``:
  the same rows, columnar (`usv_swarm.results.parquet`);
- with ``foxglove``, ``run.mcap`` for Foxglove and/or a live Foxglove WebSocket server, fed the
  same blocks (`usv_swarm.results.mcap`).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import tomli_w

from usv_swarm.results.background import BackgroundWork
from usv_swarm.results.block import CSV_COLUMNS, StepBlock, csv_text
from usv_swarm.results.mcap import MCAP_TMP_NAME, FoxgloveLog, FoxgloveOutput, LiveServerError
from usv_swarm.results.parquet import ParquetTables, parquet_name
from usv_swarm.results.steps import BlockRecorder

#: Room kept free in the results folder during a run, so that a full disk still leaves
#: space for the final metrics.json (which, with the nodes' statistics, stays below 16 KiB).
RESERVE_BYTES = 64 * 1024
_RESERVE = ".reserve"
CSV_FILES = tuple(CSV_COLUMNS)
#: Longest time rows wait in a block, and between two metrics.json.
_FLUSH_PERIOD_S = 1.0
#: Above a block's text (~200 kB): a block reaches the disk only when it is flushed whole.
_BUFFER_BYTES = 1 << 20


class ResultsWriteError(RuntimeError):
    """The results folder cannot be written; the message names the folder, the file and the OS error."""


def _finite_or_none(value, path: str, found: list[str]):
    if isinstance(value, float) and not math.isfinite(value):
        found.append(path)
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v, f"{path}.{k}" if path else str(k), found) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v, f"{path}[{i}]", found) for i, v in enumerate(value)]
    return value


def metrics_json(doc: dict) -> str:
    """`doc` as strict JSON: non-finite figures become null, their key paths listed in ``non_finite``."""
    found: list[str] = []
    clean = _finite_or_none(doc, "", found)
    if found:
        clean["non_finite"] = found
    return json.dumps(clean, indent=2, allow_nan=False) + "\n"


def write_metrics(out_dir: Path, doc: dict):
    """Replace ``out_dir/metrics.json`` atomically (a reader never sees half a file)."""
    tmp = out_dir / "metrics.json.tmp"
    try:
        tmp.write_text(metrics_json(doc), encoding="utf-8")
        os.replace(tmp, out_dir / "metrics.json")
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


def close_abandoned(out_dir: Path, reason: str) -> dict | None:
    """Close the results of a writer that died while running (metrics.json still says "running").

    Cuts the CSV files back to the ``file_bytes`` metrics.json gives, so they hold
    exactly its ``steps``, removes the unfinished Parquet files and records `reason`. Returns the metrics document (None
    without metrics.json); a folder that was closed properly is left as it is.
    """
    path = out_dir / "metrics.json"
    if not path.is_file():
        return None
    doc = json.loads(path.read_text(encoding="utf-8"))
    if doc.get("incomplete_reason") != "running":
        return doc
    for name, size in doc.get("file_bytes", {}).items():
        if name in CSV_FILES and (out_dir / name).is_file():
            os.truncate(out_dir / name, size)
        # Without its footer (written at close) a Parquet file cannot be read.
        (out_dir / parquet_name(name)).unlink(missing_ok=True)
    (out_dir / MCAP_TMP_NAME).unlink(missing_ok=True)  # neither can an MCAP file without its summary
    doc["incomplete_reason"] = reason
    (out_dir / _RESERVE).unlink(missing_ok=True)
    write_metrics(out_dir, doc)
    return doc


class ResultsWriter(BlockRecorder):
    """Streams one run's results into `out_dir`; use as a context manager.

    Call `record` (or `record_steps`) for every step, in step order, then `finish`.
    Leaving the context without `finish` (an exception, a lost node) writes every
    step recorded, closes the files and marks the run incomplete with the reason.
    Any call that cannot write raises `ResultsWriteError` after cutting the files
    back to the last block written (see the module's docstring); a writer that could
    not even start leaves nothing. With `parquet`, the Parquet files are written too; with
    `foxglove`, run.mcap and/or the live server (with a server, each call's steps go out at once).
    With `background` (not with a live server), the files are written on a thread of their own
    (`usv_swarm.results.background`), in the same order, to the same bytes; a failed write is
    raised by the next call that hands on a block, or by `finish`.
    """

    def __init__(self, out_dir: str | Path, scenario_document: dict, usv_safe_radius_m: float, *,
                 parquet: bool = False, foxglove: FoxgloveOutput | None = None, background: bool = False):
        super().__init__(usv_safe_radius_m)
        self.out_dir = Path(out_dir)
        self._started = time.perf_counter()
        self._last_flush = self._started
        self._finished = False
        self._files = {}
        self._parquet: ParquetTables | None = None
        self._foxglove: FoxgloveLog | None = None
        self._live = foxglove is not None and foxglove.ws is not None
        self._work: BackgroundWork | None = None
        self._closed: dict | None = None
        self._logged = 0  # steps of the block already given to `foxglove`
        created = []
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            for name in (_RESERVE, "scenario.toml", *CSV_FILES):
                created.append(self.out_dir / name)
            with open(self.out_dir / _RESERVE, "wb") as f:
                f.write(bytes(RESERVE_BYTES))
            (self.out_dir / "scenario.toml").write_text(tomli_w.dumps(scenario_document), encoding="utf-8")
            for name, cols in CSV_COLUMNS.items():
                f = open(self.out_dir / name, "w", encoding="utf-8", buffering=_BUFFER_BYTES)
                self._files[name] = f
                f.write(",".join(cols) + "\n")
            for f in self._files.values():
                f.flush()
            if parquet:
                self._parquet = ParquetTables(self.out_dir, CSV_COLUMNS)
            if foxglove is not None:
                usv_ids = [usv["id"] for usv in scenario_document.get("usv", ())]
                self._foxglove = FoxgloveLog(self.out_dir, foxglove, usv_ids)
            self._committed = self._snapshot()
            created.append(self.out_dir / "metrics.json")
            write_metrics(self.out_dir, self._document(False, "running"))
        except OSError as exc:
            self._close_files()
            if self._parquet is not None:
                self._parquet.discard()
            if self._foxglove is not None:
                self._foxglove.discard()
            for path in created:
                path.unlink(missing_ok=True)
            where = "" if isinstance(exc, LiveServerError) else f"cannot write the results folder {self.out_dir}: "
            raise ResultsWriteError(f"{where}{exc} (nothing written)") from None
        if background and not self._live:
            self._work = BackgroundWork(f"results {self.out_dir.name}")

    def flush(self):
        """Write out every row recorded so far and a metrics.json describing exactly them."""
        self._write_block()
        self._do(self._write_running_metrics)
        self._last_flush = time.perf_counter()

    def finish(self, **extra) -> dict:
        """Close the files, write the final metrics with `extra` entries as complete, return them."""
        self.metrics.extra.update(extra)
        return self._close(complete=True, reason=None)

    def abort(self, reason: str):
        """Close the files and mark the run incomplete, keeping everything recorded so far."""
        self._close(complete=False, reason=reason)

    # -- internals --------------------------------------------------------------------

    def _recorded(self):
        if self._live:
            try:
                self._log_foxglove()
            except OSError as exc:
                self._write_failed(exc)
        if time.perf_counter() - self._last_flush > _FLUSH_PERIOD_S:
            self.flush()
        else:
            super()._recorded()

    def _log_foxglove(self, block: StepBlock | None = None):
        """Give `foxglove` the steps of `block` (default: the one being filled) it has not had yet."""
        block = self._block if block is None else block
        if self._foxglove is not None and block is not None and block.size > self._logged:
            self._foxglove.add(block, self._logged, block.size)
            self._logged = block.size

    def _do(self, work, *args):
        """work(*args) now, or on the background thread after the work handed on before it."""
        if self._work is None:
            work(*args)
            return
        self._raise_background_failure()
        self._work.put(work, *args)

    def _raise_background_failure(self):
        failure = self._work.failure if self._work is not None else None
        if failure is not None:
            self._work.finish()
            raise failure

    def _write_block(self):
        """Write the block's rows and flush them: the files' sizes and the metrics (with the entries
        `finish` added) now describe each other. In the background a fresh block takes the next steps."""
        block = self._block
        if self._work is not None and block is not None and block.size:
            self._block = StepBlock(block.usv_ids, block.obstacle_ids)
        self._do(self._write_held, block)

    def _write_held(self, block: StepBlock | None):
        if block is not None and block.size:
            tables = block.tables()
            try:
                for name, columns in tables.items():
                    self._files[name].write(csv_text(columns))
                for f in self._files.values():
                    f.flush()
                if self._parquet is not None:
                    for name, columns in tables.items():
                        self._parquet.add(name, columns)
                self._log_foxglove(block)
            except OSError as exc:
                self._write_failed(exc)
            self._measure(block)
        self._logged = 0
        self._committed = self._snapshot()

    def _write_running_metrics(self):
        try:
            write_metrics(self.out_dir, self._document(False, "running"))
        except OSError as exc:
            self._write_failed(exc)

    def _snapshot(self) -> dict:
        """The flushed files' sizes and the metrics of the steps in them."""
        return {"file_bytes": {name: f.tell() for name, f in self._files.items()}, "metrics": self.metrics.as_dict()}

    def _document(self, complete: bool, reason: str | None) -> dict:
        return {"complete": complete, **({"incomplete_reason": reason} if not complete else {}),
                "wall_time_s": time.perf_counter() - self._started, **self._committed["metrics"],
                "file_bytes": self._committed["file_bytes"]}

    def _close_files(self):
        for f in self._files.values():
            try:
                f.close()
            except OSError:
                pass  # its rows past the last block written are cut off anyway
        self._files = {}

    def _close(self, complete: bool, reason: str | None) -> dict | None:
        if self._finished:
            if self._work is not None:
                self._work.finish()
            return None
        self._write_block()
        if self._work is None:
            return self._close_written(complete, reason)
        self._work.put(self._close_written, complete, reason)
        self._work.finish()
        self._raise_background_failure()
        return self._closed

    def _close_written(self, complete: bool, reason: str | None) -> dict | None:
        try:
            if self._parquet is not None:
                self._parquet.close()
            if self._foxglove is not None:
                self._foxglove.close()
        except OSError as exc:
            self._write_failed(exc)
        self._close_files()
        self._finished = True
        doc = self._document(complete, reason)
        try:
            (self.out_dir / _RESERVE).unlink(missing_ok=True)
            write_metrics(self.out_dir, doc)
        except OSError as exc:
            self._write_failed(exc)
        self._closed = doc
        return doc

    def _write_failed(self, exc: OSError):
        """Cut the files back to the last block written, say why in metrics.json, raise `ResultsWriteError`."""
        self._finished = True
        if self._work is None:  # in the background the run's thread owns the block, and hears of this next
            self._block = None
        self._close_files()
        if self._parquet is not None:
            self._parquet.discard()
            self._parquet = None
        if self._foxglove is not None:
            self._foxglove.discard()
            self._foxglove = None
        (self.out_dir / _RESERVE).unlink(missing_ok=True)
        when = "at the start" if self._t is None else f"at t = {self._t:.6g} s"
        file = f" ({exc.filename})" if exc.filename else ""
        steps = self._committed["metrics"]["steps"]
        reason = (f"writing the results failed {when}: {exc.strerror or exc}{file}; the files hold the "
                  f"{steps} steps written before, up to the sizes in file_bytes")
        try:
            for name, size in self._committed["file_bytes"].items():
                os.truncate(self.out_dir / name, size)
            write_metrics(self.out_dir, self._document(False, reason))
        except OSError as again:
            # metrics.json of the last flush stays: it describes the files as cut, or says
            # "running" with their sizes if the cut itself failed.
            reason += f"; marking the results incomplete failed too: {again}"
        raise ResultsWriteError(f"{self.out_dir}: {reason}") from None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if not self._finished:
            self.abort(f"{exc_type.__name__}: {exc}" if exc_type else "closed before the run finished")
