"""Serving a simulated world's devices as real byte endpoints: TCP or ptys.

Each device of :class:`~controller.sim.inprocess.SimWorld` is bridged to one endpoint that
behaves like a ser2net raw TCP port on a real robot (``socket://host:port``) or like a USB
serial adapter (a pty).  The device's output is read continuously: with no client attached,
or with a client that does not keep up, bytes are lost exactly as they are on a UART, never
queued without bound.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import tty
from dataclasses import dataclass, field

from oi.link import Link

MAX_CLIENT_BUFFER = 64 * 1024  # bytes queued to a slow TCP client before output is dropped


@dataclass
class Endpoint:
    """One served device: its URL and what it has done."""

    url: str
    bytes_out: int = 0
    bytes_in: int = 0
    dropped: int = 0
    clients: int = 0
    _tasks: list[asyncio.Task[None]] = field(default_factory=list, repr=False)
    _closers: list[object] = field(default_factory=list, repr=False)


class _TcpBridge:
    """A host-side link served on a TCP port, one client at a time (as ser2net does)."""

    def __init__(self, link: Link) -> None:
        self.link = link
        self.writer: asyncio.StreamWriter | None = None
        self.endpoint: Endpoint | None = None
        self.handlers: set[asyncio.Task[None]] = set()

    def close_clients(self) -> list[asyncio.Task[None]]:
        """Hang up on the client (it sees EOF); returns the handlers to wait for."""
        if self.writer is not None:
            self.writer.close()
        return list(self.handlers)

    async def pump_out(self) -> None:
        assert self.endpoint is not None
        ep = self.endpoint
        while True:
            data = await self.link.read(65536)
            if not data:
                return
            w = self.writer
            if w is None or w.is_closing():
                ep.dropped += len(data)
                continue
            if w.transport.get_write_buffer_size() > MAX_CLIENT_BUFFER:
                ep.dropped += len(data)
                continue
            w.write(data)
            ep.bytes_out += len(data)

    async def on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        assert self.endpoint is not None
        if self.writer is not None and not self.writer.is_closing():
            writer.close()  # the port is in use
            return
        task = asyncio.current_task()
        if task is not None:
            self.handlers.add(task)
            task.add_done_callback(self.handlers.discard)
        self.writer = writer
        self.endpoint.clients += 1
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    break
                self.endpoint.bytes_in += len(data)
                await self.link.write(data)
        except (ConnectionError, OSError):
            pass
        finally:
            if self.writer is writer:
                self.writer = None
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()


async def serve_tcp_link(link: Link, host: str, port: int = 0) -> Endpoint:
    """Serve ``link`` on ``host:port`` (0 = an ephemeral port)."""
    bridge = _TcpBridge(link)
    server = await asyncio.start_server(bridge.on_client, host, port)
    sock = server.sockets[0]
    h, p = sock.getsockname()[:2]
    ep = Endpoint(url=f"socket://{h}:{p}")
    bridge.endpoint = ep
    ep._tasks.append(asyncio.create_task(bridge.pump_out()))
    ep._closers += [server, bridge]
    return ep


async def serve_pty_link(link: Link) -> Endpoint:
    """Serve ``link`` on a new pseudo-terminal; the URL is the pty's device path."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    ep = Endpoint(url=path)
    loop = asyncio.get_running_loop()
    incoming: asyncio.Queue[bytes] = asyncio.Queue()

    def readable() -> None:
        try:
            data = os.read(master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: no process has the slave open
            if exc.errno != errno.EIO:
                raise
            return
        if data:
            incoming.put_nowait(data)

    loop.add_reader(master, readable)

    async def pump_in() -> None:
        while True:
            data = await incoming.get()
            ep.bytes_in += len(data)
            await link.write(data)

    async def pump_out() -> None:
        while True:
            data = await link.read(65536)
            if not data:
                return
            try:
                n = os.write(master, data)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise
                n = 0
            ep.bytes_out += n
            ep.dropped += len(data) - n

    def close() -> None:
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)

    ep._tasks += [asyncio.create_task(pump_in()), asyncio.create_task(pump_out())]
    ep._closers.append(close)
    return ep


async def close_endpoint(ep: Endpoint) -> None:
    for t in ep._tasks:
        t.cancel()
    for t in ep._tasks:
        with contextlib.suppress(asyncio.CancelledError):
            await t
    for c in ep._closers:
        if isinstance(c, asyncio.Server):
            c.close()  # stop listening
        elif isinstance(c, _TcpBridge):
            handlers = c.close_clients()
            if handlers:
                await asyncio.gather(*handlers, return_exceptions=True)
        elif callable(c):
            c()
