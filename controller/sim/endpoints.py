"""Provides virtual devices' byte endpoints (a device pump, a raw TCP bridge and a pty) in
clock time.

A :class:`~oi.virtual_create2.VirtualCreate2` is sans-I/O; :func:`serve_device` gives it a life
in clock time over any :class:`~oi.link.Link` (the device end of an in-memory pair, say).
The host end of such a link is then served as a real endpoint: :func:`serve_tcp` is a raw
TCP bridge, one client at a time (what ser2net does on a robot's Raspberry Pi,
``socket://host:port``); :func:`serve_pty` a raw pseudo-terminal whose slave path any pyserial
client opens like a USB serial adapter (:func:`open_pty` makes it).  The device's output is
read continuously: with no client attached, or with a client that does not keep up, bytes
are lost exactly as they are on a UART, never queued without bound.  :func:`close_endpoint`
stops serving.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import tty
from dataclasses import dataclass, field

from controller.runtime.clock import Clock
from oi.link import Link, LinkError
from oi.virtual_create2 import VirtualCreate2

STREAM_PERIOD_S = 0.015
MAX_CLIENT_BUFFER = 64 * 1024  # bytes queued to a slow TCP client before output is dropped
READ_SIZE = 65536  # the most taken from the served link at once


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


@dataclass
class Endpoint:
    """One served link: its URL and what it has done."""

    url: str
    bytes_out: int = 0
    bytes_in: int = 0
    dropped: int = 0
    clients: int = 0
    _tasks: list[asyncio.Task[None]] = field(default_factory=list, repr=False)
    _closers: list[object] = field(default_factory=list, repr=False)


class _TcpBridge:
    """A host-side link served on a TCP port, one client at a time (as ser2net does)."""

    def __init__(self, link: Link, max_client_buffer: int, read_size: int) -> None:
        self.link = link
        self.max_client_buffer = max_client_buffer
        self.read_size = read_size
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
            data = await self.link.read(self.read_size)
            if not data:
                return
            w = self.writer
            if w is None or w.is_closing():
                ep.dropped += len(data)
                continue  # nobody listening: the bytes are gone, as on a wire
            if w.transport.get_write_buffer_size() > self.max_client_buffer:
                ep.dropped += len(data)
                continue  # a client that stopped reading loses output, never memory
            w.write(data)
            ep.bytes_out += len(data)

    async def on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        assert self.endpoint is not None
        if self.writer is not None and not self.writer.is_closing():
            writer.close()  # the port is in use (ser2net refuses a second client the same way)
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


async def serve_tcp(
    link: Link,
    host: str,
    port: int = 0,
    *,
    max_client_buffer: int = MAX_CLIENT_BUFFER,
    read_size: int = READ_SIZE,
) -> Endpoint:
    """Serve ``link`` on ``host:port`` (0 = an ephemeral port); the URL is ``socket://``.

    Output the link gives while no client is attached, or while more than
    ``max_client_buffer`` bytes wait for a client that stopped reading, is dropped (counted
    in ``dropped``), ``read_size`` bytes at most at a time.
    """
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be in 0..65535, got {port!r}")
    bridge = _TcpBridge(link, max_client_buffer, read_size)
    server = await asyncio.start_server(bridge.on_client, host, port)
    sock = server.sockets[0]
    h, p = sock.getsockname()[:2]
    ep = Endpoint(url=f"socket://{h}:{p}")
    bridge.endpoint = ep
    ep._tasks.append(asyncio.create_task(bridge.pump_out()))
    ep._closers += [server, bridge]
    return ep


@dataclass(frozen=True)
class Pty:
    """A raw pseudo-terminal: the slave's path for the host, the master's fd for the device."""

    path: str
    master: int
    slave: int


def open_pty() -> Pty:
    """A new pseudo-terminal, raw from the start: bytes written before the host opens the
    port must not be echoed back or have CR/LF rewritten (OI note 13).  The slave stays
    open on our side so that the master never reads a hang-up while no host has the port
    open: a serial line has no end of file."""
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        path = os.ttyname(slave)
    except BaseException:
        os.close(slave)
        os.close(master)
        raise
    return Pty(path, master, slave)


async def serve_pty(link: Link) -> Endpoint:
    """Serve ``link`` on a new pseudo-terminal (:func:`open_pty`); the URL is the slave's path.

    What the host cannot take at once (the kernel's buffer is full) is dropped, counted in
    ``dropped``.
    """
    pty = open_pty()
    master = pty.master
    os.set_blocking(master, False)
    ep = Endpoint(url=pty.path)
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
            data = await link.read(READ_SIZE)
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
        os.close(pty.slave)

    ep._tasks += [asyncio.create_task(pump_in()), asyncio.create_task(pump_out())]
    ep._closers.append(close)
    return ep


async def close_endpoint(ep: Endpoint) -> None:
    """Stop serving ``ep``: its pumps stop, a TCP port stops listening and hangs up on its
    client, a pty is closed."""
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
