"""`cleanfleet doctor` against `cleanfleet sim-world` and `cleanfleet fake-robot` processes: the
lines, the JSON, the exit codes, and config errors."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.cli import main
from tests.support.service import start_world, write_config


@pytest.fixture(scope="module")
def world() -> Iterator[dict[str, Any]]:
    proc, endpoints = start_world("--robots", "1")
    try:
        yield endpoints
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def lines_by_check(out: str) -> dict[str, tuple[str, str]]:
    """check -> (status, rest of the line), from the text output."""
    got = {}
    for line in out.splitlines():
        _robot, status, check, rest = line.split(maxsplit=3)
        got[check] = (status, rest)
    return got


def test_sim_world_robot_on_its_dock_passes_with_move(
    world: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = write_config(tmp_path, world)
    rc = main(["doctor", "--config", str(cfg), "--move", "--seconds", "0.5"])
    out = capsys.readouterr().out
    got = lines_by_check(out)
    assert rc == 0, out
    for check in ("oi-port", "battery", "sensors", "dock", "modes", "move"):
        assert got[check][0] == "pass", out
    for check in ("laser-port", "laser-vv", "laser-pp", "laser-ii"):
        assert got[check][0] == "pass", out
    # Timing under a loaded CI machine may bunch frames or scans: a warning, never a failure.
    assert got["stream"][0] in ("pass", "warn") and got["laser-stream"][0] in ("pass", "warn")
    assert "URG-04LX" in got["laser-vv"][1]
    assert "on its dock" in got["dock"][1]
    # Docked, Safe would drop on the charger (OI note 3): the mode check and the move use Full.
    assert "Full" in got["modes"][1] and "back and forward in Full" in got["move"][1]
    assert got["firmware"][0] == "skip"  # no --reset: the robot was not rebooted


def test_json_and_reset_read_the_firmware(
    world: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = write_config(tmp_path, world)
    rc = main(["doctor", "--config", str(cfg), "--reset", "--json", "--seconds", "0.3"])
    results = json.loads(capsys.readouterr().out)
    assert rc == 0
    by = {r["check"]: r for r in results}
    assert by["firmware"]["status"] == "pass" and by["firmware"]["values"]["firmware"] == "3.7.7"
    assert by["move"]["status"] == "skip"
    assert {r["robot"] for r in results} == {world["robots"][0]["name"]}
    assert by["stream"]["values"]["frames"] > 10


@pytest.fixture
def fake_robot() -> Iterator[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller", "fake-robot", "--listen", "127.0.0.1:0"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        yield json.loads(proc.stdout.readline())["oi"]
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def config(tmp_path: Path, robots: list[tuple[str, str]]) -> Path:
    lines = [
        "[fleet]",
        'name = "doc"',
        f'state_dir = "{tmp_path / "state"}"',
        f'control_socket = "{tmp_path / "control.sock"}"',
    ]
    for name, oi in robots:
        lines += ["[[robots]]", f'name = "{name}"', f'oi = "{oi}"', "dock = [0.0, 0.0, 0.0]"]
    path = tmp_path / "fleet.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_fake_robot_passes_and_a_dead_one_fails_the_run(
    fake_robot: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = config(tmp_path, [("good", fake_robot), ("dead", "socket://127.0.0.1:9")])
    rc = main(["doctor", "--config", str(cfg), "--seconds", "0.3", "--timeout", "0.3"])
    out = capsys.readouterr().out
    assert rc == 1, out
    good = [line for line in out.splitlines() if line.startswith("good")]
    dead = [line for line in out.splitlines() if line.startswith("dead")]
    assert not any(" fail " in line for line in good), out
    assert any(" fail " in line and "connection refused" in line for line in dead), out
    # Only the robot asked for.
    rc = main(["doctor", "--config", str(cfg), "--robot", "good", "--seconds", "0.3"])
    out = capsys.readouterr().out
    assert rc == 0 and "dead" not in out


def test_config_errors_exit_2_naming_the_file_and_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = config(tmp_path, [("r1", "socket://127.0.0.1:9")])
    assert main(["doctor", "--config", str(cfg), "--robot", "r9"]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("cleanfleet doctor: ") and "fleet.toml: robots: no robot named 'r9'" in err
    )
    bad = tmp_path / "bad.toml"
    bad.write_text('[fleet]\nname = "x"\n[[robots]]\nname = "r1"\noi = "htp:/nonsense"\n')
    assert main(["doctor", "--config", str(bad)]) == 2
    assert "bad.toml: robots[0]" in capsys.readouterr().err
    assert main(["doctor", "--config", str(cfg), "--seconds", "0"]) == 2
    assert "measure_s" in capsys.readouterr().err


def test_refuses_while_the_service_answers_on_its_control_socket(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = config(tmp_path, [("r1", "socket://127.0.0.1:9")])
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(tmp_path / "control.sock"))
        s.listen()
        assert main(["doctor", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "service of fleet 'doc' is running" in err and "systemctl stop cleanfleet@doc" in err
    # A socket file left by a crashed service is no obstacle: the run goes on (and fails on r1).
    assert main(["doctor", "--config", str(cfg), "--timeout", "0.2"]) == 1
