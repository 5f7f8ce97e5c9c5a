"""Values a person types that make no sense are refused with the option or field and the value:
timeouts and stale periods at argument parsing, absurd teleop commands at the operator node."""

import json

import pytest

from test_cli import run_cli
from test_distributed_faults import TELEOP_RUN_S, Observer, run_teleop
from test_distributed_lockstep import write_scenario
from usv_swarm.distributed import Cluster, start_run, supervise
from usv_swarm.scenario import load_scenario
from usv_swarm.nodes.teleop_limits import check_teleop_command


@pytest.mark.parametrize("option, value, says", [
    ("--input-timeout", "-1", "must be finite and > 0 s, got '-1'"),
    ("--start-timeout", "0", "must be finite and > 0 s, got '0'"),
    ("--input-timeout", "nan", "must be finite and > 0 s, got 'nan'"),
    ("--start-timeout", "inf", "must be finite and > 0 s, got 'inf'"),
    ("--input-timeout", "soon", "expected a number of seconds, got 'soon'"),
    ("--stale-periods", "0", "must be >= 1, got '0'"),
    ("--stale-periods", "-3", "must be >= 1, got '-3'"),
])
@pytest.mark.parametrize("command", [("run",), ("node", "plant", "--scenario")])
def test_non_positive_or_non_finite_timings_are_refused_at_parsing(tmp_path, command, option, value, says):
    proc = run_cli(*command, str(tmp_path / "s.toml"), option, value)
    assert proc.returncode == 2
    assert f"argument {option}: {says}" in proc.stderr and "Traceback" not in proc.stderr


def test_teleop_limits_name_every_field_out_of_range():
    assert check_teleop_command(90.0, -310.0, 60.0) == (90.0, -310.0, 60.0)
    with pytest.raises(ValueError, match=r"^x = 1e\+308 m: must be finite and within \+-1e\+06 m; "
                                         r"sigma = 0.0 m\^2: must be finite, > 0 and <= 1e\+08 m\^2$"):
        check_teleop_command(1e308, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"^y = nan m"):
        check_teleop_command(0.0, float("nan"), 1.0)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_operator_refuses_an_absurd_teleop_command_and_the_run_goes_on(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path, TELEOP_RUN_S, obstacles=False))
    out = tmp_path / "out"
    with Cluster(scenario.source, "realtime", out / "logs") as cluster:
        recorder = start_run(cluster, scenario, out, progress=False)
        with Observer(cluster, scenario.run.swarm) as watch:
            watch.wait_progress(100)
            teleop = run_teleop("--run-id", cluster.run_id, "--center", "1e308", "0", "--sigma", "60")
            failed = supervise(cluster, recorder, scenario.run.n_steps, progress=False)
    assert teleop.returncode == 3
    assert "refused" in teleop.stderr and "x = 1e+308 m: must be finite and within +-1e+06 m" in teleop.stderr
    assert failed == []
    metrics = json.loads((out / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert metrics["complete"] and "non_finite" not in metrics
