"""Results gathered in blocks equal results taken step by step: metrics.json's figures and the CSV bytes.

The references are the row-by-row code the blocks replaced: a KD-tree and a distance matrix
per step for the metrics, a repr per value for the CSV text. Random data, random block
boundaries, with obstacles and without, coincident USVs, values of every magnitude.
"""

import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from usv_swarm.results import block as results_block
from usv_swarm.results import ResultsWriter
from usv_swarm.results.steps import MetricsOnly
from usv_swarm.results.metrics import ALL_PAIRS_MAX_USVS, SETTLED_AFTER_S, nearest_separation_m


def reference_metrics(steps, r_safe) -> dict:
    """metrics.json's figures computed one step at a time, the way the recorder did before blocks."""
    m = dict(steps=0, min_separation_m=math.inf, separation_violations=0, min_obstacle_distance_m=math.inf,
             min_obstacle_clearance_m=math.inf, clearance_violations=0, sq=0.0, sq_settled=0.0, n_settled=0,
             max_err=0.0, max_err_settled=0.0, sat_u=0, sat_r=0, usv_steps=0, interventions=0,
             intervention_steps=0, unavoidable=0, unavoidable_steps=0, first=None, evasions=0, evasion_steps=0,
             late=0)
    for s in steps:
        p, obs, safe = s["states"][:, :2], s["obstacle_positions"], s["obstacle_safe_radius_m"]
        active, with_usv, with_obstacle, evading, late = s["safety"]
        m["evasions"] += int(np.count_nonzero(evading))
        m["evasion_steps"] += bool(evading.any())
        m["late"] += int(np.count_nonzero(late))
        m["interventions"] += int(np.count_nonzero(active))
        m["intervention_steps"] += bool(active.any())
        unavoidable = with_usv | with_obstacle
        m["unavoidable"] += int(np.count_nonzero(unavoidable))
        m["unavoidable_steps"] += bool(unavoidable.any())
        if m["first"] is None and unavoidable.any():
            m["first"] = (s["t"], m["steps"], int(np.flatnonzero(unavoidable)[0]))
        m["steps"] += 1
        if len(p) >= 2:
            sep = float(cKDTree(p).query(p, k=2)[0][:, 1].min())
            m["min_separation_m"] = min(m["min_separation_m"], sep)
            m["separation_violations"] += sep < r_safe
        if len(obs):
            d = np.linalg.norm(p[:, None, :] - obs[None, :, :], axis=2)
            m["min_obstacle_distance_m"] = min(m["min_obstacle_distance_m"], float(d.min()))
            clearance = float((d - safe[None, :]).min())
            m["min_obstacle_clearance_m"] = min(m["min_obstacle_clearance_m"], clearance)
            m["clearance_violations"] += clearance < 0.0
        err = float(np.hypot(*(p.mean(axis=0) - s["target"])))
        m["sq"] += err * err
        m["max_err"] = max(m["max_err"], err)
        if s["t"] >= SETTLED_AFTER_S:
            m["sq_settled"] += err * err
            m["n_settled"] += 1
            m["max_err_settled"] = max(m["max_err_settled"], err)
        m["sat_u"] += int(np.count_nonzero(s["saturated_u"]))
        m["sat_r"] += int(np.count_nonzero(s["saturated_r"]))
        m["usv_steps"] += len(p)
    return m


def reference_csv(steps, usv_ids, obstacle_ids) -> dict[str, str]:
    def fmt(values):
        return ",".join(repr(float(v)) for v in values)

    text = {name: ",".join(cols) + "\n" for name, cols in results_block.CSV_COLUMNS.items()}
    for s in steps:
        t = s["t"]
        text["trajectory.csv"] += "".join(
            f"{t!r},{int(uid)},{fmt(s['states'][i])},{fmt(s['tau'][i])},{float(s['psi_err'][i])!r}\n"
            for i, uid in enumerate(usv_ids))
        text["obstacles.csv"] += "".join(
            f"{t!r},{int(oid)},{fmt(s['obstacle_positions'][j])},{float(s['obstacle_safe_radius_m'][j])!r},"
            f"{float(s['obstacle_avoid_radius_m'][j])!r}\n" for j, oid in enumerate(obstacle_ids))
        text["task_errors.csv"] += f"{t!r},{fmt(s['e_h'])},{fmt(s['target'])}\n"
    return text


def random_steps(rng, n, m, count, dt=0.13):
    """`count` steps of `n` USVs among `m` obstacles: some USVs coincide, values span many magnitudes."""
    steps = []
    for k in range(count):
        states = rng.normal(size=(n, 6)) * 10.0 ** rng.integers(-6, 5, size=(n, 6))
        states[:, :2] = rng.uniform(-60, 60, size=(n, 2))
        if n >= 3 and k % 7 == 0:
            states[2, :2] = states[1, :2]  # two USVs at one point: separation 0
        special = [0.0, -0.0, 1e-5, 1e16, 1.5e-300, 123456789.0, 0.1]
        states[rng.integers(n), 3:] = rng.choice(special, size=3)
        steps.append(dict(
            t=k * dt, states=states, tau=rng.normal(size=(n, 2)) * 100, psi_err=rng.normal(size=n) * 1e-3,
            obstacle_positions=rng.uniform(-80, 80, size=(m, 2)), obstacle_safe_radius_m=rng.uniform(1, 9, size=m),
            obstacle_avoid_radius_m=rng.uniform(10, 30, size=m), e_h=rng.normal(size=3) * 10,
            target=rng.normal(size=2) * 20, saturated_u=rng.random(n) < 0.1, saturated_r=rng.random(n) < 0.2,
            safety=(rng.random(n) < 0.3, rng.random(n) < 0.02, rng.random(n) < 0.02, rng.random(n) < 0.1,
                    rng.random(n) < 0.01)))
    return steps


def feed(recorder, steps, usv_ids, obstacle_ids, rng):
    """Record `steps` one at a time and in runs of random length, as the in-process run and the node do."""
    k = 0
    while k < len(steps):
        run = steps[k:k + int(rng.integers(1, 40))]
        if len(run) == 1:
            s = run[0]
            recorder.record(s["t"], usv_ids, s["states"], s["tau"], s["psi_err"], obstacle_ids,
                            s["obstacle_positions"], s["obstacle_safe_radius_m"], s["obstacle_avoid_radius_m"],
                            s["e_h"], s["target"], s["saturated_u"], s["saturated_r"], safety=s["safety"])
        else:
            def stack(name):
                return np.array([s[name] for s in run])

            recorder.record_steps(stack("t"), usv_ids, stack("states"), stack("tau"), stack("psi_err"), obstacle_ids,
                                  stack("obstacle_positions"), stack("obstacle_safe_radius_m"),
                                  stack("obstacle_avoid_radius_m"), stack("e_h"), stack("target"),
                                  stack("saturated_u"), stack("saturated_r"),
                                  safety=tuple(np.array([s["safety"][j] for s in run]) for j in range(5)))
        k += len(run)


@pytest.mark.parametrize("n, m", [(1, 2), (2, 0), (6, 3), (40, 5), (ALL_PAIRS_MAX_USVS + 6, 1)])
def test_block_metrics_equal_the_step_by_step_figures(n, m):
    rng = np.random.default_rng(n * 100 + m)
    steps = random_steps(rng, n, m, 300)
    usv_ids, obstacle_ids = list(range(11, 11 + n)), list(range(1, m + 1))
    recorder = MetricsOnly(usv_safe_radius_m=4.0)
    feed(recorder, steps, usv_ids, obstacle_ids, rng)
    got = recorder.finish()
    ref = reference_metrics(steps, 4.0)
    for key in ("steps", "min_separation_m", "separation_violations", "min_obstacle_distance_m",
                "min_obstacle_clearance_m", "clearance_violations"):
        want = ref[key] if math.isfinite(ref[key]) else None
        assert got[key] == want, key
    assert got["tracking_error_rms_m"] == math.sqrt(ref["sq"] / ref["steps"])
    assert got["tracking_error_max_m"] == ref["max_err"]
    assert got[f"tracking_error_rms_after_{SETTLED_AFTER_S:g}s_m"] == math.sqrt(ref["sq_settled"] / ref["n_settled"])
    assert got[f"tracking_error_max_after_{SETTLED_AFTER_S:g}s_m"] == ref["max_err_settled"]
    assert got["final_e_h"] == steps[-1]["e_h"].tolist()
    assert got["saturated_tau_u_fraction"] == ref["sat_u"] / ref["usv_steps"]
    assert got["saturated_tau_r_fraction"] == ref["sat_r"] / ref["usv_steps"]
    assert (got["safety_interventions"], got["safety_intervention_steps"], got["safety_unavoidable"],
            got["safety_unavoidable_steps"]) == (ref["interventions"], ref["intervention_steps"],
                                                 ref["unavoidable"], ref["unavoidable_steps"])
    assert (got["safety_evasions"], got["safety_evasion_steps"], got["safety_evasions_late"]) == (
        ref["evasions"], ref["evasion_steps"], ref["late"])
    t, step, row = ref["first"]
    first = got["safety_unavoidable_first"]
    assert (first["t_s"], first["step"], first["usv"]) == (t, step, usv_ids[row])
    if n >= 3:
        assert ref["separation_violations"] > 0  # the coincident USVs: the count is exercised


@pytest.mark.parametrize("n", [2, 3, 7, 8, 9, 33, ALL_PAIRS_MAX_USVS])
def test_all_pairs_separation_is_the_kd_tree_one_bit_for_bit(n):
    rng = np.random.default_rng(n)
    scale = 10.0 ** rng.integers(-3, 7, size=(50, 1, 1))
    positions = rng.normal(size=(50, n, 2)) * scale + rng.normal(size=(50, 1, 2)) * 1e4
    positions[::5, -1] = positions[::5, 0]
    want = [cKDTree(p).query(p, k=2)[0][:, 1].min() for p in positions]
    assert nearest_separation_m(positions).tolist() == want


def test_block_csv_bytes_equal_the_row_by_row_text(tmp_path, monkeypatch):
    # Small blocks, so that steps run over many block boundaries.
    monkeypatch.setattr(results_block, "BLOCK_ROWS", 23)
    rng = np.random.default_rng(7)
    n, m = 6, 3
    steps = random_steps(rng, n, m, 200)
    usv_ids, obstacle_ids = [3, 1, 2, 9, 5, 4], [7, 8, 12]
    with ResultsWriter(tmp_path, {"run": {"name": "x"}}, 4.0) as writer:
        feed(writer, steps, usv_ids, obstacle_ids, rng)
        doc = writer.finish()
    assert doc["complete"] and doc["steps"] == len(steps)
    for name, text in reference_csv(steps, usv_ids, obstacle_ids).items():
        assert (tmp_path / name).read_text(encoding="utf-8") == text, name


def test_a_change_of_obstacle_set_starts_a_new_block(tmp_path):
    rng = np.random.default_rng(3)
    first, second = random_steps(rng, 4, 2, 5), random_steps(rng, 4, 3, 4)
    for s in second:
        s["t"] += 1.0
    with ResultsWriter(tmp_path, {"run": {"name": "x"}}, 4.0) as writer:
        feed(writer, first, [1, 2, 3, 4], [1, 2], rng)
        feed(writer, second, [1, 2, 3, 4], [1, 2, 3], rng)
        writer.finish()
    a = reference_csv(first, [1, 2, 3, 4], [1, 2])["obstacles.csv"]
    b = reference_csv(second, [1, 2, 3, 4], [1, 2, 3])["obstacles.csv"]
    assert (tmp_path / "obstacles.csv").read_text() == a + b.split("\n", 1)[1]


@pytest.mark.parametrize("kind", [tuple, list])
def test_the_same_ids_object_with_other_obstacles_starts_a_new_block(tmp_path, kind):
    # The writer compares the ids of a step once per object (tuples: a loop's); a list changed in place
    # between two steps is the same object with other ids.
    rng = np.random.default_rng(4)
    first, second = random_steps(rng, 4, 2, 5), random_steps(rng, 4, 3, 4)
    for s in second:
        s["t"] += 1.0
    usv_ids = kind([1, 2, 3, 4])
    obstacle_ids = [1, 2]
    with ResultsWriter(tmp_path, {"run": {"name": "x"}}, 4.0) as writer:
        held = kind(obstacle_ids)
        feed(writer, first, usv_ids, held, rng)
        if kind is list:
            held.append(3)
        else:
            held = (1, 2, 3)
        feed(writer, second, usv_ids, held, rng)
        writer.finish()
    a = reference_csv(first, [1, 2, 3, 4], [1, 2])["obstacles.csv"]
    b = reference_csv(second, [1, 2, 3, 4], [1, 2, 3])["obstacles.csv"]
    assert (tmp_path / "obstacles.csv").read_text() == a + b.split("\n", 1)[1]


def test_an_aborted_writer_keeps_every_step_recorded(tmp_path):
    rng = np.random.default_rng(5)
    steps = random_steps(rng, 3, 1, 4)  # fewer than a block: nothing was written before the abort
    writer = ResultsWriter(tmp_path, {"run": {"name": "x"}}, 4.0, parquet=True)
    feed(writer, steps, [1, 2, 3], [1], rng)
    assert writer.recorded_steps == 4
    writer.abort("the operator vanished")
    text = reference_csv(steps, [1, 2, 3], [1])
    for name in text:
        assert (tmp_path / name).read_text() == text[name]
    import pyarrow.parquet as pq

    assert pq.read_table(tmp_path / "trajectory.parquet").num_rows == 12


def test_csv_text_writes_every_float_as_repr_does():
    rng = np.random.default_rng(11)
    edges = [1e-4, 1e10, 1e16, 1.0, 0.0]
    near = [np.nextafter(e, to) for e in edges for to in (-np.inf, np.inf)]
    values = np.concatenate([
        np.sign(rng.normal(size=200_000)) * 10.0 ** rng.uniform(-8, 20, size=200_000),
        np.round(np.sign(rng.normal(size=5000)) * 10.0 ** rng.uniform(0, 17, size=5000)), edges, near, [-0.0, np.nan, np.inf, -np.inf, 5e-324, 1.7976931348623157e308],
    ])
    ids = np.arange(len(values)) - 7
    text = results_block.csv_text({"usv": ids, "x": values, "y": values[::-1].copy()})
    want = "".join(f"{i},{x!r},{y!r}\n" for i, x, y in zip(ids.tolist(), values.tolist(), values[::-1].tolist()))
    assert text == want


def test_finish_records_its_entries_when_the_last_block_was_just_written(tmp_path):
    rng = np.random.default_rng(2)
    with ResultsWriter(tmp_path, {"run": {"name": "x"}}, 4.0) as writer:
        capacity = results_block.BLOCK_ROWS // (3 + 1)
        feed(writer, random_steps(rng, 3, 1, capacity), [1, 2, 3], [1], np.random.default_rng(0))
        assert writer.recorded_steps == capacity
        doc = writer.finish(mode="lockstep", nodes={"recorder/recorder": {"cpu_s": 1.0}})
    assert doc["mode"] == "lockstep" and doc["nodes"] and doc["steps"] == capacity
    assert '"mode": "lockstep"' in (tmp_path / "metrics.json").read_text()


@pytest.mark.parametrize("n", [ALL_PAIRS_MAX_USVS + 1, 500])
def test_each_steps_separation_is_the_kd_trees(n):
    """Per step, bit for bit a KD-tree's nearest pair: a swarm that gathers, spreads tenfold in one step
    (the search radius must grow) and shrinks again, and a step with a NaN position (NaN, as all pairs give)."""
    rng = np.random.default_rng(n)
    base = rng.uniform(0.0, np.sqrt(n) * 20.0, (n, 2))
    scales = np.array([1.0, 0.9, 0.8, 8.0, 0.5, 0.5, 3.0])
    positions = base[None] * scales[:, None, None] + rng.normal(0.0, 0.3, (len(scales), n, 2))
    positions[5, 7] = np.nan
    got = nearest_separation_m(positions)
    for k, p in enumerate(positions):
        if k == 5:
            assert np.isnan(got[k])
            continue
        assert got[k] == cKDTree(p).query(p, k=2)[0][:, 1].min(), k


@pytest.mark.parametrize("parquet", [False, True])
def test_the_background_writer_writes_the_same_bytes(tmp_path, parquet):
    """The in-process run's writer thread: every file byte for byte the writer's own, metrics.json too
    (but its wall time), with the obstacle set changing mid-run (a block handed on early)."""
    rng = np.random.default_rng(5)
    steps = random_steps(rng, 7, 3, 700) + random_steps(rng, 7, 2, 300)
    for s in steps[700:]:
        s["t"] += 700 * 0.13
    folders = {}
    for background in (False, True):
        out = tmp_path / f"background_{background}"
        feed_rng = np.random.default_rng(9)
        with ResultsWriter(out, {"run": {"name": "x"}}, 4.0, parquet=parquet, background=background) as writer:
            feed(writer, steps[:700], list(range(1, 8)), [1, 2, 3], feed_rng)
            feed(writer, steps[700:], list(range(1, 8)), [1, 2], feed_rng)
            writer.finish(mode="test")
        folders[background] = out
    names = assert_same_results(folders[False], folders[True])
    assert ("trajectory.parquet" in names) == parquet


def without_wall_time(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "wall_time_s"}


def assert_same_results(a_dir, b_dir) -> list[str]:
    """Two results folders with the same files, each byte for byte, metrics.json but its wall time; their names."""
    names = sorted(p.name for p in a_dir.iterdir())
    assert names == sorted(p.name for p in b_dir.iterdir())
    for name in names:
        a, b = a_dir / name, b_dir / name
        if name == "metrics.json":
            assert without_wall_time(json.loads(a.read_text())) == without_wall_time(json.loads(b.read_text()))
        else:
            assert a.read_bytes() == b.read_bytes(), name
    return names


def test_background_work_keeps_order_and_stops_at_the_first_failure():
    from usv_swarm.results.background import BackgroundWork

    done = []
    work = BackgroundWork("test")

    def fail():
        raise OSError("disk full")

    for k in range(20):
        work.put(done.append, k)
    work.put(fail)
    work.put(done.append, "after")
    work.finish()
    assert done == list(range(20)) and isinstance(work.failure, OSError)
