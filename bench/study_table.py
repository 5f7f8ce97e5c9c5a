"""A study as one table: one row per finished run, and back to a folder `usv-swarm study` resumes.

    python bench/study_table.py pack STUDY_DIR TABLE.parquet
    python bench/study_table.py unpack TABLE.parquet STUDY_DIR

`pack` reads every finished run of a `usv-swarm study --out` folder (`<family>/seed<seed>/` with a
complete metrics.json) into one Parquet row: its family and seed, its r_r, the scalar metrics as
columns (docs/scenarios.md for the keys), and its metrics.json and scenario.toml whole, as text,
byte for byte; the folder's study_settings.json goes into the table's metadata. `unpack` writes
those files back, so that a copy of a committed study resumes as its folder did (docs/study.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from usv_swarm.study import finished_metrics  # noqa: E402

SETTINGS_FILE = "study_settings.json"
#: Table metadata key of the study's settings (study_settings.json, verbatim).
SETTINGS_KEY = b"usv_swarm.study_settings"


def pack(study_dir: Path) -> pa.Table:
    """The finished runs of `study_dir`, one row each, sorted by family and seed."""
    rows = []
    for run in sorted(p.parent for p in study_dir.glob("*/seed*/metrics.json")):
        metrics = finished_metrics(run)
        if metrics is None:
            continue
        scenario_text = (run / "scenario.toml").read_text(encoding="utf-8")
        row = {"family": run.parent.name, "seed": int(run.name.removeprefix("seed")),
               "usv_safe_radius_m": float(tomllib.loads(scenario_text)["controller"]["usv_safe_radius_m"])}
        row.update({key: value for key, value in metrics.items()
                    if isinstance(value, (int, float)) and not isinstance(value, bool) and key not in row})
        row["metrics_json"] = (run / "metrics.json").read_text(encoding="utf-8")
        row["scenario_toml"] = scenario_text
        rows.append(row)
    if not rows:
        raise SystemExit(f"{study_dir}: no finished run (<family>/seed<seed>/metrics.json)")
    rows.sort(key=lambda r: (r["family"], r["seed"]))
    columns = list(dict.fromkeys(key for row in rows for key in row))
    types = {"family": pa.string(), "seed": pa.int64(), "metrics_json": pa.string(), "scenario_toml": pa.string()}
    table = pa.table({c: pa.array([row.get(c) for row in rows], type=types.get(c, pa.float64())) for c in columns})
    settings = study_dir / SETTINGS_FILE
    if settings.is_file():
        table = table.replace_schema_metadata({SETTINGS_KEY: settings.read_bytes()})
    return table


def unpack(table: pa.Table, study_dir: Path) -> int:
    """Write each row's metrics.json and scenario.toml back under `study_dir`; return the runs written."""
    for family, seed, metrics, scenario in zip(*(table.column(c).to_pylist()
                                                 for c in ("family", "seed", "metrics_json", "scenario_toml"))):
        run = study_dir / family / f"seed{seed}"
        run.mkdir(parents=True, exist_ok=True)
        (run / "metrics.json").write_text(metrics, encoding="utf-8")
        (run / "scenario.toml").write_text(scenario, encoding="utf-8")
    settings = (table.schema.metadata or {}).get(SETTINGS_KEY)
    if settings is not None:
        (study_dir / SETTINGS_FILE).write_bytes(settings)
    return table.num_rows


def read_runs(table_path: Path) -> dict[tuple[str, int], dict]:
    """(family, seed) -> metrics of every run of a packed study, with its r_r as "usv_safe_radius_m"."""
    table = pq.read_table(table_path, columns=["family", "seed", "usv_safe_radius_m", "metrics_json"])
    runs = {}
    for family, seed, r_r, text in zip(*(table.column(c).to_pylist() for c in table.column_names)):
        runs[(family, seed)] = {**json.loads(text), "usv_safe_radius_m": r_r}
    return runs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pack", help="a study folder into one Parquet table")
    p.add_argument("study_dir", type=Path)
    p.add_argument("table", type=Path)
    p = sub.add_parser("unpack", help="a packed study back into a folder `usv-swarm study` resumes")
    p.add_argument("table", type=Path)
    p.add_argument("study_dir", type=Path)
    args = parser.parse_args()
    if args.command == "pack":
        table = pack(args.study_dir)
        pq.write_table(table, args.table, compression="zstd")
        print(f"{args.table}: {table.num_rows} runs, {table.num_columns} columns")
    else:
        print(f"{args.study_dir}: {unpack(pq.read_table(args.table), args.study_dir)} runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
