"""The command line: build-fmu, and clear errors instead of tracebacks."""

import json
import subprocess
import sys

import pytest
from fmpy.validation import validate_fmu

from conftest import PROJECT_ROOT
from test_distributed_lockstep import write_scenario


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "usv_swarm", *args], capture_output=True, text=True,
                          cwd=PROJECT_ROOT, timeout=timeout)


def test_build_fmu_writes_a_valid_fmu_into_the_given_folder(tmp_path):
    proc = run_cli("build-fmu", "--out", str(tmp_path / "fmus"))
    assert proc.returncode == 0, proc.stderr
    fmu = tmp_path / "fmus" / "usv3dof.fmu"
    assert proc.stdout.strip() == str(fmu)
    assert validate_fmu(str(fmu)) == []


def test_plot_of_a_folder_without_results_is_a_clear_error(tmp_path):
    proc = run_cli("plot", str(tmp_path))
    assert proc.returncode == 2
    assert f"{tmp_path}: not a results folder (missing scenario.toml" in proc.stderr
    assert "Traceback" not in proc.stderr


def assert_refused(proc, message: str, code: int = 2):
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr
    assert message in proc.stderr


def test_build_fmu_of_an_unknown_model_lists_the_available_ones(tmp_path):
    proc = run_cli("build-fmu", "--model", "nope", "--out", str(tmp_path))
    assert_refused(proc, "no model 'nope': ")
    assert "available models: otter, usv3dof, " in proc.stderr


def test_a_folder_given_as_the_scenario_is_a_clear_error(tmp_path):
    assert_refused(run_cli("run", str(tmp_path)), f"usv-swarm: {tmp_path}: 1 problem(s) in the scenario:\n"
                                                   "  - is a folder, not a scenario file")


def test_more_plant_nodes_than_usvs_is_refused_naming_both(tmp_path):
    proc = run_cli("run", str(PROJECT_ROOT / "scenarios" / "paper_sim1_static_obstacles.toml"),
                   "--plant-nodes", "7", "--out", str(tmp_path / "out"))
    assert_refused(proc, "--plant-nodes 7: must be between 1 and 6, the number of USVs plant nodes serve in ")
    assert not (tmp_path / "out").exists()


def test_an_unwritable_results_folder_is_refused_before_the_run(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a read-only tmpfs here (needs root)")
    try:
        proc = run_cli("run", str(PROJECT_ROOT / "scenarios" / "paper_sim1_static_obstacles.toml"),
                       "--mode", "inprocess", "--out", str(ro / "out"))
    finally:
        subprocess.run(["umount", "-l", str(ro)], check=True)
    assert_refused(proc, f"--out {ro / 'out'}: cannot write the results folder there: Read-only file system")


def test_an_absurdly_long_run_is_refused_with_its_estimate_unless_confirmed(tmp_path):
    from usv_swarm.scenario.preflight import check_run_length
    from usv_swarm.scenario import load_scenario

    path = write_scenario(tmp_path, 2.0, step_s=1e-9)
    proc = run_cli("run", str(path), "--mode", "inprocess", "--out", str(tmp_path / "out"))
    assert_refused(proc, f"{path}: run.step_s = 1e-09 s over run.duration_s = 2.0 s is 2,000,000,000 steps, "
                         "about 2.22 TB of results and 7.01 days of wall time (inprocess); runs of more than "
                         "1,000,000 steps or 1 GB of results need --long-run")
    assert not (tmp_path / "out").exists()
    estimate = check_run_length(load_scenario(path), "realtime", long_run=True)
    assert estimate.steps == 2 * 10**9 and estimate.wall_s == 2.0


def test_a_results_folder_of_an_earlier_run_is_refused_then_replaced_whole_with_overwrite(tmp_path):
    path = write_scenario(tmp_path, 0.5, obstacles=False)
    out = tmp_path / "out"
    (out / "plots").mkdir(parents=True)
    (out / "plots" / "old.png").write_bytes(b"old")
    (out / "metrics.json").write_text('{"steps": 9}')
    proc = run_cli("run", str(path), "--mode", "inprocess", "--out", str(out), "--no-plots")
    assert_refused(proc, f"--out {out}: holds an earlier run's files (metrics.json, plots); give --overwrite "
                         "to replace it whole, or another --out")
    assert (out / "plots" / "old.png").exists()
    proc = run_cli("run", str(path), "--mode", "inprocess", "--out", str(out), "--no-plots", "--overwrite")
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "obstacles.csv", "run.mcap", "scenario.toml",
                                                      "task_errors.csv", "trajectory.csv"]
    assert json.loads((out / "metrics.json").read_text())["steps"] == 51
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "short.toml"]  # no staging folder left


@pytest.mark.slow
def test_overwrite_keeps_the_earlier_results_when_the_new_run_does_not_start(tmp_path):
    path = write_scenario(tmp_path, 0.5, obstacles=False)
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text('{"steps": 9}')
    proc = run_cli("run", str(path), "--out", str(out), "--overwrite", "--start-timeout", "0.001", "--quiet")
    assert_refused(proc, "the run did not start", code=3)
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json"]
    assert json.loads((out / "metrics.json").read_text()) == {"steps": 9}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "short.toml"]
