"""Tours are valid open 4-connected covers from the start, deterministic, and better than the
paper's nearest neighbour."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.grid import Grid
from planner.tour import path_length, path_turns, tour


@st.composite
def instances(draw: st.DrawFn) -> tuple[Grid, np.ndarray, tuple[int, int]]:
    rows = draw(st.integers(2, 14))
    cols = draw(st.integers(2, 14))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    free = rng.random((rows, cols)) >= draw(st.sampled_from([0.0, 0.15, 0.3]))
    free[0, 0] = True
    g = Grid(free)
    comp = g.components()
    reach = comp == comp[0, 0]
    kind = draw(st.sampled_from(["all", "subset", "blob"]))
    if kind == "all":
        mask = reach
    elif kind == "subset":
        mask = reach & (rng.random((rows, cols)) < 0.3)
    else:
        d = g.bfs((0, 0))
        mask = reach & (d >= 0) & (d <= max(1, int(d.max()) // 2))
    cells = np.argwhere(reach)
    start = tuple(int(v) for v in cells[draw(st.integers(0, len(cells) - 1))])
    return g, mask, start


def assert_valid(g: Grid, mask: np.ndarray, start: tuple[int, int], path: list) -> None:
    assert path[0] == start
    for a, b in itertools.pairwise(path):
        assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1, (a, b)
        assert g.free[b]
    on_path = set(path)
    assert all((int(r), int(c)) in on_path for r, c in np.argwhere(mask))


@given(instances(), st.sampled_from(["default", "paper"]))
def test_tour_is_a_valid_cover_from_start(inst: tuple, method: str) -> None:
    g, mask, start = inst
    path = tour(g, mask, start, method=method)  # type: ignore[arg-type]
    assert_valid(g, mask, start, path)
    # never shorter than the lower bound: every region cell but the start costs a move
    assert path_length(path) >= int(mask.sum()) - int(mask[start])


@given(instances())
def test_tour_deterministic(inst: tuple) -> None:
    g, mask, start = inst
    assert tour(g, mask, start, seed=7) == tour(g, mask, start, seed=7)


def test_stc_meets_the_lower_bound_on_block_maps() -> None:
    blocks = np.array([[1, 1, 0, 1], [1, 0, 1, 1], [1, 1, 1, 0]], dtype=bool)
    g = Grid(np.kron(blocks, np.ones((2, 2), dtype=bool)).astype(bool))
    start = (0, 0)
    path = tour(g, g.free, start)
    assert_valid(g, g.free, start, path)
    assert path_length(path) == g.n_free - 1


def test_start_outside_region_walks_there_first() -> None:
    g = Grid.from_strings(["....", ".##.", "...."])
    mask = np.zeros(g.free.shape, dtype=bool)
    mask[2, 1:4] = True
    path = tour(g, mask, (0, 0))
    assert_valid(g, mask, (0, 0), path)
    assert path_length(path) == 3 + 2  # down and right to (2, 1), then along the bottom row


def test_default_beats_paper_on_average() -> None:
    rng = np.random.default_rng(11)
    total = {"default": 0, "paper": 0}
    for _ in range(25):
        g = Grid(rng.random((16, 18)) >= 0.25)
        comp = g.components()
        mask = comp == np.bincount(comp[comp >= 0]).argmax()
        start = tuple(int(v) for v in np.argwhere(mask)[0])
        for m in total:
            total[m] += path_length(tour(g, mask, start, method=m))  # type: ignore[arg-type]
    assert total["default"] < total["paper"]


def test_turns_and_lengths() -> None:
    assert path_length([(0, 0)]) == 0 and path_turns([(0, 0), (0, 1)]) == 0
    assert path_turns([(0, 0), (0, 1), (1, 1), (1, 0), (2, 0)]) == 3


def test_bad_arguments() -> None:
    g = Grid.from_strings(["..#", "..."])
    with pytest.raises(ValueError, match="blocked"):
        tour(g, np.array([[0, 2]]), (0, 0))
    with pytest.raises(ValueError, match="start"):
        tour(g, np.array([[0, 1]]), (0, 2))
    with pytest.raises(ValueError, match="method"):
        tour(g, np.array([[0, 1]]), (0, 0), method="greedy")  # type: ignore[arg-type]
    g2 = Grid.from_strings([".#."])
    with pytest.raises(ValueError, match="not reachable"):
        tour(g2, np.array([[0, 2]]), (0, 0))


@given(instances(), st.integers(0, 2**31 - 1))
def test_or_opt_keeps_the_cells_and_never_lengthens(inst: tuple, seed: int) -> None:
    from planner.lattice import _expand, _Lattice
    from planner.localsearch import _or_opt

    g, mask, start = inst
    lat = _Lattice(g)
    cells = [lat.idx(int(r), int(c)) for r, c in np.argwhere(mask) if (r, c) != start]
    # A shuffled order is full of jumps: plenty for Or-opt to repair.
    order = [lat.idx(*start), *np.random.default_rng(seed).permutation(cells).tolist()]
    before = path_length(_expand(lat, order))
    out = _or_opt(lat, list(order))
    assert out[0] == order[0] and sorted(out) == sorted(order)
    after = _expand(lat, out)
    assert_valid(g, mask, start, [lat.cell(i) for i in after])
    assert path_length(after) <= before


def test_or_opt_repairs_a_shuffled_order() -> None:
    from planner.lattice import _expand, _Lattice
    from planner.localsearch import _or_opt

    g = Grid(np.ones((6, 6), dtype=bool))
    lat = _Lattice(g)
    rest = [lat.idx(r, c) for r in range(6) for c in range(6) if (r, c) != (0, 0)]
    order = [lat.idx(0, 0), *np.random.default_rng(3).permutation(rest).tolist()]
    before = path_length(_expand(lat, order))
    assert path_length(_expand(lat, _or_opt(lat, order))) < 0.8 * before


@given(instances(), st.integers(0, 2**31 - 1))
def test_end_moves_keep_the_cells_and_never_lengthen(inst: tuple, seed: int) -> None:
    from planner.localsearch import _tail_sweep

    g, mask, start = inst
    cells = [(int(r), int(c)) for r, c in np.argwhere(mask) if (r, c) != start]
    pts = np.array([start, *cells], dtype=np.int64).reshape(-1, 2)
    d = g.distance_matrix(pts)
    o = np.array([0, *(1 + np.random.default_rng(seed).permutation(len(cells)))], dtype=np.int64)
    before = int(d[o[:-1], o[1:]].sum())
    moved = _tail_sweep(d, o)
    after = int(d[o[:-1], o[1:]].sum())
    assert o[0] == 0 and sorted(o.tolist()) == list(range(len(pts)))
    assert after <= before and (after < before or not moved)


def _comb(stubs: int, length: int) -> Grid:
    """A one-cell rail up the west wall, two-cell stubs off it with a shelf row between, and
    a one-cell dead end along the north wall: one path of N-1 moves covers it from the rail's
    foot (each stub out and back, the dead end last)."""
    rows = 3 * stubs + 3
    free = np.zeros((rows, length + 3), dtype=bool)
    free[1 : rows - 1, 1] = True
    free[1, 1 : length + 2] = True
    for i in range(stubs):
        free[3 + 3 * i : 5 + 3 * i, 2 : length + 2] = True
    return Grid(free, cell_size=0.3)


@pytest.mark.parametrize("stubs,length", [(5, 12), (3, 20), (6, 7)])
def test_a_walk_out_along_a_dead_end_early_is_turned_round(stubs: int, length: int) -> None:
    # The greedy walk went up the rail and out along the dead end first, then walked back
    # over both to the stubs (170 moves for 148 cells at (5, 12)); the walk from the far end
    # turned round and the 3-opt end moves of the dense polish end it in the dead end.
    g = _comb(stubs, length)
    path = tour(g, g.free, (g.rows - 2, 1))
    assert_valid(g, g.free, (g.rows - 2, 1), path)
    assert path_length(path) == g.n_free - 1
