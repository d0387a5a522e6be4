"""A robot done with its tour docks while the others still clean (FleetOptions.home_when_done)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.robot.state import State
from tests.support.harness import map_from_world, run_fleet, write_small_world


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_world(tmp_path_factory.mktemp("world"))


@pytest.mark.parametrize("home", [True, False])
def test_robots_go_home_when_done_or_all_together(
    world_dir: Path, tmp_path: Path, home: bool
) -> None:
    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world_dir))
        m = start_mission(f)
        home_while_cleaning: set[str] = set()
        clean_seen = False
        while m.status == "running":
            if m.phase == "clean":
                clean_seen = True
                states = {u.name: u.state for u in f.units.values()}
                if State.CLEAN in states.values():
                    home_while_cleaning |= {
                        n for n, s in states.items() if s in (State.DOCKING, State.CHARGING)
                    }
            await clock.sleep(0.2)
        return {
            "clean_seen": clean_seen,
            "home_while_cleaning": home_while_cleaning,
            "summary": await f.wait_mission(),
            "states": {u.name: u.state for u in f.units.values()},
        }

    # The survey on the cleaning grid's own 0.3 m cells: on 0.4 m ones this 108-cell world's
    # robots end their survey two cells apart, their clean tours wait on each other's
    # reservations, and all three end together -- nothing left to tell the two modes apart.
    options = FleetOptions(
        home_when_done=home, seed=1, localization_workers=1, survey_cell_size_m=None
    )
    seen = run_fleet(world_dir, tmp_path / "state", scenario, options=options)
    summary = seen["summary"]
    assert seen["clean_seen"]
    assert summary["status"] == "done" and summary["coverage"] == 1.0, summary
    assert all(s is State.CHARGING for s in seen["states"].values()), seen["states"]
    if home:
        # The tours end at different times: someone was on the way home or charging while
        # another robot still cleaned.
        assert seen["home_while_cleaning"], seen
    else:
        assert not seen["home_while_cleaning"], seen
