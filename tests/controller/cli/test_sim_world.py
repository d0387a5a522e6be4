"""`cleanfleet sim-world` as a process writes one JSON line, then robots and lasers on TCP ports."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from controller.lidar.scip_host import ScipClient, VersionInfo
from oi import commands as C
from oi.packets import OIMode
from oi.stream import Frame, StreamParser


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("socket://").rsplit(":", 1)
    s = socket.create_connection((host, int(port)), timeout=10)
    s.settimeout(10)
    return s


def _read_until(sock: socket.socket, done: object, limit_s: float = 10.0) -> bytes:
    buf = bytearray()
    end = time.monotonic() + limit_s
    while time.monotonic() < end and not done(bytes(buf)):  # type: ignore[operator]
        chunk = sock.recv(65536)
        if not chunk:
            break
        buf += chunk
    return bytes(buf)


@pytest.mark.timeout(60)
def test_sim_world_serves_oi_and_laser_bytes(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "controller",
            "sim-world",
            "--robots",
            "2",
            "--speed",
            "2",
            "--seed",
            "3",
            "--truth",
            str(truth),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        info = json.loads(proc.stdout.readline())
        assert [r["name"] for r in info["robots"]] == ["r1", "r2"]
        assert info["truth"] == str(truth)
        r1 = info["robots"][0]
        assert r1["oi"].startswith("socket://127.0.0.1:")
        assert r1["dock"] == pytest.approx([3.5, 0.36, -1.5707963267948966])

        ids = [35, 7, 43, 44]
        with _connect(r1["oi"]) as oi:
            oi.sendall(C.start() + C.stream(ids))
            parser = StreamParser(ids)
            frames: list[Frame] = []
            buf = bytearray()
            end = time.monotonic() + 15
            while len(frames) < 20 and time.monotonic() < end:
                chunk = oi.recv(4096)
                assert chunk, "the OI endpoint closed"
                buf += chunk
                frames += [e for e in parser.feed(chunk) if isinstance(e, Frame)]
            assert len(frames) >= 20
            assert frames[-1][35] == OIMode.PASSIVE

        client = ScipClient()
        with _connect(r1["laser"]) as laser:
            laser.sendall(client.request_version())
            raw = _read_until(laser, lambda b: b.endswith(b"\n\n"))
            events = client.feed(raw)
            assert any(isinstance(e, VersionInfo) for e in events)

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        lines = truth.read_text().splitlines()
        assert lines
        last = json.loads(lines[-1])
        assert len(last["robots"]) == 2 and "dirt_grid" in last
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.timeout(60)
def test_sim_world_serves_ptys(tmp_path: Path) -> None:
    serial = pytest.importorskip("serial")
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller", "sim-world", "--robots", "1", "--pty",
         "--truth", str(tmp_path / "t.jsonl")],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        r1 = json.loads(proc.stdout.readline())["robots"][0]
        assert r1["oi"].startswith("/dev/") and r1["laser"].startswith("/dev/")
        port = serial.serial_for_url(r1["oi"], baudrate=115200, timeout=5)
        try:
            port.write(C.start() + C.stream([35]))
            parser = StreamParser([35])
            frames: list[Frame] = []
            end = time.monotonic() + 15
            while len(frames) < 5 and time.monotonic() < end:
                frames += [e for e in parser.feed(port.read(64)) if isinstance(e, Frame)]
            assert len(frames) >= 5 and frames[-1][35] == OIMode.PASSIVE
        finally:
            port.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.timeout(60)
def test_sim_world_night_command_on_stdin_and_eof_stops_it(tmp_path: Path) -> None:
    truth = tmp_path / "t.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "controller", "sim-world", "--robots", "1", "--seed", "4",
         "--truth", str(truth), "--truth-period", "0.1", "--control-stdin"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert proc.stdin is not None and proc.stdout is not None
        json.loads(proc.stdout.readline())

        def ask(cmd: dict[str, object]) -> dict[str, object]:
            assert proc.stdin is not None and proc.stdout is not None
            proc.stdin.write(json.dumps(cmd) + "\n")
            proc.stdin.flush()
            reply: dict[str, object] = json.loads(proc.stdout.readline())
            return reply

        def deposited() -> float:
            lines = [json.loads(x) for x in truth.read_text().splitlines() if x.strip()]
            return float(lines[-1]["dirt"]["deposited"])

        time.sleep(0.5)
        before = deposited()
        night = ask({"cmd": "night", "seconds": 3600})
        assert night["ok"] is True and night["seconds"] == 3600.0
        # The factory's floor gathers thousands of units an hour; the truth shows them at once.
        assert float(night["deposited"]) > 1000  # type: ignore[arg-type]
        assert deposited() >= before + float(night["deposited"])  # type: ignore[arg-type]
        last = json.loads(truth.read_text().splitlines()[-1])
        assert 0 < last["cleanable"]["rate_share"] < 1
        assert 0 < last["cleanable"]["remaining"] < last["dirt"]["remaining"]
        bad = ask({"cmd": "night", "seconds": -5})
        assert bad["ok"] is False and "seconds" in str(bad["error"])
        assert ask({"cmd": "fly"})["ok"] is False
        proc.stdin.close()  # the controller went away: the world must not linger
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
