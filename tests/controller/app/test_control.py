"""Tests the control socket's permissions, replies, subscriptions, a fuzz that cannot hurt it."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.app.control import (
    MAX_LINE,
    RESERVED_METHODS,
    ControlClient,
    ControlError,
    ControlServer,
    ControlSocketError,
)


async def _handler(method: str, params: dict[str, Any]) -> Any:
    if method == "status":
        return {"robots": {"r1": "IDLE"}}
    if method in ("estop", "stop"):
        return {"r1": "ESTOP" if method == "estop" else "IDLE"}
    if method == "echo":
        return params
    if method == "boom":
        raise RuntimeError("bug")
    raise ControlError(-32601, f"unknown method {method!r}")


@contextlib.contextmanager
def _short_dir() -> Iterator[Path]:
    # Unix socket paths are limited to ~107 bytes; pytest's tmp_path can be longer.  Removed
    # afterwards: the fuzz below makes one per example (it left thousands in /tmp before).
    with tempfile.TemporaryDirectory(prefix="cf-", dir="/tmp") as d:
        yield Path(d)


def _run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_socket_permissions_and_roundtrip() -> None:
    async def main(tmp: Path) -> None:
        d = tmp / "run"
        path = d / "control.sock"
        srv = ControlServer(_handler, path)
        await srv.start()
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o660
        assert stat.S_IMODE(os.stat(d).st_mode) == 0o750
        c = await ControlClient.connect(path)
        assert (await c.call("status"))["result"] == {"robots": {"r1": "IDLE"}}
        assert (await c.call("nope"))["error"]["code"] == -32601
        assert (await c.call("boom"))["error"]["code"] == -32603
        await c.close()
        await srv.close()
        assert not path.exists()

    with _short_dir() as tmp:
        _run(main(tmp))


def test_subscribers_get_events_and_slow_ones_lose_only_events() -> None:
    async def main(tmp: Path) -> None:
        path = tmp / "c.sock"
        srv = ControlServer(_handler, path)
        await srv.start()
        c = await ControlClient.connect(path)
        assert (await c.call("subscribe"))["result"]["subscribed"]
        srv.publish({"event": "state", "robot": "r1", "state": "CLEAN"})
        ev = await asyncio.wait_for(c.events.get(), 2)
        assert ev["state"] == "CLEAN"
        # A subscriber that never reads: flood it; the server stays responsive.
        _r, w = await asyncio.open_unix_connection(str(path))
        w.write(b'{"id":1,"method":"subscribe"}\n')
        await w.drain()
        await asyncio.sleep(0.05)
        for i in range(5000):
            srv.publish({"event": "tick", "i": i, "pad": "x" * 200})
        assert (await c.call("status"))["result"]["robots"]["r1"] == "IDLE"
        w.close()
        await c.close()
        await srv.close()

    with _short_dir() as tmp:
        _run(main(tmp))


def test_too_many_clients_refused() -> None:
    async def main(tmp: Path) -> None:
        path = tmp / "c.sock"
        srv = ControlServer(_handler, path, max_clients=2)
        await srv.start()
        a = await ControlClient.connect(path)
        b = await ControlClient.connect(path)
        await a.call("status")
        await b.call("status")
        # The third gets the reserved slot; the fourth is refused.
        reserved = await ControlClient.connect(path)
        assert "result" in await reserved.call("status")
        r, w = await asyncio.open_unix_connection(str(path))
        line = await asyncio.wait_for(r.readline(), 2)
        assert json.loads(line)["error"]["message"] == "too many clients"
        w.close()
        await reserved.close()
        await a.close()
        await b.close()
        await srv.close()

    with _short_dir() as tmp:
        _run(main(tmp))


@given(
    st.lists(
        st.one_of(
            st.binary(max_size=300),
            st.recursive(
                st.none() | st.booleans() | st.integers() | st.text(max_size=10),
                lambda ch: (
                    st.lists(ch, max_size=3) | st.dictionaries(st.text(max_size=6), ch, max_size=3)
                ),
                max_leaves=8,
            ).map(lambda v: json.dumps(v).encode()),
            st.fixed_dictionaries(
                {
                    "id": st.integers(),
                    "method": st.text(max_size=8),
                    "params": st.one_of(
                        st.none(),
                        st.integers(),
                        st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
                    ),
                }
            ).map(lambda v: json.dumps(v).encode()),
        ),
        max_size=8,
    )
)
def test_fuzz_keeps_serving(chunks: list[bytes]) -> None:
    async def main(tmp: Path) -> None:
        path = tmp / "f.sock"
        srv = ControlServer(_handler, path)
        await srv.start()
        r, w = await asyncio.open_unix_connection(str(path), limit=MAX_LINE * 4)
        for chunk in chunks:
            w.write(chunk + b"\n")
        w.write(b"x" * (MAX_LINE + 10) + b"\n")  # an oversized line too
        w.write(b'{"id":"last","method":"status"}\n')
        await w.drain()
        while True:
            msg = json.loads(await asyncio.wait_for(r.readline(), 5))
            if msg.get("id") == "last":
                assert msg["result"]["robots"]["r1"] == "IDLE"
                break
        w.close()
        # A fresh client is still served.
        c = await ControlClient.connect(path)
        assert "result" in await c.call("status")
        await c.close()
        await srv.close()

    with _short_dir() as tmp:
        _run(main(tmp))


def test_tcp_listener_is_loopback_only() -> None:
    import pytest

    async def main() -> None:
        srv = ControlServer(_handler, None, tcp=("0.0.0.0", 0))
        with pytest.raises(ValueError, match="loopback"):
            await srv.start()
        srv2 = ControlServer(_handler, None, tcp=("127.0.0.1", 0))
        await srv2.start()
        c = await ControlClient.connect(tcp=("127.0.0.1", srv2.tcp_port or 0))
        assert "result" in await c.call("status")
        await c.close()
        await srv2.close()

    _run(main())


async def _idle(path: Path) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    return await asyncio.open_unix_connection(str(path))


def test_estop_answers_within_100ms_with_16_idle_clients() -> None:
    """16 connections that never speak hold every normal slot; estop still gets in and
    answers at once, other methods on that slot get a clear error."""

    async def main(tmp: Path) -> list[float]:
        path = tmp / "c.sock"
        srv = ControlServer(_handler, path)  # default: 16 clients, 1 reserved, 60 s idle
        await srv.start()
        idle = [await _idle(path) for _ in range(16)]
        await asyncio.sleep(0.05)
        took: list[float] = []
        loop = asyncio.get_running_loop()
        for _ in range(5):
            t0 = loop.time()
            c = await ControlClient.connect(path)
            reply = await c.call("estop", timeout=2.0)
            took.append(loop.time() - t0)
            assert reply["result"] == {"r1": "ESTOP"}
            assert "result" in await c.call("stop")
            assert "result" in await c.call("status")
            denied = await c.call("clean")
            assert denied["error"]["code"] == -32000
            for m in RESERVED_METHODS:
                assert m in denied["error"]["message"]
            await c.close()
            await asyncio.sleep(0.02)  # the slot is released when the server sees EOF
        assert srv.stats["reserved_used"] == 5
        for _r, w in idle:
            w.close()
        await srv.close()
        return took

    with _short_dir() as tmp:
        took = _run(main(tmp))
    print(f"estop with 16 idle clients: connect+reply {max(took) * 1000:.1f} ms at worst")
    assert max(took) < 0.1, took


def test_idle_clients_are_closed_and_subscribers_are_not() -> None:
    async def main(tmp: Path) -> None:
        path = tmp / "c.sock"
        srv = ControlServer(_handler, path, idle_timeout_s=0.2)
        await srv.start()
        r, w = await _idle(path)
        sub = await ControlClient.connect(path)
        await sub.call("subscribe")
        msg = json.loads(await asyncio.wait_for(r.readline(), 2))
        assert "idle" in msg["error"]["message"]
        assert await asyncio.wait_for(r.read(), 2) == b""  # closed by the server
        await asyncio.sleep(0.4)  # twice the timeout: the subscriber is still served
        srv.publish({"event": "state", "robot": "r1", "state": "CLEAN"})
        assert (await asyncio.wait_for(sub.events.get(), 2))["state"] == "CLEAN"
        assert "result" in await sub.call("status")
        assert srv.stats["idle_closed"] == 1
        w.close()
        await sub.close()
        await srv.close()

    with _short_dir() as tmp:
        _run(main(tmp))


def test_a_silent_holder_of_the_reserved_slot_is_closed() -> None:
    async def main(tmp: Path) -> None:
        path = tmp / "c.sock"
        srv = ControlServer(_handler, path, max_clients=2, reserved_idle_s=0.2)
        await srv.start()
        idle = [await _idle(path) for _ in range(3)]  # two normal, one in the reserve
        await asyncio.sleep(0.05)
        r, w = await _idle(path)
        assert "too many" in json.loads(await asyncio.wait_for(r.readline(), 2))["error"]["message"]
        w.close()
        await asyncio.sleep(0.4)  # the reserved slot's silent holder is gone now
        c = await ControlClient.connect(path)
        assert (await c.call("estop"))["result"] == {"r1": "ESTOP"}
        await c.close()
        for _r, w2 in idle:
            w2.close()
        await srv.close()

    with _short_dir() as tmp:
        _run(main(tmp))


def test_existing_parent_directory_keeps_its_mode() -> None:
    async def main(tmp: Path) -> None:
        os.chmod(tmp, 0o1777)  # like /tmp
        srv = ControlServer(_handler, tmp / "x.sock")
        await srv.start()
        assert stat.S_IMODE(os.stat(tmp).st_mode) == 0o1777
        await srv.close()
        made = tmp / "new" / "run"
        srv2 = ControlServer(_handler, made / "x.sock")
        await srv2.start()
        assert stat.S_IMODE(os.stat(made).st_mode) == 0o750
        await srv2.close()

    with _short_dir() as tmp:
        _run(main(tmp))


def test_a_live_socket_is_never_taken_over_and_a_stale_one_is() -> None:
    import socket

    async def main(tmp: Path) -> None:
        path = tmp / "c.sock"
        first = ControlServer(_handler, path)
        await first.start()
        second = ControlServer(_handler, path)
        with pytest.raises(ControlSocketError, match=str(path)):
            await second.start()
        await second.close()  # closing the one that failed must not unlink the live socket
        c = await ControlClient.connect(path)
        assert "result" in await c.call("status")
        await c.close()
        await first.close()
        # A crash leaves the file with nobody listening: it is stale and gets replaced.
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(str(path))
        s.close()
        assert path.exists()
        third = ControlServer(_handler, path)
        await third.start()
        c = await ControlClient.connect(path)
        assert "result" in await c.call("status")
        await c.close()
        await third.close()
        # Something that is not a socket is never removed.
        path.write_text("precious")
        with pytest.raises(ControlSocketError, match="not a socket"):
            await ControlServer(_handler, path).start()
        assert path.read_text() == "precious"
        with pytest.raises(ControlSocketError, match="at most 107"):
            await ControlServer(_handler, tmp / ("x" * 120)).start()

    with _short_dir() as tmp:
        _run(main(tmp))
