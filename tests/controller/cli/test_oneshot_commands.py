"""Each console command has a one-shot client, and each sends what the console would; `cleanfleet
run` refuses a control socket another instance serves, with exit 2."""

from __future__ import annotations

import asyncio
import contextlib
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.app.control import ControlServer
from controller.cli import main
from controller.cli.console import METHODS


@contextlib.contextmanager
def _server() -> Iterator[tuple[Path, list[tuple[str, dict[str, Any]]]]]:
    """A control server on a thread's loop that records every request."""
    seen: list[tuple[str, dict[str, Any]]] = []

    async def handler(method: str, params: dict[str, Any]) -> Any:
        seen.append((method, params))
        return {"ok": method}

    with tempfile.TemporaryDirectory(prefix="cf-", dir="/tmp") as d:
        path = Path(d) / "c.sock"
        loop = asyncio.new_event_loop()
        srv = ControlServer(handler, path)
        loop.run_until_complete(srv.start())
        t = threading.Thread(target=loop.run_forever, daemon=True)
        t.start()
        try:
            yield path, seen
        finally:
            asyncio.run_coroutine_threadsafe(srv.close(), loop).result(5)
            loop.call_soon_threadsafe(loop.stop)
            t.join(5)
            loop.close()


@pytest.mark.parametrize(
    ("argv", "want"),
    [
        (["reset", "r1", "r2"], [("reset", {"robot": "r1"}), ("reset", {"robot": "r2"})]),
        (["reset"], [("reset", {})]),
        (["pause", "r1"], [("pause", {"robot": "r1"})]),
        (["resume"], [("resume", {})]),
        (["dock", "r2"], [("dock", {"robot": "r2"})]),
        (["robot-disable", "r3"], [("robot_disable", {"robot": "r3"})]),
        (["robot-enable", "r3"], [("robot_enable", {"robot": "r3"})]),
        (["log-level", "debug"], [("log_level", {"level": "debug"})]),
        (["map-save", "/tmp/m.yaml"], [("map_save", {"path": "/tmp/m.yaml"})]),
        (["map-save"], [("map_save", {})]),
        (["keepout"], [("keepout", {})]),
        (
            ["keepout", "--set", "1,2,3,4", "--set", "0,0,0.5,0.5"],
            [("keepout", {"set": [[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.5, 0.5]]})],
        ),
        (["keepout", "--clear"], [("keepout", {"set": []})]),
        (["estop"], [("estop", {})]),
    ],
)
def test_one_shot_sends_what_the_console_would(
    argv: list[str], want: list[tuple[str, dict[str, Any]]], capsys: pytest.CaptureFixture[str]
) -> None:
    with _server() as (path, seen):
        assert main([argv[0], "--socket", str(path), *argv[1:]]) == 0
    assert seen == want
    assert '"ok"' in capsys.readouterr().out


def test_every_console_command_has_a_one_shot_twin() -> None:
    from controller.cli import COMMANDS

    one_shots = {name.replace("-", "_") for name, module, _ in COMMANDS if module == "oneshot"}
    # `plan` is the offline planner's name; the fleet's dry-run plan is the console's only.
    assert set(METHODS) - {"plan"} <= one_shots, set(METHODS) - one_shots


def test_run_refuses_a_live_socket_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with _server() as (path, seen):
        cfg = tmp_path / "f.toml"
        cfg.write_text(
            f'[fleet]\nname = "f"\nstate_dir = "{tmp_path / "state"}"\n'
            f'control_socket = "{path}"\n'
            '[[robots]]\nname = "r1"\noi = "socket://127.0.0.1:9"\ndock = [0, 0, 0]\n'
        )
        assert main(["run", "--config", str(cfg), "--connect-timeout", "0.1"]) == 2
        err = capsys.readouterr().err
        assert "fleet.control_socket" in err and "in use" in err and str(path) in err
        # The first instance still answers on its socket.
        assert main(["status", "--socket", str(path)]) == 0
        assert seen == [("status", {})]


def test_run_rejects_a_bad_speed(tmp_path: Path) -> None:
    assert main(["run", "--config", str(tmp_path / "none.toml"), "--speed", "0"]) == 2
