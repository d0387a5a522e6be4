"""The dashboard's layers and history over HTTP: no-go zones set through the command API and
kept in the store, the dirt map (expected and left), each phase's own progress, the run
reports and the per-cell dirt history, and the run files it refuses to serve."""

from __future__ import annotations

import asyncio
import base64
import json
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np

from controller.fleet.fleet_map import set_map
from controller.fleet.keepout import KEEPOUT_KEY
from controller.mission.context import MissionContext, Phase
from controller.mission.history import cell_dirt_by_mission
from controller.robot.dirtdetect import after_pass
from controller.runtime.config import DashboardConfig
from controller.web.feed import counts_now, dirt_view
from controller.web.progress import PhaseMeter
from controller.web.server import Dashboard, list_runs, run_file
from tests.controller.web.test_dashboard_http import TOKEN, _base, _fleet, _run
from tests.support.harness import map_from_world, write_small_world


def test_a_zone_drawn_is_set_by_the_keepout_command_kept_in_the_store_and_served(
    tmp_path: Path,
) -> None:
    occ, res, origin = map_from_world(write_small_world(tmp_path))

    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        set_map(dash.fleet, occ, res, origin)
        b = _base(dash)
        async with http.get(b + "/api/map") as r:
            before = await r.json()
        assert before["keepout"] == {"config": [], "operator": []}
        zone = [0.9, 0.9, 1.8, 1.5]
        cmd = {"method": "keepout", "params": {"set": [zone]}}
        async with http.post(b + "/api/command", json=cmd) as r:
            body = await r.json()
            assert r.status == 200, body
            assert body["result"]["operator"] == [zone]
        assert await dash.fleet.store.meta(KEEPOUT_KEY) == [zone]
        async with http.get(b + "/api/map") as r:
            after = await r.json()
        assert after["version"] != before["version"]  # the page refetches
        assert after["keepout"]["operator"] == [zone]

        # The cleaning grid, rebuilt on the map, has the zone's floor out of it.
        def free(view: dict[str, Any]) -> int:
            return int(np.frombuffer(base64.b64decode(view["grid"]["free"]), np.uint8).sum())

        assert free(after) < free(before)
        # A bad zone is the command's error, named; nothing changes.
        bad = {"method": "keepout", "params": {"set": [[2, 2, 1, 1]]}}
        async with http.post(b + "/api/command", json=bad) as r:
            assert r.status == 400 and "x0 < x1" in (await r.json())["error"]["message"]
        clear = {"method": "keepout", "params": {"set": []}}
        async with http.post(b + "/api/command", json=clear) as r:
            assert (await r.json())["result"]["operator"] == []
        assert await dash.fleet.store.meta(KEEPOUT_KEY) == []

    _run(tmp_path, DashboardConfig(port=0), scenario)


def test_beyond_loopback_the_new_endpoints_need_the_token_too(tmp_path: Path) -> None:
    runs = _runs(tmp_path)

    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        b = _base(dash)
        paths = ("/api/dirt", "/api/history", "/api/runs/run-a/report.json", "/api/cellhistory")
        for path in paths:
            async with http.get(b + path) as r:
                assert r.status == 401, path
        async with http.get(b + "/api/runs/run-a/report.json", params={"token": TOKEN}) as r:
            assert r.status == 200  # an <img> or link carries it as a query parameter

    cfg = DashboardConfig(host="0.0.0.0", port=0, token=TOKEN)
    _run(tmp_path, cfg, scenario, runs_dir=runs)


def _runs(tmp: Path) -> Path:
    root = tmp / "runs"
    for name, status in (("run-a", "done"), ("run-b", "failed")):
        d = root / name
        d.mkdir(parents=True)
        (d / "report.json").write_text(json.dumps({"status": status, "coverage": 0.5}))
        (d / "dirt_map.png").write_bytes(b"\x89PNG fake")
    (root / "run-c").mkdir()
    (root / "run-c" / "report.json").write_text("{not json")
    (root / "no-report").mkdir()
    (tmp / "secret.json").write_text("{}")
    return root


def test_the_history_lists_run_reports_and_serves_only_their_files(tmp_path: Path) -> None:
    root = _runs(tmp_path)
    listed = {r["id"]: r for r in list_runs(root)}
    assert set(listed) == {"run-a", "run-b", "run-c"}  # no report.json: not a run
    assert listed["run-a"]["status"] == "done" and listed["run-a"]["pictures"] == ["dirt_map.png"]
    assert "report.json" in listed["run-c"]["error"]  # listed with its error, not hidden
    assert run_file(root, "run-a", "dirt_map.png") == root / "run-a" / "dirt_map.png"
    for run, name in (
        ("run-a", "../../secret.json"),
        ("..", "secret.json"),
        ("run-a", ".hidden.png"),
        ("run-a", "controller.log"),  # not a kind the page shows
        ("run-a", "missing.png"),
    ):
        assert run_file(root, run, name) is None, (run, name)

    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        b = _base(dash)
        async with http.get(b + "/api/history") as r:
            h = await r.json()
        assert {x["id"] for x in h["runs"]} == {"run-a", "run-b", "run-c"}
        async with http.get(b + "/api/runs/run-b/report.json") as r:
            assert r.status == 200 and json.loads(await r.text())["status"] == "failed"
        async with http.get(b + "/api/runs/run-a/..%2F..%2Fsecret.json") as r:
            assert r.status == 404

    _run(tmp_path, DashboardConfig(port=0), scenario, runs_dir=root)


def test_cell_history_sums_each_missions_readings_of_the_cell(tmp_path: Path) -> None:
    occ, res, origin = map_from_world(write_small_world(tmp_path))

    async def scenario(dash: Dashboard, http: aiohttp.ClientSession) -> None:
        f = dash.fleet
        grid = set_map(f, occ, res, origin)
        r, c = (int(v) for v in np.argwhere(grid.free)[0])
        xy = tuple(float(v) for v in grid.center_of(r, c))
        s = f.store
        ids = []
        for k, readings in enumerate(([2.0, 3.0], [], [7.0])):
            t0 = 1000.0 * (k + 1)
            mid = await s.start_mission(t0)
            ids.append(mid)
            for j, v in enumerate(readings):
                s.add_dirt("r1", (r, c), t0 + 10 + j, v, mid, xy, grid.cell_size)
            s.add_dirt("r1", (r, c + 1), t0 + 5, 100.0, mid)  # another cell
            s.end_mission(mid, t0 + 500)
        await s.flush()
        async with http.get(_base(dash) + "/api/cellhistory", params={"row": r, "col": c}) as resp:
            h = await resp.json()
        got = [(m["id"], m["dirt"], m["passes"]) for m in h["missions"]]
        assert got == [(ids[0], 5.0, 2), (ids[1], 0.0, 0), (ids[2], 7.0, 1)]
        async with http.get(
            _base(dash) + "/api/cellhistory", params={"row": r, "col": c, "last": 1}
        ) as resp:
            assert [m["id"] for m in (await resp.json())["missions"]] == [ids[2]]
        async with http.get(_base(dash) + "/api/cellhistory", params={"row": -1, "col": 0}) as resp:
            assert resp.status == 400 and "off the grid" in await resp.text()

    _run(tmp_path, DashboardConfig(port=0), scenario)


def test_cell_dirt_by_mission_counts_a_running_mission_up_to_now(tmp_path: Path) -> None:
    from controller.runtime.store import CellSeries

    occ, res, origin = map_from_world(write_small_world(tmp_path))
    fleet = _fleet(tmp_path)
    grid = set_map(fleet, occ, res, origin)
    series = CellSeries(
        cells=np.array([[1, 1], [1, 1]]),
        times=np.array([50.0, 5000.0]),
        values=np.array([1.0, 4.0]),
        robots=("r1", "r1"),
    )
    missions = [{"id": 1, "started_t": 0.0, "ended_t": 100.0}, {"id": 2, "started_t": 200.0}]
    got = cell_dirt_by_mission(grid, series, missions, (1, 1))
    assert [(h.mission_id, h.dirt, h.passes) for h in got] == [(1, 1.0, 1), (2, 4.0, 1)]
    asyncio.run(fleet.store.aclose())


def test_the_dirt_left_is_the_rules_belief_after_the_passes_and_phases_have_progress(
    tmp_path: Path,
) -> None:
    occ, res, origin = map_from_world(write_small_world(tmp_path))

    async def main() -> None:
        fleet = _fleet(tmp_path)
        grid = set_map(fleet, occ, res, origin)
        meter = PhaseMeter(fleet)
        assert meter.measure().phase == "no mission"
        m = MissionContext(fleet, ("plan", "clean"))
        fleet.mission = m
        assert dirt_view(fleet)["expected"] is None  # no plan yet: nothing to show
        m.expected = np.where(grid.free, 4.0, 0.0)
        free = [tuple(int(v) for v in rc) for rc in np.argwhere(grid.free)[:3]]
        agent = fleet.units["r1"].agent
        agent.clean_counts[free[0]] = 9.0  # an earlier clean's counts
        base = counts_now(fleet)
        agent.clean_counts[free[0]] = 10.0  # this clean read 1 there
        agent.clean_counts[free[1]] = 3.0
        m.done = {free[0], free[1]}
        v = dirt_view(fleet, base)
        n = grid.rows * grid.cols
        exp = np.frombuffer(base64.b64decode(v["expected"]), np.uint8).reshape(grid.rows, grid.cols)
        left = np.frombuffer(base64.b64decode(v["left"]), np.uint8).reshape(grid.rows, grid.cols)
        opts = fleet.options.dirt_detect
        top = max(4.0, after_pass(4.0, 1.0, opts), after_pass(4.0, 3.0, opts))
        assert exp.size == n and v["max"] == round(top, 3)  # one scale for both layers
        assert (exp[~grid.free] == 255).all() and (exp[grid.free] == round(4.0 / top * 254)).all()
        for cell, read in ((free[0], 1.0), (free[1], 3.0)):
            want = after_pass(4.0, read, opts) / top * 254
            assert abs(int(left[cell]) - want) <= 0.5, (cell, left[cell], want)
        assert left[free[2]] == exp[free[2]]  # not done: as expected
        want_total = 4.0 * grid.free.sum() - 8.0 + sum(after_pass(4.0, x, opts) for x in (1.0, 3.0))
        assert abs(v["total_left"] - want_total) < 0.1
        # One cell far dirtier than the rest tops the scale, not the whole floor's shade.
        m.expected[free[2]] = 100.0
        v = dirt_view(fleet, base)
        exp = np.frombuffer(base64.b64decode(v["expected"]), np.uint8).reshape(grid.rows, grid.cols)
        assert v["max"] == round(top, 3) and exp[free[2]] == 254

        # The clean's own progress; the dock's robots home (none is, here).
        m.target = set(free)
        m.enter(Phase.CLEAN)
        p = meter.measure()
        assert (p.phase, p.done, p.total, p.unit) == ("clean", 2, 3, "cells")
        m.enter(Phase.EXPLORE)
        p = meter.measure()
        assert p.total is None and p.unit == "frontiers" and p.eta_is_bound
        assert p.eta_s is not None and 0 < p.eta_s <= fleet.options.explore_max_s
        assert "at most" in p.text()
        m.enter(Phase.DOCK)
        p = meter.measure()
        assert (p.done, p.total, p.unit) == (0, 2, "robots home")
        await fleet.store.aclose()

    asyncio.run(main())
