"""With sweep points, cells by walls and machines are driven close to them, never into them."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from controller.mapping.explore import cleaning_grid
from controller.mapping.sweep import sweep_points

RES = 0.05


def _clearance(occ: np.ndarray, x: float, y: float) -> float:
    """From (x, y) to the nearest occupied pixel's square, by brute force (not the sweep's
    own distance field)."""
    rows, cols = np.nonzero(occ)
    ex = np.maximum(np.abs(x - (cols + 0.5) * RES) - RES / 2, 0.0)
    ey = np.maximum(np.abs(y - (rows + 0.5) * RES) - RES / 2, 0.0)
    return float(np.hypot(ex, ey).min())


def _room(box: tuple[int, int, int, int], shift: tuple[int, int]) -> np.ndarray:
    """A walled room (ROS order, row 0 at the bottom) with one machine; ``shift`` moves the
    walls so the 0.4 m grid falls differently on the floor."""
    occ = np.zeros((90 + shift[0], 110 + shift[1]), dtype=np.int8)
    occ[:2, :] = occ[-2:, :] = 100
    occ[:, :2] = occ[:, -2:] = 100
    r0, c0, h, w = box
    occ[r0 : r0 + h, c0 : c0 + w] = 100
    return occ


@settings(max_examples=15, deadline=None)
@given(
    st.tuples(st.integers(15, 45), st.integers(15, 60), st.integers(6, 25), st.integers(6, 25)),
    st.tuples(st.integers(0, 7), st.integers(0, 7)),
    st.booleans(),
)
def test_points_stay_in_their_cell_fit_the_robot_and_come_closer(
    box: tuple[int, int, int, int], shift: tuple[int, int], align: bool
) -> None:
    occ = _room(box, shift)
    # Aligned, the grid's origin is not the map's: the points must still land in their cells.
    grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0), align=align)
    pts = sweep_points(grid, occ, RES, (0.0, 0.0), robot_radius=0.17, margin=0.05)

    def clearance(x: float, y: float) -> float:
        return _clearance(occ, x, y)

    closer = 0
    for r, c in np.argwhere(grid.free):
        cx, cy = grid.center_of(r, c)
        px, py = pts[r, c]
        assert grid.cell_of(px, py) == (r, c)
        if (px, py) != (cx, cy):
            assert clearance(px, py) >= 0.17 + 0.05 - 1e-9  # the robot fits, with margin
            if clearance(cx, cy) >= 0.17 + 0.05:
                closer += 1
                assert clearance(px, py) <= clearance(cx, cy) - 0.03  # and it came closer
            # else it moved away: its centre lay closer to an obstacle than the margin
    # Every room has cells along its walls worth moving.
    assert closer > 0


def test_a_centre_closer_to_a_machine_than_the_margin_moves_away_from_it() -> None:
    # A machine whose east face is 0.20 m from a column of cell centres (0.17 m robot:
    # 3 cm to spare, under the 5 cm margin).  Measured in the factory: the cell there was
    # skipped for bumps in all ten runs of the experiment, and retried in the next round.
    occ = _room((20, 20, 30, 20), (0, 0))  # machine: columns 20..39 -> x 1.00..2.00 m
    grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0), cell_size=0.4, align=False)
    pts = sweep_points(grid, occ, RES, (0.0, 0.0), robot_radius=0.17, margin=0.05)
    near = 0
    for r, c in np.argwhere(grid.free):
        cx, cy = grid.center_of(r, c)
        if 1.2 < cy < 2.3 and 2.0 < cx < 2.45:  # east of the machine, level with it
            assert _clearance(occ, cx, cy) < 0.22  # the centre lacks the margin
            near += 1
            px, py = pts[r, c]
            assert _clearance(occ, px, py) >= 0.22 - 1e-9  # the point has it
            assert grid.cell_of(px, py) == (r, c)
    assert near > 0


@pytest.mark.parametrize("cell", [0.3, 0.25])
def test_open_floor_docks_and_no_go_zones_keep_their_centres(cell: float) -> None:
    # With 0.25 m cells under the 0.30 m inlet, lanes in the open may follow a moved point
    # (test below); never those by a dock or a no-go zone.
    occ = _room((40, 50, 10, 10), (3, 5))
    grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0), cell_size=cell)
    dock = (1.0, 0.3)
    zone = (4.0, 3.0, 5.0, 4.0)
    pts = sweep_points(grid, occ, RES, (0.0, 0.0), robot_radius=0.17, avoid=[dock], keepout=[zone])
    for r, c in np.argwhere(grid.free):
        cx, cy = grid.center_of(r, c)
        nbrs = [(r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)]
        open_floor = all(
            0 <= a < grid.rows and 0 <= b < grid.cols and grid.free[a, b] for a, b in nbrs
        )
        near_dock = np.hypot(cx - dock[0], cy - dock[1]) <= 0.8
        near_zone = 4.0 - 0.6 <= cx <= 5.0 + 0.6 and 3.0 - 0.6 <= cy <= 4.0 + 0.6
        if (open_floor and cell >= 0.3) or near_dock or near_zone:
            assert tuple(pts[r, c]) == (cx, cy)


def test_bad_arguments() -> None:
    occ = _room((40, 50, 10, 10), (0, 0))
    grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="margin"):
        sweep_points(grid, occ, RES, (0.0, 0.0), robot_radius=0.17, margin=-0.1)
    with pytest.raises(ValueError, match="occupancy"):
        sweep_points(grid, occ[0], RES, (0.0, 0.0), robot_radius=0.17)


@settings(max_examples=15, deadline=None)
@given(
    st.tuples(st.integers(15, 45), st.integers(15, 60), st.integers(6, 25), st.integers(6, 25)),
    st.tuples(st.integers(0, 7), st.integers(0, 7)),
    st.sampled_from([0.1, 0.15, 0.2]),
)
def test_reach_leaves_a_cell_only_towards_floor_no_cell_holds(
    box: tuple[int, int, int, int], shift: tuple[int, int], reach: float
) -> None:
    occ = _room(box, shift)
    grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0))
    pts = sweep_points(grid, occ, RES, (0.0, 0.0), robot_radius=0.17, margin=0.05, reach=reach)
    clear = ndimage.distance_transform_edt(occ == 0) * RES
    half = 0.5 * grid.cell_size
    left = 0
    for r, c in np.argwhere(grid.free):
        cx, cy = grid.center_of(r, c)
        px, py = pts[r, c]
        if (px, py) == (cx, cy):
            continue
        assert float(clear[int(py / RES), int(px / RES)]) >= 0.17 + 0.05 - 1e-9
        assert abs(px - cx) <= half + reach + 1e-9 and abs(py - cy) <= half + reach + 1e-9
        cell = grid.cell_of(px, py)
        if cell != (r, c):
            left += 1
            # Out of its cell only into one the grid does not hold.
            assert not grid.free[cell], ((r, c), cell)
    # Machines and walls that cut cells leave partial neighbours worth reaching into.
    assert left > 0


def _gaps(grid: object, pts: np.ndarray, inlet: float) -> list[float]:
    """Per pair of held 4-neighbours: how far apart their inlets' facing edges lie across
    the axis joining them (> 0: a strip between the two lanes never under the inlet)."""
    out = []
    for r, c in np.argwhere(grid.free):  # type: ignore[attr-defined]
        for dr, dc, axis, sign in ((0, 1, 0, 1.0), (-1, 0, 1, 1.0)):
            if grid.is_free(r + dr, c + dc):  # type: ignore[attr-defined]
                a, b = pts[r, c, axis], pts[r + dr, c + dc, axis]
                out.append(sign * (b - a) - inlet)
    return out


@settings(max_examples=15, deadline=None)
@given(
    st.tuples(st.integers(15, 45), st.integers(15, 60), st.integers(6, 25), st.integers(6, 25)),
    st.tuples(st.integers(0, 7), st.integers(0, 7)),
    st.sampled_from([0.0, 0.16]),
)
def test_lanes_beside_a_moved_point_follow_it_while_their_overlap_allows(
    box: tuple[int, int, int, int], shift: tuple[int, int], reach: float
) -> None:
    occ = _room(box, shift)
    grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0), cell_size=0.25, align=False)
    kw = {"robot_radius": 0.17, "margin": 0.02, "reach": reach}
    still = sweep_points(grid, occ, RES, (0.0, 0.0), inlet_width=0.25, **kw)  # no overlap
    pts = sweep_points(grid, occ, RES, (0.0, 0.0), inlet_width=0.30, **kw)
    moved_on = 0
    for r, c in np.argwhere(grid.free):
        cx, cy = grid.center_of(r, c)
        px, py = pts[r, c]
        if (px, py) != tuple(still[r, c]):
            moved_on += 1  # a lane that followed: in its cell, the robot fits there
            cell = grid.cell_of(px, py)
            # (or reaching out across the other axis into a cell the grid does not hold)
            assert cell == (r, c) or not grid.free[cell]
            assert abs(px - cx) <= 0.125 + reach + 1e-9 and abs(py - cy) <= 0.125 + reach + 1e-9
            assert _clearance(occ, px, py) >= 0.17 + 0.02 - 1e-9
    before, after = _gaps(grid, still, 0.30), _gaps(grid, pts, 0.30)
    # Lanes follow the moved points: fewer and narrower strips, none wider than before.
    assert sum(max(g, 0.0) for g in after) <= sum(max(g, 0.0) for g in before) + 1e-9
    if moved_on:
        assert sum(max(g, 0.0) for g in after) < sum(max(g, 0.0) for g in before)


def test_the_lane_beside_a_wall_lane_closes_the_strip_between_them() -> None:
    # A machine whose west face lies at x = 2.15 m or 2.20 m: the column of 0.25 m cells
    # against it (centres at x 1.875) moves east on the map's 5 cm lattice, reaching into the
    # partial cell the machine cuts, by 5 or 10 cm; with a 0.30 m inlet (5 cm overlap) the
    # next lane follows by what the overlap cannot absorb, 0 or 5 cm, and the lane after
    # that does not move.
    for face, follow in ((2.15, 0.0), (2.20, 0.05)):
        occ = _room((20, round(face / RES), 30, 20), (0, 0))
        grid = cleaning_grid(occ, RES, (0.0, 0.0, 0.0), cell_size=0.25, align=False)
        pts = sweep_points(grid, occ, RES, (0.0, 0.0), robot_radius=0.17, margin=0.02, reach=0.16)
        rows = [r for r in range(grid.rows) if 1.3 < grid.center_of(r, 0)[1] < 2.3]
        col = int(face // 0.25) - 1  # the column of cells against the machine
        assert rows
        for r in rows:
            wall_x = pts[r, col, 0]
            assert 0.19 - 1e-9 <= face - wall_x <= 0.19 + RES + 1e-9
            nxt = pts[r, col - 1, 0]
            assert nxt - grid.center_of(r, col - 1)[0] == pytest.approx(follow, abs=1e-6)
            assert wall_x - nxt <= 0.30 + 1e-9  # the inlets meet
            assert pts[r, col - 2, 0] == grid.center_of(r, col - 2)[0]
