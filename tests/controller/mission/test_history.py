"""When stored readings are re-filed on today's grid (controller.mission.history.history_events), a
reading that knows its cell's centre and size is shared among the cells its square overlaps, so the
dirt per square metre survives a new map, a lattice laid elsewhere, or another cell size."""

from __future__ import annotations

import concurrent.futures

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.mission.history import history_events, model_of_history
from controller.runtime.store import CellSeries
from planner.dirt import DirtModel
from planner.grid import Grid


def _series(
    grid: Grid, cells: list[tuple[int, int]], values: list[float], times: list[float]
) -> CellSeries:
    xy = np.array([grid.center_of(r, c) for r, c in cells], dtype=np.float64)
    return CellSeries(
        np.array(cells, dtype=np.int64).reshape(-1, 2),
        np.array(times, dtype=np.float64),
        np.array(values, dtype=np.float64),
        tuple("r1" for _ in cells),
        xy.reshape(-1, 2),
        np.full(len(cells), grid.cell_size),
    )


def test_readings_of_todays_grid_stay_whole_in_their_cells() -> None:
    grid = Grid(np.ones((5, 7), dtype=bool), cell_size=0.3, origin=(0.13, -0.41))
    cells = [(0, 0), (4, 6), (2, 3), (2, 3)]
    s = _series(grid, cells, [5.0, 7.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0])
    got_cells, times, values = history_events(grid, s)
    order = np.argsort(times)
    assert got_cells[order].tolist() == [list(c) for c in cells]
    assert values[order].tolist() == [5.0, 7.0, 2.0, 3.0]  # exactly: no float slivers


def test_a_0_4_m_reading_is_shared_by_the_0_3_m_cells_under_it() -> None:
    old = Grid(np.ones((3, 3), dtype=bool), cell_size=0.4, origin=(0.0, 0.0))
    new = Grid(np.ones((4, 4), dtype=bool), cell_size=0.3, origin=(0.0, 0.0))
    # The bottom-left 0.4 m cell, [0, 0.4) x [0, 0.4): 0.3 x 0.3, 0.1 x 0.3, 0.3 x 0.1 and
    # 0.1 x 0.1 of it lie in four 0.3 m cells.
    s = _series(old, [(2, 0)], [16.0], [5.0])
    cells, _, values = history_events(new, s)
    got = {(int(r), int(c)): float(v) for (r, c), v in zip(cells, values, strict=True)}
    assert got == pytest.approx({(3, 0): 9.0, (3, 1): 3.0, (2, 0): 3.0, (2, 1): 1.0})


@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from([0.2, 0.3, 0.4, 0.5]),
    st.sampled_from([0.2, 0.3, 0.4, 0.5]),
    st.floats(-0.3, 0.3),
    st.floats(-0.3, 0.3),
    st.lists(st.tuples(st.integers(1, 5), st.integers(1, 5), st.floats(0, 50)), max_size=12),
)
def test_dirt_is_kept_where_the_new_grid_covers_it(
    old_m: float,
    new_m: float,
    dx: float,
    dy: float,
    readings: list[tuple[int, int, float]],
) -> None:
    old = Grid(np.ones((7, 7), dtype=bool), cell_size=old_m, origin=(0.0, 0.0))
    # Today's grid covers the old one with a margin, laid with its own offset and size.
    n = int(np.ceil((7 * old_m + 1.0) / new_m)) + 2
    new = Grid(np.ones((n, n), dtype=bool), cell_size=new_m, origin=(dx - 0.5, dy - 0.5))
    cells = [(r, c) for r, c, _ in readings]
    values = [v for _, _, v in readings]
    times = [float(i) for i in range(len(readings))]
    got_cells, got_t, got_v = history_events(new, _series(old, cells, values, times))
    assert got_v.sum() == pytest.approx(sum(values), abs=1e-6)
    assert (got_v >= 0).all()
    assert ((got_cells >= 0) & (got_cells < n)).all()
    for i, (r, c) in enumerate(cells):
        # Each reading's shares lie in cells overlapping its own square, and add up to it.
        x, y = old.center_of(r, c)
        mine = got_t == times[i]
        assert got_v[mine].sum() == pytest.approx(values[i], abs=1e-6)
        for rr, cc in got_cells[mine]:
            cx, cy = new.center_of(int(rr), int(cc))
            assert abs(cx - x) < (old_m + new_m) / 2 and abs(cy - y) < (old_m + new_m) / 2


def test_the_density_survives_a_finer_grid() -> None:
    # Two passes a day apart of a 2.4 m floor at 0.4 m cells, 20 units per cell per day
    # (125 per m^2): the 0.3 m cells inside it learn 125 x 0.09 = 11.25 per day.
    old = Grid(np.ones((6, 6), dtype=bool), cell_size=0.4, origin=(0.0, 0.0))
    new = Grid(np.ones((8, 8), dtype=bool), cell_size=0.3, origin=(0.0, 0.0))
    cells = [(r, c) for r in range(6) for c in range(6)]
    day = 86_400.0
    s0 = _series(old, cells, [3.0] * 36, [0.0] * 36)
    s1 = _series(old, cells, [20.0] * 36, [day] * 36)
    s = CellSeries(
        np.vstack([s0.cells, s1.cells]),
        np.concatenate([s0.times, s1.times]),
        np.concatenate([s0.values, s1.values]),
        s0.robots + s1.robots,
        np.vstack([s0.xy, s1.xy]),  # type: ignore[list-item]
        np.concatenate([s0.cell_m, s1.cell_m]),  # type: ignore[list-item]
    )
    cells_new, t, v = history_events(new, s)
    model = DirtModel.from_events((8, 8), cells_new, t, v, session_gap=900.0)
    per_day = model.rate() * day
    assert per_day == pytest.approx(np.full((8, 8), 20.0 * 0.09 / 0.16))
    # The mission builds it in its worker (a process on real time): the same model, from
    # arguments and a result that pickle.
    with concurrent.futures.ProcessPoolExecutor(1) as pool:
        far = pool.submit(model_of_history, new, s, 900.0).result()
    assert np.array_equal(far.rate(), model.rate())


def test_rows_without_a_size_or_a_centre_are_read_as_before() -> None:
    grid = Grid(np.ones((4, 4), dtype=bool), cell_size=0.3, origin=(0.0, 0.0))
    s = CellSeries(
        np.array([[1, 1], [0, 0]], dtype=np.int64),
        np.array([1.0, 2.0]),
        np.array([4.0, 6.0]),
        ("r1", "r1"),
        np.array([[np.nan, np.nan], [1.05, 0.15]]),  # schema 1, then schema 2 (centre only)
        np.array([np.nan, np.nan]),
    )
    cells, times, values = history_events(grid, s)
    order = np.argsort(times)
    assert cells[order].tolist() == [[1, 1], [3, 3]] and values[order].tolist() == [4.0, 6.0]
