"""`usv-swarm study`: the stress families, the study on a real Dask LocalCluster, resuming, bad specs."""

import csv
import json
import subprocess
import sys

import pytest
import tomli_w

from conftest import PROJECT_ROOT
from usv_swarm.scenario import load_scenario, scenario_to_dict
from usv_swarm.study.families import FAMILIES, SCENARIOS, family_document, family_scenario

TINY = """\
[study]
families = ["jittered_starts", "other_hulls"]
runs = 2
seed_base = 7
duration_s = 1.0

[controller]
safety_filter = "off"
"""


def run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "usv_swarm", *args], capture_output=True, text=True,
                          cwd=PROJECT_ROOT, timeout=timeout)


@pytest.mark.parametrize("family", FAMILIES)
def test_each_family_gives_loadable_scenarios_reproducible_by_seed(family):
    first = family_document(family, 3)
    assert tomli_w.dumps(first) == tomli_w.dumps(family_document(family, 3))
    assert tomli_w.dumps(first) != tomli_w.dumps(family_document(family, 4))
    scenario = family_scenario(family, 3, duration_s=2.0, controller={"safety_filter": "off"})
    assert scenario.run.seed == 3 and scenario.run.duration_s == 2.0
    assert scenario.controller.safety_filter == "off"
    assert scenario_to_dict(scenario) == scenario_to_dict(family_scenario(family, 3, duration_s=2.0,
                                                                          controller={"safety_filter": "off"}))


def test_n_usvs_spans_6_to_48_and_other_hulls_flies_the_otter():
    sizes = {len(family_scenario("n_usvs", seed).usvs) for seed in range(40)}
    assert min(sizes) >= 6 and max(sizes) <= 48 and len(sizes) > 10
    assert {h.fmu for h in family_scenario("other_hulls", 1).hulls.values()} == {"builtin:otter"}


def test_jittered_starts_draws_the_starts_of_the_safety_stress_files():
    for seed in (1, 2, 3):
        stress = load_scenario(SCENARIOS / f"stress_sim1_jitter_seed{seed}.toml")
        assert family_scenario("jittered_starts", seed).initial_states().tolist() == stress.initial_states().tolist()


def _table(out):
    with open(out / "study.csv", newline="", encoding="utf-8") as f:
        return {row["family"]: row for row in csv.DictReader(f)}


def test_a_tiny_study_writes_its_table_and_resumes_with_the_missing_runs_only(tmp_path):
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY, encoding="utf-8")
    out = tmp_path / "study"
    proc = run_cli("study", str(spec), "--out", str(out), "--workers", "2")
    assert proc.returncode == 0, proc.stderr
    assert "0 of 4 runs already finished, running 4" in proc.stderr
    table = _table(out)
    assert {f: (row["runs"], row["runs_planned"]) for f, row in table.items()} == {
        "jittered_starts": ("2", "2"), "other_hulls": ("2", "2")}
    assert table["other_hulls"]["usv_safe_radius_m"] == "2.0"
    assert "| jittered_starts | 2/2 |" in (out / "study.md").read_text(encoding="utf-8")
    assert (out / "plots" / "study.png").stat().st_size > 0
    folders = sorted(p.parent for p in out.glob("*/seed*/metrics.json"))
    assert [f"{p.parent.name}/{p.name}" for p in folders] == [
        "jittered_starts/seed7", "jittered_starts/seed8", "other_hulls/seed7", "other_hulls/seed8"]
    assert "safety_filter = \"off\"" in (folders[0] / "scenario.toml").read_text(encoding="utf-8")

    # An interrupted study: one run lost its metrics, one was cut off while running (its
    # metrics say so), and a worker left a half-written run beside its place.
    (folders[0] / "metrics.json").unlink()
    cut = json.loads((folders[2] / "metrics.json").read_text(encoding="utf-8"))
    (folders[2] / "metrics.json").write_text(json.dumps({**cut, "complete": False,
                                                         "incomplete_reason": "running"}), encoding="utf-8")
    (out / "other_hulls" / ".seed8.tmp-dead").mkdir()
    before = {p: (p / "metrics.json").stat().st_mtime_ns for p in (folders[1], folders[3])}
    proc = run_cli("study", str(spec), "--out", str(out), "--workers", "2")
    assert proc.returncode == 0, proc.stderr
    assert "2 of 4 runs already finished, running 2" in proc.stderr
    assert {p: (p / "metrics.json").stat().st_mtime_ns for p in before} == before
    for redone in (folders[0], folders[2]):
        assert json.loads((redone / "metrics.json").read_text(encoding="utf-8"))["complete"] is True
    assert not list(out.glob("*/.seed*"))
    assert {f: row["runs"] for f, row in _table(out).items()} == {"jittered_starts": "2", "other_hulls": "2"}

    # Other settings into the same folder would mix runs of two studies.
    spec.write_text(TINY.replace('"off"', '"braking_barrier"'), encoding="utf-8")
    proc = run_cli("study", str(spec), "--out", str(out), "--quiet")
    assert proc.returncode == 2 and "use another --out" in proc.stderr, proc.stderr


@pytest.mark.parametrize("text, message", [
    ("[study]\nfamilies = ['jittered_starts']\nruns = 0\n", "study.runs = 0: expected an integer >= 1"),
    ("[study]\nfamilies = ['jittered_starts', 'typo']\nruns = 2\n", "study.families[1] = 'typo': unknown family"),
    ("[study]\nfamilies = ['jittered_starts']\nruns = 2\nrun = 3\n", "study.run = 3: unknown key"),
    ("[study]\nfamilies = ['jittered_starts']\nruns = 2\nduration_s = -1.0\n", "study.duration_s = -1.0"),
    ("[study]\nfamilies = ['jittered_starts']\nruns = 2\n[controller]\nsafety_filter = 'of'\n",
     "safety_filter must be one of 'braking_barrier', 'off', got 'of'"),
    ("[study]\nfamilies = ['jittered_starts']\nruns = 2\nduration_s = 1.001\n[controller]\n", "run.duration_s"),
])
def test_a_bad_spec_exits_2_naming_the_file_field_and_value(tmp_path, text, message):
    spec = tmp_path / "bad.toml"
    spec.write_text(text, encoding="utf-8")
    proc = run_cli("study", str(spec), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"usv-swarm: {spec}" in proc.stderr and message in proc.stderr
    assert not (tmp_path / "out").exists()


def test_a_study_runs_on_a_given_scheduler(tmp_path):
    from dask.distributed import LocalCluster

    spec = tmp_path / "one.toml"
    spec.write_text(TINY.replace('"jittered_starts", "other_hulls"', '"ship_crossings"').replace("runs = 2", "runs = 1"),
                    encoding="utf-8")
    # Thread workers in this process: the scheduler is what is under test, not the workers' kind.
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                      dashboard_address=None) as cluster:
        proc = run_cli("study", str(spec), "--out", str(tmp_path / "out"), "--scheduler", cluster.scheduler_address)
        assert proc.returncode == 0, proc.stderr
        assert any(prefix.startswith("ship_crossings") for prefix in cluster.scheduler.task_prefixes)
    assert _table(tmp_path / "out")["ship_crossings"]["runs"] == "1"


def test_an_unreachable_scheduler_exits_2(tmp_path):
    spec = tmp_path / "one.toml"
    spec.write_text(TINY, encoding="utf-8")
    proc = run_cli("study", str(spec), "--out", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9")
    assert proc.returncode == 2, proc.stderr
    assert "--scheduler tcp://127.0.0.1:9: cannot connect" in proc.stderr and "Traceback" not in proc.stderr
