"""A store that keeps failing (a full disk) stops the mission; its robots stop where they are and
the mission ends FAILED saying the store failed, instead of cleaning on recording nothing."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.mission.context import MissionContext, StoreLimits
from controller.robot.state import State
from controller.runtime import store as store_module
from tests.support.fulldisk import FullDisks
from tests.support.harness import map_from_world, run_fleet, write_small_world


def test_a_full_disk_stops_the_robots_and_fails_the_mission_saying_why(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    world = write_small_world(tmp_path)
    disks = wrap = FullDisks()

    real = store_module.Store

    class FaultyStore(real):  # type: ignore[misc, valid-type]
        def __init__(self, state_dir: Path) -> None:
            super().__init__(state_dir, wrap_connection=wrap)

    # The harness opens its store by this name.
    monkeypatch.setattr(store_module, "Store", FaultyStore)
    # Refused for half a second of wall time (the store's clock) is failed here.
    monkeypatch.setattr(MissionContext, "store_limits", StoreLimits(refused_for_s=0.5))

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world))
        m = start_mission(f, ("plan", "clean", "dock"))
        while m.phase != "clean" or sum(len(u.agent.cells_done) for u in f.units.values()) < 6:
            await clock.sleep(0.1)
        disks[0].full = True
        full_at = clock.now()
        summary = await f.wait_mission()
        ended = clock.now()
        states = {u.name: u.state for u in f.units.values()}
        # Stopped, and staying stopped: nobody is sent back to work.
        await clock.sleep(5.0)
        return {
            "summary": summary,
            "after_s": ended - full_at,
            "states": states,
            "later": {u.name: u.state for u in f.units.values()},
            "health": f.store.health(),
        }

    seen = run_fleet(world, tmp_path / "state", scenario, options=FleetOptions(seed=1))
    summary = seen["summary"]
    assert summary["status"] == "failed", summary
    assert summary["reason"].startswith("store failed:"), summary
    assert "disk is full" in summary["reason"]
    assert summary["coverage"] < 1.0
    # Nothing lost: the refused rows wait in memory for room on the disk.
    assert summary["store"]["rows_held"] > 0 and summary["store"]["rows_dropped"] == 0
    assert summary["store"]["ok"] is False
    # Bounded: the store retries held rows every second of wall time, and each refusal is
    # checked against the limit (virtual time runs far faster meanwhile).
    assert seen["after_s"] < 600.0, seen
    for states in (seen["states"], seen["later"]):
        assert not {State.CLEAN, State.SURVEY} & set(states.values()), states
