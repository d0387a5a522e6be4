"""The console, driven through a real pty, issues a command and shows the reply and events."""

from __future__ import annotations

import asyncio
import os
import pty
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from controller.app.control import ControlServer
from controller.cli.console import parse_line


def test_parse_line() -> None:
    assert parse_line("clean r1 r2") == ("clean", {"robots": ["r1", "r2"]})
    assert parse_line("status") == ("status", {})
    assert parse_line("log level debug") == ("log_level", {"level": "debug"})
    assert parse_line("robot disable r2") == ("robot_disable", {"robots": ["r2"]})
    assert parse_line('plan {"seed": 3}') == ("plan", {"seed": 3})
    assert parse_line("   ") is None


class _ServerThread(threading.Thread):
    def __init__(self, path: Path) -> None:
        super().__init__(daemon=True)
        self.path = path
        self.calls: list[tuple[str, dict[str, Any]]] = []
        self.ready = threading.Event()
        self.loop = asyncio.new_event_loop()
        self.server: ControlServer | None = None

    async def handler(self, method: str, params: dict[str, Any]) -> Any:
        self.calls.append((method, params))
        if method == "status":
            return {"robots": [{"name": "r1", "state": "idle"}, {"name": "r2", "state": "idle"}]}
        if method == "dock":
            assert self.server is not None
            self.server.publish({"event": "state", "robot": "r1", "state": "DOCKING"})
            return {"docking": params.get("robot", "all")}
        return {"ok": method}

    def run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.server = ControlServer(self.handler, self.path)
        self.loop.run_until_complete(self.server.start())
        self.ready.set()
        self.loop.run_forever()


def _read_until(fd: int, needle: bytes, timeout: float = 20.0) -> bytes:
    buf = b""
    end = time.monotonic() + timeout
    while needle not in buf:
        left = end - time.monotonic()
        assert left > 0, f"timed out waiting for {needle!r}; screen so far: {buf[-2000:]!r}"
        r, _, _ = select.select([fd], [], [], min(left, 0.5))
        if r:
            try:
                buf += os.read(fd, 65536)
            except OSError:
                break
    return buf


def test_console_over_pty() -> None:
    path = Path(tempfile.mkdtemp(prefix="cf-", dir="/tmp")) / "c.sock"
    srv = _ServerThread(path)
    srv.start()
    assert srv.ready.wait(10)
    master, slave = pty.openpty()
    env = dict(os.environ, TERM="xterm", COLUMNS="120", LINES="40", PROMPT_TOOLKIT_NO_CPR="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller", "console", "--socket", str(path), "--history", str(path.parent / "h")],
        stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True,
    )  # fmt: skip
    os.close(slave)
    try:
        _read_until(master, b"cleanfleet>")
        time.sleep(0.3)  # let the prompt settle before typing, as a person would
        os.write(master, b"dock r1\r")
        screen = _read_until(master, b"docking")
        if b"DOCKING" not in screen:  # the live event may arrive just after the reply
            screen += _read_until(master, b"DOCKING")
        assert b"r1" in screen
        # Wait for the prompt to come back, then leave as a user would.
        tail = screen[screen.rfind(b"docking") :]
        if b"cleanfleet>" not in tail:
            _read_until(master, b"cleanfleet>")
        time.sleep(0.3)
        os.write(master, b"quit\r")
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
        assert srv.server is not None
        asyncio.run_coroutine_threadsafe(srv.server.close(), srv.loop).result(5)
        srv.loop.call_soon_threadsafe(srv.loop.stop)
        shutil.rmtree(path.parent, ignore_errors=True)
    assert ("dock", {"robot": "r1"}) in srv.calls
    assert proc.returncode == 0
