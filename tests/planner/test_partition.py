"""Tests partitions for exact cover, connected regions, bounds, determinism, the paper's Fig. 3."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import ndimage

from planner.grid import Grid
from planner.paper import _folded_dirt, cut_region, paper_regions, snake_order
from planner.partition import lower_bound, neighbour_table, partition

FOUR = ndimage.generate_binary_structure(2, 1)


@st.composite
def instances(
    draw: st.DrawFn, blocky: bool = False
) -> tuple[Grid, list[tuple[int, int]], np.ndarray]:
    """A random map with obstacles (maybe several components), 1–5 starts, random cost."""
    rows = draw(st.integers(2, 10 if blocky else 14))
    cols = draw(st.integers(2, 10 if blocky else 14))
    seed = draw(st.integers(0, 2**31 - 1))
    density = draw(st.sampled_from([0.0, 0.15, 0.3, 0.45]))
    rng = np.random.default_rng(seed)
    free = rng.random((rows, cols)) >= density
    if blocky:
        free = np.kron(free, np.ones((2, 2), dtype=bool))
    if not free.any():
        free[0, 0] = True
    grid = Grid(free)
    cells = grid.free_cells()
    k = draw(st.integers(1, min(5, len(cells))))
    picks = rng.choice(len(cells), size=k, replace=draw(st.booleans()))
    starts = [(int(cells[i, 0]), int(cells[i, 1])) for i in picks]
    cost = 1.6 + rng.choice([0.0, 1.0, 1.5, 3.0], size=free.shape, p=[0.6, 0.2, 0.1, 0.1])
    return grid, starts, cost


def check_partition(grid: Grid, starts: list[tuple[int, int]], cost: np.ndarray, p) -> None:  # type: ignore[no-untyped-def]
    comp = grid.components()
    start_comps = {int(comp[r, c]) for r, c in starts}
    reachable = np.isin(comp, list(start_comps)) & grid.free
    # exact cover: reachable cells in exactly one region, the rest blocked or reported
    assert np.all((p.labels >= 0) == reachable)
    assert p.labels.max() < len(starts)
    reported = np.zeros_like(grid.free)
    for cells in p.unreachable:
        assert not reported[cells[:, 0], cells[:, 1]].any()
        reported[cells[:, 0], cells[:, 1]] = True
    assert np.array_equal(reported, grid.free & ~reachable)
    for i, (r, c) in enumerate(starts):
        mine = p.labels == i
        if not mine.any():
            assert p.entries[i] is None
            continue
        # one 4-connected region, in the component of the robot's start
        assert ndimage.label(mine, structure=FOUR)[1] == 1
        assert np.all(comp[mine] == comp[r, c])
        e = p.entries[i]
        assert e is not None and mine[e]
        d = grid.bfs((r, c))[e]
        step = grid.cell_size / 0.25
        assert p.times_s[i] == pytest.approx(step * d + cost[mine].sum())
    assert p.makespan_s >= p.lower_bound_s - 1e-9
    assert p.lower_bound_s == pytest.approx(lower_bound(grid, starts, cost))


@given(instances())
def test_default_partition_is_an_exact_connected_cover(inst) -> None:  # type: ignore[no-untyped-def]
    grid, starts, cost = inst
    check_partition(grid, starts, cost, partition(grid, starts, cost, seed=3))


@given(instances(blocky=True))
def test_blocky_maps_are_cut_along_blocks(inst) -> None:  # type: ignore[no-untyped-def]
    grid, starts, cost = inst
    p = partition(grid, starts, cost)
    check_partition(grid, starts, cost, p)
    lab = p.labels
    coarse = Grid(grid.free[::2, ::2].copy())
    comp = coarse.components()
    sizes = np.bincount(comp[coarse.free])
    robots = np.bincount([int(comp[r // 2, c // 2]) for r, c in starts], minlength=len(sizes))
    if np.any(sizes < 8 * robots):
        return  # too few blocks per robot: cells are partitioned one by one
    # every aligned 2x2 block belongs wholly to one robot (or to none)
    blocks = lab.reshape(lab.shape[0] // 2, 2, lab.shape[1] // 2, 2)
    assert np.all(blocks.min(axis=(1, 3)) == blocks.max(axis=(1, 3)))


@given(instances())
def test_paper_partition_is_an_exact_connected_cover(inst) -> None:  # type: ignore[no-untyped-def]
    grid, starts, cost = inst
    dirt = (cost - 1.6) * 20
    check_partition(grid, starts, cost, partition(grid, starts, cost, method="paper", dirt=dirt))


@given(instances())
def test_partition_is_deterministic_for_a_seed(inst) -> None:  # type: ignore[no-untyped-def]
    grid, starts, cost = inst
    a = partition(grid, starts, cost, seed=7)
    b = partition(grid, starts, cost, seed=7)
    assert np.array_equal(a.labels, b.labels)
    assert np.array_equal(a.times_s, b.times_s)


def test_unreachable_component_is_reported() -> None:
    grid = Grid.from_strings(["...#..", "...#..", "...#.."])
    cost = np.full((3, 6), 2.0)
    p = partition(grid, [(0, 0), (2, 2)], cost)
    assert len(p.unreachable) == 1
    assert sorted(map(tuple, p.unreachable[0].tolist())) == [
        (r, c) for r in range(3) for c in (4, 5)
    ]
    assert np.all(p.labels[:, 4:] == -1)


def test_balanced_on_an_open_room() -> None:
    grid = Grid(np.ones((12, 12), dtype=bool))
    cost = np.full((12, 12), 1.6)
    p = partition(grid, [(0, 0), (11, 11), (0, 11)], cost)
    assert p.makespan_s <= 1.02 * p.lower_bound_s


def test_robots_on_one_dock_commute_to_separate_regions() -> None:
    grid = Grid(np.ones((6, 6), dtype=bool))
    cost = np.full((6, 6), 1.6)
    p = partition(grid, [(0, 0), (0, 0)], cost)
    assert (p.labels == 0).sum() > 0 and (p.labels == 1).sum() > 0
    assert min(p.commute_s) == 0 and max(p.commute_s) > 0


def test_more_robots_than_cells_leaves_regions_empty() -> None:
    grid = Grid.from_strings(["..#"])
    p = partition(grid, [(0, 0), (0, 1), (0, 0)], np.ones((1, 3)))
    assert sorted(int((p.labels == i).sum()) for i in range(3)) == [0, 1, 1]


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"starts": [(0, 2)]}, "starts"),
        ({"starts": [(5, 0)]}, "starts"),
        ({"starts": []}, "starts"),
        ({"cost": np.ones((2, 2))}, "cost"),
        ({"cost": -np.ones((3, 3))}, "cost"),
        ({"method": "metis"}, "method"),
        ({"speed_m_s": 0.0}, "speed_m_s"),
        ({"dirt": np.ones((1, 1))}, "dirt"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs: dict, word: str) -> None:  # type: ignore[type-arg]
    grid = Grid.from_strings(["..#", "...", "..."])
    args: dict = {"starts": [(0, 0)], "cost": np.ones((3, 3))}  # type: ignore[type-arg]
    args.update(kwargs)
    with pytest.raises(ValueError, match=word):
        partition(grid, **args)


# -- the paper's Algorithm 1 / Fig. 3 ------------------------------------------------------
def test_snake_is_column_wise_from_the_top_left() -> None:
    grid = Grid(np.ones((3, 3), dtype=bool))
    order = snake_order(neighbour_table(grid), np.ones(9, dtype=bool), 0)
    cells = [tuple(grid.free_cells()[i]) for i in order]
    assert cells == [(0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (0, 1), (0, 2), (1, 2), (2, 2)]


def test_snake_backtracks_at_a_snag() -> None:
    # The first column is a dead end below (0,0)->(1,0); the walk backs up and goes right.
    grid = Grid.from_strings(["..", ".#", "##"])
    nbr = neighbour_table(grid)
    order = snake_order(nbr, np.ones(grid.n_free, dtype=bool), 0)
    assert [tuple(grid.free_cells()[i]) for i in order] == [(0, 0), (1, 0), (0, 1)]


def test_fig3_first_region_just_above_second_just_below() -> None:
    # A 4x3 room; dirt chosen so neither cut lands exactly on lambda_s.
    dirt_rc = np.array([[5, 1, 4], [3, 2, 6], [4, 5, 1], [2, 3, 4]], dtype=float)
    grid = Grid(np.ones(dirt_rc.shape, dtype=bool))
    nbr = neighbour_table(grid)
    dirt = dirt_rc[grid.free]
    lam_s = dirt.sum() / 3  # 40 / 3 = 13.33
    regions = paper_regions(grid, nbr, np.arange(grid.n_free), dirt, 3)
    sums = [float(dirt[r].sum()) for r in regions]
    # region 1: the snake down column 0 (5, 3, 4, 2) passes lambda_s with its 4th cell: kept
    assert sums[0] > lam_s and sums[0] - 2 <= lam_s
    assert sorted(map(tuple, grid.free_cells()[regions[0]].tolist())) == [
        (0, 0), (1, 0), (2, 0), (3, 0)
    ]  # fmt: skip
    # region 2: restarts top-left of what is left, up column 1 from the top: 1, 2, 5, 3 = 11,
    # then the next cell (column 2, top, dirt 4) would pass lambda_s: refused, just below
    assert sums[1] <= lam_s
    order2 = snake_order(nbr, np.isin(np.arange(grid.n_free), regions[0], invert=True), 1)
    nxt = order2[len(regions[1])]
    assert sums[1] + dirt[nxt] > lam_s
    assert sum(sums) == pytest.approx(dirt.sum())


def test_cut_region_alternates_over_and_under() -> None:
    dirt = np.array([3.0, 3.0, 3.0, 3.0])
    assert cut_region([0, 1, 2, 3], dirt, 7.0, over=True) == [0, 1, 2]
    assert cut_region([0, 1, 2, 3], dirt, 7.0, over=False) == [0, 1]
    # an under-region never ends empty
    assert cut_region([0, 1], np.array([9.0, 1.0]), 5.0, over=False) == [0]


def test_paper_keeps_the_rest_connected_by_folding_pockets() -> None:
    grid = Grid.from_strings(["....", ".##.", "...."])
    nbr = neighbour_table(grid)
    dirt = np.ones(grid.n_free)
    regions = paper_regions(grid, nbr, np.arange(grid.n_free), dirt, 2)
    for reg in regions:
        mask = np.zeros(grid.free.shape, dtype=bool)
        cells = grid.free_cells()[reg]
        mask[cells[:, 0], cells[:, 1]] = True
        assert ndimage.label(mask, structure=FOUR)[1] == 1
    assert sum(len(r) for r in regions) == grid.n_free


# Machines in aisles, as on the factory floor: the column-wise walk wraps round them, and a
# cut at lambda_s walls off pockets of what is left.
AISLES = [
    "..........................",
    "..........................",
    "...#####...####...####....",
    "...#####...####...####....",
    "...#####...####...####....",
    "..........................",
    "...#####...####...........",
    "...#####...####...####....",
    "...#####...####...####....",
    "..........................",
]


@pytest.mark.parametrize("seed", range(4))
def test_paper_regions_stay_near_lambda_where_a_cut_would_fold_pockets(seed: int) -> None:
    grid = Grid.from_strings(AISLES)
    nbr = neighbour_table(grid)
    rng = np.random.default_rng(seed)
    # Dirt falls by the machines, as in the factory world.
    d = np.where(ndimage.binary_dilation(~grid.free) & grid.free, 6.0, 1.0)
    dirt = (d * rng.uniform(0.5, 1.5, d.shape))[grid.free]
    regions = paper_regions(grid, nbr, np.arange(grid.n_free), dirt, 3)
    lam = dirt.sum() / 3
    # Folding at the paper's own cut gave [83, 93, 10] cells, 1.35 / 1.47 / 0.18 x lambda_s.
    for reg in regions:
        assert len(reg) > 0
        assert 0.75 * lam <= float(dirt[reg].sum()) <= 1.25 * lam
    assert sorted(np.concatenate(regions).tolist()) == list(range(grid.n_free))


@pytest.mark.parametrize("floor", ["open", "aisles"])
def test_paper_regions_share_the_cells_when_there_is_no_dirt(floor: str) -> None:
    grid = Grid(np.ones((12, 15), dtype=bool)) if floor == "open" else Grid.from_strings(AISLES)
    nbr = neighbour_table(grid)
    regions = paper_regions(grid, nbr, np.arange(grid.n_free), np.zeros(grid.n_free), 3)
    # Before, the first cut took everything: [n, 0, 0].
    share = grid.n_free / 3
    for reg in regions:
        assert 0.75 * share <= len(reg) <= 1.25 * share, [len(r) for r in regions]
    assert sorted(np.concatenate(regions).tolist()) == list(range(grid.n_free))


@given(instances())
def test_folded_dirt_is_all_but_the_largest_piece_of_every_suffix(inst) -> None:  # type: ignore[no-untyped-def]
    grid, starts, cost = inst
    nbr = neighbour_table(grid)
    members = np.ones(grid.n_free, dtype=bool)
    start = int(grid.node_of[starts[0]])
    order = snake_order(nbr, members, start)
    dirt = cost[grid.free]
    got = _folded_dirt(nbr, order, dirt)
    cells = grid.free_cells()
    for k in range(len(order) + 1):
        rest = order[k:]
        mask = np.zeros(grid.free.shape, dtype=bool)
        mask[cells[rest, 0], cells[rest, 1]] = True
        labels, n = ndimage.label(mask, structure=FOUR)
        if n <= 1:
            assert got[k] == pytest.approx(0.0, abs=1e-9)
            continue
        sizes = np.bincount(labels[mask])
        piece_dirt = np.bincount(labels[mask], weights=cost[mask])
        # The largest piece stays; when two tie for largest, either may.
        largest = np.flatnonzero(sizes == sizes[1:].max())
        folded = {float(cost[mask].sum() - piece_dirt[i]) for i in largest if i > 0}
        assert any(got[k] == pytest.approx(f) for f in folded), (k, got[k], folded)
