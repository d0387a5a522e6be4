"""The fleet's control API and its safety under a cliff, on the in-process simulated world."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from controller.app.commands import command
from controller.app.control import ControlError
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.motion.cells import steps_from
from controller.robot.linkconfig import STREAM_PERIOD_S, SensorFrame
from controller.robot.state import Event, State
from oi import commands
from oi.packets import OIMode, PacketId
from tests.controller.mission.test_sim_mission import until
from tests.support.harness import map_from_world, run_fleet, write_small_world

_CLIFFS = (
    PacketId.CLIFF_LEFT,
    PacketId.CLIFF_FRONT_LEFT,
    PacketId.CLIFF_FRONT_RIGHT,
    PacketId.CLIFF_RIGHT,
)


def test_control_commands(tmp_path: Path) -> None:
    world = write_small_world(tmp_path, hotspots=False)

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        assert await f.wait_connected() == []
        await until(lambda: all(u.state is State.CHARGING for u in f.units.values()), clock)
        out: dict[str, Any] = {"status": await command(f, "status")}
        with pytest.raises(ControlError, match="unknown method"):
            await command(f, "fly")
        with pytest.raises(ControlError, match="robot must be one of"):
            await command(f, "robot_disable", {"robot": "r9"})
        with pytest.raises(ControlError, match="level"):
            await command(f, "log_level", {"level": "loud"})
        with pytest.raises(ValueError, match="no map"):
            await command(f, "plan")
        set_map(f, *map_from_world(world))
        dry = await command(f, "plan")
        out["plan_cells"] = sum(len(r["region"]) for r in dry["robots"])
        out["disable"] = await command(f, "robot_disable", {"robot": "r2"})
        out["active"] = [u.name for u in f.active_units()]
        await command(f, "robot_enable", {"robot": "r2"})
        # E-stop beats everything and holds until reset.
        out["estop"] = await command(f, "estop")
        await clock.sleep(0.2)
        out["after_estop"] = {u.name: u.state for u in f.units.values()}
        out["wheels"] = [(d.actuators.left_mm_s, d.actuators.right_mm_s) for d in h.sim.devices]
        await command(f, "clean")
        await clock.sleep(0.5)
        out["after_clean"] = {u.name: u.state for u in f.units.values()}
        out["reset"] = await command(f, "reset")
        saved = await command(f, "map_save", {"path": str(tmp_path / "saved" / "map.yaml")})
        out["saved"] = saved
        await f.shutdown()
        await clock.sleep(0.1)
        out["modes"] = [d.mode for d in h.sim.devices]
        return out

    out = run_fleet(world, tmp_path / "state", scenario)
    robots = out["status"]["robots"]
    assert [r["name"] for r in robots] == ["r1", "r2", "r3"]
    assert all(r["state"] == "charging" and r["link"] == "streaming" for r in robots)
    assert out["plan_cells"] > 30
    assert out["disable"] == {"robot": "r2", "enabled": False}
    assert out["active"] == ["r1", "r3"]
    assert set(out["estop"].values()) == {"estop"}
    assert all(s is State.ESTOP for s in out["after_estop"].values())
    assert all(w == (0, 0) for w in out["wheels"])
    assert all(s is State.ESTOP for s in out["after_clean"].values())
    assert set(out["reset"].values()) == {"idle"}
    assert Path(out["saved"]["yaml"]).is_file() and Path(out["saved"]["pgm"]).is_file()
    # Safe shutdown: every robot left in Passive (Start, then Stop), so it can charge.
    assert all(m in (OIMode.PASSIVE, OIMode.OFF) for m in out["modes"]), out["modes"]


def test_cliff_faults_and_stops_the_motors_within_one_stream_period(tmp_path: Path) -> None:
    # A drop-off straight ahead of r1's dock; no keep-out zone, so the robot drives at it.
    world = write_small_world(tmp_path, box=False, hotspots=False, cliff=[0.6, 1.5, 1.4, 2.3])

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world))
        f.set_localizers(f.units.values())
        r1 = f.units["r1"]
        await until(lambda: r1.state is State.CHARGING, clock)
        grid = f.grid.require()
        start = f.grid.nearest_free(1.0, 0.7)
        goal = grid.cell_of(1.0, 2.6)
        path = grid.shortest_path(start, goal)
        cliff_frames: list[float] = []
        inner = r1.agent.supervisor.on_frame
        assert inner is not None

        def tap(sf: SensorFrame) -> None:
            if any(sf.get(p) for p in _CLIFFS):
                cliff_frames.append(sf.t)
            inner(sf)

        r1.agent.supervisor.on_frame = tap
        r1.agent.supervisor.writes = []
        r1.agent.assign(steps_from(path))
        r1.agent.command(Event.CLEAN)
        await until(lambda: r1.state is State.FAULT, clock, timeout=60.0)
        await clock.sleep(0.5)
        writes = r1.agent.supervisor.writes or []
        stop = commands.drive_direct(0, 0)
        first = cliff_frames[0]
        stops = [t for t, d in writes if d.startswith(stop) and t >= first]
        moving_after = [
            d for t, d in writes
            if t > stops[0] and d[0] == commands.Opcode.DRIVE_DIRECT and d[1:5] != b"\0\0\0\0"
        ]  # fmt: skip
        act = h.sim.devices[0].actuators
        return {
            "delay": stops[0] - first,
            "moving_after": moving_after,
            "wheels": (act.left_mm_s, act.right_mm_s),
            "brushes": (act.main_brush, act.vacuum),
            "state": r1.state,
        }

    out = run_fleet(world, tmp_path / "state", scenario, robots=1)
    assert out["state"] is State.FAULT
    assert 0.0 <= out["delay"] <= STREAM_PERIOD_S
    assert out["moving_after"] == []
    assert out["wheels"] == (0, 0) and out["brushes"] == (0, 0)
