"""The whole pipeline for a fleet — expected dirt → dwell → partition → tours —
and the ``Plan`` value it returns, with its JSON form.

Time of a robot: ``moves * cell_size / speed_m_s + turns * turn_s + sum(dwell)``, where
moves counts every step of its path (commute from the start cell included), turns every
change of direction along it (``turn_s``, what a 90° turn costs the robot over driving
straight on, is the controller's to measure; 0 by default), and each region cell dwells
once, at its first visit. The makespan is the largest robot time. The partition balances an estimate
that assumes a tour of N-1 moves; where a tour needs more (dead ends, odd corners), each
robot's measured overhead is fed back as extra load (up to ``_OVERHEAD_PASSES`` times, while
each pass lowers the makespan and the makespan is more than ``_CLOSE`` times the lower bound)
and the best plan kept. A pass refines the previous pass's
partition with the new loads (cheap: a few moves, and only regions that changed are toured
again); where an overhead exceeds ``_OVERHEAD_FRESH`` of the makespan the first pass also
partitions afresh, since a refinement keeps the shapes the tours pay for.

Lower bound (``lower_bound_s``), per free component k with r_k robots and the M_k cells to
clean there (D_k their total dwell, S_k the distinct start cells among them), the max of

* ``(step_s * (M_k - |S_k| + B_k) + D_k) / r_k``: a move reaches at most one new cell, a start
  cell is cleaned without moving, so the fleet makes at least M_k - |S_k| first visits; B_k
  counts moves that cannot be first visits: over a bridge of the free graph whose far side
  holds cells to clean but no start, someone walks in and, unless a path ends beyond it,
  back out (dead-end corridors, one-door rooms). Ends save at most what r_k root-to-leaf
  chains of the bridge forest cover (see ``_chain_savings``);
* the same beyond t steps: with F_t the cells farther than t steps from every start, every
  robot that works there first walks t steps, so ``step_s * t + (step_s * (|F_t| + B_t) +
  D(F_t)) / r_k`` for t >= 1, B_t the bridges whose near end is at least t steps out;
* ``max_c min_i (step_s * d(start_i, c) + dwell_c)``: someone walks to the cell farthest from
  every start and cleans it.

* the commute bound of :mod:`planner.bounds` (release times and a flow test), which counts
  that robots crowded together must walk before they can take cells no nearer robot takes;
  computed on floors whose flow network is small enough (``planner.bounds.MAX_ARCS``).

Each holds for every assignment of cells to robots and every walk, connected or not (a test
checks it against the exhaustive optimum on small maps), so makespan / lower bound is an
honest distance from optimal. Beyond the bridges it still assumes every cell can be reached
by a first visit, so on ragged floor plans part of the remaining gap may be unavoidable.

The JSON form (``Plan.to_json`` / ``Plan.from_json``): every key, its type and how it is read
back are in docs/plan-schema.md, which tests/planner/test_plan_schema.py holds to this code.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from planner.balance import balance, working
from planner.bounds import release_lower_bound
from planner.dwell import DEFAULT_SPEED_M_S, PAPER_DWELL, DwellTable
from planner.edges import walk_first
from planner.grid import Grid
from planner.partition import METHODS, IntArray, Partition, neighbour_table, partition
from planner.tour import Method as TourMethod
from planner.tour import path_turns, tour

Cell = tuple[int, int]
SCHEMA = "cleanfleet.plan/1"
# A second partition pass runs when some robot's tour overhead exceeds this share of the
# makespan.
_OVERHEAD_REPLAN = 0.01
# Partition passes fed with tour overheads at most, each refining the previous one's partition
# and kept only while it lowers the makespan (the passes stop at the first that does not).
_OVERHEAD_PASSES = 3
# Where some robot's tour overhead exceeds this share of the makespan, the first pass also
# partitions afresh (with the overheads as extra load) and keeps the better of the two.
_OVERHEAD_FRESH = 0.05
# No further pass once the makespan is within this factor of the lower bound: a pass could
# gain at most that much, and each costs a partition and tours (on 10k cells, a third of the
# plan's CPU).
_CLOSE = 1.02


@dataclass(frozen=True)
class RobotPlan:
    """One robot's share: its region and the ordered path with a dwell per waypoint."""

    name: str
    start: Cell
    entry: Cell | None
    region: tuple[Cell, ...]
    path: tuple[Cell, ...]
    dwell_s: tuple[float, ...]  # aligned with path
    time_s: float
    estimate_s: float  # the partition's estimate (a lower bound on time_s for the region)
    distance_m: float
    turns: int

    @property
    def moves(self) -> int:
        return max(len(self.path) - 1, 0)


@dataclass(frozen=True)
class Plan:
    """A fleet plan; the module docstring gives the time model, docs/plan-schema.md the JSON."""

    grid: Grid
    speed_m_s: float
    robots: tuple[RobotPlan, ...]
    lower_bound_s: float
    method: str = "default"
    seed: int = 0
    dwell_table: DwellTable = field(default_factory=DwellTable)
    unreachable: tuple[tuple[Cell, ...], ...] = ()
    turn_s: float = 0.0  # seconds a turn adds to a robot's time (module docstring)

    @property
    def makespan_s(self) -> float:
        return max((r.time_s for r in self.robots), default=0.0)

    @property
    def step_s(self) -> float:
        return self.grid.cell_size / self.speed_m_s

    def balance(self) -> dict[str, float]:
        """How even the robots' times are, over the robots that can usefully take work
        (:func:`planner.balance.working`; the keys are in docs/plan-schema.md)."""
        return balance(self.grid, self.robots, self.step_s)

    def working(self) -> tuple[int, ...]:
        """The robots (indices) the balance counts (:func:`planner.balance.working`)."""
        return working(self.grid, self.robots, self.step_s)

    def labels(self) -> npt.NDArray[np.int64]:
        """(rows, cols) robot index per region cell, -1 elsewhere."""
        out = np.full((self.grid.rows, self.grid.cols), -1, dtype=np.int64)
        for i, r in enumerate(self.robots):
            if r.region:
                cells = np.asarray(r.region, dtype=np.int64)
                out[cells[:, 0], cells[:, 1]] = i
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "method": self.method,
            "seed": self.seed,
            "grid": {
                "rows": self.grid.rows,
                "cols": self.grid.cols,
                "cell_size_m": self.grid.cell_size,
                "origin": list(self.grid.origin),
                "free": self.grid.to_strings(),
                "speed_m_s": self.speed_m_s,
                "turn_s": self.turn_s,
            },
            "dwell_table": self.dwell_table.to_dict(),
            "robots": [
                {
                    "name": r.name,
                    "start": list(r.start),
                    "entry": None if r.entry is None else list(r.entry),
                    "region": [list(c) for c in r.region],
                    "path": [
                        {"cell": list(c), "dwell_s": d}
                        for c, d in zip(r.path, r.dwell_s, strict=True)
                    ],
                    "time_s": r.time_s,
                    "estimate_s": r.estimate_s,
                    "distance_m": r.distance_m,
                    "moves": r.moves,
                    "turns": r.turns,
                }
                for r in self.robots
            ],
            "makespan_s": self.makespan_s,
            "lower_bound_s": self.lower_bound_s,
            "balance": self.balance(),
            "unreachable": [[list(c) for c in comp] for comp in self.unreachable],
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Plan:
        """Inverse of :meth:`to_json` (derived fields — makespan, balance, moves — are
        recomputed, so a hand-edited file cannot disagree with itself)."""
        if d.get("schema", SCHEMA) != SCHEMA:
            raise ValueError(f"schema must be {SCHEMA!r}, got {d.get('schema')!r}")
        g = d["grid"]
        grid = Grid.from_strings(
            list(g["free"]),
            cell_size=float(g["cell_size_m"]),
            origin=tuple(g.get("origin", (0.0, 0.0))),
        )
        if (grid.rows, grid.cols) != (int(g["rows"]), int(g["cols"])):
            raise ValueError("grid rows/cols disagree with the free strings")
        table = d.get("dwell_table")
        dwell = (
            DwellTable(tuple(table["edges"]), tuple(table["seconds"])) if table else DwellTable()
        )
        robots = tuple(
            RobotPlan(
                name=str(r["name"]),
                start=_cell(r["start"]),
                entry=None if r.get("entry") is None else _cell(r["entry"]),
                region=tuple(_cell(c) for c in r["region"]),
                path=tuple(_cell(p["cell"]) for p in r["path"]),
                dwell_s=tuple(float(p["dwell_s"]) for p in r["path"]),
                time_s=float(r["time_s"]),
                estimate_s=float(r.get("estimate_s", r["time_s"])),
                distance_m=float(r.get("distance_m", 0.0)),
                turns=int(r.get("turns", 0)),
            )
            for r in d["robots"]
        )
        return cls(
            grid=grid,
            speed_m_s=float(g["speed_m_s"]),
            robots=robots,
            lower_bound_s=float(d["lower_bound_s"]),
            method=str(d.get("method", "default")),
            seed=int(d.get("seed", 0)),
            dwell_table=dwell,
            unreachable=tuple(tuple(_cell(c) for c in comp) for comp in d.get("unreachable", [])),
            turn_s=float(g.get("turn_s", 0.0)),
        )


def _cell(v: Sequence[Any]) -> Cell:
    if len(v) != 2:
        raise ValueError(f"a cell must be [row, col], got {v!r}")
    return (int(v[0]), int(v[1]))


# -- the pipeline ------------------------------------------------------------------------------
def plan(
    grid: Grid,
    expected_dirt: npt.ArrayLike,
    starts: Sequence[Cell],
    *,
    names: Sequence[str] | None = None,
    method: str = "default",
    speed_m_s: float = DEFAULT_SPEED_M_S,
    dwell_table: DwellTable | None = None,
    seed: int = 0,
    turn_s: float = 0.0,
    edges: bool = False,
    again: npt.ArrayLike | None = None,
) -> Plan:
    """Plan the cleaning of every reachable free cell by the robots at ``starts``."""
    return plan_remaining(
        grid,
        expected_dirt,
        grid.free,
        starts,
        names=names,
        method=method,
        speed_m_s=speed_m_s,
        dwell_table=dwell_table,
        seed=seed,
        turn_s=turn_s,
        edges=edges,
        again=again,
    )


def plan_remaining(
    grid: Grid,
    expected_dirt: npt.ArrayLike,
    remaining_mask: npt.ArrayLike,
    starts: Sequence[Cell],
    *,
    names: Sequence[str] | None = None,
    method: str = "default",
    speed_m_s: float = DEFAULT_SPEED_M_S,
    dwell_table: DwellTable | None = None,
    seed: int = 0,
    turn_s: float = 0.0,
    edges: bool = False,
    again: npt.ArrayLike | None = None,
) -> Plan:
    """Plan only the cells of ``remaining_mask`` (e.g. what is left when a robot faults).

    Robots may cross cells already done; those cost nothing in the partition, so the regions
    balance the remaining work, and each path visits only its region's remaining cells.

    ``edges`` starts each robot's path with an edge pass (planner.edges.walk_first): past
    every wall side of its region with the wall on the robot's right, where the side brush
    is, and then tours only the cells the pass did not drive through.  Its moves
    and turns count in the robot's time, and so in the overhead fed back to the partition
    (module docstring), which balances the regions with it.  (Weighing the wall cells more in
    the partition's cost instead starved robots on random floors: the partition's block pass
    does not take uneven cells well.)  ``again`` (a mask of the grid's shape) are the cells the
    edge pass leaves partly unswept: their tours drive them a second time.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not (math.isfinite(speed_m_s) and speed_m_s > 0):
        raise ValueError(f"speed_m_s must be in (0, inf), got {speed_m_s}")
    if not (math.isfinite(turn_s) and turn_s >= 0):
        raise ValueError(f"turn_s must be in [0, inf) seconds, got {turn_s}")
    shape = (grid.rows, grid.cols)
    dirt = np.asarray(expected_dirt, dtype=np.float64)
    if dirt.shape != shape:
        raise ValueError(f"expected_dirt must have the grid's shape {shape}, got {dirt.shape}")
    must = np.asarray(remaining_mask, dtype=bool)
    if must.shape != shape:
        raise ValueError(f"remaining_mask must have the grid's shape {shape}, got {must.shape}")
    must = must & grid.free
    twice = None
    if again is not None:
        twice = np.asarray(again, dtype=bool)
        if twice.shape != shape:
            raise ValueError(f"again must have the grid's shape {shape}, got {twice.shape}")
    if names is None:
        names = [f"robot{i}" for i in range(len(starts))]
    names = [str(n) for n in names]
    if len(names) != len(starts):
        raise ValueError(f"names must have one entry per start ({len(starts)}), got {len(names)}")
    if len(set(names)) != len(names):
        raise ValueError("names must be unique")
    table = dwell_table if dwell_table is not None else PAPER_DWELL
    step_s = grid.cell_size / speed_m_s
    dwell = np.where(must, table.dwell_seconds(np.where(grid.free, dirt, 0.0)), 0.0)
    cost = np.where(must, step_s + dwell, 0.0)

    toured: dict[tuple[int, bytes, Cell | None], RobotPlan] = {}

    def robot_plan(part: Partition, i: int) -> RobotPlan:
        # A region the previous pass already toured (same cells, same entry) is not toured
        # again: a warm-started pass changes only the regions its refinement moved.
        key = (i, np.packbits(part.labels == i).tobytes(), part.entries[i])
        if key not in toured:
            toured[key] = _robot_plan(
                grid,
                part,
                i,
                names[i],
                starts[i],
                must,
                dwell,
                step_s,
                turn_s,
                method,
                seed,
                edges,
                twice,
            )
        return toured[key]

    def attempt(
        extra: npt.NDArray[np.float64] | None, warm: Partition | None = None
    ) -> tuple[Partition, tuple[RobotPlan, ...]]:
        part = partition(
            grid,
            starts,
            cost,
            method=method,
            dirt=np.where(must, np.nan_to_num(dirt, nan=0.0), 0.0),
            seed=seed,
            speed_m_s=speed_m_s,
            extra_s=None if extra is None else extra.tolist(),
            warm=warm,
        )
        return part, tuple(robot_plan(part, i) for i in range(len(starts)))

    part, robots = attempt(None)
    bound_s = release_lower_bound(
        grid, starts, must, dwell, step_s, plan_lower_bound(grid, starts, must, dwell, step_s)
    )
    if method == "default" and len(starts) > 1:
        # Tours can need more moves than the estimate's N-1 (dead ends, odd corners), and
        # the turns cost time the estimate does not count: feed each robot's measured
        # overhead back as extra load, keep the best plan. The overhead belongs to the
        # region toured, so each pass feeds back what its own tours showed. A pass refines
        # the previous one's partition (the loads moved by the overheads only), not a new one.
        # Where the overhead is large the regions' shapes are what the tours pay for, which
        # a refinement of them keeps: the first pass then also partitions afresh.
        makespan = max(r.time_s for r in robots)
        tried, tried_part = robots, part
        for n_pass in range(_OVERHEAD_PASSES):
            overhead = np.array(
                [max(0.0, r.time_s - (r.estimate_s - step_s)) if r.region else 0.0 for r in tried]
            )
            if overhead.max() <= _OVERHEAD_REPLAN * makespan or makespan <= _CLOSE * bound_s:
                break
            warm_part, warm_robots = attempt(overhead, warm=tried_part)
            tried_part, tried = warm_part, warm_robots
            if n_pass == 0 and overhead.max() > _OVERHEAD_FRESH * makespan:
                fresh_part, fresh = attempt(overhead)
                if max(r.time_s for r in fresh) < max(r.time_s for r in warm_robots):
                    tried_part, tried = fresh_part, fresh
            if max(r.time_s for r in tried) >= makespan:
                break  # the tours did not follow the rebalance: further passes chase noise
            part, robots = tried_part, tried
            makespan = max(r.time_s for r in robots)
    unreachable = tuple(
        tuple((int(r), int(c)) for r, c in comp if must[r, c])
        for comp in part.unreachable
        if must[comp[:, 0], comp[:, 1]].any()
    )
    return Plan(
        grid=grid,
        speed_m_s=float(speed_m_s),
        robots=robots,
        lower_bound_s=bound_s,
        method=method,
        seed=seed,
        dwell_table=table,
        unreachable=unreachable,
        turn_s=float(turn_s),
    )


def _robot_plan(
    grid: Grid,
    part: Partition,
    i: int,
    name: str,
    start: Cell,
    must: npt.NDArray[np.bool_],
    dwell: npt.NDArray[np.float64],
    step_s: float,
    turn_s: float,
    method: str,
    seed: int,
    edges: bool = False,
    again: npt.NDArray[np.bool_] | None = None,
) -> RobotPlan:
    start = (int(start[0]), int(start[1]))
    mine = (part.labels == i) & must
    region_cells = np.argwhere(mine)
    how: TourMethod = "paper" if method == "paper" else "default"
    if edges and len(region_cells):
        # The walls first, then the rest (planner.edges.walk_first).
        walk, rest = walk_first(grid, mine, start, again)
        path = (
            [*walk, *tour(grid, rest, walk[-1], method=how, seed=seed)[1:]] if rest.any() else walk
        )
    else:
        path = tour(grid, region_cells, start, method=how, seed=seed)
    # Each region cell dwells at its first visit only (vectorised: a region of 10k cells
    # costs this loop 30 ms in Python).
    at = np.asarray(path, dtype=np.int64).reshape(-1, 2)
    first = np.zeros(len(at), dtype=bool)
    first[np.unique(at[:, 0] * grid.cols + at[:, 1], return_index=True)[1]] = True
    take = first & mine[at[:, 0], at[:, 1]]
    dwells: list[float] = np.where(take, dwell[at[:, 0], at[:, 1]], 0.0).tolist()
    moves = max(len(path) - 1, 0)
    turns = path_turns(path)
    return RobotPlan(
        name=name,
        start=start,
        entry=part.entries[i],
        region=tuple((r, c) for r, c in region_cells.tolist()),
        path=tuple(path),
        dwell_s=tuple(dwells),
        time_s=moves * step_s + turns * turn_s + float(sum(dwells)),
        estimate_s=float(part.times_s[i]),
        distance_m=moves * grid.cell_size,
        turns=turns,
    )


def plan_lower_bound(
    grid: Grid,
    starts: Sequence[Cell],
    must: npt.NDArray[np.bool_],
    dwell: npt.NDArray[np.float64],
    step_s: float,
) -> float:
    """The makespan lower bound of the module docstring, in seconds."""
    start_nodes = np.array([grid.node_of[int(r), int(c)] for r, c in starts], dtype=np.int64)
    comp = grid.components()[grid.free]
    must_n = must[grid.free]
    dwell_n = dwell[grid.free]
    dist = grid.node_distances(start_nodes).astype(np.float64)
    bridges = _dead_end_bridges(grid, must_n, start_nodes)
    best = 0.0
    for k in np.unique(comp[start_nodes]):
        robots = np.flatnonzero(comp[start_nodes] == k)
        cells = np.flatnonzero((comp == k) & must_n)
        if len(cells) == 0:
            continue
        r_k = len(robots)
        dmin = dist[np.ix_(robots, cells)].min(axis=0)
        best = max(best, float((step_s * dmin + dwell_n[cells]).max()))
        mine = bridges.component == k
        near = dist[np.ix_(robots, bridges.near[mine])].min(axis=0)
        forced = bridges.forced[mine]
        saved = _chain_savings(bridges.parent, np.flatnonzero(mine), r_k)
        on_start = len({int(s) for s in start_nodes[robots] if must_n[s]})
        revisits = max(int(forced.sum()) - saved, 0)
        mean = step_s * (len(cells) - on_start + revisits) + float(dwell_n[cells].sum())
        best = max(best, mean / r_k)
        # Beyond t steps, for every t at once: counts of what lies farther out, by sorting.
        t = np.arange(1, int(dmin.max()), dtype=np.float64)
        if len(t) == 0:
            continue
        by_d = np.argsort(dmin, kind="stable")
        d_sorted = dmin[by_d]
        tail_dwell = np.concatenate([np.cumsum(dwell_n[cells][by_d][::-1])[::-1], [0.0]])
        first_beyond = np.searchsorted(d_sorted, t, side="right")
        n_beyond = len(cells) - first_beyond
        near_sorted = np.sort(near)
        tail_forced = np.concatenate([np.cumsum(forced[np.argsort(near)][::-1])[::-1], [0]])
        far_forced = tail_forced[np.searchsorted(near_sorted, t, side="left")]
        revisits_t = np.maximum(far_forced - saved, 0)
        beyond = step_s * t + (step_s * (n_beyond + revisits_t) + tail_dwell[first_beyond]) / r_k
        best = max(best, float(beyond.max()))
    return best


@dataclass(frozen=True)
class _Bridges:
    """Bridges of the free graph whose far side holds cells to clean and no start (so every
    robot going there comes back over the bridge, unless its path ends there): per bridge its
    far-side cell ``node``, near-side cell ``near``, component, the moves it forces that are
    not first visits (``forced``: the move back, plus the move in when ``node`` is not to be
    cleaned) and the nearest such bridge between it and the starts (``parent``, -1: none)."""

    node: IntArray
    near: IntArray
    component: IntArray
    forced: IntArray
    parent: IntArray


def _dead_end_bridges(grid: Grid, must_n: npt.NDArray[np.bool_], start_nodes: IntArray) -> _Bridges:
    nbr = neighbour_table(grid)
    n = grid.n_free
    comp = grid.components()[grid.free].tolist()
    nb_list = [[v for v in row if v >= 0] for row in nbr.tolist()]
    tin = [-1] * n
    low = [0] * n
    par = [-1] * n
    sub_start = [0] * n
    sub_must = [int(m) for m in must_n.tolist()]
    for s in start_nodes.tolist():
        sub_start[int(s)] += 1
    preorder: list[int] = []
    next_nb = [0] * n  # per node, the next neighbour the depth-first search looks at
    timer = 0
    # Depth-first from one start per component, so the side of a tree edge away from the
    # root is the subtree below it: start-free iff the subtree holds no start.
    for root in dict.fromkeys(int(s) for s in start_nodes.tolist()):
        if tin[root] >= 0:
            continue
        tin[root] = low[root] = timer
        timer += 1
        preorder.append(root)
        stack = [root]
        while stack:
            u = stack[-1]
            nbs = nb_list[u]
            i = next_nb[u]
            if i < len(nbs):
                next_nb[u] = i + 1
                v = nbs[i]
                if tin[v] < 0:
                    par[v] = u
                    tin[v] = low[v] = timer
                    timer += 1
                    preorder.append(v)
                    stack.append(v)
                elif v != par[u] and tin[v] < low[u]:
                    low[u] = tin[v]
                continue
            stack.pop()
            p = par[u]
            if p >= 0:
                low[p] = min(low[p], low[u])
                sub_start[p] += sub_start[u]
                sub_must[p] += sub_must[u]
    counted = [
        par[v] >= 0 and low[v] > tin[par[v]] and sub_start[v] == 0 and sub_must[v] > 0
        for v in range(n)
    ]
    nearest = [-1] * n  # the deepest counted bridge (by far-side node) at or above each node
    for v in preorder:
        p = par[v]
        nearest[v] = v if counted[v] else (nearest[p] if p >= 0 else -1)
    nodes = [v for v in preorder if counted[v]]
    index = {v: i for i, v in enumerate(nodes)}
    return _Bridges(
        node=np.array(nodes, dtype=np.int64),
        near=np.array([par[v] for v in nodes], dtype=np.int64),
        component=np.array([comp[v] for v in nodes], dtype=np.int64),
        forced=np.array([2 - int(must_n[v]) for v in nodes], dtype=np.int64),
        parent=np.array([index.get(nearest[par[v]], -1) for v in nodes], dtype=np.int64),
    )


def _chain_savings(parent: IntArray, selected: IntArray, n_robots: int) -> int:
    """The most bridge returns ``n_robots`` path ends can save among the ``selected`` bridges
    (one whole component's, in preorder: parents first). An end beyond a chain of bridges
    saves each one's move back, so the ends save at most the bridges covered by ``n_robots``
    root-to-leaf chains of the bridge forest: the ``n_robots`` longest paths of its long-path
    decomposition."""
    m = len(selected)
    if m == 0:
        return 0
    local = {int(g): i for i, g in enumerate(selected.tolist())}
    par = [local.get(int(p), -1) for p in parent[selected].tolist()]
    height = [1] * m
    tallest = [-1] * m
    for i in range(m - 1, -1, -1):
        p = par[i]
        if p >= 0 and height[i] + 1 > height[p]:
            height[p] = height[i] + 1
            tallest[p] = i
    heads = sorted(
        (height[i] for i in range(m) if par[i] < 0 or tallest[par[i]] != i), reverse=True
    )
    return int(sum(heads[:n_robots]))


def replan(
    current: Plan,
    expected_dirt: npt.ArrayLike,
    done: npt.ArrayLike,
    positions: Mapping[str, Cell],
    *,
    failed: Sequence[str] = (),
    seed: int | None = None,
) -> Plan:
    """Re-plan what is not ``done`` among the robots still running (``positions``: name →
    current cell of each survivor; ``failed`` names are dropped even if given a position)."""
    names = [r.name for r in current.robots if r.name in positions and r.name not in failed]
    unknown = set(positions) - {r.name for r in current.robots}
    if unknown:
        raise ValueError(f"positions names robots not in the plan: {sorted(unknown)}")
    if not names:
        raise ValueError("positions must hold at least one surviving robot")
    remaining = current.grid.free & ~np.asarray(done, dtype=bool)
    return plan_remaining(
        current.grid,
        expected_dirt,
        remaining,
        [positions[n] for n in names],
        names=names,
        method=current.method,
        speed_m_s=current.speed_m_s,
        dwell_table=current.dwell_table,
        seed=current.seed if seed is None else seed,
        turn_s=current.turn_s,
    )
