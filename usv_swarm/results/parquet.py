"""The columnar copy of a run's results: ``<name>.parquet`` beside each CSV file, same columns.

Ids are int64 and every other column float64, so each value reads back as the CSV text
gives it, bit for bit. The rows are written in row groups of `ROW_GROUP_ROWS` during
the run (memory stays flat over its length) and the files are closed with the CSV files: a
finished or aborted run's Parquet files hold exactly the rows of its CSV files. A write that
fails, or a writer killed outright, leaves no Parquet file (a Parquet file without its footer
cannot be read); the CSV files are the record.

`--parquet auto` (the default) writes them for large runs only, from
`AUTO_MIN_TRAJECTORY_ROWS` rows of trajectory.csv on: there `usv-swarm plot` would spend
tens of seconds and gigabytes parsing CSV, while a small run's CSV files read in a second.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

#: Rows buffered per table before a row group is written (~5 MB of trajectory).
ROW_GROUP_ROWS = 1 << 16
_ID_COLUMNS = ("usv", "obstacle")


def parquet_name(csv_name: str) -> str:
    return csv_name.removesuffix(".csv") + ".parquet"


class ParquetTables:
    """One Parquet writer per CSV file of `tables` (CSV name -> its columns), fed block by block.

    Raises OSError (pyarrow's I/O errors are OSError) when a file cannot be written.
    """

    def __init__(self, out_dir: Path, tables: dict[str, tuple[str, ...]]):
        self.paths = {name: out_dir / parquet_name(name) for name in tables}
        self._writers: dict[str, pq.ParquetWriter] = {}
        self._pending: dict[str, list[dict[str, np.ndarray]]] = {name: [] for name in tables}
        self._pending_rows = dict.fromkeys(tables, 0)
        try:
            for name, columns in tables.items():
                schema = pa.schema([(c, pa.int64() if c in _ID_COLUMNS else pa.float64()) for c in columns])
                self._writers[name] = pq.ParquetWriter(self.paths[name], schema, compression="zstd",
                                                       use_dictionary=[c for c in columns if c in _ID_COLUMNS])
        except BaseException:
            self.discard()
            raise

    def add(self, name: str, columns: dict[str, np.ndarray]):
        """Append rows to table `name`; the arrays are copied (the caller reuses its buffers)."""
        rows = len(next(iter(columns.values())))
        if not rows:
            return
        self._pending[name].append({c: np.array(v, copy=True) for c, v in columns.items()})
        self._pending_rows[name] += rows
        if self._pending_rows[name] >= ROW_GROUP_ROWS:
            self._write_pending(name)

    def close(self):
        """Write the rows still buffered and each file's footer."""
        for name in self._writers:
            self._write_pending(name)
        while self._writers:
            self._writers.popitem()[1].close()

    def discard(self):
        """Close without caring for the files, then remove them (after a failed write)."""
        while self._writers:
            try:
                self._writers.popitem()[1].close()
            except OSError:
                pass  # the file goes anyway
        for path in self.paths.values():
            path.unlink(missing_ok=True)

    def _write_pending(self, name: str):
        blocks = self._pending[name]
        if not blocks:
            return
        writer = self._writers[name]
        table = pa.Table.from_arrays([pa.array(np.concatenate([b[c] for b in blocks]), type=field.type)
                                      for c, field in zip(writer.schema.names, writer.schema)],
                                     schema=writer.schema)
        self._pending[name] = []
        self._pending_rows[name] = 0
        writer.write_table(table, row_group_size=len(table))


def read_table(path: Path) -> dict[str, np.ndarray]:
    """A Parquet file's columns as numpy arrays."""
    table = pq.read_table(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}
