"""`cleanfleet halt` gives every configured robot Drive 0 then Start, and each ends in Passive;
unreachable ones are named, and the exit code says whether all were reached.

The robots are virtual Create 2s served on TCP ports (as ser2net serves a real one), each
driving in Safe mode as a controller killed mid-clean leaves it.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller.cli import halt
from controller.runtime.clock import LoopClock
from controller.sim.endpoints import close_endpoint, serve_device, serve_tcp
from oi import commands
from oi.link import memory_link_pair
from oi.packets import OIMode
from oi.virtual_create2 import VirtualCreate2


class _Recording(VirtualCreate2):
    """A Create 2 that keeps every byte the host sent it."""

    def __init__(self) -> None:
        super().__init__(seed=0)
        self.heard = bytearray()

    def receive(self, data: bytes | bytearray | memoryview) -> None:
        self.heard += bytes(data)
        super().receive(data)


class _Robots:
    """Virtual robots on TCP ports, served by a loop on a thread of their own (the command
    under test runs its own loop, as it does under systemd)."""

    def __init__(self, n: int) -> None:
        self.devices = [_Recording() for _ in range(n)]
        self.urls: list[str] = []
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self.loop.run_until_complete, args=(self._serve(),))
        self._thread.start()
        assert self._ready.wait(30)

    async def _serve(self) -> None:
        self._stop = asyncio.Event()
        served = []
        for dev in self.devices:
            # Driving in Safe mode on its last command, as a crashed controller leaves it.
            dev.receive(commands.start() + commands.safe() + commands.drive(200, 0x8000))
            assert dev.mode is OIMode.SAFE and dev.actuators.left_mm_s == 200
            dev.heard.clear()
            host, device = memory_link_pair()
            ep = await serve_tcp(host, "127.0.0.1", 0)
            task = asyncio.create_task(serve_device(dev, device, LoopClock()))
            served.append((ep, task, host, device))
            self.urls.append(ep.url)
        self._ready.set()
        await self._stop.wait()
        for ep, task, host, device in served:
            task.cancel()
            await close_endpoint(ep)
            host.close()
            device.close()

    def close(self) -> None:
        assert self._stop is not None
        self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)
        self.loop.close()


@pytest.fixture
def robots() -> Iterator[_Robots]:
    r = _Robots(2)
    try:
        yield r
    finally:
        r.close()


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()  # nobody listens here now: a connect is refused
    return port


def _config(tmp_path: Path, urls: list[str]) -> Path:
    text = '[fleet]\nname = "test"\n'
    for i, url in enumerate(urls):
        text += f'\n[[robots]]\nname = "r{i + 1}"\noi = "{url}"\ndock = [0.0, 0.0, 0.0]\n'
    path = tmp_path / "fleet.toml"
    path.write_text(text)
    return path


def _halt(config: Path, timeout: float = 2.0) -> int:
    parser = argparse.ArgumentParser()
    halt.configure(parser)
    return halt.run(parser.parse_args(["--config", str(config), "--timeout", str(timeout)]))


def _settled(robots: _Robots) -> None:
    # The bytes cross a TCP bridge and a memory link on the robots' loop: wait for them.
    for _ in range(200):
        done = asyncio.run_coroutine_threadsafe(asyncio.sleep(0.01, True), robots.loop)
        done.result(5)
        if all(len(d.heard) >= len(halt.HALT_BYTES) for d in robots.devices):
            return


def test_every_robot_gets_drive_0_then_start_and_ends_in_passive(
    robots: _Robots, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = _halt(_config(tmp_path, robots.urls))
    _settled(robots)
    out = capsys.readouterr().out.splitlines()
    assert rc == 0, out
    assert [line.split()[:2] for line in out] == [["r1", "ok"], ["r2", "ok"]]
    for dev in robots.devices:
        assert bytes(dev.heard) == commands.drive(0, 0) + commands.start()
        assert dev.mode is OIMode.PASSIVE
        assert dev.actuators.left_mm_s == 0 and dev.actuators.right_mm_s == 0


def test_an_unreachable_robot_is_named_and_fails_the_exit_code(
    robots: _Robots, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    dead = f"socket://127.0.0.1:{_closed_port()}"
    rc = _halt(_config(tmp_path, [robots.urls[0], dead, robots.urls[1]]), timeout=1.0)
    _settled(robots)
    lines = capsys.readouterr().out.splitlines()
    assert rc == 1
    assert [line.split()[:2] for line in lines] == [
        ["r1", "ok"],
        ["r2", "unreachable"],
        ["r3", "ok"],
    ]
    assert dead in lines[1]
    # The dead one did not hold the others up: both live robots were stopped.
    assert all(d.mode is OIMode.PASSIVE for d in robots.devices)


def test_a_bad_config_touches_nothing(
    robots: _Robots, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[fleet]\nname = "test"\n')
    assert _halt(bad) == 2
    assert "robots" in capsys.readouterr().err
    assert all(d.mode is OIMode.SAFE and not d.heard for d in robots.devices)
