"""Results that survive failures: a full disk (a real small tmpfs), a writer that dies, non-finite figures.

A full disk must leave a consistent partial result: every CSV file cut at a row
boundary, holding exactly the steps metrics.json counts, marked incomplete with
the reason; metrics.json is strict JSON whatever the figures are.
"""

import csv
import json
import math
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest

from test_cli import run_cli
from test_distributed_lockstep import write_scenario
from usv_swarm.results import CSV_FILES, ResultsWriter, close_abandoned, metrics_json

pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def small_disk(tmp_path):
    """A 640 kB tmpfs (root only; skipped elsewhere)."""
    mount = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=640k", "tmpfs", str(mount)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=True)


def assert_consistent_incomplete(out: Path, reason_part: str):
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["complete"] is False and reason_part in metrics["incomplete_reason"]
    steps = metrics["steps"]
    assert steps > 0
    usvs = {row["usv"] for row in csv.DictReader((out / "trajectory.csv").open())}
    for name in CSV_FILES:
        text = (out / name).read_text(encoding="utf-8")
        assert len(text.encode()) == metrics["file_bytes"][name]
        assert text.endswith("\n"), f"{name} ends in a cut-off row"
        rows = list(csv.reader(text.splitlines()))
        assert all(len(r) == len(rows[0]) for r in rows), f"{name} has a cut-off row"
        times = sorted({r[0] for r in rows[1:]}, key=float)
        if name != "obstacles.csv":
            assert len(times) == steps
        if name == "trajectory.csv":
            assert len(rows) - 1 == steps * len(usvs)
    assert not (out / ".reserve").exists()
    return metrics


@pytest.mark.parametrize("parquet", ["off", "on"])
def test_inprocess_run_on_a_full_disk_exits_3_with_a_consistent_incomplete_result(tmp_path, small_disk, parquet):
    scenario = write_scenario(tmp_path, 20.0, n_usv=4)
    out = small_disk / "out"
    proc = run_cli("run", str(scenario), "--mode", "inprocess", "--out", str(out), "--no-plots", "--quiet",
                   "--parquet", parquet)
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"usv-swarm: {out}: writing the results failed at t = " in proc.stderr
    assert "No space left on device" in proc.stderr
    assert_consistent_incomplete(out, "No space left on device")
    assert not list(out.glob("*.parquet"))


@pytest.mark.slow
def test_recorder_node_on_a_full_disk_ends_the_run_with_a_consistent_incomplete_result(tmp_path, small_disk):
    scenario = write_scenario(tmp_path, 20.0, n_usv=4)
    out = small_disk / "out"
    proc = run_cli("run", str(scenario), "--mode", "lockstep", "--out", str(out), "--no-plots", "--quiet")
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr
    metrics = assert_consistent_incomplete(out, "No space left on device")
    assert metrics["steps"] < 2001


def test_a_writer_that_cannot_start_leaves_nothing(small_disk):
    (small_disk / "filler").write_bytes(bytes(600 * 1024))
    with pytest.raises(Exception, match=r"cannot write the results folder .*No space left on device.*nothing written"):
        ResultsWriter(small_disk / "out", {"run": {"name": "x" * 200_000}}, 10.0)
    assert list((small_disk / "out").iterdir()) == []


def record_steps(writer: ResultsWriter, n: int, start: int = 0):
    states = np.zeros((2, 6))
    states[1, 0] = 20.0
    for k in range(start, start + n):
        writer.record(k * 0.1, [1, 2], states, np.zeros((2, 2)), np.zeros(2), [7], np.array([[50.0, 0.0]]),
                      np.array([5.0]), np.array([8.0]), np.zeros(3), np.zeros(2), np.zeros(2, bool),
                      np.zeros(2, bool))


def test_a_writer_that_died_is_closed_by_cutting_back_to_its_last_flush(tmp_path):
    writer = ResultsWriter(tmp_path, {"run": {"name": "x"}}, 10.0, parquet=True)
    record_steps(writer, 5)
    writer.flush()
    record_steps(writer, 3, start=5)
    for f in writer._files.values():  # rows past the flush reach the disk, as a dying process leaves them
        f.flush()
        f.write("12.5,1,3.")
        f.flush()
    assert (tmp_path / "trajectory.parquet").is_file()  # open, without its footer
    doc = close_abandoned(tmp_path, "recorder killed")
    assert doc["incomplete_reason"] == "recorder killed" and doc["steps"] == 5
    assert_consistent_incomplete(tmp_path, "recorder killed")
    assert not list(tmp_path.glob("*.parquet"))


def test_metrics_json_is_strict_json_with_non_finite_figures_as_null_and_listed(tmp_path):
    text = metrics_json({"steps": 3, "tracking_error_rms_m": math.inf, "final_e_h": [1.0, math.nan, 2.0],
                         "nodes": {"a": {"x": -math.inf}}})
    doc = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in metrics.json"))
    assert doc["tracking_error_rms_m"] is None and doc["final_e_h"] == [1.0, None, 2.0]
    assert doc["non_finite"] == ["tracking_error_rms_m", "final_e_h[1]", "nodes.a.x"]
    # The writer: a target at 1e308 m makes the tracking error overflow to inf.
    with ResultsWriter(tmp_path, {"run": {"name": "x"}}, 10.0) as writer:
        states = np.zeros((2, 6))
        writer.record(0.0, [1, 2], states, np.zeros((2, 2)), np.zeros(2), [], np.zeros((0, 2)), np.zeros(0),
                      np.zeros(0), np.array([1e308, 1e308, 0.0]), np.array([1e308, 1e308]),
                      np.zeros(2, bool), np.zeros(2, bool))
        writer.finish()
    doc = json.loads((tmp_path / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert doc["tracking_error_rms_m"] is None and "tracking_error_rms_m" in doc["non_finite"]
