"""The command line: every subcommand has help; usage errors are one `error:` line with exit code 2."""
import subprocess
import sys

import pytest

from hil.cli.main import COMMANDS


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_has_help(command, capsys):
    """In this process (a fresh interpreter per command would spend seconds importing the same libraries);
    the entry point in a fresh interpreter is tested below."""
    from hil.cli.main import main

    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code in (0, None)
    assert COMMANDS[command][1].split()[0] in capsys.readouterr().out


def test_help_in_a_fresh_interpreter_lists_every_command():
    res = _cli("--help")
    assert res.returncode == 0, res.stderr
    assert all(name in res.stdout for name in COMMANDS)


@pytest.mark.parametrize("args", [("run", "--bogus"), ("bench", "nope"), ("frobnicate",), ("run", "--set"),
                                  ("bench", "rig", "--repeat", "x")])
def test_usage_errors_are_one_line_with_exit_code_2(cli, args):
    res = cli(*args)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")


def test_a_usage_error_in_a_fresh_interpreter_is_exit_2():
    res = _cli("run", "--bogus")
    assert res.returncode == 2 and res.stderr.startswith("error: ") and res.stderr.count("\n") == 1
    assert "--bogus" in res.stderr


def test_debug_shows_the_traceback():
    res = _cli("--debug", "run", "--set", "bus.drop_rate=2")
    assert res.returncode != 0 and "Traceback" in res.stderr and "ConfigError" in res.stderr


def test_debug_works_after_the_command_too():
    res = _cli("run", "--set", "run.duration_s=1e308", "--debug")
    assert res.returncode != 0 and "Traceback" in res.stderr and "ConfigError" in res.stderr


def test_bad_input_is_exit_2_before_anything_is_written(cli, tmp_path):
    res = _cli("run", "--set", "run.duration_s=1e308", "--out", str(tmp_path / "never"))
    assert res.returncode == 2 and res.stderr.startswith("error: ") and res.stderr.count("\n") == 1
    assert "'run.duration_s'" in res.stderr and not (tmp_path / "never").exists()
    res = cli("run", "--out", "")
    assert res.returncode == 2 and "--out: must name a folder" in res.stderr


def test_run_list_shows_every_key_with_its_range(cli):
    from hil.rig.scenario import SCHEMA

    res = cli("run", "--list")
    assert res.returncode == 0
    lines = res.stdout.splitlines()
    for section, keys in SCHEMA.items():
        for key, spec in keys.items():
            line = next(ln for ln in lines if ln.strip().startswith(f"{section}.{key} = "))
            assert spec.rule in line and spec.help in line
