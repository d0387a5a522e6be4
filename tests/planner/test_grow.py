"""Tests the planner's start-up-light replacements (component labels, the robot-fits erosion,
the seed pairing) against the scipy routines they replace, the warm-started partition, and the
pull that cleans a commute on the way (planner/grow.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from planner.grid import Grid, label_components
from planner.grow import _pull_entries
from planner.partition import neighbour_table, partition
from planner.raster import _safe_pixels
from planner.seeds import pair_robots

masks = st.tuples(st.integers(1, 30), st.integers(1, 30), st.integers(0, 2**31 - 1)).map(
    lambda t: np.random.default_rng(t[2]).random((t[0], t[1])) < 0.6
)


@settings(max_examples=60)
@given(masks)
def test_component_labels_match_ndimage(mask: np.ndarray) -> None:
    lab, n = label_components(mask)
    ref, n_ref = ndimage.label(mask, structure=ndimage.generate_binary_structure(2, 1))
    assert n == n_ref
    assert np.all((lab >= 0) == mask)
    # the same partition of the cells, whatever the numbering
    pairs = {(int(a), int(b)) for a, b in zip(lab[mask], ref[mask], strict=True)}
    assert len(pairs) == n


@settings(max_examples=60)
@given(masks, st.sampled_from([0.01, 0.025, 0.05, 0.1]), st.sampled_from([0.0, 0.05, 0.17, 0.3]))
def test_safe_pixels_match_the_distance_transform(
    mask: np.ndarray, resolution: float, radius: float
) -> None:
    padded = np.pad(mask, 1, constant_values=False)
    ref = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * resolution > radius
    assert np.array_equal(_safe_pixels(mask, resolution, radius), ref)


@settings(max_examples=60)
@given(st.integers(1, 9), st.integers(0, 2**31 - 1))
def test_pairing_is_a_least_total_assignment(k: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    dist = rng.integers(0, 6, size=(k, 40)).astype(np.float64)  # ties on purpose
    seeds = rng.choice(40, size=k, replace=False)
    got = pair_robots(dist, seeds)
    assert sorted(got.tolist()) == list(range(k))
    rows, cols = linear_sum_assignment(dist[:, seeds])
    assert dist[np.arange(k), seeds[got]].sum() == dist[rows, seeds[cols]].sum()


def _corridor_floor() -> tuple[Grid, list[tuple[int, int]], np.ndarray]:
    free = np.zeros((7, 24), dtype=bool)
    free[1:6, 1:23] = True
    return Grid(free, cell_size=0.3), [(3, 1), (3, 2)], np.where(free, 2.0, 0.0)


def test_warm_start_refines_the_given_partition() -> None:
    grid, starts, cost = _corridor_floor()
    cold = partition(grid, starts, cost, speed_m_s=0.25)
    warm = partition(grid, starts, cost, speed_m_s=0.25, extra_s=[0.0, 5.0], warm=cold)
    # the robot given 5 s more work elsewhere gets fewer cells; every cell still has a robot
    assert (warm.labels == 1).sum() < (cold.labels == 1).sum()
    assert np.all((warm.labels >= 0) == grid.free)


def test_pull_cleans_the_commute_on_the_way() -> None:
    # Robot 1 commutes over robot 0's cells to its region in the east half: pulled, it
    # takes the cells of its path (each a step less commute), robot 0 keeps a connected
    # region, and the fleet's total load falls by one step per cell taken.
    grid, starts, cost = _corridor_floor()
    step_s = 1.2
    nbr = neighbour_table(grid)
    w = cost[grid.free]
    owner = np.where(grid.free_cells()[:, 1] <= 11, 0, 1).astype(np.int64)
    dist = grid.node_distances([grid.node_of[s] for s in starts]).astype(np.float64)
    entry = np.array([grid.node_of[starts[0]], grid.node_of[3, 12]], dtype=np.int64)
    load = np.array([float(w[owner == i].sum()) for i in (0, 1)])
    load += step_s * dist[[0, 1], entry]
    before = load.sum()
    ids = np.array([0, 1], dtype=np.int64)
    assert _pull_entries(grid, ids, load, owner, entry, w, nbr, dist, step_s)
    assert dist[1, entry[1]] == 0  # it now starts in its own region
    taken = int((owner == 1).sum()) - 55
    assert taken == 10
    assert np.isclose(load.sum(), before - step_s * taken)
    for i in (0, 1):
        mask = np.zeros(grid.free.shape, dtype=bool)
        mask[grid.free] = owner == i
        assert label_components(mask)[1] == 1
