"""The paper's dwell table read as half-open bins, and its validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.dwell import DEFAULT_SPEED_M_S, MAX_SPEED_M_S, PAPER_DWELL, DwellTable


def test_paper_bins_at_edges() -> None:
    table = DwellTable()
    dirt = np.array([0, 12, 12.999, 13, 26.999, 27, 39.5, 40, 51.99, 52, 64.999, 65, 1e9])
    expect = [0, 0, 0, 1, 1, 1.5, 1.5, 2, 2, 2.5, 2.5, 3, 3]
    assert table.dwell_seconds(dirt).tolist() == expect


def test_shape_kept_and_nan_is_clean() -> None:
    out = DwellTable().dwell_seconds(np.array([[np.nan, 13.0], [70.0, 0.0]]))
    assert out.shape == (2, 2) and out.tolist() == [[0.0, 1.0], [3.0, 0.0]]


def test_validation() -> None:
    with pytest.raises(ValueError, match="seconds must have"):
        DwellTable(edges=(1, 2), seconds=(0, 1))
    with pytest.raises(ValueError, match="strictly increasing"):
        DwellTable(edges=(2, 2), seconds=(0, 1, 2))
    with pytest.raises(ValueError, match="seconds must each"):
        DwellTable(edges=(1,), seconds=(0, -1))
    with pytest.raises(ValueError, match="expected_dirt"):
        DwellTable().dwell_seconds(np.array([-0.5]))
    assert 0 < DEFAULT_SPEED_M_S < MAX_SPEED_M_S == 0.5


@given(st.lists(st.floats(0, 200, allow_nan=False), min_size=1, max_size=50))
def test_monotone_in_dirt(values: list[float]) -> None:
    v = np.sort(np.array(values))
    d = DwellTable().dwell_seconds(v)
    assert np.all(np.diff(d) >= 0) and d.min() >= 0 and d.max() <= 3


@given(st.floats(0.1, 1.0), st.floats(0.0, 200.0))
def test_table_for_another_cell_keeps_time_per_area(cell: float, density: float) -> None:
    # ``density`` is dirt per 0.4 m cell; a cell of ``cell`` metres holds (cell/0.4)^2 of it.
    k = (cell / 0.4) ** 2
    scaled = PAPER_DWELL.for_cell(cell)
    here = float(scaled.dwell_seconds(density * k))
    paper = float(PAPER_DWELL.dwell_seconds(density))
    assert here == pytest.approx(paper * k, abs=1e-9)


def test_table_for_cell_validates() -> None:
    with pytest.raises(ValueError, match="cell_size"):
        PAPER_DWELL.for_cell(0.0)
