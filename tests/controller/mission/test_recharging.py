"""A robot recharging after a low battery is never re-tasked before ``resume_above_pct``, because
the mission's plans, sweep rounds and re-plans pick robots by ``RobotUnit.available``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.mission.mission import Mission
from controller.robot.state import State
from tests.support.harness import map_from_world, run_fleet, write_small_world


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_world(tmp_path_factory.mktemp("world"))


def test_a_recharging_robot_sits_the_mission_out(world_dir: Path, tmp_path: Path) -> None:
    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world_dir))
        r1 = f.units["r1"]
        while r1.state is not State.CHARGING:
            await clock.sleep(0.1)
        # Home on a low battery, charging until resume_above_pct (the agent's flag).
        r1.agent.recharging = True
        m = start_mission(f, ("plan", "clean", "dock"))
        r1_states = set()
        while m.status == "running":
            r1_states.add(r1.state)
            await clock.sleep(0.2)
        assert isinstance(m, Mission)
        return {
            "summary": await f.wait_mission(),
            "planned": [p["robots"] for p in m.stats.plans],
            "r1_states": r1_states,
        }

    seen = run_fleet(world_dir, tmp_path / "state", scenario, options=FleetOptions(seed=1))
    assert seen["summary"]["status"] == "done" and seen["summary"]["coverage"] == 1.0
    assert seen["planned"] and all("r1" not in robots for robots in seen["planned"]), seen
    assert seen["r1_states"] == {State.CHARGING}, seen


def test_with_every_robot_recharging_the_plan_waits_for_the_first_charged(
    world_dir: Path, tmp_path: Path
) -> None:
    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world_dir))
        while any(u.state is not State.CHARGING for u in f.units.values()):
            await clock.sleep(0.1)
        for u in f.units.values():
            u.agent.recharging = True
        m = start_mission(f, ("plan",))
        await clock.sleep(30.0)
        waiting = m.plan is None and m.status == "running"
        f.units["r2"].agent.recharging = False  # r2 reached resume_above_pct
        summary = await f.wait_mission()
        assert isinstance(m, Mission)
        return {"waiting": waiting, "summary": summary, "planned": m.stats.plans[0]["robots"]}

    seen = run_fleet(world_dir, tmp_path / "state", scenario, options=FleetOptions(seed=1))
    assert seen["waiting"] and seen["summary"]["status"] == "done"
    assert seen["planned"] == ["r2"]


def test_a_robot_sent_home_mid_clean_goes_by_the_map_and_frees_its_cells(
    world_dir: Path, tmp_path: Path
) -> None:
    """Low battery mid-tour beside the box: it finishes its cell and goes home by the map
    (Seek Dock from there saw no dock: it sat 280 s, holding its cell, and the others left
    a cell of the floor uncleaned), and the clean finishes without it."""

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world_dir))
        m = start_mission(f, ("plan", "clean", "dock"))
        r2 = f.units["r2"]
        while not (r2.state is State.CLEAN and len(r2.agent.cells_done) >= 6):
            await clock.sleep(0.1)
        dev = h.sim.device("r2")
        dev.battery.charge_mah = 0.12 * dev.battery.capacity_mah
        low_at = clock.now()
        home_after: float | None = None
        r2_states: set[State] = set()
        while m.status == "running":
            await clock.sleep(0.2)
            if home_after is None and r2.state is State.CHARGING:
                home_after = clock.now() - low_at
            if home_after is not None:
                r2_states.add(r2.state)
        return {"summary": await f.wait_mission(), "home_after": home_after, "states": r2_states}

    seen = run_fleet(world_dir, tmp_path / "state", scenario, options=FleetOptions(seed=2))
    assert seen["home_after"] is not None and seen["home_after"] < 60.0, seen
    assert seen["states"] == {State.CHARGING}, seen  # never re-tasked while recharging
    assert seen["summary"]["status"] == "done" and seen["summary"]["coverage"] == 1.0, seen
