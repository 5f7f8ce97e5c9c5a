"""Scenario files: the paper's scenarios load; every kind of bad value is named, all at once."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from conftest import PROJECT_ROOT, SCENARIOS
from usv_swarm.scenario import ScenarioError, load_scenario, scenario_to_dict
from usv_swarm.scenario.model import Track

MINIMAL = """
[run]
step_s = 0.01
duration_s = 2.0

[operator]
sigma_m2 = 80.0
target = [[0.0, 0.0, 0.0], [2.0, 10.0, 0.0]]

[[usv]]
id = 1
x = 0.0
y = 20.0

[[usv]]
id = 2
x = 0.0
y = -20.0

[[obstacle]]
id = 1
x = 200.0
y = 0.0
"""


def write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_scenarios_load(path):
    s = load_scenario(path)
    assert len(s.usvs) >= 2 and s.run.n_steps > 0


@pytest.mark.parametrize("table, bad_id", [("usv", -1), ("usv", 2**32), ("obstacle", -3), ("obstacle", 2**32)])
def test_an_id_the_wire_cannot_carry_is_refused_naming_it(tmp_path, table, bad_id):
    # Both ids travel as uint32 (docs/protocol.md): one out of range is refused before the run.
    text = MINIMAL.replace(f"[[{table}]]\nid = 1", f"[[{table}]]\nid = {bad_id}")
    assert str(bad_id) in text
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, text))
    message = str(err.value)
    assert f"{table}[0].id" in message and str(bad_id) in message and "2^32-1" in message


def test_minimal_scenario_defaults_and_track_interpolation(tmp_path):
    s = load_scenario(write(tmp_path, MINIMAL))
    assert s.run.n_steps == 200
    assert s.controller.obstacle_safe_radius_m == s.obstacles[0].radius_safe_m
    X_h, X_h_dot = s.command(1.0)
    assert X_h.tolist() == [5.0, 0.0, 80.0]
    assert X_h_dot.tolist() == [5.0, 0.0, 0.0]
    assert s.command(3.0)[1].tolist() == [0.0, 0.0, 0.0]  # the target holds still after its last point


def test_resolved_scenario_round_trips(tmp_path):
    import tomli_w

    s = load_scenario(write(tmp_path, MINIMAL))
    again = load_scenario(write(tmp_path, tomli_w.dumps(scenario_to_dict(s)), "resolved.toml"))
    assert scenario_to_dict(again) == scenario_to_dict(s)


@pytest.mark.parametrize("normalisation, sigma_m2", [("printed", 20.0**2 / 2), ("mean_square", 20.0**2)])
def test_rms_radius_sets_sigma_d_in_the_controllers_normalisation(tmp_path, normalisation, sigma_m2):
    import tomli_w

    text = MINIMAL.replace("sigma_m2 = 80.0", "rms_radius_m = 20.0").replace(
        "[operator]", f'[controller]\nsigma_normalisation = "{normalisation}"\n\n[operator]')
    s = load_scenario(write(tmp_path, text))
    assert s.operator.rms_radius_m == 20.0 and s.operator.sigma_m2 == sigma_m2
    assert s.command(0.0)[0][2] == sigma_m2
    doc = scenario_to_dict(s)
    assert doc["operator"]["rms_radius_m"] == 20.0 and "sigma_m2" not in doc["operator"]
    assert doc["controller"]["sigma_normalisation"] == normalisation
    again = load_scenario(write(tmp_path, tomli_w.dumps(doc), "resolved.toml"))
    assert again.operator == s.operator and again.controller == s.controller


@pytest.mark.parametrize("edit, fragments", [
    (lambda t: t.replace("sigma_m2 = 80.0", "sigma_m2 = -4.0"), ["operator.sigma_m2 = -4.0", "> 0"]),
    (lambda t: t.replace("[2.0, 10.0, 0.0]", "[0.0, 10.0, 0.0]"),
     ["operator.target[1][0] = 0.0", "must increase"]),
    (lambda t: t.replace("step_s = 0.01", "step_s = 0.01\nstep_size = 0.1"), ["run.step_size", "unknown key"]),
    (lambda t: t.replace("[operator]", "[controller]\nusv_safe_radius_m = 30.0\n\n[operator]"),
     ["usv_safe_radius_m", "30"]),
    (lambda t: t.replace("id = 2", "id = 1"), ["usv[1].id = 1", "duplicate"]),
    (lambda t: t.replace("x = 200.0", "x = 5.0\nradius_safe_m = 30.0\nradius_avoid_m = 60.0"),
     ["usv[0]", "inside its safe radius"]),
    (lambda t: t.replace("duration_s = 2.0", "duration_s = nan"), ["run.duration_s = nan", "finite"]),
    (lambda t: t.replace('y = 20.0', 'y = "north"'), ["usv[0].y = 'north'", "number"]),
    (lambda t: t.replace("sigma_m2 = 80.0", "rms_radius_m = -3.0"), ["operator.rms_radius_m = -3.0", "> 0"]),
    (lambda t: t.replace("sigma_m2 = 80.0", "sigma_m2 = 80.0\nrms_radius_m = 20.0"),
     ["operator.rms_radius_m = 20.0", "either sigma_m2 or rms_radius_m, not both", "sigma_m2 = 80.0"]),
    (lambda t: t.replace("sigma_m2 = 80.0", ""), ["operator.sigma_m2: missing", "rms_radius_m"]),
    (lambda t: t.replace("[operator]", '[controller]\nsigma_normalisation = "1/n"\n\n[operator]'),
     ["sigma_normalisation must be one of", "'1/n'"]),
])
def test_bad_values_are_named(tmp_path, edit, fragments):
    path = write(tmp_path, edit(MINIMAL))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    text = str(info.value)
    assert str(path) in text
    for fragment in fragments:
        assert fragment in text


def test_every_problem_is_reported_at_once(tmp_path):
    text = MINIMAL.replace("sigma_m2 = 80.0", "sigma_m2 = 0.0").replace("id = 2", "id = 1")
    text = text.replace("duration_s = 2.0", "duration_s = 2.0\ncolour = 'red'")
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, text))
    assert len(info.value.problems) == 3


def test_cli_refuses_a_bad_scenario_before_running(tmp_path):
    path = write(tmp_path, MINIMAL.replace("[2.0, 10.0, 0.0]", "[1.0e-3, 10.0, 0.0], [1.0e-3, 0.0, 0.0]"))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "run", str(path), "--mode", "inprocess",
                           "--out", str(out)], capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=120)
    assert proc.returncode == 2
    assert "operator.target[2][0] = 0.001" in proc.stderr and str(path) in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_missing_file_and_broken_toml(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(write(tmp_path, "[run\nstep_s = 1"))


BRIDGE = """
[bridge]
profile = "ardupilot-guided"

[[bridge.links]]
usv = 1
url = "udpout:127.0.0.1:14550"
target_system = 1

[[bridge.links]]
usv = 2
url = "URL2"
target_system = 2
"""


def test_bridge_section_is_part_of_the_scenario(tmp_path):
    s = load_scenario(write(tmp_path, MINIMAL + BRIDGE.replace("URL2", "tcp:127.0.0.1:5760")))
    assert [link.usv for link in s.bridge.links] == [1, 2]
    assert s.bridge.links[1].target_system == 2


def test_bridge_problems_are_reported_with_the_scenario_problems(tmp_path):
    text = (MINIMAL + BRIDGE.replace("URL2", "udp:127.0.0.1:1").replace("usv = 2", "usv = 9")
            ).replace("sigma_m2 = 80.0", "sigma_m2 = -1.0")
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, text))
    text = str(info.value)
    assert "bridge.links[1].url = 'udp:127.0.0.1:1'" in text
    assert "operator.sigma_m2 = -1.0" in text


def test_a_track_position_is_np_interp_to_the_bit_and_its_velocity_the_segments_slope():
    # The run loops ask for it every step in floats; the trajectories were recorded with np.interp.
    rng = np.random.default_rng(5)
    for trial in range(400):
        n = int(rng.integers(1, 8))
        times = np.cumsum(rng.uniform(0.01, 50.0, n)) - rng.uniform(0.0, 30.0)
        xs, ys = rng.normal(0.0, rng.choice([1.0, 1e3, 1e6]), n), rng.normal(0.0, 100.0, n)
        if trial % 7 == 0:
            ys[:] = 5.0  # a flat track
        track = Track(tuple(times.tolist()), tuple(xs.tolist()), tuple(ys.tolist()))
        for t in np.concatenate([rng.uniform(times[0] - 10.0, times[-1] + 10.0, 100), times, [np.nan, np.inf]]):
            expected = [np.interp(t, track.t_s, track.x_m), np.interp(t, track.t_s, track.y_m)]
            np.testing.assert_array_equal(track.position(t), expected, err_msg=f"t = {t!r}, track {track}")
            if n > 1 and times[0] <= t < times[-1]:  # the velocity's segment, as np.searchsorted found it
                k = int(np.searchsorted(times, t, side="right")) - 1
                dt = times[k + 1] - times[k]
                slope = [(xs[k + 1] - xs[k]) / dt, (ys[k + 1] - ys[k]) / dt]
                np.testing.assert_array_equal(track.velocity(t), slope, err_msg=f"t = {t!r}, track {track}")


def _written_back(scenario, folder):
    import tomli_w

    path = folder / f"{scenario.run.name}-again.toml"
    path.write_bytes(tomli_w.dumps(scenario_to_dict(scenario)).encode())
    return load_scenario(path)


def _same_scenario(a, b):
    """The same scenario whatever file it came from: its document and what it runs on, sources aside."""
    assert scenario_to_dict(a) == scenario_to_dict(b)
    assert a.usvs == b.usvs and a.obstacles == b.obstacles and a.environment == b.environment
    assert a.controller == b.controller and a.geo == b.geo
    strip = (lambda c: None if c is None else dataclasses.replace(c, source="", signing_key_file=c.signing_key_file
                                                                   and c.signing_key_file.resolve()))
    assert strip(a.bridge) == strip(b.bridge)


@pytest.mark.parametrize("path", sorted((PROJECT_ROOT / "scenarios").glob("*.toml")), ids=lambda p: p.name)
def test_every_scenario_written_back_and_read_again_is_the_same_scenario(tmp_path, path):
    scenario = load_scenario(path)
    _same_scenario(scenario, _written_back(scenario, tmp_path))


@pytest.mark.parametrize("family", ["jittered_starts", "ship_crossings", "n_usvs", "other_hulls"])
@pytest.mark.parametrize("seed", [1, 7])
def test_every_generated_study_scenario_written_back_is_the_same_scenario(tmp_path, family, seed):
    from usv_swarm.study.families import family_scenario

    scenario = family_scenario(family, seed)
    _same_scenario(scenario, _written_back(scenario, tmp_path))


def test_a_scenario_with_mavlink_plants_and_a_bridge_keeps_both_when_written_back(tmp_path):
    """`plant = "mavlink"` and `[bridge]` were dropped: the scenario read again had no boats and no links."""
    key = tmp_path / "keys" / "signing.key"
    key.parent.mkdir()
    key.write_bytes(bytes(range(32)))
    text = ('[run]\nname = "hil"\nswarm = "hil"\nstep_s = 0.05\nduration_s = 2.0\n'
            "[geo]\norigin = [63.4, 10.4]\n[operator]\nsigma_m2 = 80.0\ntarget = [[0.0, 0.0, 0.0]]\n"
            '[[usv]]\nid = 1\nx = 0.0\ny = 0.0\npsi = 0.0\nplant = "mavlink"\n'
            "[[usv]]\nid = 2\nx = 20.0\ny = 0.0\npsi = 0.0\n"
            '[bridge]\nprofile = "ardupilot-guided"\nsigning_key_file = "keys/signing.key"\n'
            '[[bridge.links]]\nusv = 1\nurl = "udpout:127.0.0.1:14550"\ntarget_system = 1\n')
    (tmp_path / "hil.toml").write_text(text, encoding="utf-8")
    scenario = load_scenario(tmp_path / "hil.toml")
    elsewhere = tmp_path / "results"
    elsewhere.mkdir()
    again = _written_back(scenario, elsewhere)
    assert again.mavlink_usv_ids == (1,) and again.bridge is not None
    assert again.bridge.signing_key_file.resolve() == key.resolve()
    _same_scenario(scenario, again)
