"""Issue 11's figures from its study folders: the default over every run, and the three laws side by side.

    python bench/issue11_summary.py DEFAULT_STUDY [--safety-off STUDY] [--printed STUDY]

DEFAULT_STUDY is the `--out` folder of `bench/studies/issue11_default.toml` or the study packed as one
table (`bench/studies/issue11_default.parquet`, `bench/study_table.py`); the others those of the two
20-seed samples. Each run's metrics.json is read (docs/scenarios.md for the keys). Printed as Markdown for docs/study.md and
docs/paper-reproduction.md:
- over the default study: runs inside r_r and r_o, escapes flagged late, each run inside r_o
  named, and the median centre RMS after 20 s pooled over the families whose target is within
  the hulls' reach (all but `faster_target`, whose 17-18.5 m/s target the swarm loses while it
  gives way to the ships, and wins back at the task speed limit's pace), and over all runs;
- the seeds the samples share with the default, law by law and family by family.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from usv_swarm.study import RMS_KEY, finished_metrics  # noqa: E402

RMS_LIMIT_M = 25.0
OUT_OF_REACH = {"faster_target"}


def load_runs(folder: Path) -> dict[tuple[str, int], dict]:
    """(family, seed) -> metrics of every finished run under `folder` (or in a packed study's table), with
    its r_r as "usv_safe_radius_m"."""
    if folder.suffix == ".parquet":
        from study_table import read_runs

        return read_runs(folder)
    runs = {}
    for run in sorted(path.parent for path in folder.glob("*/seed*/metrics.json")):
        metrics = finished_metrics(run)
        if metrics is not None:
            scenario = tomllib.loads((run / "scenario.toml").read_text(encoding="utf-8"))
            metrics["usv_safe_radius_m"] = scenario["controller"]["usv_safe_radius_m"]
            runs[(run.parent.name, int(run.name.removeprefix("seed")))] = metrics
    return runs


def _families(runs: dict) -> list[str]:
    return sorted({family for family, _ in runs})


def default_summary(runs: dict) -> str:
    lines = []
    inside_r_r = [key for key, m in runs.items() if m["separation_violations"]]
    inside_r_o = [key for key, m in runs.items() if m["clearance_violations"]]
    late = [key for key, m in runs.items() if m.get("safety_evasions_late")]
    lines.append(f"Over the {len(runs)} runs: {len(inside_r_r)} below r_r, {len(inside_r_o)} inside r_o, "
                 f"{len(late)} with an escape flagged late.")
    for family, seed in sorted(inside_r_o):
        m = runs[(family, seed)]
        lines.append(f"- `{family}` seed {seed}: {m['min_obstacle_clearance_m']:.2f} m beyond r_o "
                     f"({m['clearance_violations']} USV-steps inside), late escape steps "
                     f"{m.get('safety_evasions_late', 0)}.")
    worst_sep = min(m["min_separation_m"] / m["usv_safe_radius_m"] for m in runs.values())
    clear = [m["min_obstacle_clearance_m"] for m in runs.values() if m["min_obstacle_clearance_m"] is not None]
    lines.append(f"Least separation over r_r {worst_sep:.3f}; least clearance beyond r_o {min(clear):.2f} m.")
    reach = [m[RMS_KEY] for (family, _), m in runs.items() if family not in OUT_OF_REACH]
    every = [m[RMS_KEY] for m in runs.values()]
    lines.append(f"Median centre RMS after 20 s over the {len(reach)} runs of the families within reach: "
                 f"{statistics.median(reach):.1f} m (at most {RMS_LIMIT_M:g} m asked); runs at or below "
                 f"{RMS_LIMIT_M:g} m: {sum(r <= RMS_LIMIT_M for r in reach) / len(reach):.0%}. Over all "
                 f"{len(every)} runs, `faster_target` too: {statistics.median(every):.1f} m.")
    cells = []
    for family in _families(runs):
        rms = [m[RMS_KEY] for (f, _), m in runs.items() if f == family]
        cells.append(f"`{family}` {statistics.median(rms):.1f} m ({sum(r <= RMS_LIMIT_M for r in rms) / len(rms):.0%}"
                     f" at or below)")
    lines.append("By family, median and share at or below: " + ", ".join(cells) + ".")
    return "\n".join(lines)


def side_by_side(laws: dict[str, dict]) -> str:
    """One row per family and law over the seeds every law has run."""
    shared = set.intersection(*(set(runs) for runs in laws.values()))
    lines = [f"Seeds run under every law: {len(shared)}.", "",
             "| family | law | runs | runs below r_r | runs inside r_o | worst separation / r_r "
             "| worst clearance beyond r_o [m] | centre RMS after 20 s [m]: median |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for family in sorted({f for f, _ in shared}):
        for law, runs in laws.items():
            keys = sorted(k for k in shared if k[0] == family)
            ms = [runs[k] for k in keys]
            sep = min(m["min_separation_m"] / m["usv_safe_radius_m"] for m in ms)
            clear = [m["min_obstacle_clearance_m"] for m in ms if m["min_obstacle_clearance_m"] is not None]
            lines.append(
                f"| {family} | {law} | {len(ms)} | {sum(bool(m['separation_violations']) for m in ms)} "
                f"| {sum(bool(m['clearance_violations']) for m in ms)} | {sep:.2f} "
                f"| {min(clear):.2f} | {statistics.median(m[RMS_KEY] for m in ms):.1f} |")
    pooled = []
    for law, runs in laws.items():
        reach = [runs[k][RMS_KEY] for k in shared if k[0] not in OUT_OF_REACH]
        pooled.append(f"{law} {statistics.median(reach):.1f} m")
    lines += ["", "Median centre RMS after 20 s over these seeds of the families within reach: "
              + ", ".join(pooled) + "."]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("default", type=Path, help="the default study's folder")
    parser.add_argument("--safety-off", type=Path, help="the 20-seed sample with the safety layer off")
    parser.add_argument("--printed", type=Path, help="the 20-seed sample under the paper-printed preset")
    args = parser.parse_args()
    runs = load_runs(args.default)
    print(default_summary(runs))
    laws = {"default": runs}
    for law, folder in (("safety layer off", args.safety_off), ("printed", args.printed)):
        if folder is not None:
            laws[law] = load_runs(folder)
    if len(laws) > 1:
        print()
        print(side_by_side(laws))


if __name__ == "__main__":
    main()
