"""How the `usv-swarm` command line explains itself: one formatter for every parser, the
descriptions and the examples of each command's ``--help``.

`HelpfulParser` is the parser class of the top level; argparse builds every subcommand's
parser (and theirs) with the class of the parser it hangs from, so each one gets the
formatter without every ``add_parser`` call having to name it.
"""

from __future__ import annotations

import argparse

#: What `usv-swarm --help` says before the list of commands.
TOOL_DESCRIPTION = """\
Co-simulation and deployment of swarms of unmanned surface vehicles (USVs): hull FMUs
stepped by fmpy, the paper's three-layer swarm controller, Zenoh nodes, a MAVLink bridge.
SI units and the NED frame throughout. Each command has its own --help."""

TOOL_EPILOG = """\
examples:
  usv-swarm run scenarios/paper_sim1_static_obstacles.toml --out results/sim1
  usv-swarm run my_hull.toml --mode inprocess --no-plots
  usv-swarm build-fmu --list
  usv-swarm plot results/sim1

exit codes: 0 done; 2 bad input, nothing run; 3 the run failed or ended early (partial
results kept, marked incomplete); 4 a realtime run that was not clean; 130 interrupted.
Documentation: README.md and docs/ (scenarios.md for the scenario format)."""

#: Per command: (description, epilog with examples). The one-line `help` in the command
#: list stays with the add_parser call.
COMMANDS = {
    "build-fmu": ("Compile one of the project's hull models (fmu_build/<model>/) into a co-simulation FMU. "
                  "Commands that need a built-in FMU (builtin:<model> in a scenario) build it themselves "
                  "when it is missing or its sources changed.",
                  """\
examples:
  usv-swarm build-fmu --list                 the models and what each is
  usv-swarm build-fmu                        build/fmu/usv3dof.fmu
  usv-swarm build-fmu --model otter --out hulls"""),
    "run": ("Run a scenario file and write its results folder: trajectory.csv, obstacles.csv, "
            "task_errors.csv, metrics.json, scenario.toml and plots/*.png. The default mode, lockstep, "
            "starts every node (plants, controller, operator, recorder) as its own process over Zenoh and "
            "writes the same files, byte for byte, as inprocess.",
            """\
examples:
  usv-swarm run scenarios/paper_sim1_static_obstacles.toml --out results/sim1
  usv-swarm run scenarios/mixed_fleet.toml --mode inprocess --no-plots
  usv-swarm run scenarios/paper_sim2_moving_obstacles.toml --plant-nodes 3 --out results/sim2
  usv-swarm run scenarios/paper_sim1_static_obstacles.toml --out results/sim1 --overwrite

The scenario format: docs/scenarios.md. Exit codes: usv-swarm --help."""),
    "plot": ("Redraw plots/*.png of a results folder, from its Parquet files where it has them, else "
             "from its CSV files.",
             """\
example:
  usv-swarm plot results/sim1"""),
    "study": ("N seeded runs of each stress family on Dask (a LocalCluster on this machine unless "
              "--scheduler is given): one results folder per run, study.csv, study.md and plots/study.png. "
              "Started again on the same folder, it runs only the runs it lacks (docs/study.md).",
              """\
examples:
  usv-swarm study my_study.toml --out results/my_study --workers 2
  usv-swarm study my_study.toml --out results/my_study --scheduler tcp://192.0.2.5:8786"""),
    "node": ("One node of the distributed co-simulation, for runs across hosts (docs/deployment.md). "
             "`usv-swarm run` starts these itself on one host.",
             """\
examples:
  usv-swarm node plant --scenario sim.toml --usv 1,2,3 --connect tcp/192.0.2.1:7447
  usv-swarm node recorder --scenario sim.toml --out results/sim --connect tcp/192.0.2.1:7447"""),
    "teleop": ("Send the running swarm's operator node a new command X_h: the centre the swarm "
               "follows and its spread.",
               """\
examples:
  usv-swarm teleop --center 100 50 --sigma 80 --scenario sim.toml
  usv-swarm teleop --center 0 0 --sigma 80 --swarm demo --run-id 3f2a --connect tcp/192.0.2.1:7447"""),
    "console": ("The operator's web page (docs/console.md). Live: joins the running swarm as `usv-swarm teleop` "
                "does and shows the USVs with headings and trails, the obstacles with r_o and R_o, the target "
                "and the commanded spread, and the run's status; a click or drag on the map moves the target, "
                "a slider sets sigma, a button makes the operator stop the run safely. With --replay it plays "
                "a finished results folder with a time slider. It prints the URL to open, with the token "
                "every request needs; it listens on 127.0.0.1 unless --host is given.",
                """\
examples:
  usv-swarm console                                   this user's one live local run
  usv-swarm console --run-id r5f0c2a9e61b7 --port 0   one of several, any free port
  usv-swarm console --replay results/sim1
  usv-swarm console --scenario sim1.toml --run-id r1 --zenoh-config pki/console/zenoh.json5 --host 0.0.0.0"""),
    "router": ("A Zenoh router that nodes on several hosts connect to (docs/deployment.md).",
               """\
example:
  usv-swarm router --listen tcp/0.0.0.0:7447"""),
    "certs": ("Make a CA, a certificate per node and the Zenoh configs of a secure multi-host run: "
              "mutual TLS and the router's access control (docs/security.md).",
              """\
example:
  usv-swarm certs secure --swarm demo --router 192.0.2.1"""),
    "export-mavlink": ("Write a finished run's tau as MAVLink telemetry logs, DIR/mavlink/usv<N>.tlog, "
                       "through a mapping profile (docs/mavlink.md).",
                       """\
example:
  usv-swarm export-mavlink results/sim1 --profile ardupilot-guided"""),
}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Paragraphs of descriptions and epilogs wrapped, examples kept line for line, each option's default shown.

    A paragraph (lines between blank lines) with an indented line is an example block and
    is printed as written. The default is appended unless the help text already states it
    (a default computed at run time, "default: results/<scenario name>", is only words) or
    there is none to show: None (not given), False (a flag), an empty list (a repeatable option).
    """

    def _fill_text(self, text, width, indent):
        paragraphs = text.split("\n\n")
        return "\n\n".join(p if any(line.startswith(" ") for line in p.splitlines())
                           else super(HelpFormatter, self)._fill_text(p, width, indent) for p in paragraphs)

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, [], argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


class HelpfulParser(argparse.ArgumentParser):
    """An ArgumentParser whose formatter is `HelpFormatter` unless told otherwise."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def command_text(name: str) -> dict:
    """The description and epilog keywords of command `name`'s add_parser call."""
    description, epilog = COMMANDS[name]
    return {"description": description, "epilog": epilog}
