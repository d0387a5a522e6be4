"""Runs whole missions in virtual time with a fleet of three on the in-process simulated world.

The robots, lasers and floor are the simulator's, reached only through in-memory byte links;
the fleet maps the floor, surveys the dirt, plans, cleans with dwell and docks.  Ground truth
is read only to score the result.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.robot.state import State
from controller.robot.turncost import store_key
from controller.runtime.clock import Clock
from oi.link import Link
from planner.dirt import DirtModel
from tests.support.harness import (
    FaultyLink,
    map_from_world,
    run_fleet,
    truth_dirt_on,
    write_small_world,
)


async def until(pred: Callable[[], bool], clock: Clock, timeout: float = 600.0) -> None:
    end = clock.now() + timeout
    while not pred():
        if clock.now() > end:
            raise TimeoutError("condition not met in time")
        await clock.sleep(0.05)


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_world(tmp_path_factory.mktemp("world"))


def test_full_mission_maps_cleans_docks_and_rides_out_a_stall_and_garbage(
    world_dir: Path, tmp_path: Path
) -> None:
    faulty: dict[str, FaultyLink] = {}

    def wrap(url: str, link: Link) -> Link:
        faulty[url] = FaultyLink(link)
        return faulty[url]

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        assert f.grid.grid is None  # nothing stored: the first robot must map the floor
        m = start_mission(f)
        r2 = f.units["r2"]
        link = faulty["memory://r2/oi"]
        await until(lambda: m.phase == "clean", clock)
        seen: dict[str, Any] = {"dirt_at_clean": truth_dirt_on(h.sim, f.grid.grid, m.target)}
        await clock.sleep(5.0)
        assert m.plan is not None
        seen["eta"] = (m.progress()["eta_s"], m.plan.makespan_s)
        await until(lambda: r2.state is State.CLEAN and len(r2.agent.cells_done) > 3, clock)
        frames = r2.agent.supervisor.stats.frames
        link.garbage = bytes(range(256)) * 2  # line noise inside a frame
        await clock.sleep(1.0)
        assert r2.agent.supervisor.stats.frames > frames + 30  # resynchronised, still streaming
        link.stalled = True
        await until(lambda: r2.state is State.STALE, clock, timeout=5.0)
        await clock.sleep(0.3)
        act = h.sim.devices[1].actuators
        seen["wheels_while_stale"] = (act.left_mm_s, act.right_mm_s)
        link.stalled = False
        await until(lambda: r2.state is not State.STALE, clock, timeout=10.0)
        seen["after_stall"] = r2.state
        # The restarted link lost the cleaning motors' command: the agent must re-send it
        # (it once drove the rest of its tour with the vacuum off, believing it on).
        await clock.sleep(1.0)
        act = h.sim.devices[1].actuators  # a Start gives the device fresh actuators
        seen["cleaning_after_stall"] = (r2.state, act.vacuum, act.main_brush)
        await until(lambda: m.phase != "clean", clock)
        seen["dirt_left"] = truth_dirt_on(h.sim, f.grid.grid, m.target)
        seen["dirt_totals"] = h.sim.truth()["dirt"]
        seen["summary"] = await f.wait_mission()
        seen["states"] = {u.name: u.state for u in f.units.values()}
        seen["stats"] = r2.agent.supervisor.stats.as_dict()
        seen["stored_map"] = await f.store.latest_map()
        seen["localization"] = {u.name: u.tracker.stats.matched for u in f.units.values()}
        seen["turn_cost"] = m.turn_cost
        seen["plans"] = m.stats.plans
        seen["turn_cost_kept"] = await f.store.meta(
            store_key(f.grid.require().cell_size, f.options.clean_speed_m_s)
        )
        return seen

    seen = run_fleet(world_dir, tmp_path / "state", scenario, wrap_oi=wrap)
    summary = seen["summary"]
    assert summary["status"] == "done"
    assert summary["coverage"] == 1.0 and summary["cells_total"] >= 30
    assert all(s is State.CHARGING for s in seen["states"].values()), seen["states"]
    # The stall: wheels stopped while the link was silent, then the clean carried on.
    assert seen["wheels_while_stale"] == (0, 0)
    assert seen["after_stall"] is State.CLEAN
    state, vacuum, brush = seen["cleaning_after_stall"]
    assert state is State.CLEAN and vacuum > 0 and brush != 0, seen["cleaning_after_stall"]
    assert seen["stats"]["stale_episodes"] >= 1
    assert seen["stats"]["skipped_bytes"] > 0 or seen["stats"]["checksum_errors"] > 0
    # The map the first robot made was saved and shared; every robot was scan-matched.
    assert seen["stored_map"] is not None and seen["stored_map"].image
    assert all(n > 20 for n in seen["localization"].values())
    # The survey's passes taught the fleet what a turn costs, and the clean was planned with
    # it: every plan's times count the turns at the cost known when it was made.
    eta, makespan = seen["eta"]  # 5 s into the clean, the plan's time left
    assert makespan - 5.0 - 1.0 <= eta <= makespan - 5.0 + 1.0, seen["eta"]
    tc = seen["turn_cost"]
    plans = {p["tag"]: p["turn_s"] for p in seen["plans"]}
    assert plans["survey"] == FleetOptions().plan_turn_s  # a fresh store: the setting
    assert tc.tours >= 3 and plans["clean"] != plans["survey"] and 0 < plans["clean"] < 5
    assert seen["turn_cost_kept"] == tc.to_json()  # ... and the next mission starts from it
    # Most of the dirt ever deposited has been picked up (survey passes and the clean), though
    # one robot lost its link for a while. The cleaning head is ~0.36 m wide on 0.4 m lanes,
    # so strips between lanes and along walls keep some dirt (measured: 70 % picked).
    totals = seen["dirt_totals"]
    assert totals["picked"] >= 0.6 * totals["deposited"], totals
    # And the clean itself removed dirt from the cells it was planned for.
    assert seen["dirt_left"] < seen["dirt_at_clean"], seen


def test_mission_covers_everything_when_a_robot_dies_mid_clean(
    world_dir: Path, tmp_path: Path
) -> None:
    faulty: dict[str, FaultyLink] = {}

    def wrap(url: str, link: Link) -> Link:
        faulty[url] = FaultyLink(link)
        return faulty[url]

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world_dir))
        start_mission(f)
        r3 = f.units["r3"]

        def out_in_the_hall() -> bool:
            # Mid-clean and away from the docks, so its body does not wall anyone in.
            p = r3.pose()
            return r3.state is State.CLEAN and p is not None and p.y > 1.4

        await until(out_in_the_hall, clock)
        left_to_r3 = len(r3.agent.remaining)
        faulty["memory://r3/oi"].stalled = True  # for good: the robot is gone
        summary = await f.wait_mission()
        held = f.reservations.held_by("r3")
        return {
            "summary": summary,
            "held": held,
            "near": {(r + dr, c + dc) for r, c in held for dr in (-1, 0, 1) for dc in (-1, 0, 1)},
            "left_to_r3": left_to_r3,
            "states": {u.name: u.state for u in f.units.values()},
            "failed": r3.failed,
            "done_by": {u.name: len(u.agent.cells_done) for u in f.units.values()},
        }

    seen = run_fleet(
        world_dir,
        tmp_path / "state",
        scenario,
        wrap_oi=wrap,
        options=FleetOptions(survey_passes=1, fail_after_s=3.0, seed=2, localization_workers=1),
    )
    summary = seen["summary"]
    assert seen["left_to_r3"] > 3  # r3 really had work left when it died
    assert summary["status"] == "done"
    assert summary["coverage"] == 1.0
    assert summary["replans"] >= 1 and summary["failures"] == {"r3": "link lost"}
    # Only the cells under the dead robot, and those too close to it for another body, are
    # out of reach: the cells it held (two at most) and their side neighbours.
    blocked = [tuple(c) for c in summary["blocked_cells"]]
    assert 0 < len(blocked) <= 2 + 6 and summary["unreachable_cells"] == []
    assert seen["held"] and set(blocked) <= seen["near"], (blocked, seen["held"])
    assert seen["failed"] == "link lost"
    assert seen["states"]["r1"] is State.CHARGING and seen["states"]["r2"] is State.CHARGING


def test_restart_mid_mission_rebuilds_the_dirt_model_from_the_store(
    world_dir: Path, tmp_path: Path
) -> None:
    observed: list[tuple[tuple[int, int], float, float]] = []

    async def first(h: Harness) -> float:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world_dir))
        add = f.store.add_dirt

        def spy(
            robot: str, cell: tuple[int, int], t: float, reading: float, mid: Any, **kw: Any
        ) -> None:
            observed.append((cell, t, reading))
            add(robot, cell, t, reading, mid, **kw)

        f.store.add_dirt = spy  # type: ignore[method-assign]
        from controller.fleet.fleet_map import save_map

        await save_map(f, None)
        m = start_mission(f, ("survey",))
        await until(lambda: m.phase == "survey_dirt", clock)
        await clock.sleep(25.0)  # mid-survey: the controller goes down here
        return clock.now()

    state = tmp_path / "state"
    # Survey readings on the cleaning grid's own cells, so that the model rebuilt on it can
    # be checked cell for cell (readings re-filed by area: tests/controller/mission/test_history.py).
    opts = FleetOptions(survey_passes=3, localization_workers=1, survey_cell_size_m=None)
    t_crash = run_fleet(world_dir, state, first, options=opts)
    assert len(observed) > 20

    async def second(h: Harness) -> tuple[DirtModel, bool]:
        from controller.fleet.fleet_map import load_stored_map
        from controller.mission.mission import Mission
        from controller.mission.plan import dirt_model

        loaded = await load_stored_map(h.fleet)
        return await dirt_model(Mission(h.fleet, ("plan",))), loaded

    rebuilt, loaded = run_fleet(world_dir, state, second, start=t_crash + 5.0)
    assert loaded
    cells = [c for c, _, _ in observed]
    expect = DirtModel.from_events(
        rebuilt.shape,
        cells,
        [t for _, t, _ in observed],
        [k for _, _, k in observed],
        session_gap=FleetOptions().dirt_session_gap_s,
    )
    assert (rebuilt.passes == expect.passes).all()
    assert rebuilt.sum_k == pytest.approx(expect.sum_k)
    assert rebuilt.sum_dt == pytest.approx(expect.sum_dt)
    assert rebuilt.passes.sum() == len(observed)
