"""The command table: --help lists what is installed; unknown commands fail with exit 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

from controller.cli import available_commands, main


def test_help_lists_available_commands(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name, _, _ in available_commands():
        assert name in out


def test_unknown_command_exits_2(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["no-such-command"]) == 2
    assert "unknown command" in capsys.readouterr().err


def test_console_script_runs() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "controller", "--help"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0 and "bench" in proc.stdout


def test_bench_fleet_rejects_a_laser_skip_out_of_range() -> None:
    with pytest.raises(SystemExit, match=r"--laser-skip must be in 0\.\.9, got 10"):
        main(["bench", "fleet", "--laser-skip", "10", "--sizes", "3"])
