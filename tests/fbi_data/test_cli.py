"""The fbi-data command line: help for every subcommand, one-line errors, exit codes."""

import subprocess
import sys

import pytest

from fbi_data.cli import build_parser

SUBCOMMANDS = sorted(build_parser()._subparsers._group_actions[0].choices)


def _run(*args):
    return subprocess.run([sys.executable, "-m", "fbi_data.cli", *args], capture_output=True, text=True)


def test_expected_subcommands_exist():
    assert {"validate", "rollout", "replay", "inspect", "layout"} <= set(SUBCOMMANDS)


def test_top_level_help_runs_as_a_program():
    r = _run("--help")
    assert r.returncode == 0 and all(cmd in r.stdout for cmd in SUBCOMMANDS)


@pytest.mark.parametrize("cmd", SUBCOMMANDS)
def test_every_subcommand_has_help_describing_its_options(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([cmd, "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0
    assert "usage: fbi-data" in out and len(out.splitlines()) >= 4
    parser = build_parser()._subparsers._group_actions[0].choices[cmd]
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, f"{cmd} {action.option_strings} has no help text"


@pytest.mark.parametrize("cmd", SUBCOMMANDS)
def test_bad_arguments_give_one_line_and_exit_2(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([cmd, "--no-such-flag"])
    assert exc.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "error" in lines[0]


def test_bad_argument_from_the_shell_is_one_line():
    r = _run("rollout", "--episodes", "many", "--out", "/tmp/x.h5")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "invalid int value" in r.stderr


def test_missing_file_is_one_clear_line():
    r = _run("replay", "--traj", "/nonexistent/rl.h5", "--out", "/tmp/never.zarr")
    assert r.returncode == 1
    assert r.stderr.strip().splitlines()[-1].startswith("fbi-data replay: error: /nonexistent/rl.h5")
    assert "Traceback" not in r.stderr
