"""The dashboard over HTTP, without a browser: its token beyond loopback, its command API on the
control socket's table, what it serves of the map, and a browser that stops reading."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest

from controller.app.control import INVALID_PARAMS, METHOD_NOT_FOUND
from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import set_map
from controller.fleet.options import RobotSpec
from controller.runtime.clock import LoopClock
from controller.runtime.config import ConfigError, DashboardConfig, parse_config
from controller.runtime.store import Store
from controller.web.server import Dashboard, DashboardError
from tests.support.harness import map_from_world, write_small_world

TOKEN = "s3cret-token-0123456789"


def _fleet(tmp: Path) -> Fleet:
    # Robots whose links are never opened: the fleet is not run, the dashboard reads it.
    specs = [RobotSpec(f"r{i}", "socket://127.0.0.1:9", None, (1.0 + i, 0.4, 0.0)) for i in (1, 2)]
    return Fleet(specs, Store(tmp / "state"), clock=LoopClock())


Scenario = Callable[[Dashboard, aiohttp.ClientSession], Awaitable[None]]


def _run(tmp: Path, cfg: DashboardConfig, scenario: Scenario, **kw: Any) -> None:
    async def main() -> None:
        fleet = _fleet(tmp)
        dash = Dashboard(fleet, cfg, **kw)
        await dash.start()
        try:
            async with aiohttp.ClientSession() as http:
                await scenario(dash, http)
        finally:
            await dash.close()
            await fleet.store.aclose()

    asyncio.run(main())


def _base(dash: Dashboard) -> str:
    return f"http://127.0.0.1:{dash.port}"


def test_beyond_loopback_needs_a_token_in_the_config(tmp_path: Path) -> None:
    base = {"fleet": {"name": "f", "state_dir": str(tmp_path), "control_socket": str(tmp_path / "c.sock")},
            "robots": [{"name": "r1", "oi": "/dev/null", "dock": [0, 0, 0]}]}  # fmt: skip
    with pytest.raises(ConfigError, match=r"dashboard.host.*beyond loopback"):
        parse_config({**base, "dashboard": {"host": "0.0.0.0"}}, "f.toml")
    with pytest.raises(ConfigError, match=r"dashboard.tokn: unknown key"):
        parse_config({**base, "dashboard": {"tokn": TOKEN}}, "f.toml")
    with pytest.raises(ConfigError, match=r"dashboard.token: the token must be at least 16"):
        parse_config({**base, "dashboard": {"host": "0.0.0.0", "token": "short"}}, "f.toml")
    with pytest.raises(ConfigError, match=r"dashboard.port: must be an integer"):
        parse_config({**base, "dashboard": {"port": "80"}}, "f.toml")
    (tmp_path / "tok").write_text(TOKEN + "\n")
    cfg = parse_config(
        {**base, "dashboard": {"host": "0.0.0.0", "token_file": str(tmp_path / "tok")}}, "f.toml"
    )
    assert cfg.dashboard.token == TOKEN and not cfg.dashboard.loopback
    assert parse_config(base, "f.toml").dashboard == DashboardConfig()
    assert TOKEN not in repr(cfg.dashboard)


def test_the_server_refuses_to_listen_beyond_loopback_without_a_token(tmp_path: Path) -> None:
    async def main() -> None:
        fleet = _fleet(tmp_path)
        with pytest.raises(DashboardError, match="beyond loopback"):
            await Dashboard(fleet, DashboardConfig(host="0.0.0.0", port=0)).start()
        await fleet.store.aclose()

    asyncio.run(main())


def test_beyond_loopback_every_api_request_needs_the_token(tmp_path: Path) -> None:
    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        b = _base(dash)
        async with http.get(b + "/") as r:  # the page itself holds no secret
            assert r.status == 200 and "E-STOP" in await r.text()
        for path in ("/api/state", "/api/map", "/api/plan", "/api/events", "/api/cells/r1"):
            async with http.get(b + path) as r:
                assert r.status == 401, path
            async with http.get(
                b + path, headers={"Authorization": "Bearer wrong-token-xxxxxxxx"}
            ) as r:
                assert r.status == 401, path
        cmd = {"method": "estop", "params": {}}
        async with http.post(b + "/api/command", json=cmd) as r:
            assert r.status == 401
        # Nothing reached the robots without the token.
        assert all(u.agent.state.value == "connecting" for u in dash.fleet.units.values())
        auth = {"Authorization": f"Bearer {TOKEN}"}
        async with http.get(b + "/api/state", headers=auth) as r:
            assert r.status == 200
            assert [x["name"] for x in (await r.json())["robots"]] == ["r1", "r2"]
        async with http.post(b + "/api/command", json=cmd, headers=auth) as r:
            assert r.status == 200, await r.text()
            assert (await r.json())["result"] == {"r1": "estop", "r2": "estop"}
        # The event stream takes the token as a query parameter (EventSource sends no headers).
        async with http.get(b + "/api/events", params={"token": TOKEN}) as r:
            assert r.status == 200 and r.content_type == "text/event-stream"
            first = await asyncio.wait_for(r.content.readuntil(b"\n\n"), 5)
            assert first.startswith(b"event: hello\n")
        assert dash.stats["unauthorized"] == 11

    # 0.0.0.0 only to be "beyond loopback"; the test talks to it over 127.0.0.1.
    _run(tmp_path, DashboardConfig(host="0.0.0.0", port=0, token=TOKEN), scenario)


def test_commands_go_through_the_control_table_and_foreign_pages_cannot_send_them(
    tmp_path: Path,
) -> None:
    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        b = _base(dash) + "/api/command"
        async with http.post(b, json={"method": "selfdestruct"}) as r:
            body = await r.json()
            assert r.status == 400 and body["error"]["code"] == METHOD_NOT_FOUND
            assert "known: status, survey, clean" in body["error"]["message"]
        async with http.post(b, json={"method": "dock", "params": {"robot": "r9"}}) as r:
            body = await r.json()
            assert body["error"]["code"] == INVALID_PARAMS and "r9" in body["error"]["message"]
        async with http.post(b, json={"method": "status"}) as r:
            assert r.status == 200 and len((await r.json())["result"]["robots"]) == 2
        # A form post (no preflight) from anywhere, and a JSON post naming another origin.
        async with http.post(b, data="method=estop") as r:
            assert r.status == 415
        hdr = {"Origin": "http://evil.example"}
        async with http.post(b, json={"method": "estop"}, headers=hdr) as r:
            assert r.status == 403
        # DNS rebinding: a page on evil.example resolved to 127.0.0.1 sends its own Host.
        async with http.get(_base(dash) + "/api/state", headers={"Host": "evil.example"}) as r:
            assert r.status == 403
        assert all(u.agent.state.value == "connecting" for u in dash.fleet.units.values())

    _run(tmp_path, DashboardConfig(port=0), scenario)


def test_the_map_it_serves_is_the_fleets(tmp_path: Path) -> None:
    occ, res, origin = map_from_world(write_small_world(tmp_path))

    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        async with http.get(_base(dash) + "/api/state") as r:
            before = (await r.json())["map_version"]
        grid = set_map(dash.fleet, occ, res, origin)
        async with http.get(_base(dash) + "/api/state") as r:
            assert (await r.json())["map_version"] != before
        async with http.get(_base(dash) + "/api/map") as r:
            m = await r.json()
        o = m["occupancy"]
        got = np.frombuffer(base64.b64decode(o["data"]), np.uint8).reshape(o["rows"], o["cols"])
        assert np.array_equal(got.astype(np.int8), occ)
        g = m["grid"]
        free = np.frombuffer(base64.b64decode(g["free"]), np.uint8).reshape(g["rows"], g["cols"])
        assert np.array_equal(free.astype(bool), grid.free) and g["cell_size"] == grid.cell_size
        async with http.get(_base(dash) + "/api/cells/r1", params={"from": "0"}) as r:
            assert (await r.json()) == {"robot": "r1", "from": 0, "total": 0, "cells": []}
        dash.fleet.units["r1"].agent.cells_done.extend([(2, 3), (2, 4)])
        async with http.get(_base(dash) + "/api/cells/r1", params={"from": "1"}) as r:
            assert (await r.json())["cells"] == [[2, 4]]

    _run(tmp_path, DashboardConfig(port=0), scenario)


async def _sse_messages(resp: aiohttp.ClientResponse, n: int) -> AsyncIterator[tuple[str, Any]]:
    for _ in range(n):
        raw = await asyncio.wait_for(resp.content.readuntil(b"\n\n"), 5)
        head, data = raw.decode().strip().split("\n", 1)
        yield head.removeprefix("event: "), json.loads(data.removeprefix("data: "))


def test_the_stream_carries_state_and_events(tmp_path: Path) -> None:
    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        async with http.get(_base(dash) + "/api/events") as r:
            kinds = [k async for k, _ in _sse_messages(r, 2)]
            assert kinds == ["hello", "state"]
            dash.fleet.publish({"event": "state", "robot": "r1", "state": "estop"})
            async for kind, data in _sse_messages(r, 3):
                if kind == "fleet":
                    assert data["robot"] == "r1" and data["state"] == "estop" and "t" in data
                    break
            else:
                raise AssertionError("no fleet event within 3 messages")

    async def wired(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        dash.fleet._publish = dash.publish  # what the service's fan-out does
        await scenario(dash, http)

    _run(tmp_path, DashboardConfig(port=0), wired, period_s=0.05)


def test_a_browser_that_stops_reading_is_cut_off_and_never_blocks_the_loop(tmp_path: Path) -> None:
    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        loop = asyncio.get_running_loop()
        s = socket.create_connection(("127.0.0.1", int(dash.port or 0)))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.sendall(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        try:
            for _ in range(100):
                if dash.clients:
                    break
                await asyncio.sleep(0.02)
            (feed,) = dash.clients
            blob = "x" * 50_000
            worst = 0.0
            for i in range(400):  # 20 MB offered to a peer that reads nothing
                t0 = loop.time()
                dash.publish(
                    {"event": "robot", "robot": "r1", "what": "test", "i": i, "blob": blob}
                )
                worst = max(worst, loop.time() - t0)
                assert len(feed.events) <= dash.queue_limit
                await asyncio.sleep(0)
            assert feed.dropped > 0
            for _ in range(200):  # its write times out (0.3 s here): the client is dropped
                if not dash.clients:
                    break
                await asyncio.sleep(0.05)
            assert not dash.clients and dash.stats["slow_closed"] == 1
            # Generous (a loaded machine deschedules us for tens of ms): waiting on the peer
            # would take forever, since it never reads.
            assert worst < 0.5, worst
            async with http.get(_base(dash) + "/api/state") as r:
                assert r.status == 200  # the server goes on for everyone else
        finally:
            s.close()

    import controller.web.server as server

    old = server.WRITE_TIMEOUT_S
    server.WRITE_TIMEOUT_S = 0.3
    try:
        _run(tmp_path, DashboardConfig(port=0), scenario, queue_limit=16)
    finally:
        server.WRITE_TIMEOUT_S = old


def test_run_exits_2_when_the_configured_dashboard_port_is_taken(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cfg = tmp_path / "f.toml"
        cfg.write_text(
            f'[fleet]\nname = "f"\nstate_dir = "{tmp_path / "state"}"\n'
            f'control_socket = "{tmp_path / "c.sock"}"\n'
            f"[dashboard]\nport = {port}\n"
            '[[robots]]\nname = "r1"\noi = "socket://127.0.0.1:9"\ndock = [0, 0, 0]\n'
        )
        assert main(["run", "--config", str(cfg), "--connect-timeout", "0.1"]) == 2
    err = capsys.readouterr().err
    assert f"dashboard cannot listen on 127.0.0.1:{port}" in err and str(cfg) in err
    assert not (tmp_path / "c.sock").exists()  # the control socket it had opened is closed


def test_the_default_port_taken_it_takes_a_free_one(tmp_path: Path) -> None:
    from controller.runtime.config import DEFAULT_DASHBOARD_PORT

    holder = socket.socket()
    try:
        holder.bind(("127.0.0.1", DEFAULT_DASHBOARD_PORT))
        holder.listen()
    except OSError:
        pass  # something else holds it already: the same case

    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        assert dash.port != DEFAULT_DASHBOARD_PORT
        async with http.get(_base(dash) + "/api/state") as r:
            assert r.status == 200

    try:
        _run(tmp_path, DashboardConfig(), scenario)
    finally:
        holder.close()
