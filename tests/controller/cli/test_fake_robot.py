"""`cleanfleet fake-robot` as a subprocess, driven by a raw-socket client written from the spec."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from collections.abc import Iterator

import pytest

START, SAFE, STOP, RESET = 128, 131, 173, 7
SENSORS, QUERY_LIST, STREAM, PAUSE_RESUME, DRIVE = 142, 149, 148, 150, 137


@pytest.fixture
def robot() -> Iterator[str]:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "controller",
            "fake-robot",
            "--listen",
            "127.0.0.1:0",
            "--seed",
            "3",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line, proc.stderr.read() if proc.stderr else "no output"
        yield json.loads(line)["oi"]
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0


class Client:
    """Blocking socket client: send raw opcodes, read exact byte counts with a deadline."""

    def __init__(self, url: str) -> None:
        host, port = url.removeprefix("socket://").rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)), timeout=5.0)

    def send(self, *data: int) -> None:
        self.sock.sendall(bytes(data))

    def read(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            assert chunk, "connection closed"
            buf += chunk
        return buf

    def quiet(self, seconds: float) -> bytes:
        """Everything that arrives within ``seconds``."""
        self.sock.settimeout(seconds)
        buf = b""
        try:
            while chunk := self.sock.recv(4096):
                buf += chunk
        except TimeoutError:
            pass
        finally:
            self.sock.settimeout(5.0)
        return buf


def test_fake_robot_speaks_the_open_interface(robot: str) -> None:
    cl = Client(robot)
    cl.send(SENSORS, 35)
    assert cl.quiet(0.2) == b""  # Off: only Start is heard
    cl.send(START, SAFE, SENSORS, 35)
    assert cl.read(1) == bytes([2])  # Safe

    # Stream [35, 43]: [19][n=5][35][mode][43][hi][lo][checksum], sum of all bytes = 0 mod 256.
    cl.send(STREAM, 2, 35, 43)
    cl.send(DRIVE, 0, 200, 0x80, 0x00)  # 200 mm/s straight
    frames = cl.read(8 * 20)
    encoders = []
    for i in range(0, len(frames), 8):
        f = frames[i : i + 8]
        assert f[0] == 19 and f[1] == 5 and f[2] == 35 and f[3] == 2 and f[4] == 43
        assert sum(f) & 0xFF == 0
        encoders.append(int.from_bytes(f[5:7], "big", signed=True))
    assert encoders[-1] > encoders[0]

    cl.send(PAUSE_RESUME, 0)
    cl.quiet(0.2)  # frames already on their way
    assert cl.quiet(0.2) == b""
    cl.send(QUERY_LIST, 3, 35, 39, 26)
    reply = cl.read(5)
    assert reply[0] == 2
    assert int.from_bytes(reply[1:3], "big", signed=True) == 200  # requested velocity
    assert int.from_bytes(reply[3:5], "big") == 2068  # battery capacity, mAh

    cl.send(STOP)
    cl.send(SENSORS, 35)
    assert cl.quiet(0.2) == b""
    cl.send(RESET)
    banner = cl.quiet(0.5)
    assert b"r3-robot/tags/release-stm32-3.7.7" in banner
    cl.sock.close()

    # The robot outlives a client (a ser2net bridge): a new connection finds it still Off.
    again = Client(robot)
    again.send(START, SENSORS, 35)
    assert again.read(1) == bytes([1])
    again.sock.close()
