"""The command line: build-fmu, and clear errors instead of tracebacks."""

import subprocess
import sys

from fmpy.validation import validate_fmu

from conftest import PROJECT_ROOT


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
