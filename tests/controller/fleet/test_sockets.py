"""Runs a short mission over real sockets, `cleanfleet sim-world` in a subprocess, the fleet here.

The real I/O path: TCP bridges (as ser2net on a robot), pyserial's ``socket://`` URLs, a
scaled real-time clock on both sides, and the safe shutdown seen from the world's truth.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
from pathlib import Path
from typing import Any

from controller.app.commands import command
from controller.fleet.fleet import Fleet
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions, RobotSpec
from controller.motion.cells import steps_from
from controller.robot.state import Event, State
from controller.runtime.clock import ScaledClock
from controller.runtime.store import Store
from controller.sim.launch import start_world, stop_world
from tests.support.harness import map_from_world, write_small_world

SPEED = 2.0


async def _mission(world: dict[str, Any], world_json: Path, state: Path) -> dict[str, Any]:
    clock = ScaledClock(SPEED)
    specs = [
        RobotSpec(r["name"], r["oi"], r["laser"], tuple(r["dock"]))  # type: ignore[arg-type]
        for r in world["robots"]
    ]
    store = Store(state)
    fleet = Fleet(specs, store, clock=clock, options=FleetOptions(stale_periods=6))
    task = asyncio.create_task(fleet.run())
    out: dict[str, Any] = {}
    try:
        await fleet.started()
        assert await fleet.wait_connected(20.0) == []
        r1 = fleet.units["r1"]
        end = clock.now() + 20.0
        while r1.state is not State.CHARGING and clock.now() < end:
            await clock.sleep(0.1)
        out["docked_state"] = r1.state
        set_map(fleet, *map_from_world(world_json))
        fleet.set_localizers(fleet.units.values())
        grid = fleet.grid.require()
        fleet_grid = fleet.grid
        path = grid.shortest_path(fleet_grid.nearest_free(1.0, 0.7), grid.cell_of(1.0, 2.1))
        r1.agent.assign(steps_from(path, [0.0] * (len(path) - 1) + [1.0]))
        r1.agent.command(Event.CLEAN)
        end = clock.now() + 60.0
        while r1.state is not State.IDLE and clock.now() < end:
            await clock.sleep(0.1)
        out.update(
            path=path,
            state=r1.state,
            cells=list(r1.agent.cells_done),
            pose=r1.pose(),
            target=grid.center_of(*path[-1]),
            stats=r1.agent.supervisor.stats.as_dict(),
            matched=r1.tracker.stats.matched,
            status=await command(fleet, "status"),
        )
    finally:
        await fleet.shutdown()
        await asyncio.gather(task, return_exceptions=True)
        await store.aclose()
    await asyncio.sleep(1.0)  # wall: let the world write a truth line after the shutdown
    return out


def test_short_mission_over_sockets_and_safe_shutdown(tmp_path: Path) -> None:
    world_json = write_small_world(tmp_path, box=False, hotspots=False)
    truth = tmp_path / "truth.jsonl"
    args = argparse.Namespace(world=world_json, robots=1, speed=SPEED, seed=3)
    with (tmp_path / "world.log").open("w") as log:
        proc, world = start_world(args, truth, log)
        try:
            assert world["robots"][0]["oi"].startswith("socket://127.0.0.1:")
            out = asyncio.run(_mission(world, world_json, tmp_path / "state"))
        finally:
            stop_world(proc)
    assert out["docked_state"] is State.CHARGING
    assert out["state"] is State.IDLE
    assert out["cells"] == out["path"]
    assert out["stats"]["frames"] > 100 and out["stats"]["checksum_errors"] == 0
    assert out["matched"] > 5
    assert out["status"]["robots"][0]["link"] == "streaming"
    last = json.loads(truth.read_text().splitlines()[-1])["robots"][0]
    tx, ty = out["target"]
    # The robot really is where the controller drove it (ground truth, other process).
    assert math.hypot(last["pose"][0] - tx, last["pose"][1] - ty) < 0.15
    # Shut down safely: Start then Stop leave the OI in Passive or off, never Safe/Full.
    assert last["mode"] in (0, 1)
