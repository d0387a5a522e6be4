"""The dirt survey on its own, coarser grid: its cells, no-go cells carried over, and the
cleaning grid given back with the readings re-filed on it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.app.commands import start_mission
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.mission.surveygrid import cells_under
from planner.grid import Grid
from tests.support.harness import map_from_world, run_fleet, write_small_world


def _square(g: Grid, r: int, c: int) -> tuple[float, float, float, float]:
    x, y = g.center_of(r, c)
    h = 0.5 * g.cell_size
    return x - h, y - h, x + h, y + h


def _overlap(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    return max(w, 0.0) * max(h, 0.0)


@settings(max_examples=60, deadline=None)
@given(
    fine=st.sampled_from([0.25, 0.3]),
    coarse=st.sampled_from([0.4, 0.5, 0.6]),
    shift=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)),
    picks=st.lists(st.tuples(st.integers(0, 11), st.integers(0, 13)), max_size=6),
)
def test_no_go_cells_cover_every_coarse_cell_they_overlap(
    fine: float, coarse: float, shift: tuple[float, float], picks: list[tuple[int, int]]
) -> None:
    clean = Grid(np.ones((12, 14), dtype=bool), fine, (0.0, 0.0))
    rows, cols = int(12 * fine / coarse) + 2, int(14 * fine / coarse) + 2
    survey = Grid(np.ones((rows, cols), dtype=bool), coarse, shift)
    got = cells_under(survey, clean, picks)
    want = {
        (r, c)
        for r in range(rows)
        for c in range(cols)
        for p in picks
        if _overlap(_square(survey, r, c), _square(clean, *p)) > 1e-9
    }
    assert got == want


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_small_world(tmp_path_factory.mktemp("world"))


def test_the_survey_reads_on_its_cells_and_the_plan_runs_on_the_cleaning_grid(
    world_dir: Path, tmp_path: Path
) -> None:
    sizes: list[float | None] = []
    counts: list[float] = []

    async def scenario(h: Harness) -> dict[str, Any]:
        f, clock = h.fleet, h.clock
        set_map(f, *map_from_world(world_dir))
        clean = f.grid.grid
        assert clean is not None
        f.grid.nogo = {(4, 6)}
        add = f.store.add_dirt

        def spy(*a: Any, **kw: Any) -> None:
            sizes.append(kw.get("cell_m"))
            counts.append(float(a[3]))
            add(*a, **kw)

        f.store.add_dirt = spy  # type: ignore[method-assign]
        m = start_mission(f, ("survey", "plan"))
        seen_survey_grid: set[float] = set()
        while m.status == "running":
            if m.phase == "survey_dirt" and f.grid.grid is not None:
                seen_survey_grid.add(f.grid.grid.cell_size)
            await clock.sleep(0.5)
        await f.wait_mission()
        assert m.plan is not None
        return {
            "clean": clean,
            "after": f.grid.grid,
            "nogo_after": set(f.grid.nogo),
            "seen": seen_survey_grid,
            "plan_grid": m.plan.grid,
            "plan_cells": {c for r in m.plan.robots for c in r.region},
            "model": m.model,
            "survey_cells": {c for r in m.survey_plan.robots for c in r.region}
            if m.survey_plan
            else set(),
        }

    opts = FleetOptions(survey_cell_size_m=0.4, survey_passes=1, localization_workers=1)
    seen = run_fleet(world_dir, tmp_path / "state", scenario, options=opts)
    clean: Grid = seen["clean"]
    assert clean.cell_size == pytest.approx(0.3)
    # The survey drove 0.4 m cells and filed its readings with that size ...
    assert seen["seen"] == {0.4}
    assert sizes and all(s == pytest.approx(0.4) for s in sizes)
    # ... and the plan is on the very cleaning grid again, its no-go cell kept out.
    assert seen["after"] is clean and seen["plan_grid"] is clean
    assert seen["nogo_after"] == {(4, 6)} and (4, 6) not in seen["plan_cells"]
    # The readings, re-filed by area, are passes of the cleaning cells with their counts:
    # all of them but the shares of floor the cleaning grid does not hold.
    model = seen["model"]
    assert model.shape == clean.free.shape and float(model.passes[clean.free].sum()) > 0
    refiled = float(model.events()[2].sum())
    assert sum(counts) > 0 and 0.8 * sum(counts) <= refiled <= sum(counts) + 1e-6
