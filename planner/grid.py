"""The cleaning grid (free cells, 4-connectivity, geodesic distances) and the
pure parsers that turn map files' bytes/text into one (ROS map_server YAML + PGM, MovingAI).

Conventions: row 0 is the TOP row of the map (image order); ``origin`` is the world (x, y) of
the lower-left corner of the map, as in ROS. Cells are ``cell_size`` metres square.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

_FOUR = ndimage.generate_binary_structure(2, 1)


@dataclass(frozen=True, eq=False)
class Grid:
    """A cleaning grid: ``free[r, c]`` is True where the robot can clean; 4-connected."""

    free: BoolArray
    cell_size: float = 0.4
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        free = np.asarray(self.free)
        if free.ndim != 2:
            raise ValueError(f"free must be a 2-D array, got shape {free.shape}")
        if free.shape[0] < 1 or free.shape[1] < 1:
            raise ValueError(f"free must have at least one row and column, got {free.shape}")
        if free.dtype != np.bool_:
            raise ValueError(f"free must be a bool array, got dtype {free.dtype}")
        if not (math.isfinite(self.cell_size) and self.cell_size > 0):
            raise ValueError(f"cell_size must be in (0, inf) metres, got {self.cell_size}")
        if len(self.origin) != 2 or not all(math.isfinite(v) for v in self.origin):
            raise ValueError(f"origin must be two finite metres (x, y), got {self.origin}")
        # An immutable private copy: the grid is shared between threads and plans.
        frozen = free.copy()
        frozen.flags.writeable = False
        object.__setattr__(self, "free", frozen)
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))

    # -- identity -------------------------------------------------------------------------
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Grid):
            return NotImplemented
        return (
            self.cell_size == other.cell_size
            and self.origin == other.origin
            and self.free.shape == other.free.shape
            and bool(np.array_equal(self.free, other.free))
        )

    def __hash__(self) -> int:
        return hash((self.free.shape, self.free.tobytes(), self.cell_size, self.origin))

    # -- shape ----------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        return int(self.free.shape[0])

    @property
    def cols(self) -> int:
        return int(self.free.shape[1])

    @property
    def n_free(self) -> int:
        return int(self._node_cells.shape[0])

    def _check(self, r: int, c: int) -> None:
        if not 0 <= r < self.rows:
            raise ValueError(f"row r must be in [0, {self.rows - 1}], got {r}")
        if not 0 <= c < self.cols:
            raise ValueError(f"column c must be in [0, {self.cols - 1}], got {c}")

    def index(self, r: int, c: int) -> int:
        """Flat row-major index ``r * cols + c``."""
        self._check(r, c)
        return r * self.cols + c

    def is_free(self, r: int, c: int) -> bool:
        """True when (r, c) is inside the grid and free."""
        return 0 <= r < self.rows and 0 <= c < self.cols and bool(self.free[r, c])

    def free_cells(self) -> IntArray:
        """Free cells as a (k, 2) int array of [row, col], row-major order."""
        return self._node_cells.copy()

    def neighbors(self, r: int, c: int) -> list[tuple[int, int]]:
        """Free 4-neighbours of (r, c) in the order up, down, left, right."""
        self._check(r, c)
        out = []
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            if self.is_free(r + dr, c + dc):
                out.append((r + dr, c + dc))
        return out

    # -- graph ----------------------------------------------------------------------------
    @cached_property
    def _node_cells(self) -> IntArray:
        return np.argwhere(self.free).astype(np.int64)

    @cached_property
    def node_of(self) -> IntArray:
        """(rows, cols) int: the node number of each free cell (row-major), -1 elsewhere."""
        node = np.full(self.free.shape, -1, dtype=np.int64)
        node[self.free] = np.arange(self.n_free, dtype=np.int64)
        node.flags.writeable = False
        return node

    @cached_property
    def adjacency(self) -> csr_matrix:
        """Sparse symmetric (n_free, n_free) adjacency of free cells, unit weights."""
        node = self.node_of
        right = self.free[:, :-1] & self.free[:, 1:]
        down = self.free[:-1, :] & self.free[1:, :]
        a = np.concatenate([node[:, :-1][right], node[:-1, :][down]])
        b = np.concatenate([node[:, 1:][right], node[1:, :][down]])
        n = self.n_free
        data = np.ones(2 * a.shape[0], dtype=np.float64)
        return csr_matrix((data, (np.concatenate([a, b]), np.concatenate([b, a]))), shape=(n, n))

    def components(self) -> IntArray:
        """Label per free cell (0..n-1 in row-major order of each component's first cell), -1
        for blocked cells."""
        raw, n = ndimage.label(self.free, structure=_FOUR)
        raw = raw.astype(np.int64)
        if n == 0:
            return np.full(self.free.shape, -1, dtype=np.int64)
        flat = raw.ravel()
        # Relabel by first appearance so the labelling does not depend on scipy internals.
        labels_in_order = flat[flat > 0]
        uniq, first = np.unique(labels_in_order, return_index=True)
        remap = np.full(n + 1, -1, dtype=np.int64)
        remap[uniq[np.argsort(first)]] = np.arange(n, dtype=np.int64)
        labels: IntArray = remap[raw]
        return labels

    def _node(self, cell: tuple[int, int], name: str) -> int:
        r, c = int(cell[0]), int(cell[1])
        self._check(r, c)
        if not self.free[r, c]:
            raise ValueError(f"{name} {(r, c)} is not a free cell")
        return int(self.node_of[r, c])

    def bfs(self, start: tuple[int, int]) -> IntArray:
        """Geodesic 4-connected step distance from ``start`` to every cell, -1 if unreachable."""
        dist: IntArray = self.bfs_many([start])[0]
        return dist

    def bfs_many(self, starts: npt.ArrayLike) -> IntArray:
        """Step distances from each start: int (k, rows, cols), -1 where unreachable."""
        cells = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
        idx = [self._node((int(r), int(c)), "start") for r, c in cells]
        d = self.node_distances(idx)
        out = np.full((len(idx), self.rows, self.cols), -1, dtype=np.int64)
        out[:, self.free] = d
        return out

    def node_distances(self, nodes: npt.ArrayLike) -> IntArray:
        """Step distances from the given node numbers to every node: int (k, n_free), -1
        unreachable."""
        idx = np.asarray(nodes, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            return np.zeros((0, self.n_free), dtype=np.int64)
        d = dijkstra(self.adjacency, directed=False, unweighted=True, indices=idx)
        d = np.atleast_2d(d)
        out = np.where(np.isfinite(d), d, -1).astype(np.int64)
        return out

    def distance_matrix(self, cells: npt.ArrayLike) -> IntArray:
        """Geodesic step distances between the given free cells: int (k, k), -1 unreachable."""
        cells_a = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        idx = np.array([self._node((int(r), int(c)), "cell") for r, c in cells_a], dtype=np.int64)
        if idx.size == 0:
            return np.zeros((0, 0), dtype=np.int64)
        return self.node_distances(idx)[:, idx]

    def shortest_path(self, a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]]:
        """4-adjacent free cells from a to b inclusive; ValueError if b is unreachable."""
        ia = self._node(a, "a")
        ib = self._node(b, "b")
        if ia == ib:
            return [(int(a[0]), int(a[1]))]
        _, pred = dijkstra(
            self.adjacency,
            directed=False,
            unweighted=True,
            indices=ia,
            return_predecessors=True,
            min_only=False,
        )
        if pred[ib] < 0:
            raise ValueError(f"b {tuple(b)} is not reachable from a {tuple(a)}")
        nodes = [ib]
        while nodes[-1] != ia:
            nodes.append(int(pred[nodes[-1]]))
        cells = self._node_cells[np.array(nodes[::-1])]
        return [(int(r), int(c)) for r, c in cells]

    # -- world coordinates ----------------------------------------------------------------
    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """The cell containing world point (x, y) metres; ValueError outside the map."""
        rows, cols = self.free.shape  # once: this runs on every frame of every robot
        size = self.cell_size
        width = cols * size
        height = rows * size
        ox, oy = self.origin
        if not ox <= x < ox + width:
            raise ValueError(f"x must be in [{ox}, {ox + width}) m, got {x}")
        if not oy <= y < oy + height:
            raise ValueError(f"y must be in [{oy}, {oy + height}) m, got {y}")
        c = min(int((x - ox) // size), cols - 1)
        k = min(int((y - oy) // size), rows - 1)
        return (rows - 1 - k, c)

    def cells_of(self, x: npt.ArrayLike, y: npt.ArrayLike) -> IntArray:
        """:meth:`cell_of` for many points at once: (N, 2) of (row, col), (-1, -1) for a
        point outside the map instead of an error. The same comparisons and floor division,
        so a point on a cell's edge lands where ``cell_of`` puts it."""
        xs = np.asarray(x, dtype=np.float64).ravel()
        ys = np.asarray(y, dtype=np.float64).ravel()
        if xs.shape != ys.shape:
            raise ValueError(f"x and y must hold as many values, got {xs.size} and {ys.size}")
        rows, cols = self.free.shape
        size = self.cell_size
        ox, oy = self.origin
        inside = (ox <= xs) & (xs < ox + cols * size) & (oy <= ys) & (ys < oy + rows * size)
        c = np.minimum(np.floor_divide(xs - ox, size), cols - 1)
        k = np.minimum(np.floor_divide(ys - oy, size), rows - 1)
        out: IntArray = np.full((xs.size, 2), -1, dtype=np.int64)
        out[inside, 0] = (rows - 1 - k[inside]).astype(np.int64)
        out[inside, 1] = c[inside].astype(np.int64)
        return out

    def center_of(self, r: int, c: int) -> tuple[float, float]:
        """World (x, y) metres of the centre of cell (r, c)."""
        self._check(r, c)
        ox, oy = self.origin
        return (ox + (c + 0.5) * self.cell_size, oy + (self.rows - r - 0.5) * self.cell_size)

    # -- text form ------------------------------------------------------------------------
    def to_strings(self) -> list[str]:
        """One string per row, top row first: "." free, "#" not."""
        lut = np.array(["#", "."])
        return ["".join(lut[row.astype(np.int64)]) for row in self.free]

    @classmethod
    def from_strings(
        cls,
        rows: list[str] | tuple[str, ...],
        cell_size: float = 0.4,
        origin: tuple[float, float] = (0.0, 0.0),
    ) -> Grid:
        """Inverse of :meth:`to_strings`; any character other than "." or "#" is an error."""
        if len(rows) == 0:
            raise ValueError("rows must hold at least one row")
        width = len(rows[0])
        for i, line in enumerate(rows):
            if len(line) != width:
                raise ValueError(f"rows[{i}] has length {len(line)}, expected {width}")
            bad = set(line) - {".", "#"}
            if bad:
                raise ValueError(f"rows[{i}] holds characters {sorted(bad)}; only '.' and '#'")
        free = np.array([[ch == "." for ch in line] for line in rows], dtype=np.bool_)
        return cls(free.reshape(len(rows), width), cell_size=cell_size, origin=origin)


# -- rasterising an occupancy image to cleaning cells -------------------------------------
def from_occupancy(
    free_px: BoolArray,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float] = (0.0, 0.0),
    cell_size: float = 0.4,
    robot_radius: float = 0.17,
    offset_px: tuple[int, int] = (0, 0),
) -> Grid:
    """Rasterise a free-pixel mask (row 0 = top) into cleaning cells of ``cell_size`` metres.

    The rule, exactly:

    1. Cells are aligned to the map's lower-left corner (the ROS origin) moved right and up by
       ``offset_px`` = (dx, dy) whole pixels; only whole cells are kept, so the ``dx`` pixel
       columns on the left, the ``dy`` pixel rows at the bottom and a partial strip at the top
       and right edges belong to no cell. A pixel belongs to the cell containing its centre.
    2. A pixel is *safe* when no non-free pixel centre lies within ``robot_radius`` of its
       centre, counting everything outside the image as non-free (the free set eroded by a
       disc of the robot's radius: where the robot's centre may be). Pixels outside the cells
       still count here: the lattice's placement does not change where the robot fits.
    3. A cell is free iff every pixel of its footprint is free, and the pixels nearest its
       centre (1, 2 or 4 of them) are safe, so the robot fits when centred on the cell even
       where ``robot_radius`` exceeds half a cell.

    The grid's origin is the lattice's lower-left corner, ``origin + offset_px * resolution``.
    The origin's yaw (a third element) is ignored, as AMCL does.
    """
    px = _check_raster(free_px, resolution, origin, cell_size, robot_radius)
    n = lattice_offsets(resolution, cell_size)
    dx, dy = offset_px
    if not all(isinstance(v, (int, np.integer)) and 0 <= v < n for v in (dx, dy)):
        raise ValueError(f"offset_px must be two whole pixels in 0..{n - 1}, got {offset_px}")
    return _cells(
        px, _safe_pixels(px, resolution, robot_radius), resolution, origin, cell_size, dx, dy
    )


def lattice_offsets(resolution: float, cell_size: float) -> int:
    """How many distinct whole-pixel placements a cell lattice has along each axis (the pixels
    across a cell, rounded up): ``offset_px`` of :func:`from_occupancy` runs over 0..n-1."""
    return max(1, math.ceil(cell_size / resolution - 1e-9))


def from_occupancy_placements(
    free_px: BoolArray,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float] = (0.0, 0.0),
    cell_size: float = 0.4,
    robot_radius: float = 0.17,
) -> list[tuple[tuple[int, int], Grid]]:
    """:func:`from_occupancy` at every whole-pixel placement of the lattice, ``(offset_px,
    grid)`` with ``dy`` the outer loop: where the walls fall against the cells decides how many
    whole cells a map holds (a lattice half a cell off the machines loses a band along each).
    The distance transform, the costly part, is computed once for all of them."""
    px = _check_raster(free_px, resolution, origin, cell_size, robot_radius)
    safe = _safe_pixels(px, resolution, robot_radius)
    n = lattice_offsets(resolution, cell_size)
    out = []
    for dy in range(n):
        for dx in range(n):
            if not _whole_cells(px.shape[0] - dy, px.shape[1] - dx, cell_size / resolution):
                continue  # this placement leaves no whole cell
            out.append(((dx, dy), _cells(px, safe, resolution, origin, cell_size, dx, dy)))
    return out


def _check_raster(
    free_px: BoolArray,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
    cell_size: float,
    robot_radius: float,
) -> BoolArray:
    px = np.asarray(free_px)
    if px.ndim != 2 or px.dtype != np.bool_:
        raise ValueError(f"free_px must be a 2-D bool array, got {px.dtype} {px.shape}")
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be in (0, inf) m/px, got {resolution}")
    if not (math.isfinite(cell_size) and cell_size >= resolution):
        raise ValueError(f"cell_size must be in [{resolution}, inf) m, got {cell_size}")
    if not (math.isfinite(robot_radius) and robot_radius >= 0):
        raise ValueError(f"robot_radius must be in [0, inf) m, got {robot_radius}")
    if len(origin) not in (2, 3):
        raise ValueError(f"origin must be (x, y) or (x, y, yaw), got {origin}")
    h, w = px.shape
    if not _whole_cells(h, w, cell_size / resolution):
        raise ValueError(
            f"map of {w}x{h} px at {resolution} m/px is smaller than one {cell_size} m cell"
        )
    return px


def _whole_cells(h: int, w: int, ratio: float) -> bool:
    return math.floor(w / ratio + 1e-9) >= 1 and math.floor(h / ratio + 1e-9) >= 1


def _safe_pixels(px: BoolArray, resolution: float, robot_radius: float) -> BoolArray:
    padded = np.pad(px, 1, constant_values=False)
    dist_px = ndimage.distance_transform_edt(padded)[1:-1, 1:-1]
    safe: BoolArray = dist_px * resolution > robot_radius
    return safe


def _cells(
    px_full: BoolArray,
    safe_full: BoolArray,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float],
    cell_size: float,
    dx: int,
    dy: int,
) -> Grid:
    ratio = cell_size / resolution
    # The lattice starts dx pixels right of and dy pixels above the map's lower-left corner:
    # cut those off (row 0 is the top, so the bottom rows are the last ones).
    px = px_full[: px_full.shape[0] - dy, dx:]
    safe = safe_full[: safe_full.shape[0] - dy, dx:]
    h, w = px.shape
    if not _whole_cells(h, w, ratio):
        raise ValueError(
            f"offset_px ({dx}, {dy}) leaves less than one whole {cell_size} m cell of a "
            f"{px_full.shape[1]}x{px_full.shape[0]} px map"
        )
    cols = math.floor(w / ratio + 1e-9)
    rows = math.floor(h / ratio + 1e-9)
    # Pixel column i has its centre at (i + 0.5) px; k counts pixel rows from the bottom.
    ci = np.floor((np.arange(w) + 0.5) / ratio).astype(np.int64)
    k_from_bottom = h - 1 - np.arange(h)
    rk = np.floor((k_from_bottom + 0.5) / ratio).astype(np.int64)
    keep_c = ci < cols
    keep_r = rk < rows
    sub = px[np.ix_(keep_r, keep_c)]
    cell_c = ci[keep_c]
    cell_r = rows - 1 - rk[keep_r]  # grid row, top = 0
    flat = (cell_r[:, None] * cols + cell_c[None, :]).ravel()
    blocked = np.bincount(flat, weights=(~sub).ravel().astype(np.float64), minlength=rows * cols)
    count = np.bincount(flat, minlength=rows * cols)
    footprint_free = (blocked == 0) & (count > 0)

    # Centre of cell (r, c) in pixel-index coordinates (pixel i's centre is at i).
    cx = (np.arange(cols) + 0.5) * ratio - 0.5
    ck = (np.arange(rows) + 0.5) * ratio - 0.5  # from the bottom, for grid row rows-1-r
    cy = (h - 1) - ck[::-1]  # image row of the centre for grid rows 0..rows-1
    centre_safe = np.ones((rows, cols), dtype=np.bool_)
    for ys in (np.floor(cy + 1e-9), np.ceil(cy - 1e-9)):
        for xs in (np.floor(cx + 1e-9), np.ceil(cx - 1e-9)):
            yi = np.clip(ys.astype(np.int64), 0, h - 1)
            xi = np.clip(xs.astype(np.int64), 0, w - 1)
            centre_safe &= safe[np.ix_(yi, xi)]
    free = footprint_free.reshape(rows, cols) & centre_safe
    # The kept cells start at the lattice's lower-left corner.
    ox = float(origin[0]) + dx * resolution
    oy = float(origin[1]) + dy * resolution
    return Grid(free, cell_size=float(cell_size), origin=(ox, oy))


# -- PGM -----------------------------------------------------------------------------------
_PGM_TOKEN = re.compile(rb"(?:\s|#[^\n\r]*[\n\r])*([^\s#]+)")


def parse_pgm(data: bytes) -> npt.NDArray[np.uint8]:
    """Decode a binary (P5) or ASCII (P2) PGM into uint8 (H, W), row 0 at the top.

    Any maxval 1..65535 is accepted; values are rescaled to 0..255 (rounded), so 8-bit files
    (what map_saver writes) come back byte for byte.
    """
    if len(data) < 2 or data[:2] not in (b"P5", b"P2"):
        raise ValueError("data is not a PGM image: magic must be P5 or P2")
    magic = data[:2]
    pos = 2
    header: list[int] = []
    while len(header) < 3:
        m = _PGM_TOKEN.match(data, pos)
        if m is None:
            raise ValueError("PGM header is truncated (need width, height, maxval)")
        try:
            header.append(int(m.group(1)))
        except ValueError:
            raise ValueError(f"PGM header field {m.group(1)!r} is not an integer") from None
        pos = m.end()
    w, h, maxval = header
    if w < 1 or h < 1:
        raise ValueError(f"PGM width and height must be >= 1, got {w}x{h}")
    if not 1 <= maxval <= 65535:
        raise ValueError(f"PGM maxval must be in [1, 65535], got {maxval}")
    if magic == b"P5":
        # Exactly one whitespace byte separates the header from the raster.
        if pos >= len(data) or data[pos : pos + 1] not in (b" ", b"\n", b"\r", b"\t"):
            raise ValueError("PGM header must end with one whitespace byte before the raster")
        pos += 1
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        need = w * h * dtype.itemsize
        raster = data[pos : pos + need]
        if len(raster) < need:
            raise ValueError(f"PGM raster is truncated: {len(raster)} of {need} bytes")
        values = np.frombuffer(raster, dtype=dtype).astype(np.int64)
    else:
        tokens = data[pos:].split()
        if len(tokens) < w * h:
            raise ValueError(f"PGM raster is truncated: {len(tokens)} of {w * h} values")
        try:
            values = np.array([int(t) for t in tokens[: w * h]], dtype=np.int64)
        except ValueError:
            raise ValueError("PGM (P2) raster holds a non-integer value") from None
    if values.size and int(values.max()) > maxval:
        raise ValueError(f"PGM pixel value {int(values.max())} exceeds maxval {maxval}")
    if maxval != 255:
        values = (values * 255 + maxval // 2) // maxval
    return values.astype(np.uint8).reshape(h, w)


# -- ROS map_server YAML --------------------------------------------------------------------
@dataclass(frozen=True)
class RosMapMeta:
    """The fields of a ROS map_server YAML file (see docs/map-format.md §2)."""

    image: str
    resolution: float
    origin: tuple[float, float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str = "trinary"


_MODES = ("trinary", "scale", "raw")


def _yaml_scalar(raw: str) -> str | float | list[str | float]:
    s = raw.strip()
    if s.startswith("[") and s.endswith("]"):
        inner = s[1:-1].strip()
        items = [] if not inner else [p.strip() for p in inner.split(",")]
        return [_yaml_number_or_str(p) for p in items]
    return _yaml_number_or_str(s)


def _yaml_number_or_str(s: str) -> str | float:
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"":
        return s[1:-1]
    try:
        return float(s)
    except ValueError:
        return s


def parse_ros_yaml(text: str) -> RosMapMeta:
    """Parse the flat YAML subset map_server files use (``key: value`` lines, flow lists,
    comments, quoted strings) with map_server's required keys and checks."""
    fields: dict[str, str | float | list[str | float]] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = _strip_comment(line).rstrip()
        if not stripped.strip() or stripped.strip() in ("---", "..."):
            continue
        if ":" not in stripped:
            raise ValueError(f"map YAML line {lineno} is not 'key: value': {line!r}")
        key, _, value = stripped.partition(":")
        fields[key.strip()] = _yaml_scalar(value)
    for key in ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"):
        if key not in fields:
            raise ValueError(f"map YAML lacks the required key {key!r}")
    image = fields["image"]
    if not isinstance(image, str | float) or str(image).strip() == "":
        raise ValueError("map YAML 'image' must be a non-empty file name")
    image_s = image if isinstance(image, str) else str(fields["image"])
    resolution = _float_field(fields, "resolution")
    if not resolution > 0:
        raise ValueError(f"map YAML 'resolution' must be in (0, inf), got {resolution}")
    origin = fields["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise ValueError(f"map YAML 'origin' must be [x, y, yaw], got {origin!r}")
    if not all(isinstance(v, float) for v in origin):
        raise ValueError(f"map YAML 'origin' must hold three numbers, got {origin!r}")
    ox, oy, oyaw = (float(v) for v in origin)
    negate = _float_field(fields, "negate")
    if negate not in (0.0, 1.0):
        raise ValueError(f"map YAML 'negate' must be 0 or 1, got {negate}")
    occ = _float_field(fields, "occupied_thresh")
    free = _float_field(fields, "free_thresh")
    if not 0.0 <= occ <= 1.0:
        raise ValueError(f"map YAML 'occupied_thresh' must be in [0, 1], got {occ}")
    if not 0.0 <= free <= 1.0:
        raise ValueError(f"map YAML 'free_thresh' must be in [0, 1], got {free}")
    mode = fields.get("mode", "trinary")
    if mode not in _MODES:
        raise ValueError(f"map YAML 'mode' must be one of {_MODES}, got {mode!r}")
    return RosMapMeta(
        image=image_s,
        resolution=resolution,
        origin=(ox, oy, oyaw),
        negate=bool(negate),
        occupied_thresh=occ,
        free_thresh=free,
        mode=str(mode),
    )


def _strip_comment(line: str) -> str:
    # A '#' starts a comment outside quotes (YAML needs whitespace before it or line start).
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
    return line


def _float_field(fields: dict[str, str | float | list[str | float]], key: str) -> float:
    v = fields[key]
    if not isinstance(v, float) or not math.isfinite(v):
        raise ValueError(f"map YAML {key!r} must be a finite number, got {v!r}")
    return v


def occupancy_from_pgm(img: npt.ArrayLike, meta: RosMapMeta) -> npt.NDArray[np.int8]:
    """map_server's pixel → occupancy rule (image_loader.cpp): int8 (H, W), -1 unknown, 0 free,
    100 occupied (1..99 in ``scale`` mode, raw bytes wrapped to int8 in ``raw`` mode).

    Unlike ``nav_msgs/OccupancyGrid`` the rows are NOT flipped: row 0 stays the top row, the
    convention of :class:`Grid`. ``img`` is (H, W) grey or (H, W, C) with C channels 0..255,
    the last one being alpha when C is 2 or 4.
    """
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"img must be (H, W) or (H, W, C) with C in 1..4, got {a.shape}")
    a = a.astype(np.float64)
    n_ch = a.shape[2]
    has_alpha = n_ch in (2, 4)
    avg_channels = n_ch if (meta.mode == "trinary" or not has_alpha) else n_ch - 1
    color_avg = a[:, :, :avg_channels].sum(axis=2) / avg_channels
    # map_server reads "alpha" as the raw last channel byte of any multi-channel image.
    alpha = np.ones(color_avg.shape) if n_ch == 1 else a[:, :, -1]
    if meta.negate:
        color_avg = 255.0 - color_avg
    if meta.mode == "raw":
        raw: npt.NDArray[np.int8] = (
            np.trunc(color_avg).astype(np.int64).astype(np.uint8).view(np.int8)
        )
        return raw
    occ = (255.0 - color_avg) / 255.0
    out = np.full(color_avg.shape, -1, dtype=np.int64)
    is_occ = occ > meta.occupied_thresh
    is_free = ~is_occ & (occ < meta.free_thresh)
    out[is_occ] = 100
    out[is_free] = 0
    if meta.mode == "scale":
        between = ~is_occ & ~is_free & ~(alpha < 1.0)
        ratio = (occ[between] - meta.free_thresh) / (meta.occupied_thresh - meta.free_thresh)
        out[between] = (1 + 98 * ratio).astype(np.int64)
    return out.astype(np.int8)


# -- MovingAI -------------------------------------------------------------------------------
_MOVINGAI_FREE = frozenset(".G")
_MOVINGAI_BLOCKED = frozenset("@TOWS")


def parse_movingai(text: str, cell_size: float = 0.4) -> Grid:
    """Parse a MovingAI ``.map`` (``type``/``height``/``width``/``map`` header, then the rows);
    one map cell is one cleaning cell. '.' and 'G' are free; '@', 'T', 'O', 'W', 'S' are not."""
    lines = text.splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i].strip() != "map":
        line = lines[i].strip()
        if line:
            key, _, value = line.partition(" ")
            header[key.lower()] = value.strip()
        i += 1
    if i == len(lines):
        raise ValueError("MovingAI map lacks the 'map' line that starts the grid")
    for key in ("height", "width"):
        if key not in header:
            raise ValueError(f"MovingAI header lacks {key!r}")
    try:
        h, w = int(header["height"]), int(header["width"])
    except ValueError:
        raise ValueError("MovingAI height and width must be integers") from None
    if h < 1 or w < 1:
        raise ValueError(f"MovingAI height and width must be >= 1, got {h}x{w}")
    body = [ln.rstrip("\r") for ln in lines[i + 1 :]]
    while body and not body[-1].strip():
        body.pop()
    if len(body) != h:
        raise ValueError(f"MovingAI map declares height {h} but has {len(body)} rows")
    free = np.zeros((h, w), dtype=np.bool_)
    for r, row in enumerate(body):
        if len(row) != w:
            raise ValueError(f"MovingAI row {r} has {len(row)} cells, expected width {w}")
        bad = set(row) - _MOVINGAI_FREE - _MOVINGAI_BLOCKED
        if bad:
            raise ValueError(f"MovingAI row {r} holds unknown terrain {sorted(bad)}")
        free[r] = [ch in _MOVINGAI_FREE for ch in row]
    return Grid(free, cell_size=cell_size)
