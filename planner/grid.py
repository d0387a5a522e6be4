"""Models the cleaning grid with free cells, 4-connectivity, geodesic distances, world
coordinates and a text form. Grids are built from occupancy images by :mod:`planner.raster`;
map files are parsed by :mod:`planner.mapformats`.

Conventions: row 0 is the TOP row of the map (image order); ``origin`` is the world (x, y) of
the lower-left corner of the map, as in ROS. Cells are ``cell_size`` metres square.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]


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

    def offset_nodes(self, offsets: Sequence[tuple[int, int]]) -> IntArray:
        """(n_free, len(offsets)) node numbers of the cells at each ``(d_row, d_col)`` of
        ``offsets`` from every free cell, in node order; -1 where that cell is not free or
        off the grid."""
        node = np.full((self.rows + 2, self.cols + 2), -1, dtype=np.int64)
        node[1:-1, 1:-1] = self.node_of
        cells = self.free_cells()
        out = np.empty((len(cells), len(offsets)), dtype=np.int64)
        for k, (dr, dc) in enumerate(offsets):
            out[:, k] = node[cells[:, 0] + 1 + dr, cells[:, 1] + 1 + dc]
        return out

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
        raw, n = label_components(self.free)
        if n == 0:
            return np.full(self.free.shape, -1, dtype=np.int64)
        flat = raw.ravel()
        # Relabel by first appearance so the labelling does not depend on scipy internals.
        labels_in_order = flat[flat >= 0]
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


def label_components(mask: BoolArray) -> tuple[IntArray, int]:
    """4-connected components of ``mask``: (labels, count), labels 0..count-1 on the mask and
    -1 elsewhere. (A sparse graph search rather than ``scipy.ndimage.label``: importing
    scipy.ndimage costs a command-line start-up about half a second.)"""
    free = np.asarray(mask, dtype=bool)
    node = np.full(free.shape, -1, dtype=np.int64)
    n = int(free.sum())
    node[free] = np.arange(n, dtype=np.int64)
    if n == 0:
        return node, 0
    right = free[:, :-1] & free[:, 1:]
    down = free[:-1, :] & free[1:, :]
    a = np.concatenate([node[:, :-1][right], node[:-1, :][down]])
    b = np.concatenate([node[:, 1:][right], node[1:, :][down]])
    adj = csr_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(n, n))
    count, lab = connected_components(adj, directed=False)
    out = np.full(free.shape, -1, dtype=np.int64)
    out[free] = lab
    return out, int(count)
