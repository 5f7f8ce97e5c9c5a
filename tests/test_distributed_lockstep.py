"""Lockstep runs over Zenoh, every node its own process: equal to the in-process run, bit for bit."""

import argparse
import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from usv_swarm.distributed import Cluster, DistributedRunError, run_distributed
from usv_swarm.inprocess import run_inprocess
from usv_swarm.scenario import load_scenario

pytestmark = pytest.mark.timeout(120)

RESULT_FILES = ("trajectory.csv", "obstacles.csv", "task_errors.csv", "scenario.toml")


def write_scenario(folder: Path, duration_s: float, *, n_usv: int = 4, step_s: float = 0.01,
                   obstacles: bool = True) -> Path:
    """A short scenario with its own swarm name, so runs of different tests never mix."""
    usvs = "".join(f"[[usv]]\nid = {i + 1}\nx = {45.0 - 12.5 * i}\ny = {160.0 + 8.0 * (i % 3)}\n"
                   f"psi = 0.9093\n" for i in range(n_usv))
    text = (f'[run]\nname = "short"\nswarm = "t{uuid.uuid4().hex[:10]}"\nstep_s = {step_s}\n'
            f"duration_s = {duration_s}\n\n[operator]\nsigma_m2 = 80.0\n"
            "target = [[0.0, 40.0, 180.0], [30.0, 250.0, 450.0]]\n\n" + usvs
            + ("[[obstacle]]\nid = 1\nx = 60.0\ny = 230.0\n[[obstacle]]\nid = 2\n"
               "track = [[0.0, 120.0, 300.0], [10.0, 80.0, 260.0]]\n" if obstacles else ""))
    path = folder / "short.toml"
    path.write_text(text, encoding="utf-8")
    return path


def assert_same_results(a: Path, b: Path):
    for name in RESULT_FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), f"{name} differs between {a} and {b}"


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A 3 s scenario and its in-process results, the reference of the lockstep runs."""
    folder = tmp_path_factory.mktemp("lockstep")
    scenario = load_scenario(write_scenario(folder, 3.0))
    run_inprocess(scenario, folder / "inprocess", progress=False)
    return scenario, folder


@pytest.mark.slow
@pytest.mark.parametrize("plant_nodes", [1, 2])
def test_lockstep_equals_inprocess_bit_for_bit(short_run, plant_nodes):
    from test_results_parquet import assert_parquet_equals_csv

    scenario, folder = short_run
    out = folder / f"lockstep-{plant_nodes}"
    # One of the two runs writes Parquet too: the recorder's, from the same blocks as its CSV.
    parquet = "on" if plant_nodes == 2 else "off"
    metrics = run_distributed(scenario, out, "lockstep",
                              argparse.Namespace(plant_nodes=plant_nodes, quiet=True, parquet=parquet))
    assert metrics["complete"] and metrics["steps"] == scenario.run.n_steps + 1
    assert metrics["mode"] == "lockstep" and metrics["plant_nodes"] == plant_nodes
    assert metrics["dropped_messages"] == 0
    assert_same_results(folder / "inprocess", out)
    assert bool(list(out.glob("*.parquet"))) == (parquet == "on")
    if parquet == "on":
        assert_parquet_equals_csv(out)
    trip = metrics["nodes"]["plant/plant-1"]["round_trip"]
    assert trip["n"] == scenario.run.n_steps + 1 and trip["mean_us"] > 0
    recorder = metrics["nodes"]["recorder/recorder"]
    assert 0 <= recorder["loop_cpu_s"] <= recorder["cpu_s"]


@pytest.mark.slow
def test_lockstep_equals_inprocess_with_the_mean_square_sigma(tmp_path):
    # The recorder recomputes e_h from the states: it must use the scenario's normalisation too.
    path = write_scenario(tmp_path, 1.0)
    path.write_text(path.read_text().replace("sigma_m2 = 80.0", "rms_radius_m = 22.0").replace(
        "[operator]", '[controller]\nsigma_normalisation = "mean_square"\n\n[operator]'))
    scenario = load_scenario(path)
    assert scenario.operator.sigma_m2 == 22.0**2
    run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    metrics = run_distributed(scenario, tmp_path / "lockstep", "lockstep",
                              argparse.Namespace(plant_nodes=1, quiet=True))
    assert metrics["complete"]
    assert_same_results(tmp_path / "inprocess", tmp_path / "lockstep")


@pytest.mark.slow
def test_eighty_usvs_over_two_plant_nodes_equal_inprocess_bit_for_bit(tmp_path):
    # Beyond 64 USVs the controller pairs USVs by a grid and the recorder's metrics take a KD-tree
    # per step: the large-swarm paths, with STATE from two nodes interleaved into one swarm.
    import tomli_w

    from usv_swarm.study.spread import paper_rms_radius_m, sim1_course_document

    doc = sim1_course_document(80, paper_rms_radius_m(80), duration_s=1.0)
    doc["run"]["swarm"] = f"t{uuid.uuid4().hex[:10]}"
    path = tmp_path / "sim1_n80.toml"
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    scenario = load_scenario(path)
    run_inprocess(scenario, tmp_path / "inprocess", progress=False)
    metrics = run_distributed(scenario, tmp_path / "lockstep", "lockstep",
                              argparse.Namespace(plant_nodes=2, quiet=True))
    assert metrics["complete"] and metrics["steps"] == scenario.run.n_steps + 1
    assert metrics["plant_nodes"] == 2 and metrics["dropped_messages"] == 0
    assert_same_results(tmp_path / "inprocess", tmp_path / "lockstep")


@pytest.mark.slow
def test_missing_node_times_out_naming_it(tmp_path):
    scenario_path = write_scenario(tmp_path, 1.0)
    with Cluster(scenario_path, "lockstep", tmp_path / "logs", options=["--start-timeout", "1.5"]) as cluster:
        controller = cluster.add("controller", "controller")
        plant = cluster.add("plant", "plant-1", "--usv", "1,2,3")
        cluster.add("operator", "operator")
        assert cluster.wait(30), "nodes did not give up"
    assert controller.proc.returncode == 3 and plant.proc.returncode == 3
    reason = controller.last_error()
    assert "timed out after 1.5 s" in reason
    assert "missing recorder node (no liveliness token on usv/" in reason
    assert "USV 4 (no plant node hosts it)" in reason
    assert "ended the run: timed out" in plant.last_error() and "recorder node" in plant.last_error()


@pytest.mark.slow
def test_run_that_cannot_start_raises_with_the_reason(tmp_path, monkeypatch):
    scenario = load_scenario(write_scenario(tmp_path, 1.0))
    monkeypatch.setattr("usv_swarm.distributed.split_usvs", lambda ids, n: [list(ids)[:-1]])
    with pytest.raises(DistributedRunError, match=r"USV 4 \(no plant node hosts it\)"):
        run_distributed(scenario, tmp_path / "out", "lockstep",
                        argparse.Namespace(quiet=True, connect=[], listen=[], zenoh_config=None,
                                           plant_nodes=1, stale_periods=None, start_timeout=2.0))


@pytest.mark.slow
def test_ctrl_c_leaves_no_process_behind(tmp_path):
    scenario_path = write_scenario(tmp_path, 30.0)
    out = tmp_path / "out"
    # A shell without job control starts background commands (CI's, nohup's) with SIGINT ignored,
    # and Python keeps an ignored SIGINT ignored: the run then went on to its end and exited 0, 30 s
    # later, which is what two CI runs saw. A terminal's Ctrl-C finds the default handler.
    code = ("import argparse, signal, sys\n"
            "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "from usv_swarm.scenario import load_scenario\n"
            "from usv_swarm.distributed import run_distributed\n"
            f"run_distributed(load_scenario({str(scenario_path)!r}), {str(out)!r}, 'realtime', "
            "argparse.Namespace(quiet=False))\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.DEVNULL,
                              cwd=Path(__file__).resolve().parent.parent)
    # The recorder writes metrics.json when the run has started (after 'go').
    assert wait_for(lambda: (out / "metrics.json").is_file(), 60), "the run did not start"
    parent.send_signal(2)
    parent.communicate(timeout=60)
    assert parent.returncode != 0
    # Every node's command line names the scenario file.
    leftovers = [p for p in Path("/proc").iterdir() if p.name.isdigit() and _cmdline_mentions(p, str(scenario_path))]
    assert leftovers == [], "node processes left behind"
    metrics = json.loads((out / "metrics.json").read_text())
    # Ctrl-C is said as such: the launcher hands its SIGINT on before any SIGTERM.
    assert metrics["complete"] is False and "interrupted (SIGINT, Ctrl-C)" in metrics["incomplete_reason"]


def wait_for(condition, timeout_s: float, poll_s: float = 0.05) -> bool:
    """Poll a condition on files another process writes, until it holds or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


def _cmdline_mentions(proc: Path, text: str) -> bool:
    try:
        return text in (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
