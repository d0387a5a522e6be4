"""In crash recovery, a clean killed part-way is closed as interrupted and the next clean resumes
it, planning only the cells the store does not record cleaned since it began.

The crash is the store as a SIGKILL leaves it: a consistent copy of the database taken while
the mission runs (its row ``running``, every committed batch in), opened by a second fleet on a
fresh world, as a restarted service opens its state directory.
"""

from __future__ import annotations

import sqlite3
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.mission.context import MissionStatus
from controller.mission.mission import Mission
from controller.runtime.store import DB_NAME
from controller.runtime.storehealth import INTERRUPTED
from tests.support.harness import map_from_world, run_fleet, write_small_world

PHASES = ("plan", "clean", "dock")


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_world(tmp_path_factory.mktemp("world"))


def _options() -> FleetOptions:
    return FleetOptions(seed=1, localization_workers=1)


def _rows(state: Path) -> list[tuple[int, tuple[int, int], float]]:
    """(mission, cell, dwell) of every cleaning record.  Plain SQLite, not a Store: opening
    a Store is a restart (it closes the missions left running)."""
    con = sqlite3.connect(state / DB_NAME)
    try:
        q = "SELECT mission_id, r, c, duration_s FROM cleaning_events ORDER BY t, id"
        return [(int(m), (int(r), int(c)), float(d)) for m, r, c, d in con.execute(q)]
    finally:
        con.close()


def test_a_crashed_clean_is_closed_as_interrupted_and_resumed_where_it_stopped(
    world_dir: Path, tmp_path: Path
) -> None:
    crashed = tmp_path / "crashed"
    crashed.mkdir()

    async def first(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world_dir))
        m = start_mission(f, PHASES)
        while m.phase != "clean" or sum(len(u.agent.cells_done) for u in f.units.values()) < 20:
            assert m.status == "running"
            await clock.sleep(0.1)
        # What a SIGKILL now leaves on the disk: every committed batch, the row 'running'.
        await f.store.backup(crashed / DB_NAME)
        return {"target": set(m.target), "wall": clock.wall()}

    before = run_fleet(world_dir, tmp_path / "first", first, options=_options())
    done_before = {cell for _, cell, _ in _rows(crashed)}
    target = before["target"]
    assert 20 <= len(done_before) < len(target)  # part-way, as the store recorded it

    async def second(h: Harness) -> dict[str, Any]:
        f = h.fleet
        rows = await f.store.missions()
        (closed,) = f.store.interrupted
        set_map(f, *map_from_world(world_dir))
        m = start_mission(f, PHASES)
        summary = await f.wait_mission()
        assert isinstance(m, Mission)
        return {
            "rows": rows,
            "closed": closed,
            "summary": summary,
            "plan_cells": m.stats.plans[0]["cells"],
            "target": set(m.target),
            "already": set(m.already_done),
            "after": await f.store.missions(),
        }

    seen = run_fleet(world_dir, crashed, second, options=_options(), start=before["wall"] + 30.0)
    (row,) = seen["rows"]
    assert row["status"] == INTERRUPTED == MissionStatus.INTERRUPTED
    assert seen["closed"].id == row["id"] and row["ended_t"] is not None
    summary = seen["summary"]
    assert summary["status"] == "done" and summary["coverage"] == 1.0, summary
    # Exactly the cells the store did not record cleaned were planned, and said so.
    assert seen["already"] == done_before
    assert summary["resumes"] == row["id"]
    assert summary["cells_already_done"] == len(done_before)
    assert seen["target"] == target - done_before
    assert seen["plan_cells"] == len(target - done_before)
    assert seen["after"][-1]["config"]["resumes"] == row["id"]
    # Over both processes: every reachable cell cleaned, none twice.  A cell counts as
    # cleaned where the store records it; the second process's robots only pass over cells
    # the first cleaned (their docks' cells, the way to their share), with no dwell there.
    rows = _rows(crashed)
    assert target <= {cell for _, cell, _ in rows}
    dwelt = Counter(cell for _, cell, d in rows if d > 0)
    assert [c for c, n in dwelt.items() if n > 1] == []
    again = [(mid, cell, d) for mid, cell, d in rows if mid != row["id"] and cell in done_before]
    assert all(d == 0 and cell not in seen["target"] for _, cell, d in again), again


def test_a_finished_mission_is_not_resumed(world_dir: Path, tmp_path: Path) -> None:
    async def scenario(h: Harness) -> list[dict[str, Any]]:
        f = h.fleet
        set_map(f, *map_from_world(world_dir))
        out = []
        for _ in range(2):
            start_mission(f, PHASES)
            out.append(await f.wait_mission())
        return out

    first, second = run_fleet(world_dir, tmp_path / "state", scenario, options=_options())
    assert first["resumes"] is None and second["resumes"] is None
    assert second["cells_already_done"] == 0 and second["coverage"] == 1.0
