"""The console script and its subcommands, smoke-run in a subprocess as a user would."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

VENV_BIN = Path(sys.executable).parent
CLI = str(VENV_BIN / "ms-imagine")


def run(*args, timeout=120):
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env={**os.environ, "CI": "true"})


def test_help_lists_commands():
    out = run(CLI, "--help")
    assert out.returncode == 0, out.stderr
    assert "tasks" in out.stdout


def test_unknown_command_is_a_clear_error():
    out = run(CLI, "no-such-command")
    assert out.returncode == 2
    assert "unknown command 'no-such-command'" in out.stderr


def test_tasks_lists_registered_ids():
    out = run(CLI, "tasks")
    assert out.returncode == 0, out.stderr
    ids = out.stdout.split()
    from ms_imagine.list_tasks import registered_env_ids

    assert ids == registered_env_ids()
    assert all(i.endswith("-v1") for i in ids)


def test_tasks_runs_as_module():
    out = run(sys.executable, "-m", "ms_imagine.list_tasks", "--help")
    assert out.returncode == 0 and "--verbose" in out.stdout


@pytest.mark.parametrize("name", ["tasks"])
def test_subcommand_help(name):
    out = run(CLI, *name.split(), "--help")
    assert out.returncode == 0, out.stderr
