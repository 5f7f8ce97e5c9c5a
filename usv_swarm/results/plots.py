"""The paper's figures, drawn from a results folder's files only (so `usv-swarm plot DIR` can redraw them).

Each table is read from its Parquet file when the folder has one (the same rows, read in a
fraction of the time), else from its CSV file. Charts put east (y) to the right and north (x)
up, as on a nautical chart.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from usv_swarm.results.block import CSV_COLUMNS
from usv_swarm.scenario import ScenarioError, read_toml
from usv_swarm.results.parquet import parquet_name, read_table


class ResultsFolderError(ValueError):
    """A folder that does not hold a run's results."""


def read_results_table(results_dir: Path, csv_name: str):
    """Table `csv_name`'s columns by name, None when it has no row; from Parquet if there is one."""
    parquet = results_dir / parquet_name(csv_name)
    path = parquet if parquet.is_file() else results_dir / csv_name
    try:
        if path is parquet:
            table = read_table(path)
        elif path.stat().st_size <= len(",".join(CSV_COLUMNS[csv_name])) + 1:
            return None
        else:
            table = np.atleast_1d(np.genfromtxt(path, delimiter=",", names=True))
    except ValueError as exc:  # pyarrow's errors on a file that is not Parquet are ValueErrors too
        raise ResultsFolderError(f"{path}: cannot be read as a results table: {exc}") from None
    names = table.dtype.names if isinstance(table, np.ndarray) else tuple(table)
    missing = [c for c in CSV_COLUMNS[csv_name] if c not in names]
    if missing:
        raise ResultsFolderError(f"{path}: missing column(s) {', '.join(missing)}")
    return table if len(table["t"]) else None


def plot_results(results_dir: str | Path) -> list[Path]:
    """Draw plots/*.png for the run in `results_dir`; return the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    results_dir = Path(results_dir)
    missing = ["scenario.toml"] if not (results_dir / "scenario.toml").is_file() else []
    missing += [name for name in CSV_COLUMNS
                if not (results_dir / name).is_file() and not (results_dir / parquet_name(name)).is_file()]
    if missing:
        raise ResultsFolderError(f"{results_dir}: not a results folder (missing {', '.join(missing)})")
    try:
        scenario = read_toml(results_dir / "scenario.toml")
    except ScenarioError as exc:
        raise ResultsFolderError(str(exc)) from None
    traj = read_results_table(results_dir, "trajectory.csv")
    errs = read_results_table(results_dir, "task_errors.csv")
    obs = read_results_table(results_dir, "obstacles.csv")
    if traj is None or errs is None:
        raise ResultsFolderError(f"{results_dir}: the run recorded no step (trajectory and task errors are empty)")
    plots = results_dir / "plots"
    plots.mkdir(exist_ok=True)
    name = scenario["run"]["name"]
    usv_ids = list(dict.fromkeys(int(u) for u in traj["usv"]))
    first = usv_ids[0]
    written = []

    def save(fig, stem):
        path = plots / f"{stem}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    snapshots = scenario["run"].get("snapshot_times_s") or [float(traj["t"].max())]
    fig, axes = plt.subplots(1, len(snapshots), figsize=(5.2 * len(snapshots), 5.2), squeeze=False)
    colours = plt.cm.tab10(np.linspace(0, 1, 10))
    for ax, t_snap in zip(axes[0], snapshots):
        before = errs["t"] <= t_snap + 1e-9
        ax.plot(errs["target_y"][before], errs["target_x"][before], "k:", lw=1.5, label="target")
        ax.plot(errs["target_y"][before][-1:], errs["target_x"][before][-1:], "k*", ms=10)
        for n, uid in enumerate(usv_ids):
            rows = (traj["usv"] == uid) & (traj["t"] <= t_snap + 1e-9)
            c = colours[n % 10]
            ax.plot(traj["y"][rows], traj["x"][rows], color=c, lw=1.2, label=f"USV {uid}")
            ax.plot(traj["y"][rows][-1:], traj["x"][rows][-1:], "o", color=c, ms=4)
        if obs is not None:
            for oid in dict.fromkeys(int(o) for o in obs["obstacle"]):
                rows = (obs["obstacle"] == oid) & (obs["t"] <= t_snap + 1e-9)
                if not rows.any():
                    continue
                x, y = obs["x"][rows], obs["y"][rows]
                if np.ptp(x) > 0 or np.ptp(y) > 0:
                    ax.plot(y, x, color="grey", lw=0.8, ls="--")
                ax.add_patch(Circle((y[-1], x[-1]), obs["radius_safe_m"][rows][-1], color="grey", alpha=0.5))
                ax.add_patch(Circle((y[-1], x[-1]), obs["radius_avoid_m"][rows][-1], fill=False,
                                    color="grey", ls="--", lw=0.8))
        ax.set_title(f"t = {t_snap:g} s")
        ax.set_xlabel("y east [m]")
        ax.set_ylabel("x north [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{name}: paths of the swarm")
    save(fig, "paths")

    fig, ax1 = plt.subplots(figsize=(7, 4))
    ax1.plot(errs["t"], errs["e1"], label="e1 (north) [m]")
    ax1.plot(errs["t"], errs["e2"], label="e2 (east) [m]")
    ax1.set_xlabel("t [s]")
    ax1.set_ylabel("centre error [m]")
    ax2 = ax1.twinx()
    ax2.plot(errs["t"], errs["e3"], color="C2", label="e3 [m$^2$]")
    ax2.set_ylabel("variance error [m$^2$]")
    lines = ax1.get_lines() + ax2.get_lines()
    ax1.legend(lines, [ln.get_label() for ln in lines], fontsize=8)
    ax1.grid(alpha=0.3)
    ax1.set_title(f"{name}: tele-operated task error (Eq. 6)")
    save(fig, "task_errors")

    rows = traj["usv"] == first
    for column, label, stem in (("psi_err", "yaw error psi - psi^a [rad]", "yaw_error_usv1"),
                                ("tau_u", "thrust tau_u [N]", "thrust_usv1"),
                                ("tau_r", "yaw moment tau_r [N m]", "yaw_moment_usv1")):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(traj["t"][rows], traj[column][rows], lw=0.8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.set_title(f"{name}: USV {first}")
        save(fig, stem)
    return written
