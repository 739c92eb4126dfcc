"""The command line: every subcommand has help; usage errors are one `error:` line with exit code 2."""
import subprocess
import sys

import pytest

from hil.cli import COMMANDS


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_has_help(command):
    res = _cli(command, "--help")
    assert res.returncode == 0, res.stderr
    assert COMMANDS[command][1].split()[0] in res.stdout


@pytest.mark.parametrize("args", [("run", "--bogus"), ("bench", "nope"), ("frobnicate",), ("run", "--set")])
def test_usage_errors_are_one_line_with_exit_code_2(args):
    res = _cli(*args)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")


def test_debug_shows_the_traceback():
    res = _cli("--debug", "run", "--set", "bus.drop_rate=2")
    assert res.returncode != 0 and "Traceback" in res.stderr and "ConfigError" in res.stderr
