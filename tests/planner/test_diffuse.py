"""Tests the global balancing of planner.diffuse and the peel move of planner.refine: regions
stay connected around their entries, loads stay the sum of what each region holds, and on
the many-robot benchmark maps (when the shared maps are there) the plan is within 1.05 x its
bound."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components

from planner.diffuse import diffuse
from planner.grid import Grid
from planner.grow import _weighted_voronoi
from planner.mapformats import parse_movingai
from planner.partition import neighbour_table
from planner.plan import plan
from planner.refine import _best_peel, _ring_table, _Tree


def _regions(seed: int, k: int) -> tuple[Grid, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A random floor cut into ``k`` connected regions (a Voronoi of random seeds) with uneven
    cell weights: grid, owner per node, entry per region, weights, loads."""
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(6, 16)), int(rng.integers(6, 16))
    free = rng.random((rows, cols)) >= 0.2
    g = Grid(free)
    comp = g.components()[g.free]
    big = int(np.bincount(comp).argmax())
    g = Grid(free & (g.components() == big))
    n = g.n_free
    seeds = rng.choice(n, size=min(k, n), replace=False)
    d = g.node_distances(seeds).astype(np.float64)
    w = rng.choice([1.0, 2.0, 3.5], size=n)
    lab = _weighted_voronoi(d, w, np.zeros(len(seeds)))
    load = np.bincount(lab, weights=w, minlength=len(seeds)).astype(np.float64)
    return g, lab.astype(np.int64), seeds.astype(np.int64), w, load


def _connected(g: Grid, owner: np.ndarray, i: int) -> bool:
    nodes = np.flatnonzero(owner == i)
    sub = g.adjacency[nodes][:, nodes]
    return connected_components(sub, directed=False)[0] == 1


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 6))
def test_diffusion_keeps_regions_connected_and_loads_honest(seed: int, k: int) -> None:
    g, owner, entries, w, load = _regions(seed, k)
    ids = np.arange(len(entries), dtype=np.int64)
    before = float(load.sum())
    diffuse(ids, load, owner, entries, w, neighbour_table(g))
    assert np.allclose(load, np.bincount(owner, weights=w, minlength=len(ids)))
    assert load.sum() == pytest.approx(before)
    for i in ids.tolist():
        assert owner[entries[i]] == i and _connected(g, owner, i)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 5))
def test_a_peeled_cell_leaves_its_region_connected(seed: int, k: int) -> None:
    g, owner, entries, w, load = _regions(seed, k)
    nbr = neighbour_table(g)
    ring = _ring_table(g)
    a = int(np.argmax(load))
    got = _best_peel(a, _Tree(nbr, owner, a, int(entries[a]), w), load, owner, nbr, ring, w)
    if got is None:
        return
    b, x = got
    assert x != entries[a] and owner[x] == a and b != a
    assert any(owner[v] == b for v in nbr[x] if v >= 0)  # it touches its receiver
    assert load[a] - w[x] > load[b]  # the pair's larger load falls
    owner = owner.copy()
    owner[x] = b
    assert _connected(g, owner, a) and _connected(g, owner, b)


def _roots(path: Path) -> list[tuple[int, int]]:
    m = re.search(r"root:\s*(\[.*?\]\])", path.read_text(), re.S)
    assert m is not None
    return [(int(y), int(x)) for x, y in ast.literal_eval(m.group(1))]


@pytest.mark.parametrize("name", ["ht_chantry", "terrain_large"])
def test_many_robot_maps_are_within_five_percent_of_the_bound(name: str, shared_dir: Path) -> None:
    # Before the peel moves and the diffusion pass: 1.065 and 1.073.
    maps = shared_dir / "data" / "maps"
    inst = maps / "ls_mcpp_instances" / f"{name}.mcpp"
    if not inst.is_file():
        pytest.skip(f"no {inst}")
    grid = parse_movingai((maps / "movingai_format" / f"{name}.map").read_text())
    rng = np.random.default_rng(1)
    dirt = np.where(grid.free, rng.gamma(0.6, 25.0, size=grid.free.shape), 0.0)
    p = plan(grid, dirt, _roots(inst), turn_s=0.0)
    assert p.makespan_s <= 1.05 * p.lower_bound_s
