"""Occupancy grid ray insertion, and saving/loading it as ROS map_server YAML + PGM."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from controller.localization.occupancy import L_MAX, OccupancyGrid, load_map, save_map


def _grid_with(occ: np.ndarray, res: float, origin: tuple[float, float]) -> OccupancyGrid:
    """A grid whose to_ros() is ``occ``-like: 100 -> certainly occupied, 0 -> free, -1 unknown."""
    g = OccupancyGrid(occ.shape, origin, res)
    g.logodds[occ == 100] = L_MAX
    g.logodds[occ == 0] = -L_MAX
    return g


@given(
    arrays(
        np.int8,
        st.tuples(st.integers(1, 12), st.integers(1, 12)),
        elements=st.sampled_from([-1, 0, 100]),
    ),
    st.floats(0.01, 1.0),
    st.floats(-50, 50),
    st.floats(-50, 50),
)
def test_round_trip_has_map_server_semantics(
    tmp_path_factory: pytest.TempPathFactory, occ: np.ndarray, res: float, ox: float, oy: float
) -> None:
    d = tmp_path_factory.mktemp("map")
    g = _grid_with(occ, res, (ox, oy))
    assert np.array_equal(g.to_ros(), occ)
    save_map(d / "m.yaml", g)
    back, res2, origin = load_map(d / "m.yaml")
    assert np.array_equal(back, occ)  # same cells, same row order (row 0 = bottom = lowest y)
    assert res2 == pytest.approx(res, abs=1e-6)
    assert origin[:2] == pytest.approx((ox, oy), abs=1e-6)


def test_files_are_byte_exact_map_saver_output(tmp_path: Path) -> None:
    occ = np.array([[0, 100], [-1, -1]], dtype=np.int8)  # row 0 is the bottom row
    save_map(tmp_path / "m.yaml", _grid_with(occ, 0.05, (-12.2, -12.2)))
    pgm = (tmp_path / "m.pgm").read_bytes()
    assert pgm.startswith(b"P5\n# CREATOR: map_saver.cpp 0.050 m/pix\n2 2\n255\n")
    # Top image row first: the grid's last row (unknown) -> 205 205, then (free, occ) -> 254 0.
    assert pgm.endswith(bytes([205, 205, 254, 0]))
    assert (tmp_path / "m.yaml").read_text() == (
        "image: m.pgm\nresolution: 0.050000\norigin: [-12.200000, -12.200000, 0.000000]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n\n"
    )


def test_ray_insertion_marks_free_and_occupied() -> None:
    g = OccupancyGrid((40, 40), (0.0, 0.0), 0.1)
    pts = np.array([[1.5, 0.0], [0.0, 1.5]])
    for _ in range(5):
        g.insert(np.array([1.0, 1.0, 0.0]), pts)
    ros = g.to_ros()
    assert ros[10, 25] == 100 and ros[25, 10] == 100  # the two returns
    # Free along the rays, up to one cell short of the return.
    assert (ros[10, 10:24] == 0).all() and (ros[10:24, 10] == 0).all()
    assert ros[30, 30] == -1  # never seen
    once = OccupancyGrid((40, 40), (0.0, 0.0), 0.1)
    once.insert(np.array([1.0, 1.0, 0.0]), pts)
    assert once.to_ros()[10, 25] == 100 and once.to_ros()[10, 15] == -1  # one miss is not free
    with pytest.raises(ValueError, match="resolution"):
        OccupancyGrid((4, 4), (0, 0), 0.0)
    with pytest.raises(ValueError, match="free < occupied"):
        g.to_ros(occupied=0.2, free=0.5)
