"""The in-process run's writer process: the writer's bytes, and what is left when either side dies."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import PROJECT_ROOT
from test_results_blocks import assert_same_results, feed, random_steps, without_wall_time
from usv_swarm.results import ResultsWriteError, ResultsWriter
from usv_swarm.results.mcap import foxglove_output
from usv_swarm.results.process import ResultsProcess, can_fork

pytestmark = pytest.mark.skipif(not can_fork(), reason="the writer process needs fork (Linux)")

DOC = {"run": {"name": "x"}, "usv": [{"id": k} for k in range(1, 8)]}


def _steps():
    rng = np.random.default_rng(5)
    steps = random_steps(rng, 7, 3, 700) + random_steps(rng, 7, 2, 300)
    for s in steps[700:]:
        s["t"] += 700 * 0.13
    return steps


def _write(writer, steps):
    feed_rng = np.random.default_rng(9)
    with writer:
        feed(writer, steps[:700], tuple(range(1, 8)), (1, 2, 3), feed_rng)
        feed(writer, steps[700:], tuple(range(1, 8)), (1, 2), feed_rng)
        assert writer.recorded_steps == len(steps)  # sent and held, whichever side measures them
        return writer.finish(mode="test")


def test_the_writer_process_writes_the_writers_bytes(tmp_path):
    steps = _steps()
    mcap = foxglove_output("on", None, 7000, "printed")
    own = _write(ResultsWriter(tmp_path / "own", DOC, 4.0, parquet=True, foxglove=mcap), steps)
    child = _write(ResultsProcess(tmp_path / "child", DOC, 4.0, parquet=True, foxglove=mcap), steps)
    assert without_wall_time(own) == without_wall_time(child)
    assert "run.mcap" in assert_same_results(tmp_path / "own", tmp_path / "child")


def test_a_folder_the_writer_cannot_make_fails_at_the_start(tmp_path):
    (tmp_path / "taken").write_text("a file, not a folder")
    with pytest.raises(ResultsWriteError, match="cannot write the results folder"):
        ResultsProcess(tmp_path / "taken", DOC, 4.0)


def test_a_writer_that_dies_is_reported_and_its_folder_cut_to_its_last_metrics(tmp_path):
    steps = _steps()
    writer = ResultsProcess(tmp_path / "out", DOC, 4.0)
    with pytest.raises(ResultsWriteError, match=r"results writer process ended \(exit code -9\)"):
        with writer:
            feed(writer, steps[:300], tuple(range(1, 8)), (1, 2, 3), np.random.default_rng(1))
            os.kill(writer._process.pid, signal.SIGKILL)
            feed(writer, steps[300:700], tuple(range(1, 8)), (1, 2, 3), np.random.default_rng(2))
            writer.finish()
    doc = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert doc["complete"] is False and "exit code -9" in doc["incomplete_reason"]
    rows = (tmp_path / "out" / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 7 * doc["steps"]


_KILLED_RUN = """
import os, signal, sys
import numpy as np
sys.path.insert(0, sys.argv[2])
from test_results_blocks import feed, random_steps
from usv_swarm.results.process import ResultsProcess
writer = ResultsProcess(sys.argv[1], {"run": {"name": "x"}}, 4.0)
feed(writer, random_steps(np.random.default_rng(5), 7, 3, 500), tuple(range(1, 8)), (1, 2, 3),
     np.random.default_rng(9))
writer._write_block()
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_run_process_killed_leaves_its_folder_marked_incomplete(tmp_path):
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-c", _KILLED_RUN, str(out), str(PROJECT_ROOT / "tests")],
                         cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == -signal.SIGKILL, run.stderr
    deadline = time.monotonic() + 60
    while json.loads((out / "metrics.json").read_text()).get("incomplete_reason") == "running":
        assert time.monotonic() < deadline, "the writer never closed the folder"
        time.sleep(0.1)
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["complete"] is False and doc["incomplete_reason"] == "the run's process ended before the run did"
    assert doc["steps"] == 500
    assert len((out / "trajectory.csv").read_text().splitlines()) == 1 + 7 * 500
