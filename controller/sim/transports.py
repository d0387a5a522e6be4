"""Byte endpoints for virtual robots — a device pump, real ptys and a TCP bridge.

A :class:`~oi.virtual_create2.VirtualCreate2` is sans-I/O; :func:`serve_device` gives it a life in
clock time over any :class:`~oi.link.Link`.  :func:`open_pty_pair` makes a real
pseudo-terminal whose slave path any pyserial client can open, like a USB serial adapter;
:func:`serve_tcp` is a raw TCP bridge (what ser2net does on a robot's Raspberry Pi).  Device
ends drop output nobody reads, as a UART does, instead of buffering it.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from collections.abc import Callable

from controller.runtime.clock import Clock
from oi.link import DEFAULT_MAX_PENDING, Link, LinkError, StreamLink, memory_link_pair
from oi.virtual_create2 import VirtualCreate2

STREAM_PERIOD_S = 0.015


async def serve_device(
    device: VirtualCreate2, link: Link, clock: Clock, period: float = STREAM_PERIOD_S
) -> None:
    """Pump bytes both ways and step ``device`` in ``clock`` time until the link ends.

    Host bytes are handed to the device as they arrive and its replies go out at once; the
    device is stepped every ``period`` by the clock time that actually passed, so a late
    wake-up is caught up rather than lost.
    """
    if not 0.001 <= period <= 1.0:
        raise ValueError(f"period must be in 0.001..1.0 s, got {period!r}")

    async def flush() -> None:
        out = device.output()
        if out:
            await link.write(out)

    async def pump_in() -> None:
        while data := await link.read(4096):
            device.receive(data)
            await flush()

    async def tick() -> None:
        last = clock.now()
        due = last
        while True:
            due += period
            await clock.sleep(due - clock.now())
            now = clock.now()
            device.step(max(0.0, now - last))
            last = now
            if due < now - 10 * period:
                due = now  # far behind (a stalled loop, a debugger): resume the grid from here
            await flush()

    ticker = asyncio.create_task(tick())
    try:
        await pump_in()
    except LinkError:
        pass  # the peer went away while we wrote: the same as end of stream
    finally:
        ticker.cancel()
        with contextlib.suppress(asyncio.CancelledError, LinkError):
            await ticker


class PtyLink(StreamLink):
    """The master side of a pseudo-terminal as a device-end :class:`~oi.link.Link`."""

    def __init__(
        self,
        path: str,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        read_transport: asyncio.BaseTransport,
        slave_fd: int,
        max_pending: int,
    ) -> None:
        super().__init__(f"pty://{path}", reader, writer, max_pending=max_pending, overflow="drop")
        self.path = path
        self._read_transport = read_transport
        self._slave_fd: int | None = slave_fd

    def close(self) -> None:
        super().close()
        self._read_transport.close()
        if self._slave_fd is not None:
            os.close(self._slave_fd)
            self._slave_fd = None


async def open_pty_pair(max_pending: int = DEFAULT_MAX_PENDING) -> tuple[str, PtyLink]:
    """A new pty: ``(slave path for the host's pyserial, device-side link on the master)``."""
    master, slave = os.openpty()
    try:
        # Raw from the start: bytes written before the host opens the port must not be
        # echoed back or have CR/LF rewritten (OI note 13).
        tty.setraw(slave)
        path = os.ttyname(slave)
        loop = asyncio.get_running_loop()
        reader = asyncio.StreamReader(limit=max_pending)
        read_protocol = asyncio.StreamReaderProtocol(reader)
        read_transport, _ = await loop.connect_read_pipe(
            lambda: read_protocol, os.fdopen(master, "rb", buffering=0)
        )
        write_protocol = asyncio.StreamReaderProtocol(asyncio.StreamReader())
        write_transport, _ = await loop.connect_write_pipe(
            lambda: write_protocol, os.fdopen(os.dup(master), "wb", buffering=0)
        )
    except BaseException:
        os.close(slave)
        with contextlib.suppress(OSError):
            os.close(master)
        raise
    writer = asyncio.StreamWriter(write_transport, write_protocol, reader, loop)
    # The slave stays open on our side so the master never reads a hang-up (EIO) while no
    # host has the port open: a serial line has no end of file.
    return path, PtyLink(path, reader, writer, read_transport, slave, max_pending)


class DeviceServer:
    """One virtual robot behind a raw TCP port: one client at a time, like ser2net."""

    def __init__(self, device: VirtualCreate2, clock: Clock, period: float) -> None:
        self.device = device
        self._clock = clock
        self._period = period
        self._host_end, self._device_end = memory_link_pair()
        self._client: asyncio.StreamWriter | None = None
        self._server: asyncio.Server | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self.url = ""
        self.connections = 0

    async def _start(self, host: str, port: int) -> None:
        self._server = await asyncio.start_server(self._on_client, host, port)
        sock = self._server.sockets[0]
        bound_host, bound_port = sock.getsockname()[:2]
        self.url = f"socket://{bound_host}:{bound_port}"
        # The robot lives whether or not anyone is connected.
        self._tasks = [
            asyncio.create_task(
                serve_device(self.device, self._device_end, self._clock, self._period)
            ),
            asyncio.create_task(self._to_client()),
        ]

    async def _to_client(self) -> None:
        while data := await self._host_end.read(4096):
            client = self._client
            if client is None or client.is_closing():
                continue  # nobody listening: the bytes are gone, as on a wire
            if client.transport.get_write_buffer_size() > DEFAULT_MAX_PENDING:
                continue  # a client that stopped reading loses output, never memory
            client.write(data)

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._client is not None:
            writer.close()  # port in use (ser2net refuses a second client the same way)
            return
        self._client = writer
        self.connections += 1
        try:
            while data := await reader.read(4096):
                await self._host_end.write(data)
        except (ConnectionError, LinkError):
            pass
        finally:
            self._client = None
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()

    async def serve_forever(self) -> None:
        if self._server is None:
            raise RuntimeError("DeviceServer is not listening: create it with serve_tcp()")
        await asyncio.gather(*self._tasks)

    async def aclose(self) -> None:
        if self._server is not None:
            self._server.close()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        if self._client is not None:
            self._client.close()
        self._host_end.close()
        self._device_end.close()
        if self._server is not None:
            await self._server.wait_closed()


async def serve_tcp(
    device_factory: Callable[[], VirtualCreate2],
    host: str,
    port: int,
    clock: Clock,
    *,
    period: float = STREAM_PERIOD_S,
) -> DeviceServer:
    """Start serving one virtual robot on ``host:port`` (0 picks a free port); see ``url``."""
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be in 0..65535, got {port!r}")
    server = DeviceServer(device_factory(), clock, period)
    await server._start(host, port)
    return server
