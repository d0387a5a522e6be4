"""In the command table, --help lists what is installed and unknown commands fail with exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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


def test_sim_refuses_more_robots_than_the_world_has_docks(tmp_path: Path) -> None:
    # The factory has three docks; a fourth robot would start on the floor with no home
    # (it used to end in a TypeError once the world was running).
    with pytest.raises(SystemExit, match=r"--robots must be in 1\.\.3 for factory\.json"):
        main(["sim", "--robots", "5", "--out", str(tmp_path / "run")])
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(SystemExit, match="cannot read"):
        main(["sim", "--world", str(bad), "--out", str(tmp_path / "run2")])


def test_sim_options_follow_the_command_line() -> None:
    import argparse

    from controller.cli.sim import configure, sim_options

    parser = argparse.ArgumentParser()
    configure(parser)
    plain = sim_options(parser.parse_args([]))
    assert not plain.wall_follow and plain.keepout  # the factory's pit is a no-go zone
    follow = sim_options(parser.parse_args(["--wall-follow", "--no-keepout", "--night", "0"]))
    assert follow.wall_follow and not follow.keepout
    assert follow.survey_interval_s == follow.wait_before_clean_s == 0.0
