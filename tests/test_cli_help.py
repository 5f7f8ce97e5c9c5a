"""The command line explains itself: every command's --help describes it, every option has help
text and shows its default, the commands give examples; `build-fmu --list` lists the models."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from conftest import PROJECT_ROOT
from fmu_build import list_models
from usv_swarm.cli import build_parser, main
from usv_swarm.cli.help import HelpfulParser


def _parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command words, parser) of `parser` and of every subcommand under it, found by walking the parser."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def _shows_no_default(default) -> bool:
    return default in (None, False, [], argparse.SUPPRESS)


def help_problems(parser: argparse.ArgumentParser) -> list[str]:
    """What the --help of `parser` and its subcommands lacks: a description, a subcommand's or an
    option's help text, a default that is not shown. Read from each parser's formatted help."""
    problems = []
    for path, sub in _parsers(parser):
        command = " ".join(("usv-swarm", *path))
        if not sub.description:
            problems.append(f"{command}: no description")
        formatter = sub._get_formatter()
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
                continue
            name = "/".join(action.option_strings) or action.dest
            if isinstance(action, argparse._SubParsersAction):
                listed = {choice.dest for choice in action._choices_actions if choice.help}
                problems += [f"{command} {c}: no help in the command list" for c in action.choices if c not in listed]
                continue
            block = formatter._format_action(action)
            if not action.help or not action.help.strip():
                problems.append(f"{command} {name}: no help text")
            elif not _shows_no_default(action.default) and "default" not in block:
                problems.append(f"{command} {name}: its default {action.default!r} is not shown")
    return problems


def test_every_command_and_option_of_usv_swarm_explains_itself():
    assert help_problems(build_parser()) == []


def test_the_check_finds_what_a_parser_leaves_unexplained():
    parser = HelpfulParser(prog="demo", description="a demo")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("go", help="go somewhere", description="Go.")
    p.add_argument("--fast", action="store_true")
    p.add_argument("--speed", type=float, default=2.0, help="how fast [m/s]")
    plain = sub.add_parser("quiet", formatter_class=argparse.HelpFormatter)
    plain.add_argument("--speed", type=float, default=2.0, help="how fast [m/s]")
    assert help_problems(parser) == ["usv-swarm quiet: no help in the command list",
                                     "usv-swarm go --fast: no help text",
                                     "usv-swarm quiet: no description",
                                     "usv-swarm quiet --speed: its default 2.0 is not shown"]


@pytest.mark.parametrize("path", [path for path, _ in _parsers(build_parser())], ids=" ".join)
def test_each_help_prints_and_exits_0(path, capsys):
    with pytest.raises(SystemExit) as info:
        main([*path, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: usv-swarm")
    if len(path) == 1:  # a command of the top level: its examples
        assert "example" in out and f"usv-swarm {path[0]}" in out.split("example", 1)[1]


def test_the_top_level_help_describes_the_tool_and_lists_every_command():
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "--help"], capture_output=True, text=True,
                          cwd=PROJECT_ROOT, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "swarms of unmanned surface vehicles" in proc.stdout
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert len(commands) >= 9
    for name in commands:
        assert f"\n    {name} " in proc.stdout or f"\n    {name}\n" in proc.stdout, name
    assert "exit codes: 0 done; 2 bad input" in proc.stdout


def test_run_help_says_lockstep_is_the_default(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "lockstep (the default): every node its own process over Zenoh" in out
    assert "--start-timeout S how long to wait for the other nodes at the start [s] (default: 60.0)" in out


def test_build_fmu_list_names_every_buildable_model_with_its_description(capsys):
    assert main(["build-fmu", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    models = list_models()
    assert [line.split()[0] for line in lines] == [name for name, _ in models]
    assert {"usv3dof", "otter", "usv3dof_enu_deg"} <= {name for name, _ in models}
    usv3dof = next(line for line in lines if line.startswith("usv3dof "))
    assert "3-DOF surge-sway-yaw hull of the paper's 13 m USV (Eq. 1), NED frame" in usv3dof


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["node", "recorder", "--help"], ["console", "--help"]])
def test_help_imports_none_of_the_numerics(argv):
    """`--help` builds the parser only: scipy, numba and the controller took it to 2-11 s."""
    code = ("import sys\nfrom usv_swarm.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            "heavy = sorted(m for m in ('scipy', 'numba', 'controller', 'pyarrow', 'foxglove', 'matplotlib') "
            "if m in sys.modules)\nprint('HEAVY', heavy)")
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, cwd=PROJECT_ROOT,
                          timeout=120)
    assert "HEAVY []" in proc.stdout, proc.stdout[-300:] + proc.stderr[-300:]
