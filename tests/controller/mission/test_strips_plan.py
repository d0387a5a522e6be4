"""The clean's plan on the simulated factory drives every strip cell of a region twice: the
edge pass hugging its wall, then the tour through its centre (the last pass, marked plain)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.options import FleetOptions
from controller.mapping.mapfiles import load_ros_map
from controller.mission.mission import Mission
from controller.mission.plan import plan_cells
from controller.motion.cells import plain_passes
from controller.sim.worldfile import DEFAULT_WORLD, keepout_of
from tests.support.harness import run_fleet


def _plan(tmp_path: Path, strip_m: float) -> dict[str, Any]:
    spec_map = DEFAULT_WORLD.parent / "factory.yaml"
    occ, res, origin = load_ros_map(spec_map)

    async def scenario(h: Harness) -> dict[str, Any]:
        f = h.fleet
        set_map(f, np.ascontiguousarray(occ[::-1]), res, (origin[0], origin[1], origin[2]))
        m = Mission(f, ("clean",))
        g = f.grid.require()
        dirt = np.full((g.rows, g.cols), 5.0)
        plan = await plan_cells(m, g, dirt, g.free.copy(), list(f.units.values()), tag="clean")
        return {"plan": plan, "strips": m.strips}

    return run_fleet(
        DEFAULT_WORLD,
        tmp_path / "state",
        scenario,
        options=FleetOptions(
            survey_passes=1,
            seed=3,
            localization_workers=1,
            keepout=keepout_of(DEFAULT_WORLD),
            strip_again_m=strip_m,
        ),
    )


def test_every_strip_cell_is_toured_again_through_its_centre(tmp_path: Path) -> None:
    if not DEFAULT_WORLD.is_file():
        pytest.skip(f"no factory world at {DEFAULT_WORLD}")
    got = _plan(tmp_path / "on", 0.05)
    strips, plan = got["strips"], got["plan"]
    assert strips is not None and 20 <= int(strips.sum()) <= int(plan.grid.free.sum()) // 2
    for r in plan.robots:
        passes = Counter(r.path)
        mine = [c for c in r.region if strips[c]]
        assert mine, r.name
        assert all(passes[c] >= 2 for c in mine), r.name
        plain = plain_passes(r.path, set(mine))
        # One plain pass per strip cell, never the first pass of a cell.
        assert sum(plain) == len(mine)
        first = {c: r.path.index(c) for c in mine}
        assert all(k != first[c] for k, c in enumerate(r.path) if plain[k])
    off = _plan(tmp_path / "off", 0.0)
    assert off["strips"] is None
    assert sum(r.time_s for r in plan.robots) > sum(r.time_s for r in off["plan"].robots)
