"""Where a run's results are written: the results folder and everything in it.

`usv_swarm.results.writer` writes a folder (`ResultsWriter`: trajectory.csv, obstacles.csv,
task_errors.csv, metrics.json, scenario.toml) from steps recorded one by one or in blocks
(`steps`, `block`), on a thread (`background`) or in a process of its own (`process`), with the
run's metrics (`metrics`), Parquet beside the CSV (`parquet`), run.mcap and the live Foxglove view
(`mcap`, `foxglove_encoding`); `plots` draws the figures. docs/scenarios.md lists the files.

The names below load on first use: the command line's --help reads the Parquet and MCAP options'
limits, which must not import pyarrow and the Foxglove SDK for that.
"""

from __future__ import annotations

import importlib

__all__ = ["CSV_FILES", "ResultsWriteError", "ResultsWriter", "close_abandoned", "metrics_json", "write_metrics"]


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module("usv_swarm.results.writer"), name)
    raise AttributeError(f"module 'usv_swarm.results' has no attribute {name!r}")
