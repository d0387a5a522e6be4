"""Plans the edge passes of a region: walks along its walls and obstacles with them on the
robot's right, where the side brush is.

A tour drives each cell once, in whatever direction its lane runs, so along a wall the side
brush (front right on a Create 2) faces the wall only where the lane happens to run with the
wall on its right.  The band next to a wall is floor the inlet never reaches (the robot's
body is wider than the inlet), so only the side brush cleans it, and only from that side.

:func:`brushed_sides` finds the wall sides a path sweeps; :func:`edge_walk` traces the
boundary of a region's cells with the right-hand rule (the wall-follower's rule: turn right
if you can, else straight, else left, else back) from every wall side it must sweep, keeps each contour's stretch from its first to its last such side (the rest runs
along other robots' cells, not walls) and joins the stretches by shortest paths, nearest
first.  A wall side is a cell's edge towards a cell that is not free (a wall, a machine, a
no-go zone, the map's edge); edges towards free cells of other regions are not walls.

:func:`walk_first` is how planner.plan uses it: the walk from the robot's start first, then
a tour of only the region's cells the walk did not pass, so its time counts in the robot's.
A walk appended after a full tour drives every wall cell twice (once in its lane, once along
its wall); walked first, the wall cells are done and the tour leaves them out.  On the
factory's arm (c) (docs/results.md §3) the appended walk cost 86 s of 411 for the same dirt
the walk first leaves in 343 s.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from planner.grid import Grid

Cell = tuple[int, int]
Dir = tuple[int, int]  # (d_row, d_col): rows count down, so north is (-1, 0)
# A wall side: the cell and the direction from it to the wall.
Side = tuple[Cell, Dir]
DIRS: tuple[Dir, ...] = ((-1, 0), (0, 1), (1, 0), (0, -1))


def right_of(d: Dir) -> Dir:
    """The direction on the right of heading ``d`` (clockwise, rows counting down)."""
    return (d[1], -d[0])


def left_of(d: Dir) -> Dir:
    return (-d[1], d[0])


def _free(grid: Grid, r: int, c: int) -> bool:
    return 0 <= r < grid.rows and 0 <= c < grid.cols and bool(grid.free[r, c])


def wall_sides(grid: Grid, cells: npt.NDArray[np.bool_]) -> set[Side]:
    """Every (cell, direction) of ``cells`` whose 4-neighbour that way is not free."""
    out: set[Side] = set()
    for r, c in np.argwhere(cells & grid.free):
        for d in DIRS:
            if not _free(grid, int(r) + d[0], int(c) + d[1]):
                out.add(((int(r), int(c)), d))
    return out


def brushable_sides(grid: Grid, region: npt.NDArray[np.bool_]) -> set[Side]:
    """The wall sides of ``region`` a robot moving through its cells can have on its right:
    all but a dead end's far face (met head on, then turned from) and a lone cell's."""
    region = np.asarray(region, dtype=bool) & grid.free
    rows, cols = region.shape
    out: set[Side] = set()
    for (r, c), n in wall_sides(grid, region):
        nb = [
            d
            for d in DIRS
            if 0 <= r + d[0] < rows and 0 <= c + d[1] < cols and region[r + d[0], c + d[1]]
        ]
        if nb and nb != [(-n[0], -n[1])]:
            out.add(((r, c), n))
    return out


def brushed_sides(grid: Grid, path: Sequence[Cell]) -> set[Side]:
    """The wall sides ``path`` drives past with the wall on its right: a step from a cell
    and the step into one, heading ``d``, sweep the wall at ``right_of(d)`` of that cell."""
    out: set[Side] = set()
    for a, b in itertools.pairwise(path):
        d = (b[0] - a[0], b[1] - a[1])
        if d not in DIRS:
            continue
        n = right_of(d)
        for cell in (a, b):
            if not _free(grid, cell[0] + n[0], cell[1] + n[1]):
                out.add((cell, n))
    return out


def _contour(
    cells: npt.NDArray[np.bool_], start: Cell, heading: Dir
) -> tuple[list[tuple[Cell, Dir]], tuple[Cell, Dir] | None]:
    """The right-hand walk over ``cells`` from ``start`` heading ``heading`` (the wall on its
    right) until it would repeat a state: the (cell, heading) of every step, and the state it
    would repeat (None for a lone cell).  The walk is deterministic, so from a repeated state
    on it only goes round again; it is a closed loop when that state is the first."""
    rows, cols = cells.shape

    def inside(r: int, c: int) -> bool:
        return 0 <= r < rows and 0 <= c < cols and bool(cells[r, c])

    states: list[tuple[Cell, Dir]] = [(start, heading)]
    seen = {(start, heading)}
    cell, d = start, heading
    while True:
        for turn in (right_of(d), d, left_of(d), (-d[0], -d[1])):
            nxt = (cell[0] + turn[0], cell[1] + turn[1])
            if inside(*nxt):
                cell, d = nxt, turn
                break
        else:
            return states, None  # a lone cell: nowhere to go
        if (cell, d) in seen:  # at most 4 states a cell: the loop ends
            return states, (cell, d)
        seen.add((cell, d))
        states.append((cell, d))


def _walls_passed(grid: Grid, cell: Cell, arrive: Dir, leave: Dir) -> list[Side]:
    """The wall sides of ``cell`` on the robot's right while it arrives heading ``arrive``
    and leaves heading ``leave`` (both sides when it turns there)."""
    out = []
    for h in (arrive, leave):
        n = right_of(h)
        if not _free(grid, cell[0] + n[0], cell[1] + n[1]):
            out.append((cell, n))
    return out


def edge_walk(
    grid: Grid,
    region: npt.NDArray[np.bool_],
    start: Cell,
) -> list[Cell]:
    """A walk from ``start`` over the region's cells that drives past every wall side of the
    region (of :func:`brushable_sides`) with the wall on its right (module docstring);
    ``[start]`` when there is none.  Consecutive cells are 4-neighbours; the joins between contours may cross
    free cells outside the region."""
    region = np.asarray(region, dtype=bool) & grid.free
    todo = brushable_sides(grid, region)
    stretches: list[list[Cell]] = []
    while todo:
        cell, n = min(todo)  # the first in (row, col) order: deterministic
        states, again = _contour(region, cell, left_of(n))
        k = len(states)
        closed = again == states[0]
        hits: list[int] = []
        covered: set[Side] = set()
        for i, (c, arrive) in enumerate(states):
            leave = states[i + 1][1] if i + 1 < k else (arrive if again is None else again[1])
            sides = _walls_passed(grid, c, arrive, leave)
            if any(s in todo for s in sides):
                hits.append(i)
            covered.update(sides)
        # Also the starting side itself (a lone cell has no step to pass it on).
        covered.add((cell, n))
        todo -= covered
        if not hits:
            stretches.append([cell])
            continue
        # Each stretch starts one step before its first wanted side and ends one step past
        # its last: a side is on the right as the robot arrives in its cell, or leaves it,
        # heading the walk's way, not the way a join happens to come in or go on.
        if not closed:
            cells = [c for c, _ in states] + ([again[0]] if again is not None else [])
            lead: list[Cell] = []
            if hits[0] == 0:
                behind = (cell[0] - states[0][1][0], cell[1] - states[0][1][1])
                lead = [behind] if _free(grid, *behind) else []
            stretches.append(lead + cells[max(hits[0] - 1, 0) : hits[-1] + 2])
            continue
        # Cut the loop at its longest run without a wanted wall side.
        gaps = [(hits[(j + 1) % len(hits)] - hits[j]) % k or k for j in range(len(hits))]
        j = int(np.argmax(gaps))
        first = hits[(j + 1) % len(hits)]
        span = (hits[j] - first) % k
        stretches.append([states[(first - 1 + t) % k][0] for t in range(min(span + 3, k + 2))])
    walk: list[Cell] = [start]
    while stretches:
        here = walk[-1]
        dist = grid.bfs(here)
        far = 1 << 30  # unreachable from here
        steps = [int(dist[s[0]]) if dist[s[0]] >= 0 else far for s in stretches]
        best = int(np.argmin(steps))
        s = stretches.pop(best)
        if steps[best] >= far:
            continue  # not reachable from here (another component)
        walk.extend(grid.shortest_path(here, s[0])[1:])
        for c in s[1:]:
            if c != walk[-1]:
                walk.append(c)
    return walk


def walk_first(
    grid: Grid,
    region: npt.NDArray[np.bool_],
    start: Cell,
    again: npt.NDArray[np.bool_] | None = None,
) -> tuple[list[Cell], npt.NDArray[np.bool_]]:
    """The region's edge walk from ``start`` (:func:`edge_walk`) and the region's cells it
    does not pass, for a tour from the walk's last cell (module docstring).

    Every cell the walk drives through is passed under the head, its joins' cells too, so
    none of them needs the tour; a cell the walk passes with no wall beside it is one the
    tour would only have driven through again.  Except the cells of ``again``: where the
    walk drives a cell off its centre, hugging the wall, part of the cell's floor stays out
    of the inlet's reach (controller/mapping/sweep.py), and those cells stay in the tour.
    """
    walk = edge_walk(grid, region, start)
    rest = np.asarray(region, dtype=bool) & grid.free
    keep = rest & np.asarray(again, dtype=bool) if again is not None else None
    for c in walk:
        rest[c] = False
    if keep is not None:
        rest |= keep
    return walk, rest
