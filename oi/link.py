"""Provides Create 2 Open Interface transports as a thin async byte link (the only asyncio
file in ``oi``).

:func:`open_link` opens any pyserial URL: a device path (``/dev/serial/by-id/…``), a pty, or
``socket://host:port`` (a ser2net raw TCP bridge), always raw 8N1 without flow control
(OI note 13).  :func:`memory_link_pair` gives two connected in-memory ends with the same
interface, for virtual time (no file descriptors, so a ``VirtualTimeLoop`` never waits).

The link never stalls the event loop and never buffers without bound:

* pyserial-asyncio-fast 0.16 has two write bugs (its open PR #36).  Its eager write goes
  through ``serial.Serial.write``, which with ``write_timeout=0`` swallows EAGAIN and retries
  in a busy loop (pyserial #280): a peer that stops reading freezes the whole event loop.
  After a partial write it leaves the fd registered as a writer, so once the buffer drains the
  loop wakes on every iteration to an ``AssertionError``.  :class:`_SerialTransport` keeps the
  library's transport but writes with one non-blocking ``os.write`` and unregisters the writer
  when its buffer is empty.
* Every link holds at most ``max_pending`` unsent bytes.  A write that would exceed it
  raises :class:`LinkFullError` (``overflow="raise"``, the host default: a late motion command
  is worse than a loud failure) or is dropped and counted in ``dropped_bytes``
  (``overflow="drop"``, the device side: a UART nobody listens to just loses bytes).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import os
import urllib.parse
from typing import Any, Literal, Protocol

import serial
from serial_asyncio_fast import SerialTransport

Overflow = Literal["raise", "drop"]

DEFAULT_MAX_PENDING = 16 * 1024  # ~1.4 s of output at 115200 baud


class LinkError(ConnectionError):
    """The link failed (the port vanished, the peer closed while we wrote, …)."""


class LinkFullError(LinkError):
    """A write would have queued more than ``max_pending`` bytes: the peer is not reading."""


class Link(Protocol):
    """A bidirectional byte link to a robot (or, on the device side, to a host)."""

    url: str
    dropped_bytes: int

    async def read(self, max_bytes: int = 4096) -> bytes:
        """Up to ``max_bytes`` as soon as any are available; ``b""`` at end of stream."""
        ...

    async def write(self, data: bytes) -> None:
        """Queue ``data`` without waiting for the peer; bounded (see module docstring)."""
        ...

    async def drain(self) -> None:
        """Wait until the queued bytes fall below the low-water mark."""
        ...

    def pending(self) -> int:
        """Bytes written but not yet handed to the OS (or, in memory, not yet read)."""
        ...

    def close(self) -> None: ...

    async def aclose(self) -> None: ...


def _check_common(max_bytes: int) -> None:
    if not 1 <= max_bytes <= 1 << 24:
        raise ValueError(f"max_bytes must be in 1..{1 << 24}, got {max_bytes!r}")


def _check_options(max_pending: int, overflow: str) -> None:
    if not 64 <= max_pending <= 1 << 26:
        raise ValueError(f"max_pending must be in 64..{1 << 26}, got {max_pending!r}")
    if overflow not in ("raise", "drop"):
        raise ValueError(f"overflow must be 'raise' or 'drop', got {overflow!r}")


class _SerialTransport(SerialTransport):
    """pyserial-asyncio-fast's transport with a write path that cannot block or spin."""

    def _write_data(self, data: bytes | bytearray | memoryview) -> None:
        try:
            n = os.write(self._serial.fileno(), data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._fatal_error(exc, "Fatal write error on serial transport")
            return
        if n == len(data):
            if self._closing:
                self._close()
            return
        self._write_buffer.append(memoryview(data)[n:].tobytes())
        self._maybe_pause_protocol()
        self._ensure_writer()

    async def _call_connection_lost(self, exc: Exception | None, *, flush: bool) -> None:
        # Upstream runs tcdrain in a worker thread on close; with a peer that never reads
        # (a pty nobody drains) that thread never returns and interpreter exit hangs on it.
        # The kernel still sends what it holds after close, so skipping it loses nothing.
        await super()._call_connection_lost(exc, flush=False)

    def _write_ready(self) -> None:
        if not self._write_buffer:
            self._remove_writer()
            return
        data = b"".join(self._write_buffer)
        self._write_buffer.clear()
        self._write_data(data)
        if not self._write_buffer:
            self._remove_writer()
        self._maybe_resume_protocol()


class StreamLink:
    """A :class:`Link` over an asyncio stream pair (serial transport or TCP socket)."""

    def __init__(
        self,
        url: str,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        *,
        max_pending: int = DEFAULT_MAX_PENDING,
        overflow: Overflow = "raise",
    ) -> None:
        _check_options(max_pending, overflow)
        self.url = url
        self._reader = reader
        self._writer = writer
        self.max_pending = max_pending
        self.overflow: Overflow = overflow
        self.dropped_bytes = 0
        writer.transport.set_write_buffer_limits(high=max_pending // 2, low=max_pending // 8)

    @property
    def serial(self) -> Any:
        """The pyserial instance behind the link (``None`` for TCP)."""
        return self._writer.transport.get_extra_info("serial")

    async def read(self, max_bytes: int = 4096) -> bytes:
        _check_common(max_bytes)
        try:
            return await self._reader.read(max_bytes)
        except (OSError, serial.SerialException):
            # A vanished port or a hung-up pty is the end of this stream; the supervisor
            # above decides whether to reopen.
            return b""

    def pending(self) -> int:
        return self._writer.transport.get_write_buffer_size()

    async def write(self, data: bytes) -> None:
        if self._writer.transport.is_closing():
            raise LinkError(f"{self.url}: link is closed")
        if self.pending() + len(data) > self.max_pending:
            if self.overflow == "drop":
                self.dropped_bytes += len(data)
                return
            raise LinkFullError(
                f"{self.url}: {self.pending()} bytes already queued, peer is not reading "
                f"(max_pending={self.max_pending})"
            )
        self._writer.write(data)

    async def drain(self) -> None:
        try:
            await self._writer.drain()
        except (OSError, serial.SerialException) as exc:
            raise LinkError(f"{self.url}: {exc}") from exc

    def close(self) -> None:
        self._writer.close()

    async def aclose(self, timeout: float = 1.0) -> None:
        """Close after sending what is queued; after ``timeout`` s the rest is dropped."""
        if not 0.0 <= timeout <= 3600.0:
            raise ValueError(f"timeout must be in 0..3600 s, got {timeout!r}")
        self.close()
        # Shielded: a timeout must not cancel the transport's own close waiter.
        closed = asyncio.ensure_future(self._wait_closed())
        try:
            async with asyncio.timeout(timeout):
                await asyncio.shield(closed)
        except TimeoutError:
            # The peer is not reading: a graceful close would wait for it forever.
            self._writer.transport.abort()
            await closed

    async def _wait_closed(self) -> None:
        # An already broken link is fine: closing is all we wanted.
        with contextlib.suppress(OSError, serial.SerialException):
            await self._writer.wait_closed()


async def open_link(
    url: str,
    baudrate: int = 115200,
    *,
    max_pending: int = DEFAULT_MAX_PENDING,
    overflow: Overflow = "raise",
) -> StreamLink:
    """Open any pyserial URL as a :class:`Link`, raw 8N1 at ``baudrate``, no flow control."""
    if not 300 <= baudrate <= 4_000_000:
        raise ValueError(f"baudrate must be in 300..4000000, got {baudrate!r}")
    _check_options(max_pending, overflow)
    loop = asyncio.get_running_loop()
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme == "socket":
        if parsed.hostname is None or parsed.port is None:
            raise ValueError(f"url must be socket://HOST:PORT, got {url!r}")
        # The same path pyserial-asyncio-fast takes for socket://: asyncio's own socket
        # transport, which never blocks on a full send buffer.
        reader, writer = await asyncio.open_connection(parsed.hostname, parsed.port)
    else:
        ser = await loop.run_in_executor(
            None,
            lambda: serial.serial_for_url(
                url,
                baudrate=baudrate,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                xonxoff=False,
                rtscts=False,
                dsrdtr=False,
                timeout=0,
                write_timeout=0,
            ),
        )
        if not hasattr(ser, "fileno"):
            ser.close()
            raise ValueError(f"url {url!r} names a pyserial handler without a file descriptor")
        reader = asyncio.StreamReader(limit=max_pending, loop=loop)
        protocol = asyncio.StreamReaderProtocol(reader, loop=loop)
        transport = _SerialTransport(loop, protocol, ser)
        writer = asyncio.StreamWriter(transport, protocol, reader, loop)
    return StreamLink(url, reader, writer, max_pending=max_pending, overflow=overflow)


class _Pipe:
    """One direction of an in-memory link: a bounded byte queue with EOF."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.buf: collections.deque[bytes] = collections.deque()
        self.size = 0
        self.eof = False
        self._readable = asyncio.Event()
        self._drained = asyncio.Event()
        self._drained.set()

    def put(self, data: bytes) -> None:
        self.buf.append(data)
        self.size += len(data)
        self._readable.set()
        if self.size > self.capacity // 4:
            self._drained.clear()

    def close(self) -> None:
        self.eof = True
        self._readable.set()
        self._drained.set()

    async def get(self, max_bytes: int) -> bytes:
        while not self.buf:
            if self.eof:
                return b""
            self._readable.clear()
            await self._readable.wait()
        out = bytearray()
        while self.buf and len(out) < max_bytes:
            chunk = self.buf.popleft()
            take = max_bytes - len(out)
            if len(chunk) > take:
                self.buf.appendleft(chunk[take:])
                chunk = chunk[:take]
            out += chunk
        self.size -= len(out)
        if self.size <= self.capacity // 4:
            self._drained.set()
        return bytes(out)

    async def wait_drained(self) -> None:
        await self._drained.wait()


class MemoryLink:
    """One end of an in-memory :class:`Link` pair: bytes written here are read at the peer."""

    def __init__(
        self,
        url: str,
        rx: _Pipe,
        tx: _Pipe,
        *,
        overflow: Overflow = "raise",
    ) -> None:
        self.url = url
        self._rx = rx
        self._tx = tx
        self.max_pending = tx.capacity
        self.overflow: Overflow = overflow
        self.dropped_bytes = 0
        self._closed = False

    async def read(self, max_bytes: int = 4096) -> bytes:
        _check_common(max_bytes)
        if self._closed:
            return b""
        return await self._rx.get(max_bytes)

    def pending(self) -> int:
        return self._tx.size

    async def write(self, data: bytes) -> None:
        if self._closed:
            raise LinkError(f"{self.url}: link is closed")
        if self._tx.eof:
            raise LinkError(f"{self.url}: peer closed the link")
        if not data:
            return
        if self._tx.size + len(data) > self._tx.capacity:
            if self.overflow == "drop":
                self.dropped_bytes += len(data)
                return
            raise LinkFullError(
                f"{self.url}: {self._tx.size} bytes already queued, peer is not reading "
                f"(max_pending={self._tx.capacity})"
            )
        self._tx.put(bytes(data))

    async def drain(self) -> None:
        await self._tx.wait_drained()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._tx.close()
            self._rx.close()

    async def aclose(self) -> None:
        self.close()


def memory_link_pair(
    max_pending: int = DEFAULT_MAX_PENDING,
    *,
    host_overflow: Overflow = "raise",
    device_overflow: Overflow = "drop",
    name: str = "memory",
) -> tuple[MemoryLink, MemoryLink]:
    """Two connected ends ``(host, device)``; each direction holds at most ``max_pending``."""
    _check_options(max_pending, host_overflow)
    _check_options(max_pending, device_overflow)
    to_device, to_host = _Pipe(max_pending), _Pipe(max_pending)
    host = MemoryLink(f"{name}://host", rx=to_host, tx=to_device, overflow=host_overflow)
    device = MemoryLink(f"{name}://device", rx=to_device, tx=to_host, overflow=device_overflow)
    return host, device
