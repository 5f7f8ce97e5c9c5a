"""The `usv-swarm` command line."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from usv_swarm.cli.exit_codes import EXIT_BAD_INPUT, EXIT_DEGRADED, EXIT_RUN_FAILED

_python_format_warning = warnings.formatwarning


def _cmd_build_fmu(args) -> int:
    from fmu_build import FmuBuildError, build_fmu, list_models

    if args.list:
        models = list_models()
        width = max(len(name) for name, _ in models)
        for name, description in models:
            print(f"{name:<{width}}  {description}")
        return 0
    try:
        path = build_fmu(args.model, Path(args.out) if args.out else None)
    except FmuBuildError as exc:
        print(f"usv-swarm build-fmu: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f"usv-swarm build-fmu: cannot write {exc.filename or args.out}: {exc.strerror or exc}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    print(path)
    return 0


def _cmd_run(args) -> int:
    from usv_swarm.scenario.preflight import OutputFolder, check_plant_nodes, check_run_length
    from usv_swarm.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.mode != "inprocess":
        check_plant_nodes(scenario, args.plant_nodes)
    check_run_length(scenario, args.mode, args.long_run)
    if scenario.environment is not None and scenario.environment.ignored_by:
        # Once per run, here: every node loads the scenario, and each would say it again.
        print(f"usv-swarm: warning: hull {', '.join(repr(h) for h in scenario.environment.ignored_by)} "
              "ignores [environment]: its FMU has no current and wind inputs (docs/scenarios.md); "
              "its USVs run in still water and still air", file=sys.stderr)
    folder = OutputFolder(Path(args.out) if args.out else Path("results") / scenario.run.name, args.overwrite)
    plotted = True
    try:
        metrics = _run(args, scenario, folder.path)
        if not args.no_plots:
            from usv_swarm.results.plots import plot_results

            try:
                plot_results(folder.path)
            except OSError as exc:  # the results are written; only the figures are missing
                print(f"usv-swarm: plots not drawn: {exc.strerror or exc} ({exc.filename})", file=sys.stderr)
                plotted = False
    finally:
        folder.close()
    _print_summary(folder.target, metrics)
    if not (metrics.get("complete", True) and plotted):
        return EXIT_RUN_FAILED
    return EXIT_DEGRADED if metrics.get("degraded") else 0


def _run(args, scenario, out: Path) -> dict:
    if args.mode == "inprocess":
        from usv_swarm.inprocess import run_inprocess

        return run_inprocess(scenario, out, progress=not args.quiet, parquet=args.parquet, mcap=args.mcap,
                             foxglove_ws=args.foxglove_ws)
    from usv_swarm.distributed import run_distributed

    return run_distributed(scenario, out, mode=args.mode, args=args)


def _print_summary(out: Path, metrics: dict):
    from usv_swarm.results import metrics_json

    keys = ("complete", "steps", "wall_time_s", "min_separation_m", "separation_violations",
            "min_obstacle_clearance_m", "clearance_violations", "tracking_error_rms_after_20s_m", "degraded")
    print(f"results in {out}/")
    print(metrics_json({k: metrics[k] for k in keys if k in metrics}), end="")
    if metrics.get("degraded"):
        from usv_swarm.nodes.recorder import DEGRADATIONS

        print("not a clean run: " + "; ".join(f"{n} {DEGRADATIONS[k]}" for k, n in metrics["degraded"].items()),
              file=sys.stderr)


def _cmd_plot(args) -> int:
    from usv_swarm.results.plots import plot_results

    for path in plot_results(args.results):
        print(path)
    return 0


def _cmd_study(args) -> int:
    from usv_swarm.study import load_spec, markdown_table, run_study

    if args.workers is not None and args.workers < 1:
        print(f"usv-swarm study: --workers {args.workers}: expected an integer >= 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    spec = load_spec(args.spec)
    out = Path(args.out)
    rows, failures = run_study(spec, out, scheduler=args.scheduler, workers=args.workers, quiet=args.quiet,
                               plots=not args.no_plots, command=f"usv-swarm study {args.spec} --out {args.out}")
    print(markdown_table(rows), end="")
    print(f"table in {out / 'study.csv'} and {out / 'study.md'}")
    for failure in failures:
        print(f"usv-swarm study: run failed: {failure}", file=sys.stderr)
    return EXIT_RUN_FAILED if failures else 0


def build_parser() -> argparse.ArgumentParser:
    from usv_swarm.cli.help import TOOL_DESCRIPTION, TOOL_EPILOG, HelpfulParser, command_text
    from usv_swarm.scenario.preflight import MAX_RESULT_BYTES, MAX_STEPS
    from usv_swarm.cli.bridge import add_export_arguments, run_export_from_args
    from usv_swarm.cli.nodes import add_foxglove_arguments, add_parquet_argument, add_timing_arguments, register_commands
    from runtime.zenoh_config import add_zenoh_arguments

    parser = HelpfulParser(prog="usv-swarm", description=TOOL_DESCRIPTION, epilog=TOOL_EPILOG)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                title="commands (usv-swarm COMMAND --help for each)")

    p = sub.add_parser("build-fmu", help="compile a hull FMU from fmu_build/", **command_text("build-fmu"))
    p.add_argument("--model", default="usv3dof", help="the model folder in fmu_build/ (--list shows them)")
    p.add_argument("--list", action="store_true", help="list the buildable models with their descriptions and exit")
    p.add_argument("--out", help="output folder (default: build/fmu in the project)")
    p.set_defaults(func=_cmd_build_fmu)

    p = sub.add_parser("run", help="run a scenario and write its results folder", **command_text("run"))
    p.add_argument("scenario", help="scenario TOML file (docs/scenarios.md)")
    p.add_argument("--mode", choices=("inprocess", "lockstep", "realtime"), default="lockstep",
                   help="lockstep (the default): every node its own process over Zenoh, each step waits for "
                        "every input; realtime: the same nodes paced by the wall clock; inprocess: one process "
                        "(an FMU that embeds Python still gets a plant process of its own)")
    p.add_argument("--out", help="results folder (default: results/<scenario name>)")
    p.add_argument("--no-plots", action="store_true", help="skip drawing plots/*.png")
    add_parquet_argument(p)
    add_foxglove_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--plant-nodes", type=int, default=1, metavar="N",
                   help="lockstep/realtime: split the swarm across N plant nodes")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a results folder that holds an earlier run, once the new run has recorded a step")
    p.add_argument("--long-run", action="store_true",
                   help=f"confirm a run of more than {MAX_STEPS:,} steps or {MAX_RESULT_BYTES // 10**9} GB of results")
    add_timing_arguments(p)
    # The nodes of a local run link over their own private sockets; only a secure multi-host
    # configuration may replace that, never a bare endpoint (docs/security.md).
    add_zenoh_arguments(p, swarm=False, endpoints=False)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("plot", help="redraw the plots of a results folder", **command_text("plot"))
    p.add_argument("results", help="a results folder written by `usv-swarm run`")
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser("study", help="N seeded runs per stress family on Dask: a table and plots (docs/study.md)",
                       **command_text("study"))
    p.add_argument("spec", help="study spec TOML file")
    p.add_argument("--out", required=True, help="study folder: one results folder per run, study.csv, study.md, plots/")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://host:8786); default: a LocalCluster on this machine")
    p.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--no-plots", action="store_true", help="skip drawing plots/study.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no status line")
    p.set_defaults(func=_cmd_study)

    register_commands(sub)

    from usv_swarm.cli.console import add_console_command

    add_console_command(sub)

    p = sub.add_parser("export-mavlink", help="write a finished run's tau as MAVLink tlogs (DIR/mavlink/usv<N>.tlog)",
                       **command_text("export-mavlink"))
    add_export_arguments(p)
    p.set_defaults(func=run_export_from_args)
    return parser


def _format_warning(message, category, filename, lineno, line=None) -> str:
    """The project's warnings as one line for the user; other packages' as Python prints them."""
    from plants import HullFmuWarning

    if issubclass(category, HullFmuWarning):
        return f"usv-swarm: warning: {message}\n"
    return _python_format_warning(message, category, filename, lineno, line)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # After the parse: `--help` and a usage error need none of the numerics (scipy, numba: seconds).
    from plants import PlantError
    from usv_swarm.distributed import DistributedRunError
    from usv_swarm.results.plots import ResultsFolderError
    from usv_swarm.scenario.preflight import RunRefused
    from usv_swarm.results import ResultsWriteError
    from usv_swarm.scenario import ScenarioError
    from usv_swarm.study import StudySpecError

    warnings.formatwarning = _format_warning
    try:
        return args.func(args)
    except (ScenarioError, ResultsFolderError, RunRefused, StudySpecError) as exc:
        print(f"usv-swarm: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PlantError as exc:
        print(f"usv-swarm: plant failed: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except (DistributedRunError, ResultsWriteError) as exc:
        print(f"usv-swarm: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except KeyboardInterrupt:
        print("usv-swarm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
