"""`usv-swarm study SPEC`: N seeded runs per stress family on Dask, one results folder per run, a table and plots.

The SPEC format and the output are in docs/study.md. A run is finished when its folder holds
a metrics.json that says ``"complete": true``; each run is written beside its place
(``.<seed folder>.tmp-<hex>``) and moved there whole once complete, so an interrupted study
resumes with the runs it lacks and never counts half a run.
"""

from __future__ import annotations

import csv
import datetime
import json
import math
import os
import shutil
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from usv_swarm.results.metrics import SETTLED_AFTER_S
from usv_swarm.scenario import ScenarioError, read_toml
from usv_swarm.study.families import FAMILIES, family_scenario

SPEC_KEYS = {"study", "controller"}
STUDY_KEYS = {"families", "runs", "seed_base", "duration_s"}
RMS_KEY = f"tracking_error_rms_after_{SETTLED_AFTER_S:g}s_m"
#: Columns of study.csv (a public contract: add, never rename).
COLUMNS = ("family", "runs", "runs_planned", "usv_safe_radius_m", "separation_violation_rate",
           "clearance_violation_rate", "worst_separation_m", "worst_clearance_m", "centre_rms_after_20s_median_m",
           "centre_rms_after_20s_p95_m", "saturated_tau_u_fraction", "saturated_tau_r_fraction",
           "safety_unavoidable_steps", "worst_separation_over_r_r", "safety_evasion_steps")
#: What a study's runs depend on beyond family and seed: a folder's runs must share them.
SETTINGS_FILE = "study_settings.json"
#: Long enough for a scheduler across a network, short enough that a wrong address fails soon.
CONNECT_TIMEOUT_S = 10.0


class StudySpecError(ValueError):
    """A SPEC file or a results folder that cannot take the study; the message names file, field and value."""


@dataclass(frozen=True)
class StudySpec:
    source: str
    families: tuple[str, ...]
    runs: int
    seed_base: int
    duration_s: float | None
    controller: dict

    @property
    def seeds(self) -> range:
        return range(self.seed_base, self.seed_base + self.runs)

    def settings(self) -> dict:
        return {"duration_s": self.duration_s, "controller": self.controller}


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def load_spec(path: str | Path) -> StudySpec:
    """Read and check a SPEC file; raise `StudySpecError` naming the file, the field and the value."""
    path = Path(path)
    try:
        raw = read_toml(path)
    except ScenarioError as exc:
        raise StudySpecError(f"{path}: cannot read the study spec: {'; '.join(exc.problems)}") from None

    def bad(field, value, why):
        return StudySpecError(f"{path}: {field} = {value!r}: {why}")

    for key in raw:
        if key not in SPEC_KEYS:
            raise bad(key, raw[key], f"unknown section; a study spec has {', '.join(sorted(SPEC_KEYS))}")
    study = raw.get("study")
    if not isinstance(study, dict):
        raise StudySpecError(f"{path}: study: the [study] table is required")
    for key in study:
        if key not in STUDY_KEYS:
            raise bad(f"study.{key}", study[key], f"unknown key; [study] has {', '.join(sorted(STUDY_KEYS))}")
    families = study.get("families")
    if not (isinstance(families, list) and families):
        raise bad("study.families", families, "expected a non-empty array of family names")
    for i, name in enumerate(families):
        if name not in FAMILIES:
            raise bad(f"study.families[{i}]", name, f"unknown family; the families are {', '.join(FAMILIES)}")
        if families.index(name) != i:
            raise bad(f"study.families[{i}]", name, "named twice")
    runs = study.get("runs")
    if not (_is_int(runs) and runs >= 1):
        raise bad("study.runs", runs, "expected an integer >= 1 (runs per family)")
    seed_base = study.get("seed_base", 1)
    if not (_is_int(seed_base) and seed_base >= 0):
        raise bad("study.seed_base", seed_base, "expected an integer >= 0")
    duration = study.get("duration_s")
    if duration is not None and not (isinstance(duration, (int, float)) and not isinstance(duration, bool)
                                     and math.isfinite(duration) and duration > 0):
        raise bad("study.duration_s", duration, "expected a finite number of seconds > 0")
    controller = raw.get("controller", {})
    if not isinstance(controller, dict):
        raise bad("controller", controller, "expected a table of [controller] keys")
    spec = StudySpec(str(path), tuple(families), runs, seed_base,
                     None if duration is None else float(duration), dict(controller))
    # The loader checks each override and the duration as a scenario file's own, and its
    # message names the key and the value; the families' draws change neither.
    for name in spec.families:
        try:
            family_scenario(name, spec.seed_base, duration_s=spec.duration_s, controller=spec.controller,
                            source=f"{path} (family {name}, seed {spec.seed_base})")
        except ScenarioError as exc:
            raise StudySpecError(str(exc)) from None
    return spec


def run_folder(out: Path, family: str, seed: int) -> Path:
    return out / family / f"seed{seed}"


def finished_metrics(folder: Path) -> dict | None:
    """The metrics of a finished run in `folder`, None when it is missing, incomplete or unreadable."""
    try:
        doc = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("complete") is True else None


def run_one(family: str, seed: int, duration_s: float | None, controller: dict, folder: str) -> dict:
    """One run on a worker: written beside `folder`, moved into it once complete; returns its metrics."""
    from usv_swarm.inprocess import run_inprocess

    target = Path(folder)
    scenario = family_scenario(family, seed, duration_s=duration_s, controller=controller)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex}"
    try:
        # No run.mcap: thousands of runs are read through study.csv, not opened one by one in Foxglove.
        metrics = run_inprocess(scenario, tmp, progress=False, mcap="off")
        if metrics.get("complete") is not True:
            raise RuntimeError(f"{family} seed {seed}: incomplete: {metrics.get('incomplete_reason')}")
        if target.exists():  # an interrupted run's leftovers
            shutil.rmtree(target)
        try:
            os.replace(tmp, target)
        except OSError:
            # A worker of an interrupted study may have finished the same run meanwhile.
            if finished_metrics(target) is None:
                raise
        return metrics
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _check_settings(out: Path, spec: StudySpec):
    path = out / SETTINGS_FILE
    settings = spec.settings()
    if path.is_file():
        held = json.loads(path.read_text(encoding="utf-8"))
        if held != settings:
            raise StudySpecError(f"{spec.source}: --out {out} holds runs made with {json.dumps(held)}, "
                                 f"this spec asks for {json.dumps(settings)}: use another --out")
    else:
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(settings, indent=1) + "\n", encoding="utf-8")


def _percentile(values, q):
    return float(np.percentile(values, q)) if values else None


def finished_runs(out: Path, spec: StudySpec, family: str) -> list[tuple[dict, float]]:
    """The metrics and r_r [m] of each finished run of `family` in `out`, by seed."""
    runs = []
    for seed in spec.seeds:
        folder = run_folder(out, family, seed)
        m = finished_metrics(folder)
        if m is not None:
            scenario = read_toml(folder / "scenario.toml")
            runs.append((m, scenario["controller"]["usv_safe_radius_m"]))
    return runs


def summarise(out: Path, spec: StudySpec) -> list[dict]:
    """One row per family (`COLUMNS`) from the finished runs in `out`."""
    rows = []
    for family in spec.families:
        found = finished_runs(out, spec, family)
        runs = [m for m, _ in found]
        # A family may mix hulls of other sizes (other_hulls): the table gives the least r_r.
        r_r = min(r for _, r in found) if found else None
        ratios = [m["min_separation_m"] / r for m, r in found if m["min_separation_m"] is not None]
        n = len(runs)
        seps = [m["min_separation_m"] for m in runs if m["min_separation_m"] is not None]
        clears = [m["min_obstacle_clearance_m"] for m in runs if m["min_obstacle_clearance_m"] is not None]
        rms = [m[RMS_KEY] for m in runs if m.get(RMS_KEY) is not None]
        rows.append({
            "family": family, "runs": n, "runs_planned": spec.runs, "usv_safe_radius_m": r_r,
            "separation_violation_rate": sum(m["separation_violations"] > 0 for m in runs) / n if n else None,
            "clearance_violation_rate": sum(m["clearance_violations"] > 0 for m in runs) / n if n else None,
            "worst_separation_m": min(seps, default=None), "worst_clearance_m": min(clears, default=None),
            "centre_rms_after_20s_median_m": _percentile(rms, 50), "centre_rms_after_20s_p95_m": _percentile(rms, 95),
            "saturated_tau_u_fraction": float(np.mean([m["saturated_tau_u_fraction"] for m in runs])) if n else None,
            "saturated_tau_r_fraction": float(np.mean([m["saturated_tau_r_fraction"] for m in runs])) if n else None,
            "safety_unavoidable_steps": sum(m.get("safety_unavoidable_steps", 0) for m in runs),
            "worst_separation_over_r_r": min(ratios, default=None),
            "safety_evasion_steps": sum(m.get("safety_evasion_steps", 0) for m in runs),
        })
    return rows


def _fmt(v, digits=2) -> str:
    if v is None:
        return "n/a"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def markdown_table(rows: list[dict]) -> str:
    head = ("| family | runs | runs below r_r | runs inside r_o | worst separation [m] (least r_r) / r_r "
            "| worst clearance beyond r_o [m] | centre RMS after 20 s [m]: median / p95 "
            "| saturated tau_u / tau_r | unavoidable steps |\n"
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n")
    lines = []
    for r in rows:
        def pct(key):
            return "n/a" if r[key] is None else f"{100 * r[key]:.0f} %"
        lines.append(f"| {r['family']} | {r['runs']}/{r['runs_planned']} | {pct('separation_violation_rate')} "
                     f"| {pct('clearance_violation_rate')} | {_fmt(r['worst_separation_m'])} "
                     f"({_fmt(r['usv_safe_radius_m'], 1)}) / {_fmt(r['worst_separation_over_r_r'])} "
                     f"| {_fmt(r['worst_clearance_m'])} "
                     f"| {_fmt(r['centre_rms_after_20s_median_m'], 1)} / {_fmt(r['centre_rms_after_20s_p95_m'], 1)} "
                     f"| {pct('saturated_tau_u_fraction')} / {pct('saturated_tau_r_fraction')} "
                     f"| {r['safety_unavoidable_steps']} |")
    return head + "\n".join(lines) + "\n"


def write_table(out: Path, rows: list[dict], header: str) -> list[Path]:
    csv_path, md_path = out / "study.csv", out / "study.md"
    with open(csv_path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
    md_path.write_text(header + "\n\n" + markdown_table(rows), encoding="utf-8")
    return [csv_path, md_path]


def plot_study(out: Path, spec: StudySpec) -> Path:
    """plots/study.png: per family, each run's worst separation / r_r, worst clearance and centre RMS."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = {"worst separation / r_r": [], "worst clearance beyond r_o [m]": [],
              "centre RMS after 20 s [m]": []}
    for family in spec.families:
        sep, clear, rms = [], [], []
        for m, r_r in finished_runs(out, spec, family):
            if m["min_separation_m"] is not None:
                sep.append(m["min_separation_m"] / r_r)
            if m["min_obstacle_clearance_m"] is not None:
                clear.append(m["min_obstacle_clearance_m"])
            if m.get(RMS_KEY) is not None:
                rms.append(m[RMS_KEY])
        for values, key in zip((sep, clear, rms), panels):
            panels[key].append(values)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    for ax, (title, data), limit in zip(axes, panels.items(), (1.0, 0.0, None)):
        for i, values in enumerate(data, 1):
            ax.scatter(np.full(len(values), i) + np.linspace(-0.15, 0.15, len(values)), values, s=12)
        if limit is not None:
            ax.axhline(limit, color="red", lw=1, ls="--")
        ax.set_xticks(range(1, len(spec.families) + 1), spec.families, rotation=30, ha="right")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    (out / "plots").mkdir(exist_ok=True)
    path = out / "plots" / "study.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _client(scheduler: str | None, workers: int | None):
    import logging

    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout=CONNECT_TIMEOUT_S), None
        except (OSError, ValueError) as exc:
            raise StudySpecError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
    # Processes, one thread each: a run is CPU-bound Python and its FMU is not shared across threads.
    cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.ERROR)
    return Client(cluster), cluster


def run_study(spec: StudySpec, out: Path, *, scheduler: str | None = None, workers: int | None = None,
              quiet: bool = False, plots: bool = True, command: str = "") -> tuple[list[dict], list[str]]:
    """Run the spec's missing runs into `out`, write the table (and plots); return its rows and the failures."""
    from tqdm import tqdm

    _check_settings(out, spec)
    for family in spec.families:
        for leftover in (out / family).glob(".seed*.tmp-*"):
            shutil.rmtree(leftover, ignore_errors=True)
    # Seed by seed across the families: a study cut short has runs of every family.
    planned = [(f, s) for s in spec.seeds for f in spec.families]
    todo = [(f, s) for f, s in planned if finished_metrics(run_folder(out, f, s)) is None]
    failures = []
    if not quiet:
        print(f"usv-swarm study: {len(planned) - len(todo)} of {len(planned)} runs already finished, "
              f"running {len(todo)}", file=sys.stderr, flush=True)
    if todo:
        from dask.distributed import as_completed

        client, cluster = _client(scheduler, workers)
        try:
            futures = {client.submit(run_one, f, s, spec.duration_s, spec.controller,
                                     str(run_folder(out, f, s).resolve()), key=f"{f}-seed{s}-{uuid.uuid4().hex[:8]}",
                                     pure=False): (f, s)
                       for f, s in todo}
            with tqdm(total=len(todo), unit="run", disable=quiet, desc="study") as bar:
                for future in as_completed(futures):
                    family, seed = futures[future]
                    try:
                        future.result()
                    except Exception as exc:  # one failed run must not lose the others
                        failures.append(f"{family} seed {seed}: {type(exc).__name__}: {exc}")
                    bar.update()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    rows = summarise(out, spec)
    header = (f"Study `{spec.source}`, {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC"
              + (f": `{command}`" if command else ""))
    write_table(out, rows, header)
    if plots:
        plot_study(out, spec)
    return rows, failures
