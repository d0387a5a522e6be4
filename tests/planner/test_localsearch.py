"""Tests the dense sweeps of planner.localsearch, which skip the positions without a move by
a block-wide look, against the sweeps that search every position in turn
(tests/planner/sweeps_reference.py): the same moves in the same order, on raw and on walked
orders."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import localsearch
from planner.grid import Grid
from tests.planner import sweeps_reference

SWEEPS = ("two_opt_sweep", "or_opt_sweep", "tail_sweep")


@settings(max_examples=40)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(3, 14),
    st.integers(3, 18),
    st.sampled_from([0.0, 0.2, 0.35]),
    st.sampled_from(SWEEPS),
    st.booleans(),
)
def test_block_sweeps_make_the_moves_of_the_position_by_position_ones(
    seed: int, rows: int, cols: int, blocked: float, sweep: str, raw: bool
) -> None:
    rng = np.random.default_rng(seed)
    g = Grid(rng.random((rows, cols)) >= blocked)
    comp = g.components()
    if not (comp >= 0).any():
        return
    cells = np.argwhere(comp == np.bincount(comp[comp >= 0]).argmax())
    if len(cells) < 4:
        return
    d = g.distance_matrix(cells)
    # raw: a random order (a move nearly everywhere); else row order, snake-like, few moves
    o = rng.permutation(len(cells)) if raw else np.arange(len(cells))
    o = o.astype(np.int64)
    ours, ref = o.copy(), o.copy()
    moved = getattr(localsearch, f"_{sweep}")(d, ours)
    assert moved == getattr(sweeps_reference, sweep)(d, ref)
    assert np.array_equal(ours, ref)
    assert sorted(ours.tolist()) == list(range(len(cells)))
