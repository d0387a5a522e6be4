"""The operator's no-go zones: set over the control socket's ``keepout`` command, applied to the
cleaning grid at once, kept in the store across a restart, refused mid-mission and when
malformed."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.app.commands import command
from controller.app.control import ControlError
from controller.eval.fleet_on_sim import Harness
from controller.fleet.fleet_map import set_map
from controller.fleet.keepout import parse_zones, stored_zones
from controller.mission.mission import Mission
from controller.runtime.store import Store
from tests.support.harness import map_from_world, run_fleet, write_small_world

ZONE = [3.0, 0.9, 4.2, 1.5]  # the hall's east side, off the docks


def test_keepout_set_applies_to_the_grid_and_is_stored(tmp_path: Path) -> None:
    world = write_small_world(tmp_path)

    async def scenario(h: Harness) -> dict[str, Any]:
        f = h.fleet
        assert await f.wait_connected() == []
        set_map(f, *map_from_world(world))
        before = f.grid.require().n_free
        listed = await command(f, "keepout")
        reply = await command(f, "keepout", {"set": [ZONE]})
        after = f.grid.require().n_free
        with pytest.raises(ControlError, match="zone 0"):
            await command(f, "keepout", {"set": [[1.0, 1.0, 0.5, 2.0]]})
        f.run_mission(Mission(f, ("plan", "clean", "dock")))
        await asyncio.sleep(0)
        with pytest.raises(ControlError, match="a mission is running"):
            await command(f, "keepout", {"set": []})
        f.cancel_mission()
        return {"before": before, "after": after, "listed": listed, "reply": reply}

    out = run_fleet(world, tmp_path / "state", scenario)
    assert out["listed"] == {"config": [], "operator": [], "in_effect": []}
    assert out["reply"]["operator"] == [ZONE] and out["reply"]["in_effect"] == [ZONE]
    # 1.2 m x 0.6 m of floor left the grid.
    assert out["after"] < out["before"] - 2, out
    # Kept for the next start (the service reads them back before adopting a map).
    with Store(tmp_path / "state") as s:
        assert asyncio.run(stored_zones(s)) == (tuple(ZONE),)


_coord = st.floats(min_value=-100, max_value=100, allow_nan=False)


@given(st.lists(st.tuples(_coord, _coord, _coord, _coord), max_size=8))
def test_zones_parse_exactly_when_every_one_is_a_proper_rectangle(raw: list[Any]) -> None:
    zones = [list(z) for z in raw]
    proper = all(z[0] < z[2] and z[1] < z[3] for z in zones)
    if proper:
        assert parse_zones(zones) == tuple(tuple(z) for z in zones)
    else:
        with pytest.raises(ValueError, match="zone"):
            parse_zones(zones)


@pytest.mark.parametrize(
    "bad", [{"x0": 1}, [[1, 2, 3]], [[0, 0, "1", 1]], [[0, 0, float("inf"), 1]], [[True, 0, 1, 1]]]
)
def test_malformed_zones_are_refused_by_name(bad: Any) -> None:
    with pytest.raises(ValueError):
        parse_zones(bad)
