"""The control socket: permissions, replies, subscriptions, and a fuzz that cannot hurt it."""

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

from hypothesis import given
from hypothesis import strategies as st

from controller.app.control import MAX_LINE, ControlClient, ControlError, ControlServer


async def _handler(method: str, params: dict[str, Any]) -> Any:
    if method == "status":
        return {"robots": {"r1": "IDLE"}}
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
        r, w = await asyncio.open_unix_connection(str(path))
        line = await asyncio.wait_for(r.readline(), 2)
        assert json.loads(line)["error"]["message"] == "too many clients"
        w.close()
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
