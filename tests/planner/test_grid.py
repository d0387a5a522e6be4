"""Grid graph operations against simple references, occupancy rasterising, and map loaders."""

from __future__ import annotations

import itertools
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.mapping.mapfiles import load_grid, load_ros_map, save_ros_map
from planner.grid import Grid
from planner.mapformats import (
    RosMapMeta,
    occupancy_from_pgm,
    parse_movingai,
    parse_pgm,
    parse_ros_yaml,
)
from planner.raster import from_occupancy, from_occupancy_placements, lattice_offsets


@st.composite
def grids(draw: st.DrawFn, max_side: int = 12) -> Grid:
    rows = draw(st.integers(1, max_side))
    cols = draw(st.integers(1, max_side))
    density = draw(st.sampled_from([0.0, 0.2, 0.35, 0.5]))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    return Grid(rng.random((rows, cols)) >= density)


def ref_bfs(g: Grid, start: tuple[int, int]) -> np.ndarray:
    dist = np.full(g.free.shape, -1)
    dist[start] = 0
    q = deque([start])
    while q:
        r, c = q.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < g.rows and 0 <= nc < g.cols and g.free[nr, nc] and dist[nr, nc] < 0:
                dist[nr, nc] = dist[r, c] + 1
                q.append((nr, nc))
    return dist


@given(grids())
def test_bfs_matches_reference(g: Grid) -> None:
    cells = g.free_cells()
    for r, c in cells[:: max(1, len(cells) // 4)]:
        assert np.array_equal(g.bfs((int(r), int(c))), ref_bfs(g, (int(r), int(c))))


@given(grids())
def test_components_match_reference(g: Grid) -> None:
    labels = g.components()
    assert np.array_equal(labels < 0, ~g.free)
    seen_order: list[int] = []
    for r, c in g.free_cells():
        lab = int(labels[r, c])
        if lab not in seen_order:
            seen_order.append(lab)
        reach = ref_bfs(g, (int(r), int(c))) >= 0
        assert np.array_equal(reach, labels == lab)
    assert seen_order == list(range(len(seen_order)))


@given(grids(), st.data())
def test_shortest_path_is_shortest_and_valid(g: Grid, data: st.DataObject) -> None:
    cells = g.free_cells()
    if len(cells) == 0:
        return
    a = tuple(int(v) for v in cells[data.draw(st.integers(0, len(cells) - 1))])
    b = tuple(int(v) for v in cells[data.draw(st.integers(0, len(cells) - 1))])
    d = ref_bfs(g, a)[b]
    if d < 0:
        with pytest.raises(ValueError, match="not reachable"):
            g.shortest_path(a, b)
        return
    path = g.shortest_path(a, b)
    assert path[0] == a and path[-1] == b and len(path) == d + 1
    for p, q in itertools.pairwise(path):
        assert abs(p[0] - q[0]) + abs(p[1] - q[1]) == 1 and g.free[q]


@given(grids())
def test_strings_round_trip_and_neighbours(g: Grid) -> None:
    assert Grid.from_strings(g.to_strings()) == g
    assert g.n_free == int(g.free.sum())
    for r, c in g.free_cells()[:10]:
        for nr, nc in g.neighbors(int(r), int(c)):
            assert g.free[nr, nc] and abs(nr - r) + abs(nc - c) == 1
        assert g.index(int(r), int(c)) == r * g.cols + c


def test_world_coordinates_row_zero_is_top() -> None:
    g = Grid(np.ones((3, 4), dtype=bool), cell_size=0.5, origin=(1.0, -2.0))
    assert g.center_of(2, 0) == (1.25, -1.75)  # bottom-left cell
    assert g.center_of(0, 3) == (2.75, -0.75)  # top-right: 1.5 m tall
    for r in range(3):
        for c in range(4):
            assert g.cell_of(*g.center_of(r, c)) == (r, c)
    with pytest.raises(ValueError, match="x must be in"):
        g.cell_of(0.9, -1.0)
    with pytest.raises(ValueError, match="row r"):
        g.center_of(3, 0)


def test_bad_grids_rejected() -> None:
    with pytest.raises(ValueError, match="bool"):
        Grid(np.ones((2, 2), dtype=int))
    with pytest.raises(ValueError, match="cell_size"):
        Grid(np.ones((2, 2), dtype=bool), cell_size=0.0)
    with pytest.raises(ValueError, match="characters"):
        Grid.from_strings(["..x"])


# -- rasterising -----------------------------------------------------------------------------
def test_from_occupancy_robot_must_fit() -> None:
    # 0.05 m pixels, 0.4 m cells (8 px): a room 24 x 16 px with a wall column in the middle.
    px = np.ones((16, 24), dtype=bool)
    px[:, 11] = False
    g = from_occupancy(px, 0.05, (0.0, 0.0), cell_size=0.4, robot_radius=0.17)
    assert g.free.shape == (2, 3)
    # the middle column of cells holds the wall pixels; the outer ones are clear
    assert g.free[:, 0].all() and g.free[:, 2].all() and not g.free[:, 1].any()
    # a robot bigger than a cell fits nowhere next to the map edge
    g_big = from_occupancy(np.ones((16, 24), dtype=bool), 0.05, (0.0, 0.0), 0.4, 0.25)
    assert not g_big.free.any()


def test_from_occupancy_aligns_to_lower_left() -> None:
    px = np.ones((20, 16), dtype=bool)  # 1.0 m tall, 0.8 m wide: 2.5 cells tall
    px[0:4, :] = False  # blocked strip at the very top is the dropped partial row
    g = from_occupancy(px, 0.05, (3.0, 4.0), cell_size=0.4, robot_radius=0.0)
    assert g.free.shape == (2, 2) and g.free.all()
    assert g.origin == (3.0, 4.0)


# -- PGM / YAML / occupancy semantics ---------------------------------------------------------
def test_parse_pgm_p5_p2_and_16_bit() -> None:
    p5 = b"P5\n# comment\n3 2\n255\n" + bytes([0, 128, 255, 1, 2, 3])
    assert parse_pgm(p5).tolist() == [[0, 128, 255], [1, 2, 3]]
    p2 = b"P2\n3 1\n# c\n15\n0 15 5\n"
    assert parse_pgm(p2).tolist() == [[0, 255, 85]]
    p16 = b"P5 2 1 65535 " + np.array([0, 65535], dtype=">u2").tobytes()
    assert parse_pgm(p16).tolist() == [[0, 255]]
    with pytest.raises(ValueError, match="truncated"):
        parse_pgm(b"P5\n3 2\n255\n" + bytes(3))
    with pytest.raises(ValueError, match="magic"):
        parse_pgm(b"P6\n1 1\n255\n\x00\x00\x00")


def test_parse_ros_yaml() -> None:
    meta = parse_ros_yaml(
        "image: testmap.png  # the image\nresolution: 0.1\norigin: [2.0, 3.0, 1.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n\n"
    )
    assert meta == RosMapMeta("testmap.png", 0.1, (2.0, 3.0, 1.0), False, 0.65, 0.196, "trinary")
    with pytest.raises(ValueError, match="free_thresh"):
        parse_ros_yaml(
            "image: a.pgm\nresolution: 0.1\norigin: [0,0,0]\nnegate: 0\noccupied_thresh: 0.65\n"
        )
    with pytest.raises(ValueError, match="mode"):
        parse_ros_yaml(
            "image: a.pgm\nresolution: 0.1\norigin: [0,0,0]\nnegate: 0\n"
            "occupied_thresh: 0.65\nfree_thresh: 0.2\nmode: fancy\n"
        )


def _meta(**kw: object) -> RosMapMeta:
    base: dict[str, object] = dict(
        image="m.pgm",
        resolution=0.05,
        origin=(0.0, 0.0, 0.0),
        negate=False,
        occupied_thresh=0.65,
        free_thresh=0.196,
        mode="trinary",
    )
    base.update(kw)
    return RosMapMeta(**base)  # type: ignore[arg-type]


def test_trinary_thresholds_and_saver_bytes() -> None:
    img = np.array([[0, 205, 254, 255, 90, 89, 204, 206]], dtype=np.uint8)
    # p = (255 - v) / 255: 90 -> 0.647 (< 0.65: unknown), 89 -> 0.651 (occupied),
    # 205 -> 0.19608 (just above 0.196: unknown), 206 -> 0.192 (free)
    assert occupancy_from_pgm(img, _meta()).tolist() == [[100, -1, 0, 0, -1, 100, -1, 0]]


def test_negate_and_scale_and_raw() -> None:
    img = np.array([[0, 255, 128]], dtype=np.uint8)
    assert occupancy_from_pgm(img, _meta(negate=True)).tolist() == [[0, 100, -1]]
    scale = occupancy_from_pgm(np.array([[128]], dtype=np.uint8), _meta(mode="scale"))
    p = (255 - 128) / 255
    assert scale.tolist() == [[int(1 + 98 * (p - 0.196) / (0.65 - 0.196))]]
    raw = occupancy_from_pgm(np.array([[0, 100, 200]], dtype=np.uint8), _meta(mode="raw"))
    assert raw.tolist() == [[0, 100, 200 - 256]]


def test_ros_map_save_load_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    occ = rng.choice(np.array([-1, 0, 100], dtype=np.int8), size=(7, 9))
    pgm = save_ros_map(tmp_path / "m.yaml", occ, 0.05, (-1.5, 2.25, 0.0))
    assert pgm.read_bytes().startswith(b"P5\n# CREATOR: map_saver.cpp 0.050 m/pix\n9 7\n255\n")
    text = (tmp_path / "m.yaml").read_text()
    assert text.endswith("free_thresh: 0.196\n\n") and "image: m.pgm" in text
    back, res, origin = load_ros_map(tmp_path / "m.yaml")
    assert np.array_equal(back, occ) and res == 0.05 and origin == (-1.5, 2.25, 0.0)
    # intermediate values go the map_saver way: <= 25 free, >= 65 occupied, others unknown
    save_ros_map(tmp_path / "n.yaml", np.array([[25, 26, 64, 65]]), 0.1, (0.0, 0.0))
    assert load_ros_map(tmp_path / "n.yaml")[0].tolist() == [[0, -1, -1, 100]]


def test_load_grid_from_ros_map(tmp_path: Path) -> None:
    occ = np.zeros((16, 24), dtype=np.int8)
    occ[:, 11] = 100
    save_ros_map(tmp_path / "room.yaml", occ, 0.05, (1.0, 2.0, 0.0))
    g = load_grid(tmp_path / "room.yaml")
    assert g.free.tolist() == [[True, False, True], [True, False, True]]
    assert g.origin == (1.0, 2.0)


def test_loader_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.yaml"):
        load_grid(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.map"
    bad.write_text("type octile\nheight 2\nwidth 2\nmap\n..\n")
    with pytest.raises(ValueError, match=r"bad\.map"):
        load_grid(bad)
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(ValueError, match="unknown map format"):
        load_grid(tmp_path / "x.txt")


def test_parse_movingai() -> None:
    g = parse_movingai("type octile\nheight 2\nwidth 4\nmap\n.G@T\nOWS.\n")
    assert g.to_strings() == ["..##", "###."]
    with pytest.raises(ValueError, match="unknown terrain"):
        parse_movingai("type octile\nheight 1\nwidth 1\nmap\nx\n")


def test_real_maps_load(shared_dir: Path) -> None:
    maps = shared_dir / "data" / "maps"
    g = load_grid(maps / "movingai_format" / "AR0205SR.map")
    assert (g.rows, g.cols, g.n_free) == (220, 220, 13088)
    assert int(g.components().max()) + 1 == 1
    g2 = load_grid(maps / "movingai_format" / "floor_small.map")
    assert g2.n_free == 184
    for name in ("lab_ipa.png", "Freiburg79_scan.png", "office_a.png"):
        fp = load_grid(maps / "ipa_png" / name)
        assert fp.n_free > 500, name


# -- where the lattice of cells lies -----------------------------------------------------------
@st.composite
def rasters(draw: st.DrawFn) -> np.ndarray:
    h = draw(st.integers(8, 30))
    w = draw(st.integers(8, 30))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    px = rng.random((h, w)) >= draw(st.sampled_from([0.0, 0.02, 0.1]))
    # A few solid blocks, like machines, at any pixel position.
    for _ in range(draw(st.integers(0, 3))):
        r, c = int(rng.integers(0, h)), int(rng.integers(0, w))
        px[r : r + int(rng.integers(2, 9)), c : c + int(rng.integers(2, 9))] = False
    return px


@settings(deadline=None)
@given(rasters(), st.sampled_from([0.0, 0.1, 0.17]))
def test_every_placement_keeps_the_rule(px: np.ndarray, radius: float) -> None:
    res, cs, origin = 0.05, 0.4, (1.0, -2.0)
    h, w = px.shape
    placed = from_occupancy_placements(px, res, origin, cell_size=cs, robot_radius=radius)
    assert [o for o, _ in placed] == [
        (dx, dy) for dy in range(8) for dx in range(8) if h - dy >= 8 and w - dx >= 8
    ]
    assert placed[0][0] == (0, 0)
    assert placed[0][1] == from_occupancy(px, res, origin, cell_size=cs, robot_radius=radius)
    # Pixel centres in metres (row 0 is the top of the image).
    xs = origin[0] + (np.arange(w) + 0.5) * res
    ys = origin[1] + (h - 1 - np.arange(h) + 0.5) * res
    for (dx, dy), g in placed:
        assert g == from_occupancy(px, res, origin, cs, radius, offset_px=(dx, dy))
        assert g.origin == pytest.approx((origin[0] + dx * res, origin[1] + dy * res))
        assert (g.rows, g.cols) == ((h - dy) // 8, (w - dx) // 8)
        for r, c in np.argwhere(g.free):
            # Every pixel whose centre lies in a free cell is free.
            x0 = g.origin[0] + c * cs
            y0 = g.origin[1] + (g.rows - 1 - r) * cs
            inside = ((xs > x0) & (xs < x0 + cs))[None, :] & ((ys > y0) & (ys < y0 + cs))[:, None]
            assert inside.sum() == 64 and px[inside].all()


def test_the_lattice_can_be_placed_against_the_machines() -> None:
    # A 2.1 x 1.2 m room whose one machine spans 0.5-0.9 m: at the map's corner the lattice
    # cuts it across two cell columns; placed 2 px (0.1 m) right, it fills exactly one.
    px = np.ones((24, 42), dtype=bool)
    px[:, 10:18] = False
    corner = from_occupancy(px, 0.05, (0.0, 0.0), 0.4, 0.0)
    moved = from_occupancy(px, 0.05, (0.0, 0.0), 0.4, 0.0, offset_px=(2, 0))
    assert corner.free.shape == moved.free.shape == (3, 5)
    assert corner.free[:, [0, 3, 4]].all() and not corner.free[:, [1, 2]].any()
    assert moved.free[:, [0, 2, 3, 4]].all() and not moved.free[:, 1].any()
    assert moved.origin == pytest.approx((0.1, 0.0))
    counts = {o: int(g.free.sum()) for o, g in from_occupancy_placements(px, 0.05, cell_size=0.4)}
    assert counts[(0, 0)] == 9 and counts[(2, 0)] == 12
    assert max(counts, key=lambda o: counts[o]) == (2, 0)
    assert sorted(counts.values())[-2] < 12  # the only placement this good


def test_placement_arguments() -> None:
    px = np.ones((16, 16), dtype=bool)
    with pytest.raises(ValueError, match=r"offset_px must be two whole pixels in 0\.\.7"):
        from_occupancy(px, 0.05, offset_px=(8, 0))
    with pytest.raises(ValueError, match="offset_px"):
        from_occupancy(px, 0.05, offset_px=(0, -1))
    with pytest.raises(ValueError, match="less than one whole"):
        from_occupancy(np.ones((10, 16), dtype=bool), 0.05, offset_px=(0, 3))
    assert lattice_offsets(0.05, 0.4) == 8 and lattice_offsets(0.03, 0.4) == 14
    assert lattice_offsets(0.4, 0.4) == 1


@given(grids(), st.lists(st.tuples(st.floats(-1.0, 6.0), st.floats(-1.0, 6.0)), max_size=30))
def test_cells_of_is_cell_of_for_many_points(g: Grid, pts: list[tuple[float, float]]) -> None:
    g = Grid(g.free, cell_size=0.4, origin=(-0.3, 0.1))
    # Points on cell edges too, where floor division decides.
    pts = pts + [(-0.3 + 0.4 * k, 0.1 + 0.4 * k) for k in range(4)]
    got = g.cells_of([p[0] for p in pts], [p[1] for p in pts])
    assert got.shape == (len(pts), 2)
    for (x, y), rc in zip(pts, got, strict=True):
        try:
            want = g.cell_of(x, y)
        except ValueError:
            want = (-1, -1)
        assert tuple(int(v) for v in rc) == want
    with pytest.raises(ValueError, match="as many values"):
        g.cells_of([0.0, 1.0], [0.0])
