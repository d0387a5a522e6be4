"""The fault proxy forwards bytes unchanged both ways until a switch is thrown, and each switch
does what it says: a reset ends the connection, garbage is spliced in, a stall swallows, a
refusal keeps clients out, and bytes sent to the robot reach it."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.sim.faultproxy import FaultProxy, split_socket_url


async def _echo_upstream() -> tuple[asyncio.Server, str, list[bytes]]:
    """A 'robot' that echoes what it gets and records it."""
    got: list[bytes] = []

    async def on(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while data := await reader.read(4096):
            got.append(data)
            writer.write(data)
            await writer.drain()
        writer.close()

    server = await asyncio.start_server(on, "127.0.0.1", 0)
    host, port = server.sockets[0].getsockname()[:2]
    return server, f"socket://{host}:{port}", got


async def _read_exactly(reader: asyncio.StreamReader, n: int) -> bytes:
    return await asyncio.wait_for(reader.readexactly(n), 5)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.binary(min_size=1, max_size=3000), min_size=1, max_size=8))
def test_bytes_pass_unchanged_both_ways(chunks: list[bytes]) -> None:
    async def main() -> None:
        server, url, got = await _echo_upstream()
        proxy = FaultProxy(url)
        host, port = split_socket_url(await proxy.start())
        reader, writer = await asyncio.open_connection(host, port)
        for c in chunks:
            writer.write(c)
        await writer.drain()
        data = b"".join(chunks)
        assert await _read_exactly(reader, len(data)) == data
        assert b"".join(got) == data
        writer.close()
        await proxy.close()
        server.close()

    asyncio.run(main())


def test_switches() -> None:
    async def main() -> None:
        server, url, got = await _echo_upstream()
        proxy = FaultProxy(url)
        host, port = split_socket_url(await proxy.start())
        reader, writer = await asyncio.open_connection(host, port)
        writer.write(b"ab")
        assert await _read_exactly(reader, 2) == b"ab"
        # Garbage reaches the service, not the robot.
        proxy.garbage(b"\xff\x00")
        assert await _read_exactly(reader, 2) == b"\xff\x00"
        # Bytes for the robot reach it as if the service had sent them.
        assert proxy.to_robot(b"\x80")
        assert await _read_exactly(reader, 1) == b"\x80"  # echoed back
        assert got[-1] == b"\x80"
        # A stall swallows what the robot says; the connection stays.
        proxy.stall(0.3)
        writer.write(b"zz")
        await writer.drain()
        await asyncio.sleep(0.1)
        assert proxy.stats.stalled_bytes == 2
        await asyncio.sleep(0.3)
        writer.write(b"ok")
        assert await _read_exactly(reader, 2) == b"ok"
        # A reset ends it: the service reads end of stream (or a reset).
        assert proxy.reset()
        with pytest.raises((asyncio.IncompleteReadError, ConnectionError)):
            await _read_exactly(reader, 1)
        # A refusal keeps new clients out for a while, then lets them in.
        proxy.refuse(0.3)
        r2, w2 = await asyncio.open_connection(host, port)
        with pytest.raises((asyncio.IncompleteReadError, ConnectionError)):
            await _read_exactly(r2, 1)
        await asyncio.sleep(0.35)
        r3, w3 = await asyncio.open_connection(host, port)
        w3.write(b"back")
        assert await _read_exactly(r3, 4) == b"back"
        assert proxy.stats.resets >= 1 and proxy.stats.refused >= 1
        for w in (writer, w2, w3):
            w.close()
        await proxy.close()
        server.close()

    asyncio.run(main())


def test_a_url_that_is_not_a_socket_is_refused() -> None:
    with pytest.raises(ValueError, match="socket://HOST:PORT"):
        split_socket_url("/dev/ttyUSB0")
