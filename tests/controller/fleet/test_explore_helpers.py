"""Unit tests of the survey helpers (frontiers, keep-out cells) and of the kept-open link."""

from __future__ import annotations

import asyncio

import numpy as np

from controller.fleet.links import KeepOpenLink
from controller.mapping.explore import cleaning_grid, next_frontier
from oi.link import memory_link_pair
from tests.support.harness import RES


def _room(unknown_right: bool) -> np.ndarray:
    occ = np.zeros((64, 88), dtype=np.int8)  # ROS order: row 0 at the bottom
    occ[:2, :] = occ[-2:, :] = 100
    occ[:, :2] = occ[:, -2:] = 100
    if unknown_right:
        occ[2:-2, 48:-2] = -1
    return occ


def test_frontier_is_the_nearest_free_cell_next_to_unknown_space() -> None:
    occ = _room(unknown_right=True)
    fr = next_frontier(occ, RES, (0.0, 0.0), (0.6, 1.6))
    assert fr is not None
    # Unknown space starts at x = 2.4 m (column 6 of 0.4 m cells): the frontier is column 5.
    assert fr.target[1] == 5
    assert fr.path[0] == fr.start and fr.path[-1] == fr.target
    for a, b in zip(fr.path, fr.path[1:], strict=False):
        assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and fr.grid.free[b]


def test_no_frontier_in_a_fully_known_room() -> None:
    assert next_frontier(_room(unknown_right=False), RES, (0.0, 0.0), (0.6, 1.6)) is None


def test_keepout_cells_are_not_free() -> None:
    occ = _room(unknown_right=False)
    full = cleaning_grid(occ, RES, (0.0, 0.0))
    cut = cleaning_grid(occ, RES, (0.0, 0.0), keepout=[(3.3, 0.1, 4.3, 0.9)])
    lost = full.free & ~cut.free
    assert lost.sum() > 0 and not (cut.free & ~full.free).any()
    # Only cells within the robot's reach plus the margin of the zone go (their centres half
    # a cell further).
    from controller.mapping.explore import KEEPOUT_MARGIN_M

    reach = 0.17 + KEEPOUT_MARGIN_M + 0.2
    for r, c in np.argwhere(lost):
        x, y = full.center_of(int(r), int(c))
        assert x > 3.3 - reach and y < 0.9 + reach


def test_a_kept_open_link_is_the_cable_it_wraps() -> None:
    # The in-process simulator's links, as the supervisor sees them: the cable's URL, and its
    # count of bytes dropped, which a detach and re-open must not reset.
    host, device = memory_link_pair(64, host_overflow="drop", name="r1")
    link = KeepOpenLink(host)
    assert link.url == host.url == "r1://host"

    async def main() -> None:
        await link.write(b"x" * 80)  # more than the cable holds: dropped and counted
        assert link.dropped_bytes == host.dropped_bytes == 80
        link.close()  # detaches only
        await link.write(b"ok")
        assert await device.read() == b"ok"
        link.dropped_bytes = 0
        assert host.dropped_bytes == 0

    asyncio.run(main())
