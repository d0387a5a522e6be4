"""Runs the service end to end, `cleanfleet run` against a simulated fleet on sockets under a fake
systemd, through READY → WATCHDOG → a survey → SIGTERM → every robot stopped, nothing lost.

Two real processes, as in production: `cleanfleet sim-world` serves the robots on
``socket://`` ports (as ser2net bridges would), `cleanfleet run --config` is the service.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from controller.app.control import ControlClient
from controller.runtime.store import DB_NAME
from tests.support.service import start_world, write_config


def _notifications(sock: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


class _Notifications:
    """Drains the notify socket on a thread, as systemd does: a datagram queue nobody reads
    fills after ~10 messages, and the service (rightly) drops what does not fit."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.got: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.got += _notifications(self.sock)
            time.sleep(0.02)

    def stop(self) -> list[str]:
        self._stop.set()
        self._thread.join()
        self.got += _notifications(self.sock)
        return self.got


async def _wait_cells(path: Path, want: int, timeout: float) -> tuple[int, bool]:
    """Start a survey; wait until the fleet reports ``want`` dirt observations (or
    ``timeout``). Returns the observations reported and whether any robot was surveying."""
    client = await ControlClient.connect(path)
    try:
        reply = await client.call("survey")
        assert "result" in reply, reply
        end = time.monotonic() + timeout
        seen, surveying = 0, False
        while time.monotonic() < end:
            status = (await client.call("status"))["result"]
            # Observations (cell visits with the vacuum on) the fleet has handed to its store.
            seen = sum(int(r.get("dirt_observations", 0)) for r in status["robots"])
            surveying = surveying or any(r.get("state") == "survey" for r in status["robots"])
            if seen >= want and surveying:
                break
            await asyncio.sleep(0.5)
        return seen, surveying
    finally:
        await client.close()


def _last_truth(path: Path) -> list[dict[str, Any]]:
    lines = path.read_text().strip().splitlines()
    return [json.loads(x) for x in lines[-6:]]


@pytest.mark.timeout(240)
def test_sigterm_mid_mission_stops_robots_and_loses_nothing() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="cf-svc-", dir="/tmp"))
    world_proc, world = start_world(
        "--robots", "2", "--speed", "1", "--seed", "3",
        "--truth", str(tmp / "truth.jsonl"), "--truth-period", "0.2",
    )  # fmt: skip
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp / "notify.sock"))
    notify.setblocking(False)
    cfg = write_config(tmp, world, 'log_level = "info"')
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp / "notify.sock"), WATCHDOG_USEC="1000000")
    env.pop("WATCHDOG_PID", None)
    service = subprocess.Popen(
        [sys.executable, "-m", "controller", "run", "--config", str(cfg)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
    )  # fmt: skip
    drain = _Notifications(notify)
    try:
        got = drain.got
        end = time.monotonic() + 90
        while not any(m.startswith("READY=1") for m in got):
            assert service.poll() is None, f"service exited early with {service.returncode}"
            assert time.monotonic() < end, f"no READY=1 within 90 s; got {got}"
            time.sleep(0.2)
        ready_text = next(m for m in got if m.startswith("READY=1"))
        assert "unreachable" not in ready_text, ready_text
        sock_path = tmp / "run" / "control.sock"
        assert (os.stat(sock_path).st_mode & 0o777) == 0o660
        cells, surveying = asyncio.run(_wait_cells(sock_path, want=2, timeout=75))
        assert surveying, "no robot ever started the survey"
        service.send_signal(signal.SIGTERM)
        rc = service.wait(timeout=15)  # the unit's TimeoutStopSec
        assert rc == 0
        got = drain.stop()
        kinds = [m.split("=", 1)[0] for m in got]
        assert "WATCHDOG" in kinds
        assert kinds.index("READY") < kinds.index("STOPPING")
        assert not sock_path.exists()
        # Every observation the fleet reported is in the store.
        con = sqlite3.connect(tmp / "state" / DB_NAME)
        stored = con.execute("SELECT COUNT(*) FROM dirt_observations").fetchone()[0]
        con.close()
        assert cells >= 2, "fewer than 2 dirt observations within 75 s"
        assert stored >= cells
        # Robots are stopped and out of Safe/Full (Passive, then Off after Stop): they charge
        # on a dock and no longer move.
        time.sleep(1.5)
        last = _last_truth(tmp / "truth.jsonl")
        for r in last[-1]["robots"]:
            assert r["mode"] in (0, 1), r
        for a, b in zip(last[-2]["robots"], last[-1]["robots"], strict=True):
            assert a["pose"] == b["pose"], (a["name"], a["pose"], b["pose"])
    finally:
        if service.poll() is None:
            service.kill()
        world_proc.terminate()
        try:
            world_proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            world_proc.kill()
        drain.stop()
        notify.close()
        shutil.rmtree(tmp, ignore_errors=True)
