"""Split the free cells among robots — one connected region each, balanced on
the makespan (``method="default"``) or on dirt the paper's way (``method="paper"``).

Time model (what "balanced" means). ``cost[r, c]`` is the seconds of work a cell costs its
robot (dwell + the traversal of one cell); ``step_s = cell_size / speed_m_s`` is one move. A
robot *i* with region R_i entered at cell e_i is estimated to need

    T_i = step_s * d(start_i, e_i) + sum(cost[R_i])

where d is the geodesic (4-connected BFS) step count: the commute from its dock to its region
plus the work of the region. The makespan is max_i T_i.

Lower bound (``Partition.lower_bound_s``), per free component k holding r_k robots, the max of

* ``W_k / r_k`` with W_k the total cost of the component: some robot carries at least the mean;
* ``max_c min_i (m * d(start_i, c) + cost[c])`` with ``m = min(step_s, min cost)``: whoever
  cleans the cell c farthest from every dock first travels there, paying at least ``m`` per
  cell crossed (a commute cell costs step_s, a region cell its cost) and then c itself.

and the overall bound is the max over components. It holds for any connected partition, so
``makespan / lower_bound`` measures how far from optimal a partition is (1.0 = optimal).

Default method, per component:

0. blocks: when every aligned 2x2 block of the map is wholly free or wholly blocked (the
   2x-upsampled benchmark maps) and each robot gets >= 8 blocks, steps 1-3 run on the block
   graph. Regions of whole blocks admit a Spanning-Tree-Coverage tour of exactly N-1 moves,
   so the estimate is what the tour achieves; and the graph is 4x smaller;
1. seeds: every robot starts its region at its start cell (or, when that cell is already
   taken by another robot's seed, at the nearest free one — the commute);
2. starting partitions (:mod:`planner.grow`), each built and refined in turn until one
   reaches the target, the best kept: balanced growth (the robot with the smallest T_i claims its unclaimed frontier cell
   nearest its start; ties by a seeded random rank — the seed's only role), an
   additive-weighted geodesic Voronoi from the starts (argmin_i d(seed_i, c) + b_i, offsets
   tuned to even the loads; connected because a cell's predecessor towards its seed scores
   one less for that seed and at most one less for any other), and the same Voronoi from
   seeds spread over the floor and paired with the robots (:mod:`planner.seeds`): where the
   starts are not where the work is — docks side by side, a robot in a pocket, a strip or a
   room corner — regions grown from the starts box some robot in, while spread seeds give
   every robot a share and charge it the commute to it, across other regions; then sweeps
   of the floor row by row and column by column cut into equal work (where every part is
   connected): shelf rows of narrow aisles, which regions grown along a tree cut into stubs,
   keep their aisles whole but at the cuts. A ``warm`` partition (a later pass with new
   ``extra_s``) replaces them all;
3. refinement by subtree moves between neighbouring regions (transfer, keep, chain,
   relocate; see :mod:`planner.refine`) until the makespan is within 1.001 x the bound or no
   move lowers the largest load it touches. The refined starting partitions are compared as
   the tours will walk them: each robot's T_i plus ``step_s`` times the returns its region's
   dangling trees force (one-cell stubs and tendrils a tour walks in and back out of, see
   :mod:`planner.shape`), which the N-1 estimate does not see; ``times_s`` stay T_i.
   On whole blocks the refinement may also peel single blocks (any connected union of blocks
   keeps its N-1 tour). Where the best stays above the target it is evened globally
   (:mod:`planner.diffuse`) and refined again, and its commutes are cleaned on the way (a
   robot takes the cells before its entry on its path where their regions stay connected:
   a step of commute less per cell) and refined again, each kept only if its walked score
   is lower.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from planner.grid import Grid
from planner.grow import _grow_and_refine

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
Cell = tuple[int, int]

METHODS = ("default", "paper")

# down, up, right, left: vertical first is the paper's "vertical priority".
OFFSETS: tuple[Cell, ...] = ((1, 0), (-1, 0), (0, 1), (0, -1))

# Refinement stops once the makespan is this close to the lower bound: nothing left to win.
_TOLERANCE = 1e-3
# Work in 2x2 blocks only when each robot gets at least this many of them.
_BLOCKS_PER_ROBOT = 8


@dataclass(frozen=True)
class Partition:
    """One region per robot: ``labels[r, c]`` is the robot index owning the cell, -1 for
    blocked cells and for cells no robot can reach (those are listed in ``unreachable``)."""

    labels: IntArray
    entries: list[Cell | None]  # the cell where each robot enters its region (None: empty)
    times_s: FloatArray  # estimated T_i, see the module docstring
    commute_s: FloatArray  # the commute part of T_i
    lower_bound_s: float
    unreachable: list[IntArray] = field(default_factory=list)  # (k, 2) cells per component
    method: str = "default"

    @property
    def n_robots(self) -> int:
        return len(self.entries)

    @property
    def makespan_s(self) -> float:
        return float(self.times_s.max()) if len(self.times_s) else 0.0

    def region(self, i: int) -> IntArray:
        """Cells of robot i as a (k, 2) array of [row, col], row-major order."""
        if not 0 <= i < self.n_robots:
            raise ValueError(f"i must be in [0, {self.n_robots - 1}], got {i}")
        return np.argwhere(self.labels == i).astype(np.int64)

    def balance(self) -> float:
        """max / mean of the robots' estimated times (1.0 = perfectly even)."""
        mean = float(self.times_s.mean()) if len(self.times_s) else 0.0
        return self.makespan_s / mean if mean > 0 else 1.0


# -- graph helpers ---------------------------------------------------------------------------
def neighbour_table(grid: Grid) -> IntArray:
    """(n_free, 4) node numbers of each free cell's neighbours (down, up, right, left), -1 none."""
    return grid.offset_nodes(OFFSETS)


def _check_inputs(
    grid: Grid, starts: Sequence[Cell], cost: npt.ArrayLike, speed_m_s: float
) -> tuple[FloatArray, list[Cell]]:
    work = np.asarray(cost, dtype=np.float64)
    if work.shape != (grid.rows, grid.cols):
        raise ValueError(
            f"cost must have the grid's shape {(grid.rows, grid.cols)}, got {work.shape}"
        )
    free_work = work[grid.free]
    if not np.all(np.isfinite(free_work)) or np.any(free_work < 0):
        raise ValueError("cost must be in [0, inf) seconds on every free cell")
    if not (math.isfinite(speed_m_s) and speed_m_s > 0):
        raise ValueError(f"speed_m_s must be in (0, inf), got {speed_m_s}")
    if len(starts) < 1:
        raise ValueError("starts must hold at least one robot start cell")
    cells: list[Cell] = []
    for i, s in enumerate(starts):
        r, c = int(s[0]), int(s[1])
        if not (0 <= r < grid.rows and 0 <= c < grid.cols):
            raise ValueError(
                f"starts[{i}] = {(r, c)} must be in [0, {grid.rows - 1}] x [0, {grid.cols - 1}]"
            )
        if not grid.free[r, c]:
            raise ValueError(f"starts[{i}] = {(r, c)} is not a free cell")
        cells.append((r, c))
    return np.where(grid.free, work, 0.0), cells


def lower_bound(
    grid: Grid,
    starts: Sequence[Cell],
    cost: npt.ArrayLike,
    *,
    speed_m_s: float = 0.25,
) -> float:
    """The makespan lower bound of the module docstring (seconds, estimated-time model)."""
    work, cells = _check_inputs(grid, starts, cost, speed_m_s)
    step_s = grid.cell_size / speed_m_s
    start_nodes = np.array([grid.node_of[r, c] for r, c in cells], dtype=np.int64)
    dist = grid.node_distances(start_nodes).astype(np.float64)
    return _lower_bound(grid, work[grid.free], start_nodes, dist, step_s)


def _lower_bound(
    grid: Grid, w: FloatArray, start_nodes: IntArray, dist: FloatArray, step_s: float
) -> float:
    comp = grid.components()[grid.free]
    return max(
        (
            _component_bound(
                np.flatnonzero(comp == k), w, np.flatnonzero(comp[start_nodes] == k), dist, step_s
            )
            for k in np.unique(comp[start_nodes])
        ),
        default=0.0,
    )


def _component_bound(
    members: IntArray, w: FloatArray, robots: IntArray, dist: FloatArray, step_s: float
) -> float:
    """The bound for one component (``dist``: steps from each robot's start, inf or -1 where
    unreachable — never inside a component holding that start)."""
    wk = w[members]
    mean = float(wk.sum()) / len(robots)
    m = min(step_s, float(wk.min()))
    far = float((m * dist[np.ix_(robots, members)].min(axis=0) + wk).max())
    return max(mean, far)


# -- the entry point ---------------------------------------------------------------------------
def partition(
    grid: Grid,
    starts: Sequence[Cell],
    cost: npt.ArrayLike,
    *,
    method: str = "default",
    dirt: npt.ArrayLike | None = None,
    seed: int = 0,
    speed_m_s: float = 0.25,
    extra_s: Sequence[float] | None = None,
    warm: Partition | None = None,
) -> Partition:
    """Split the reachable free cells of ``grid`` into one connected region per robot.

    ``starts[i]`` is robot i's (row, col) dock cell; ``cost`` is (rows, cols) seconds of work
    per cell. ``method="paper"`` balances ``dirt`` (default: ``cost``) with the paper's
    Algorithm 1 (see :mod:`planner.paper`); the default minimises the makespan. Free
    components holding no start are returned in ``unreachable``, never dropped silently.

    ``extra_s`` (default method only) adds known seconds to each robot's load while
    balancing — e.g. the overhead its tour showed over the estimate on a first pass; the
    reported ``times_s`` stay the plain estimate.

    ``warm`` (default method only): a partition of the same floor and starts to refine from,
    instead of the starting partitions of step 2 — what a second pass with new ``extra_s``
    needs, since the loads moved little. Ignored where it leaves some robot without a region.
    """
    extra = np.zeros(len(starts)) if extra_s is None else np.asarray(extra_s, dtype=np.float64)
    if extra.shape != (len(starts),) or not np.all(np.isfinite(extra)) or np.any(extra < 0):
        raise ValueError(f"extra_s must be {len(starts)} seconds in [0, inf), got {extra_s!r}")
    if warm is not None and (
        warm.labels.shape != (grid.rows, grid.cols) or warm.n_robots != len(starts)
    ):
        raise ValueError("warm must be a partition of the same grid and starts")
    return _partition(
        grid, starts, cost, method, dirt, seed, speed_m_s, extra, allow_blocks=True, warm=warm
    )


def _partition(
    grid: Grid,
    starts: Sequence[Cell],
    cost: npt.ArrayLike,
    method: str,
    dirt: npt.ArrayLike | None,
    seed: int,
    speed_m_s: float,
    extra: FloatArray,
    *,
    allow_blocks: bool,
    whole_blocks: bool = False,
    warm: Partition | None = None,
) -> Partition:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    work, cells = _check_inputs(grid, starts, cost, speed_m_s)
    if dirt is None:
        balance_on = work
    else:
        balance_on = np.asarray(dirt, dtype=np.float64)
        if balance_on.shape != (grid.rows, grid.cols):
            raise ValueError(
                f"dirt must have the grid's shape {(grid.rows, grid.cols)}, got {balance_on.shape}"
            )
        balance_on = np.where(grid.free, np.nan_to_num(balance_on, nan=0.0), 0.0)
        if np.any(balance_on < 0):
            raise ValueError("dirt must be in [0, inf) on every free cell")
    step_s = grid.cell_size / speed_m_s
    rng = np.random.default_rng(seed)
    w = work[grid.free]
    n = grid.n_free
    start_nodes = np.array([grid.node_of[r, c] for r, c in cells], dtype=np.int64)
    dist = grid.node_distances(start_nodes).astype(np.float64)
    dist[dist < 0] = np.inf
    comp = grid.components()[grid.free]
    nbr = neighbour_table(grid)
    owner = np.full(n, -1, dtype=np.int64)
    entry_nodes = np.full(len(cells), -1, dtype=np.int64)
    unreachable: list[IntArray] = []
    node_cells = grid.free_cells()
    # One random rank per cell breaks ties between equally near cells (the seed's only role).
    rank = rng.permutation(n)

    blocks = _block_mask(grid) if method == "default" and allow_blocks else None
    if blocks is not None and not _roomy(blocks, [(r // 2, c // 2) for r, c in cells]):
        blocks = None
    if blocks is not None:
        # The map is made of aligned 2x2 blocks (as 2x-upsampled benchmark maps are): regions
        # made of whole blocks admit a Spanning-Tree-Coverage tour of exactly N-1 moves, so
        # the estimate is met; and the block graph is 4x smaller.
        coarse = _partition_blocks(grid, blocks, cells, work, seed, speed_m_s, extra, warm)
        owner[:] = coarse[grid.free]
    for k in range(int(comp.max()) + 1 if n else 0):
        members = np.flatnonzero(comp == k)
        robots = np.flatnonzero(comp[start_nodes] == k)
        if len(robots) == 0:
            unreachable.append(node_cells[members])
            continue
        if blocks is not None:
            for i in robots:
                mine = members[owner[members] == i]
                if len(mine):
                    entry_nodes[i] = int(mine[np.lexsort((mine, dist[i, mine]))[0]])
            continue
        if method == "paper":
            from planner.paper import paper_regions

            regions = paper_regions(grid, nbr, members, balance_on[grid.free], len(robots))
            _assign_paper(regions, robots, dist, owner, entry_nodes)
        else:
            target = _component_bound(members, w, robots, dist, step_s) * (1 + _TOLERANCE)
            start = _warm_start(warm, grid, robots, members, dist, w, step_s, extra)
            _grow_and_refine(
                grid,
                members,
                robots,
                start_nodes,
                dist,
                w,
                nbr,
                rank,
                step_s,
                owner,
                entry_nodes,
                target,
                extra,
                whole_blocks,
                start,
            )

    labels = np.full((grid.rows, grid.cols), -1, dtype=np.int64)
    labels[grid.free] = owner
    times = np.zeros(len(cells))
    commute = np.zeros(len(cells))
    entries: list[Cell | None] = []
    for rob, e in enumerate(entry_nodes.tolist()):
        if e < 0:
            entries.append(None)
            continue
        entries.append((int(node_cells[e, 0]), int(node_cells[e, 1])))
        commute[rob] = step_s * float(dist[rob, e])
        times[rob] = commute[rob] + float(w[owner == rob].sum())
    lb = _lower_bound(grid, w, start_nodes, np.where(np.isfinite(dist), dist, -1.0), step_s)
    return Partition(
        labels=labels,
        entries=entries,
        times_s=times,
        commute_s=commute,
        lower_bound_s=lb,
        unreachable=unreachable,
        method=method,
    )


def _block_mask(grid: Grid) -> npt.NDArray[np.bool_] | None:
    """The coarse mask when every aligned 2x2 block is wholly free or wholly blocked."""
    if grid.rows < 2 or grid.cols < 2:
        return None
    rows, cols = grid.rows + grid.rows % 2, grid.cols + grid.cols % 2
    padded = np.zeros((rows, cols), dtype=bool)
    padded[: grid.rows, : grid.cols] = grid.free
    b = padded.reshape(rows // 2, 2, cols // 2, 2)
    full: npt.NDArray[np.bool_] = np.asarray(b.all(axis=(1, 3)))
    if not np.array_equal(full, b.any(axis=(1, 3))) or not full.any():
        return None
    return full


def _roomy(blocks: npt.NDArray[np.bool_], starts: list[Cell]) -> bool:
    """True when every block component holds at least ``_BLOCKS_PER_ROBOT`` blocks per robot
    starting in it, so that working in whole blocks costs little balance."""
    coarse = Grid(blocks)
    comp = coarse.components()
    sizes = np.bincount(comp[blocks])
    robots = np.bincount([int(comp[r, c]) for r, c in starts], minlength=len(sizes))
    return bool(np.all(sizes >= _BLOCKS_PER_ROBOT * robots))


def _partition_blocks(
    grid: Grid,
    blocks: npt.NDArray[np.bool_],
    cells: list[Cell],
    work: FloatArray,
    seed: int,
    speed_m_s: float,
    extra: FloatArray,
    warm: Partition | None = None,
) -> IntArray:
    """Partition the block grid (cost = the sum of a block's cells; a coarse step is two fine
    moves, which the doubled cell size already says) and return fine labels."""
    rows, cols = blocks.shape
    padded = np.zeros((rows * 2, cols * 2))
    padded[: grid.rows, : grid.cols] = work
    coarse_cost = padded.reshape(rows, 2, cols, 2).sum(axis=(1, 3))
    coarse = Grid(blocks, cell_size=2 * grid.cell_size)
    coarse_warm = None
    if warm is not None:
        # whole blocks: a block's top-left cell carries its label
        fine = np.full((rows * 2, cols * 2), -1, dtype=np.int64)
        fine[: grid.rows, : grid.cols] = warm.labels
        coarse_warm = Partition(
            labels=np.where(blocks, fine[::2, ::2], -1),
            entries=[None if e is None else (e[0] // 2, e[1] // 2) for e in warm.entries],
            times_s=warm.times_s,
            commute_s=warm.commute_s,
            lower_bound_s=warm.lower_bound_s,
        )
    # One level only: coarser blocks would make the balance too granular.
    part = _partition(
        coarse,
        [(r // 2, c // 2) for r, c in cells],
        coarse_cost,
        "default",
        None,
        seed,
        speed_m_s,
        extra,
        allow_blocks=False,
        whole_blocks=True,
        warm=coarse_warm,
    )
    fine = np.kron(part.labels, np.ones((2, 2), dtype=np.int64))[: grid.rows, : grid.cols]
    labels: IntArray = np.where(grid.free, fine, -1).astype(np.int64)
    return labels


def _assign_paper(
    regions: list[IntArray],
    robots: IntArray,
    dist: FloatArray,
    owner: IntArray,
    entry_nodes: IntArray,
) -> None:
    """Give the paper's regions to the robots minimising the total commute (the paper fixes
    the pairing by hand; an assignment is the neutral reading)."""
    from scipy.optimize import linear_sum_assignment

    commute = np.zeros((len(robots), len(regions)))
    for j, reg in enumerate(regions):
        if len(reg):
            commute[:, j] = dist[np.ix_(robots, reg)].min(axis=1)
    rows, cols = linear_sum_assignment(commute)
    for a, j in zip(rows, cols, strict=True):
        i = int(robots[a])
        reg = regions[j]
        if len(reg) == 0:
            continue
        owner[reg] = i
        entry_nodes[i] = int(reg[int(np.argmin(dist[i, reg]))])


# -- default method ----------------------------------------------------------------------------
def _warm_start(
    warm: Partition | None,
    grid: Grid,
    robots: IntArray,
    members: IntArray,
    dist: FloatArray,
    w: FloatArray,
    step_s: float,
    extra: FloatArray,
) -> tuple[IntArray, FloatArray, IntArray] | None:
    """The owner, load and entry arrays of ``warm`` on this component, or None where it has
    none to give (no warm partition, or a robot of the component without a region)."""
    if warm is None:
        return None
    owner = warm.labels[grid.free].astype(np.int64)
    entry = np.full(len(warm.entries), -1, dtype=np.int64)
    for i in robots.tolist():
        e = warm.entries[i]
        if e is None or not grid.free[e] or owner[grid.node_of[e]] != i:
            return None
        entry[i] = int(grid.node_of[e])
    if not np.all(np.isin(owner[members], robots)):
        return None
    load = np.zeros(len(warm.entries))
    for i in robots.tolist():
        load[i] = step_s * float(dist[i, entry[i]]) + float(extra[i]) + float(w[owner == i].sum())
    return owner, load, entry
