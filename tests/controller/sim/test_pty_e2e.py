"""Runs end to end over a real pty, host pyserial link <-> kernel pty <-> virtual Create 2."""

from __future__ import annotations

import asyncio
import contextlib

from controller.runtime.clock import LoopClock
from controller.sim.endpoints import close_endpoint, serve_device, serve_pty
from oi import commands as c
from oi.link import StreamLink, memory_link_pair, open_link
from oi.packets import OIMode, PacketId
from oi.stream import Frame, StreamParser
from oi.virtual_create2 import VirtualCreate2


async def _frames(link: StreamLink, parser: StreamParser, count: int) -> list[Frame]:
    out: list[Frame] = []
    async with asyncio.timeout(10.0):
        while len(out) < count:
            out += [e for e in parser.feed(await link.read()) if isinstance(e, Frame)]
    return out


async def _until_quiet(link: StreamLink, gap: float) -> bytes:
    """What arrives until the line has been silent for ``gap`` seconds."""
    got = b""
    while True:
        try:
            async with asyncio.timeout(gap):
                got += await link.read()
        except TimeoutError:
            return got


def test_drive_over_a_real_pty() -> None:
    async def main() -> None:
        host_end, device_end = memory_link_pair()
        endpoint = await serve_pty(host_end)
        path = endpoint.url
        device = VirtualCreate2(seed=7)
        server = asyncio.create_task(serve_device(device, device_end, LoopClock()))
        host = await open_link(path)
        assert host.serial is not None and host.serial.bytesize == 8
        parser = StreamParser([PacketId.GROUP_100])
        await host.write(c.start() + c.safe() + c.stream([100]) + c.drive_direct(200, 200))
        frames = await _frames(host, parser, 20)
        last = frames[-1]
        assert last[PacketId.OI_MODE] == OIMode.SAFE
        assert last[PacketId.REQUESTED_RIGHT_VELOCITY] == 200
        assert last[43] > frames[0][43] and last[44] > frames[0][44]

        # Start: back to Passive, the wheels stop, and a Drive is then ignored.
        await host.write(c.start())
        await _frames(host, parser, 3)
        await host.write(c.drive_direct(300, 300))
        settled = await _frames(host, parser, 10)
        assert all(f[PacketId.OI_MODE] == OIMode.PASSIVE for f in settled)
        assert settled[-1][43] == settled[0][43] and settled[-1][44] == settled[0][44]
        assert settled[-1][PacketId.REQUESTED_RIGHT_VELOCITY] == 200  # the last accepted one
        assert parser.stats.checksum_errors == 0

        # Leave it as a driver must (OI note 2): Start then Stop, and the line goes quiet.
        await host.write(c.start() + c.stop())
        await host.drain()
        await _until_quiet(host, 0.1)
        assert device.mode == OIMode.OFF
        assert await _until_quiet(host, 0.1) == b""
        await host.aclose()
        device_end.close()
        server.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await server
        await close_endpoint(endpoint)

    asyncio.run(main())
