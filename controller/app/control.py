"""Serves line-delimited JSON requests, replies and event subscriptions on the control socket.

Request ``{"id": 1, "method": "status", "params": {}}`` → reply ``{"id": 1, "result": ...}``
or ``{"id": 1, "error": {"code": ..., "message": ...}}``.  ``{"method": "subscribe"}`` turns
the connection into an event feed as well: ``{"event": "state", ...}`` lines arrive between
replies.  A Unix-domain socket (mode 0660; its directory is made 0750 only when the server
creates it) is the only listener unless a loopback TCP port is configured.  A socket file that
something still answers on is never taken over (a second instance fails, naming the path); a
stale one, left by a crash, is removed.

Hostile or slow clients cannot hurt the fleet: lines are bounded (64 KiB), connections are
bounded, each client's outgoing queue is bounded (events are dropped and counted for a
client that does not read), and a malformed line gets an error reply, never an exception.
A connection that sends no complete line for ``idle_timeout_s`` (60 s) is closed; a
subscriber is exempt while it is subscribed -- it is there to read events, and its queue bound
already keeps it from costing more than a fixed amount.  When ``max_clients`` connections are
open, ``reserved`` more (1) are still accepted for the operator's way out: such a connection may
run only ``estop``, ``stop`` and ``status`` (anything else gets a BUSY error) and is closed
after ``reserved_idle_s`` (5 s) of silence, so the slot frees itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import structlog

log = structlog.get_logger("control")

MAX_LINE = 64 * 1024
MAX_CLIENTS = 16
QUEUE_LIMIT = 256
IDLE_TIMEOUT_S = 60.0
RESERVED_SLOTS = 1
RESERVED_IDLE_S = 5.0
#: What a connection in a reserved slot may run: the way out, and a look at the fleet.
RESERVED_METHODS = frozenset({"estop", "stop", "status"})
#: sun_path is 108 bytes on Linux, one of them the terminating NUL.
SUN_PATH_MAX = 107

Handler = Callable[[str, dict[str, Any]], Awaitable[Any]]


class ControlError(Exception):
    """An error reply: a code (JSON-RPC style) and a message for the user."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


PARSE_ERROR = -32700
INVALID_REQUEST = -32600
METHOD_NOT_FOUND = -32601
INVALID_PARAMS = -32602
INTERNAL_ERROR = -32603
BUSY = -32000


class ControlSocketError(OSError):
    """The control socket cannot be set up (in use, too long a path, not a socket)."""


def check_socket_path(path: Path) -> None:
    """Raise :class:`ControlSocketError` when ``path`` cannot be a Unix socket's address."""
    n = len(os.fsencode(str(path)))
    if n > SUN_PATH_MAX:
        raise ControlSocketError(
            f"control socket path {str(path)!r} is {n} bytes; a Unix socket path holds at most "
            f"{SUN_PATH_MAX}"
        )


def _probe(path: Path) -> bool:
    """True when something accepts a connection on the socket file ``path``."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(1.0)
    try:
        s.connect(str(path))
    except (ConnectionRefusedError, FileNotFoundError):
        return False
    except TimeoutError:
        return True  # a listener with a full backlog is still alive
    finally:
        s.close()
    return True


class _Client:
    def __init__(self, writer: asyncio.StreamWriter, *, reserved: bool = False) -> None:
        self.writer = writer
        self.reserved = reserved
        self.queue: asyncio.Queue[bytes | None] = asyncio.Queue(QUEUE_LIMIT)
        self.subscribed = False
        self.dropped = 0

    def send(self, obj: dict[str, Any], *, droppable: bool = False) -> None:
        line = (json.dumps(obj, default=str, separators=(",", ":")) + "\n").encode()
        try:
            self.queue.put_nowait(line)
        except asyncio.QueueFull:
            self.dropped += 1
            if not droppable:
                # A reply that cannot be queued means the client stopped reading: cut it off
                # rather than buffer without bound.
                self.writer.close()


class ControlServer:
    """Serves the control protocol; ``handler(method, params)`` does the work."""

    def __init__(
        self,
        handler: Handler,
        socket_path: Path | None,
        *,
        tcp: tuple[str, int] | None = None,
        max_clients: int = MAX_CLIENTS,
        group: int | None = None,
        idle_timeout_s: float | None = IDLE_TIMEOUT_S,
        reserved: int = RESERVED_SLOTS,
        reserved_idle_s: float = RESERVED_IDLE_S,
    ) -> None:
        self.handler = handler
        self.socket_path = socket_path
        self.tcp = tcp
        self.max_clients = max_clients
        self.group = group
        self.idle_timeout_s = idle_timeout_s
        self.reserved = reserved
        self.reserved_idle_s = reserved_idle_s
        self._clients: set[_Client] = set()
        self._servers: list[asyncio.Server] = []
        self._owns_socket = False
        self.stats = {
            "connections": 0,
            "refused": 0,
            "bad_requests": 0,
            "events_dropped": 0,
            "idle_closed": 0,
            "reserved_used": 0,
        }

    def _prepare_path(self, path: Path) -> None:
        check_socket_path(path)
        parent = path.parent
        if not parent.exists():
            parent.mkdir(parents=True, exist_ok=True)
            # Only a directory this server made is its to lock down: chmod of an existing
            # one (``/tmp`` for ``/tmp/x.sock``) would break every other user of it.
            os.chmod(parent, 0o750)
        try:
            st = path.lstat()
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise ControlSocketError(
                f"control socket path {str(path)!r} exists and is not a socket"
            )
        if _probe(path):
            raise ControlSocketError(
                f"control socket {str(path)!r} is in use: another cleanfleet serves it "
                "(stop that one first)"
            )
        # Nobody answers: a crash left it behind.
        with contextlib.suppress(FileNotFoundError):
            path.unlink()

    async def start(self) -> None:
        if self.socket_path is not None:
            path = self.socket_path
            await asyncio.to_thread(self._prepare_path, path)
            old = os.umask(0o117)  # the socket is born 0660: no window where others can connect
            try:
                server = await asyncio.start_unix_server(
                    self._serve, path=str(path), limit=MAX_LINE
                )
            finally:
                os.umask(old)
            self._owns_socket = True
            os.chmod(path, 0o660)
            if self.group is not None:
                with contextlib.suppress(PermissionError):
                    os.chown(path, -1, self.group)
            self._servers.append(server)
        if self.tcp is not None:
            host, port = self.tcp
            if host not in ("127.0.0.1", "localhost", "::1"):
                raise ValueError(f"tcp control listener must be loopback, got {host!r}")
            self._servers.append(
                await asyncio.start_server(self._serve, host, port, limit=MAX_LINE)
            )

    @property
    def tcp_port(self) -> int | None:
        for s in self._servers:
            for sock in s.sockets:
                if sock.family.name.startswith("AF_INET"):
                    return int(sock.getsockname()[1])
        return None

    async def close(self) -> None:
        for s in self._servers:
            s.close()
        for c in list(self._clients):
            c.writer.close()
        for s in self._servers:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(s.wait_closed(), 1.0)
        self._servers.clear()
        if self.socket_path is not None and self._owns_socket:
            # Only the socket this server bound: never another instance's.
            self._owns_socket = False
            with contextlib.suppress(FileNotFoundError):
                self.socket_path.unlink()

    def publish(self, event: dict[str, Any]) -> None:
        """Send an event to every subscriber; slow subscribers lose events, never the loop."""
        for c in self._clients:
            if c.subscribed:
                before = c.dropped
                c.send(event, droppable=True)
                self.stats["events_dropped"] += c.dropped - before

    async def _writer_task(self, client: _Client) -> None:
        while True:
            line = await client.queue.get()
            if line is None:
                return
            client.writer.write(line)
            await client.writer.drain()

    def _timeout(self, client: _Client) -> float | None:
        if client.reserved:
            return self.reserved_idle_s
        if client.subscribed:
            return None
        return self.idle_timeout_s

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        normal = sum(1 for c in self._clients if not c.reserved)
        in_reserve = len(self._clients) - normal
        if normal >= self.max_clients and in_reserve >= self.reserved:
            self.stats["refused"] += 1
            writer.write(b'{"id":null,"error":{"code":-32000,"message":"too many clients"}}\n')
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.drain(), 1.0)
            writer.close()
            return
        client = _Client(writer, reserved=normal >= self.max_clients)
        if client.reserved:
            self.stats["reserved_used"] += 1
        self._clients.add(client)
        self.stats["connections"] += 1
        wtask = asyncio.create_task(self._writer_task(client))
        try:
            while True:
                try:
                    line = await asyncio.wait_for(reader.readuntil(b"\n"), self._timeout(client))
                except TimeoutError:
                    self.stats["idle_closed"] += 1
                    client.send(_error(None, BUSY, "idle too long: connection closed"))
                    # Let the writer flush the notice; it ends on the None below.
                    with contextlib.suppress(asyncio.QueueFull):
                        client.queue.put_nowait(None)
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(wtask, 1.0)
                    return
                except asyncio.LimitOverrunError as e:
                    # Discard the oversized line up to its end (or the buffer), tell the client.
                    self.stats["bad_requests"] += 1
                    await self._discard(reader, e.consumed)
                    client.send(_error(None, INVALID_REQUEST, f"line longer than {MAX_LINE} bytes"))
                    continue
                except asyncio.IncompleteReadError:
                    return
                await self._handle_line(client, line)
        except (ConnectionError, OSError):
            return
        finally:
            self._clients.discard(client)
            with contextlib.suppress(asyncio.QueueFull):
                client.queue.put_nowait(None)
            wtask.cancel()
            writer.close()

    @staticmethod
    async def _discard(reader: asyncio.StreamReader, consumed: int) -> None:
        await reader.readexactly(consumed)
        while True:
            try:
                await reader.readuntil(b"\n")
                return
            except asyncio.LimitOverrunError as e:
                await reader.readexactly(e.consumed)

    async def _handle_line(self, client: _Client, line: bytes) -> None:
        text = line.strip()
        if not text:
            return
        try:
            req = json.loads(text)
        except (ValueError, UnicodeDecodeError) as e:
            self.stats["bad_requests"] += 1
            client.send(_error(None, PARSE_ERROR, f"not JSON: {e}"))
            return
        if not isinstance(req, dict):
            self.stats["bad_requests"] += 1
            client.send(_error(None, INVALID_REQUEST, "a request is a JSON object"))
            return
        rid = req.get("id")
        if not isinstance(rid, str | int | float | type(None)) or isinstance(rid, bool):
            rid = None
        method = req.get("method")
        params = req.get("params", {})
        if params is None:
            params = {}
        if not isinstance(method, str) or not isinstance(params, dict):
            self.stats["bad_requests"] += 1
            client.send(
                _error(rid, INVALID_REQUEST, 'need "method" (string) and "params" (object)')
            )
            return
        if client.reserved and method not in RESERVED_METHODS:
            client.send(
                _error(
                    rid,
                    BUSY,
                    f"too many clients: this connection holds the reserved slot and may run only "
                    f"{', '.join(sorted(RESERVED_METHODS))}, not {method!r}",
                )
            )
            return
        if method == "subscribe":
            client.subscribed = True
            client.send({"id": rid, "result": {"subscribed": True}})
            return
        if method == "unsubscribe":
            client.subscribed = False
            client.send({"id": rid, "result": {"subscribed": False}})
            return
        try:
            result = await self.handler(method, params)
        except ControlError as e:
            client.send(_error(rid, e.code, e.message))
        except (ValueError, KeyError, TypeError) as e:
            client.send(_error(rid, INVALID_PARAMS, str(e)))
        except Exception as e:  # a bug in a handler must not take the server down
            log.exception("control_handler_failed", method=method)
            client.send(_error(rid, INTERNAL_ERROR, f"{type(e).__name__}: {e}"))
        else:
            client.send({"id": rid, "result": result})


def _error(rid: Any, code: int, message: str) -> dict[str, Any]:
    return {"id": rid, "error": {"code": code, "message": message}}


class ControlClient:
    """A small async client for the control socket (console, one-shot commands, tests)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer
        self._next = 0
        self.events: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self._pending: dict[Any, asyncio.Future[dict[str, Any]]] = {}
        self._task = asyncio.create_task(self._read())

    @classmethod
    async def connect(
        cls, socket_path: str | Path | None = None, tcp: tuple[str, int] | None = None
    ) -> ControlClient:
        if tcp is not None:
            r, w = await asyncio.open_connection(*tcp, limit=MAX_LINE * 4)
        else:
            r, w = await asyncio.open_unix_connection(str(socket_path), limit=MAX_LINE * 4)
        return cls(r, w)

    async def _read(self) -> None:
        try:
            while True:
                line = await self.reader.readline()
                if not line:
                    break
                msg = json.loads(line)
                if "event" in msg:
                    await self.events.put(msg)
                    continue
                fut = self._pending.pop(msg.get("id"), None)
                if fut is not None and not fut.done():
                    fut.set_result(msg)
        finally:
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(ConnectionError("control socket closed"))

    async def call(
        self, method: str, params: dict[str, Any] | None = None, timeout: float = 10.0
    ) -> dict[str, Any]:
        """Send a request; return the whole reply (``result`` or ``error``)."""
        self._next += 1
        rid = self._next
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending[rid] = fut
        self.writer.write(
            (json.dumps({"id": rid, "method": method, "params": params or {}}) + "\n").encode()
        )
        await self.writer.drain()
        return await asyncio.wait_for(fut, timeout)

    async def close(self) -> None:
        self._task.cancel()
        self.writer.close()
        with contextlib.suppress(Exception):
            await self.writer.wait_closed()
