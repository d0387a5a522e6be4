"""With `dock` during a mission, in virtual time on the small simulated hall, one robot named goes
home and the mission finishes without it; the whole fleet named ends the mission and docks all."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controller.app.commands import command
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.mission.context import MissionStatus
from controller.robot.state import State
from tests.controller.mission.test_sim_mission import until
from tests.support.harness import map_from_world, run_fleet, write_small_world


def test_dock_one_robot_mid_mission_the_others_finish(tmp_path: Path) -> None:
    world = write_small_world(tmp_path, hotspots=False)

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        assert await f.wait_connected() == []
        set_map(f, *map_from_world(world))
        await command(f, "clean")
        # Out on the floor, a few cells into its tour.
        await until(
            lambda: f.units["r2"].state is State.CLEAN and len(f.units["r2"].agent.cells_done) >= 8,
            clock,
        )
        out: dict[str, Any] = {"dock": await command(f, "dock", {"robot": "r2"})}
        out["active_after_dock"] = sorted(u.name for u in f.active_units())
        r2_states: set[State] = set()

        def watch() -> bool:
            r2_states.add(f.units["r2"].state)
            return not f.mission_running()

        await until(watch, clock, timeout=1800.0)
        out["r2_states"] = r2_states
        out["summary"] = await f.wait_mission()
        out["status"] = f.mission.status
        out["r2_enabled"] = f.units["r2"].enabled
        out["states"] = {u.name: u.state for u in f.units.values()}
        return out

    out = run_fleet(world, tmp_path / "state", scenario)
    assert out["dock"] == {"r2": "docking"}
    assert out["active_after_dock"] == ["r1", "r3"]
    # Never given cells again after the operator sent it home (it drives home as SURVEY, the
    # mission's own transit task, then docks).
    assert State.CLEAN not in out["r2_states"], out["r2_states"]
    assert out["status"] is MissionStatus.DONE
    assert out["summary"]["coverage"] > 0.95, out["summary"]["coverage"]
    assert out["r2_enabled"]  # given back to the fleet when the mission ended
    assert out["states"]["r2"] is State.CHARGING
    assert all(s is State.CHARGING for s in out["states"].values()), out["states"]


def test_dock_the_fleet_mid_mission_ends_it_and_docks_everyone(tmp_path: Path) -> None:
    world = write_small_world(tmp_path, hotspots=False)

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        assert await f.wait_connected() == []
        set_map(f, *map_from_world(world))
        await command(f, "clean")
        await until(
            lambda: all(
                u.state is State.CLEAN and len(u.agent.cells_done) >= 8 for u in f.units.values()
            ),
            clock,
        )
        first = f.mission
        out: dict[str, Any] = {"dock": await command(f, "dock")}
        out["first_status"] = first.status
        await f.wait_mission()
        out["status"] = f.mission.status
        out["states"] = {u.name: u.state for u in f.units.values()}
        return out

    out = run_fleet(world, tmp_path / "state", scenario)
    assert out["dock"]["interrupted"] is not None
    assert out["first_status"] is MissionStatus.CANCELLED
    assert out["status"] is MissionStatus.DONE
    assert all(s is State.CHARGING for s in out["states"].values()), out["states"]
