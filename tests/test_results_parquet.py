"""The Parquet copy of the results: the CSV files' rows column by column, read by `usv-swarm plot`."""

import csv

import numpy as np
import pyarrow.parquet as pq
import pytest

from test_cli import run_cli
from test_distributed_lockstep import write_scenario
from usv_swarm.results import parquet as results_parquet
from usv_swarm.inprocess import run_inprocess
from usv_swarm.results.plots import plot_results
from usv_swarm.results.block import CSV_COLUMNS
from usv_swarm.results.options import AUTO_MIN_TRAJECTORY_ROWS, wants_parquet
from usv_swarm.scenario import load_scenario

PLOTS = {"paths.png", "task_errors.png", "yaw_error_usv1.png", "thrust_usv1.png", "yaw_moment_usv1.png"}


def assert_parquet_equals_csv(folder):
    """Every Parquet file holds its CSV file's rows: same columns, ids as int64, floats bit for bit."""
    for name, columns in CSV_COLUMNS.items():
        table = pq.read_table(folder / results_parquet.parquet_name(name))
        assert table.column_names == list(columns)
        with open(folder / name, newline="") as f:
            rows = list(csv.reader(f))
        assert tuple(rows[0]) == columns and table.num_rows == len(rows) - 1
        for j, column in enumerate(columns):
            values = table.column(column).to_numpy()
            if column in ("usv", "obstacle"):
                assert values.dtype == np.int64
                assert values.tolist() == [int(r[j]) for r in rows[1:]], (name, column)
            else:
                assert values.dtype == np.float64
                assert [repr(v) for v in values.tolist()] == [r[j] for r in rows[1:]], (name, column)


@pytest.fixture(scope="module")
def parquet_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("parquet")
    scenario = load_scenario(write_scenario(folder, 3.0))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(results_parquet, "ROW_GROUP_ROWS", 500)  # several row groups in a short run
        run_inprocess(scenario, folder / "out", progress=False, parquet="on")
    return folder / "out"


def test_parquet_holds_the_csv_rows_in_row_groups(parquet_run):
    assert_parquet_equals_csv(parquet_run)
    assert pq.ParquetFile(parquet_run / "trajectory.parquet").num_row_groups > 1


def copy_of(folder, to, suffixes):
    to.mkdir()
    for path in folder.iterdir():
        if path.suffix in suffixes:
            (to / path.name).write_bytes(path.read_bytes())
    return to


def test_plot_reads_a_folder_with_parquet_only_and_draws_what_the_csv_give(parquet_run, tmp_path):
    only_parquet = copy_of(parquet_run, tmp_path / "parquet", (".parquet", ".toml"))
    only_csv = copy_of(parquet_run, tmp_path / "csv", (".csv", ".toml"))
    proc = run_cli("plot", str(only_parquet))
    assert proc.returncode == 0, proc.stderr
    plot_results(only_csv)
    assert {p.name for p in (only_parquet / "plots").iterdir()} == PLOTS
    for name in PLOTS:
        assert (only_parquet / "plots" / name).read_bytes() == (only_csv / "plots" / name).read_bytes(), name


def test_plot_names_a_parquet_file_it_cannot_read(parquet_run, tmp_path):
    broken = copy_of(parquet_run, tmp_path / "broken", (".parquet", ".csv", ".toml"))
    (broken / "task_errors.parquet").write_bytes(b"PAR1 not really")
    proc = run_cli("plot", str(broken))
    assert proc.returncode == 2
    assert f"{broken / 'task_errors.parquet'}: cannot be read as a results table" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_auto_writes_parquet_for_large_runs_only():
    assert not wants_parquet("auto", AUTO_MIN_TRAJECTORY_ROWS - 1)
    assert wants_parquet("auto", AUTO_MIN_TRAJECTORY_ROWS)
    assert wants_parquet("on", 1) and not wants_parquet("off", 10**9)
    with pytest.raises(ValueError, match="--parquet 'yes': expected one of auto, on, off"):
        wants_parquet("yes", 1)


def test_run_refuses_an_unknown_parquet_choice(tmp_path):
    proc = run_cli("run", str(write_scenario(tmp_path, 0.1)), "--parquet", "always", "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and "invalid choice: 'always'" in proc.stderr
