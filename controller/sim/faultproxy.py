"""Puts a TCP proxy with fault switches between the service and one simulated robot port.

A deployment's links fail in a few ways a fault-injection run must reproduce over real
sockets, not inside the controller: the bridge resets the connection (a ser2net restart, a
Wi-Fi drop), line noise garbles the bytes, a device stops sending (a laser's USB stalls, a
dead TX line: silence, not end of stream), the bridge refuses connections for a while, and
bytes reach the robot that the controller never sent (a user pressing the Clean button sends
the robot to Passive like a Start; a brown-out reboots it like a Reset).  :class:`FaultProxy`
forwards ``socket://`` bytes both ways unchanged until one of its switches is thrown.
:class:`ProxyThread` runs proxies on their own event loop in a thread, so a test (or the
chaos benchmark) throws switches from synchronous code while the service runs as a process.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import threading
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, TypeVar
from urllib.parse import urlsplit

T = TypeVar("T")

READ_SIZE = 4096


def split_socket_url(url: str) -> tuple[str, int]:
    """``socket://host:port`` as (host, port); ValueError naming the URL otherwise."""
    parts = urlsplit(url)
    if parts.scheme != "socket" or not parts.hostname or parts.port is None:
        raise ValueError(f"not a socket://HOST:PORT URL: {url!r}")
    return parts.hostname, parts.port


@dataclass
class ProxyStats:
    """What a proxy has forwarded and which faults it has thrown."""

    connections: int = 0
    to_host_bytes: int = 0
    to_robot_bytes: int = 0
    resets: int = 0
    garbage_bytes: int = 0
    stalled_bytes: int = 0
    injected_bytes: int = 0
    refused: int = 0


@dataclass
class _Pair:
    host: asyncio.StreamWriter
    robot: asyncio.StreamWriter
    tasks: list[asyncio.Task[None]] = field(default_factory=list)


class FaultProxy:
    """Forwards one client at a time to ``upstream`` (``socket://host:port``), with switches."""

    def __init__(self, upstream: str, listen: str = "127.0.0.1") -> None:
        self.upstream = split_socket_url(upstream)
        self.listen = listen
        self.stats = ProxyStats()
        self.url = ""
        self._server: asyncio.Server | None = None
        self._pair: _Pair | None = None
        self._stall_until = 0.0
        self._refuse_until = 0.0

    async def start(self) -> str:
        """Listen on an ephemeral port; returns the ``socket://`` URL the service opens."""
        self._server = await asyncio.start_server(self._on_client, self.listen, 0)
        host, port = self._server.sockets[0].getsockname()[:2]
        self.url = f"socket://{host}:{port}"
        return self.url

    async def close(self) -> None:
        self._drop_pair(rst=False)
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()

    # -- switches (call on the proxy's loop; ProxyThread.call does) -------------------------
    def reset(self) -> bool:
        """Reset the connection both ways now (TCP RST to the service); True if one was up."""
        if self._pair is None:
            return False
        self.stats.resets += 1
        self._drop_pair(rst=True)
        return True

    def garbage(self, data: bytes) -> None:
        """Splice ``data`` into the robot-to-service stream at the next byte boundary."""
        if self._pair is not None and data:
            self.stats.garbage_bytes += len(data)
            self._pair.host.write(data)

    def stall(self, seconds: float) -> None:
        """Swallow what the robot sends for ``seconds`` (wall): silence, the connection stays."""
        self._stall_until = max(self._stall_until, time.monotonic() + max(0.0, seconds))

    def refuse(self, seconds: float) -> None:
        """Drop the connection and refuse new ones for ``seconds`` (wall): the bridge is down."""
        self._refuse_until = max(self._refuse_until, time.monotonic() + max(0.0, seconds))
        self.reset()

    def to_robot(self, data: bytes) -> bool:
        """Send ``data`` to the robot as if the service had (True if a connection was up)."""
        if self._pair is None:
            return False
        self.stats.injected_bytes += len(data)
        self._pair.robot.write(data)
        return True

    # -- forwarding ---------------------------------------------------------------------------
    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            await self._connect(reader, writer)
        except asyncio.CancelledError:
            # The proxy closed (or its loop ended) while this client was being connected.
            _abort(writer)

    async def _connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if time.monotonic() < self._refuse_until:
            self.stats.refused += 1
            _abort(writer)
            return
        self._drop_pair(rst=False)  # one client at a time, as the bridge behind us
        try:
            r_reader, r_writer = await asyncio.open_connection(*self.upstream)
        except OSError:
            self.stats.refused += 1
            _abort(writer)
            return
        self.stats.connections += 1
        pair = _Pair(writer, r_writer)
        self._pair = pair
        pair.tasks = [
            asyncio.create_task(self._pump(r_reader, writer, to_host=True)),
            asyncio.create_task(self._pump(reader, r_writer, to_host=False)),
        ]

    async def _pump(
        self, src: asyncio.StreamReader, dst: asyncio.StreamWriter, *, to_host: bool
    ) -> None:
        try:
            while data := await src.read(READ_SIZE):
                if to_host and time.monotonic() < self._stall_until:
                    self.stats.stalled_bytes += len(data)
                    continue
                if to_host:
                    self.stats.to_host_bytes += len(data)
                else:
                    self.stats.to_robot_bytes += len(data)
                dst.write(data)
                await dst.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            pair = self._pair
            if pair is not None and dst in (pair.host, pair.robot):
                self._drop_pair(rst=False)

    def _drop_pair(self, *, rst: bool) -> None:
        pair, self._pair = self._pair, None
        if pair is None:
            return
        current = asyncio.current_task()
        for t in pair.tasks:
            if t is not current:
                t.cancel()
        for w in (pair.host, pair.robot):
            if rst:
                _abort(w)
            else:
                w.close()


def _abort(writer: asyncio.StreamWriter) -> None:
    """Close with a TCP RST (SO_LINGER 0), as a crashed bridge or a dropped route does."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.close()


class ProxyThread:
    """An event loop in a daemon thread that runs :class:`FaultProxy` objects."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self.loop.run_forever, name="faultproxy", daemon=True
        )
        self._thread.start()
        self.proxies: dict[str, FaultProxy] = {}

    def run(self, coro: Coroutine[Any, Any, T], timeout: float = 10.0) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn(*args)`` on the proxies' loop and return its result."""

        async def on_loop() -> T:
            return fn(*args)

        return self.run(on_loop())

    def proxy(self, key: str, upstream: str) -> str:
        """Start a proxy to ``upstream`` under ``key``; returns its URL."""
        p = FaultProxy(upstream)
        self.proxies[key] = p
        return self.run(p.start())

    def close(self) -> None:
        async def close_all() -> None:
            await asyncio.gather(*(p.close() for p in self.proxies.values()))

        with contextlib.suppress(Exception):
            self.run(close_all())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5)
        if not self._thread.is_alive():
            self.loop.close()
