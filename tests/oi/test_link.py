"""Tests the async link's in-memory pairs, bounded writes, a loop never stalling on a full port."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time

import pytest

from controller.runtime.clock import LoopClock, run_virtual
from controller.sim.endpoints import close_endpoint, open_pty, serve_device, serve_pty
from oi import commands as c
from oi.link import LinkError, LinkFullError, memory_link_pair, open_link
from oi.packets import OIMode
from oi.stream import Frame, StreamParser
from oi.virtual_create2 import COUNTS_PER_MM, VirtualCreate2


def test_memory_pair_round_trip_and_eof() -> None:
    async def main() -> None:
        host, dev = memory_link_pair(1024)
        await host.write(b"abc")
        await host.write(b"def")
        assert await dev.read(4) == b"abcd"
        assert await dev.read() == b"ef"
        await dev.write(b"xyz")
        dev.close()
        assert await host.read() == b"xyz"
        assert await host.read() == b""
        with pytest.raises(LinkError):
            await host.write(b"late")

    run_virtual(main)


def test_memory_pair_is_bounded() -> None:
    async def main() -> None:
        host, dev = memory_link_pair(256)
        await host.write(bytes(200))
        with pytest.raises(LinkFullError, match="not reading"):
            await host.write(bytes(100))
        assert host.pending() == 200
        await dev.write(bytes(200))
        await dev.write(bytes(100))  # the device end drops, as a UART would
        assert dev.dropped_bytes == 100 and dev.pending() == 200
        drained = asyncio.create_task(host.drain())
        await asyncio.sleep(0)
        assert not drained.done()
        assert len(await dev.read(4096)) == 200
        await drained

    run_virtual(main)


def test_link_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="max_pending"):
        memory_link_pair(8)
    with pytest.raises(ValueError, match="overflow"):
        memory_link_pair(host_overflow="block")  # type: ignore[arg-type]

    async def main() -> None:
        host, _ = memory_link_pair()
        with pytest.raises(ValueError, match="max_bytes"):
            await host.read(0)
        with pytest.raises(ValueError, match="baudrate"):
            await open_link("/dev/null", baudrate=12)
        with pytest.raises(ValueError, match="socket://HOST:PORT"):
            await open_link("socket://nohost")

    asyncio.run(main())


def test_virtual_time_device_over_memory_streams_exactly() -> None:
    """A whole virtual second costs no wall time and yields exactly 66 frames."""

    async def main() -> tuple[int, int]:
        host, dev_end = memory_link_pair()
        device = VirtualCreate2()
        server = asyncio.create_task(serve_device(device, dev_end, LoopClock()))
        await host.write(c.start() + c.full() + c.stream([35, 43]) + c.drive_direct(100, 100))
        parser = StreamParser([35, 43])
        frames: list[Frame] = []
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        while loop.time() - t0 < 1.0:
            frames += [e for e in parser.feed(await host.read()) if isinstance(e, Frame)]
        host.close()
        await server
        assert all(f[35] == OIMode.FULL for f in frames)
        return len(frames), frames[-1][43] - frames[0][43]

    n, counts = run_virtual(main)
    assert 66 <= n <= 67
    # Frames 15 ms apart at 100 mm/s: counts between the first and last frame.
    assert counts == pytest.approx((n - 1) * 0.015 * 100.0 * COUNTS_PER_MM, abs=1.0)


class LagProbe:
    """Ticks every 2 ms and records the worst gap: a stalled loop shows as a long gap."""

    def __init__(self) -> None:
        self.worst = 0.0
        self.ticks = 0
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        last = time.perf_counter()
        while True:
            await LoopClock().sleep(0.002)
            now = time.perf_counter()
            self.worst = max(self.worst, now - last)
            self.ticks += 1
            last = now

    def __enter__(self) -> LagProbe:
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()


async def _flood(link: object, chunk: bytes, limit: int) -> int:
    """Write until the link refuses; returns the bytes it accepted."""
    written = 0
    with pytest.raises(LinkFullError):
        for _ in range(limit):
            await link.write(chunk)  # type: ignore[attr-defined]
            written += len(chunk)
            await asyncio.sleep(0)
    return written


# The issue asks for no stall over 50 ms. The stall being guarded against is unbounded
# (pyserial-asyncio-fast 0.16 blocks the loop until the peer reads again); our link measured
# a worst gap of ~11 ms on a loaded 2-core machine.
STALL_BOUND_S = 0.050


async def _read_master(fd: int, max_bytes: int = 4096) -> bytes:
    """What the pty's master has, once it has any (a peer that reads only when asked)."""
    loop = asyncio.get_running_loop()
    ready = loop.create_future()
    loop.add_reader(fd, lambda: ready.done() or ready.set_result(None))
    try:
        await ready
    finally:
        loop.remove_reader(fd)
    return os.read(fd, max_bytes)


def test_pty_peer_that_stops_reading_never_stalls_the_loop() -> None:
    async def main() -> None:
        pty = open_pty()
        host = await open_link(pty.path, max_pending=4096)
        with LagProbe() as probe:
            accepted = await _flood(host, bytes(range(256)) * 4, 100_000)
            await LoopClock().sleep(0.05)
        assert host.pending() <= 4096
        assert probe.ticks > 10 and probe.worst < STALL_BOUND_S, probe.worst
        # Everything accepted arrives, in order, once the peer reads again; drain completes.
        received = bytearray()
        while len(received) < accepted:
            received += await asyncio.wait_for(_read_master(pty.master, 65536), 5.0)
        await asyncio.wait_for(host.drain(), 5.0)
        assert received == (bytes(range(256)) * 4) * (accepted // 1024)
        # After a drained partial write the fd is not left registered (the spin bug).
        await host.write(b"\x80")
        assert await asyncio.wait_for(_read_master(pty.master), 5.0) == b"\x80"
        with LagProbe() as idle:
            await LoopClock().sleep(0.1)
        assert idle.ticks > 10
        await host.aclose()
        os.close(pty.master)
        os.close(pty.slave)

    asyncio.run(main())


def test_device_end_drops_output_when_the_host_stops_reading() -> None:
    async def main() -> None:
        host_end, device_end = memory_link_pair(4096)
        ep = await serve_pty(host_end)
        host = await open_link(ep.url)
        with LagProbe() as probe:
            for _ in range(2000):
                await device_end.write(bytes(512))
                await asyncio.sleep(0)
        assert ep.dropped > 0 and device_end.pending() <= 4096
        assert probe.worst < STALL_BOUND_S, probe.worst
        await host.aclose()
        await close_endpoint(ep)
        device_end.close()

    asyncio.run(main())


def test_socket_peer_that_stops_reading_never_stalls_the_loop() -> None:
    async def main() -> None:
        hold: list[asyncio.StreamWriter] = []

        async def silent(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            hold.append(writer)  # accept, never read

        server = await asyncio.start_server(silent, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        host = await open_link(f"socket://127.0.0.1:{port}", max_pending=8192)
        with LagProbe() as probe:
            await _flood(host, bytes(4096), 1_000_000)
        assert host.pending() <= 8192
        assert probe.worst < STALL_BOUND_S, probe.worst
        host.close()
        for w in hold:
            w.close()
        server.close()
        with contextlib.suppress(Exception):
            await server.wait_closed()

    asyncio.run(main())
