"""Builds floors nobody tuned the planner on: rooms behind doors, desk islands, shelf rows,
benches with one-row strips, wall pockets, and starts placed anywhere (clustered, in a pocket).

A floor is a free mask on 0.3 m cells with the outer wall blocked. ``office()`` is the fixed
office-like floor of the planner tests; ``floors()`` is a hypothesis strategy drawing random
ones, and ``Floor.to_json`` / ``Floor.from_json`` keep the ones that failed as a corpus.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from hypothesis import strategies as st

from planner.grid import Grid

Cell = tuple[int, int]
BoolArray = npt.NDArray[np.bool_]
CELL_M = 0.3


@dataclass(frozen=True)
class Floor:
    """A floor, the robots' start cells and the expected dirt per cell."""

    name: str
    free: BoolArray
    starts: tuple[Cell, ...]
    dirt_seed: int

    @property
    def grid(self) -> Grid:
        return Grid(self.free, cell_size=CELL_M)

    def dirt(self) -> npt.NDArray[np.float64]:
        rng = np.random.default_rng(self.dirt_seed)
        return np.where(self.free, rng.gamma(0.6, 25.0, size=self.free.shape), 0.0)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "free": ["".join("." if v else "#" for v in row) for row in self.free],
            "starts": [list(s) for s in self.starts],
            "dirt_seed": self.dirt_seed,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Floor:
        free = np.array([[ch == "." for ch in row] for row in d["free"]], dtype=bool)
        return cls(
            name=str(d["name"]),
            free=free,
            starts=tuple((int(r), int(c)) for r, c in d["starts"]),
            dirt_seed=int(d["dirt_seed"]),
        )

    @classmethod
    def load(cls, path: Path) -> Floor:
        try:
            return cls.from_json(json.loads(path.read_text()))
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"{path}: not a floor file ({exc})") from exc


def _walled(rows: int, cols: int) -> BoolArray:
    free = np.ones((rows, cols), dtype=bool)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    return free


def office() -> Floor:
    """12 m x 9 m at 0.3 m cells (30 x 40 cells with the wall): three rooms along the north
    wall behind 0.9 m (3-cell) doors, an open plan with desk islands, four docks on the south
    wall, and one robot in the north-east room's corner between the wall and a bench (the
    mapping robot's last pose): its one-row strip holds a few cells only."""
    rows, cols = 32, 42  # 30 x 40 cells inside a one-cell wall
    free = _walled(rows, cols)
    free[11, 1:-1] = False  # the rooms' south wall
    free[1:11, 14] = False
    free[1:11, 28] = False
    for c0 in (6, 20, 33):  # the three 0.9 m doors
        free[11, c0 : c0 + 3] = True
    free[2, 30:41] = False  # a bench along the NE room's north wall: row 1 is a dead-end strip
    for r0 in (15, 21):  # desk islands: 2 x 5 cells, two rows of three
        for c0 in (5, 17, 29):
            free[r0 : r0 + 2, c0 : c0 + 5] = False
    docks = ((30, 6), (30, 15), (30, 26))
    corner = (1, 40)  # NE room, north-east corner, beside the bench
    return Floor("office", free, (*docks, corner), dirt_seed=25)


def warehouse(rows: int, cols: int, docks: int) -> Floor:
    """Two-cell shelf rows between two-cell aisles, a three-cell cross aisle every 30 columns,
    ``docks`` docks spread along the south wall."""
    free = _walled(rows, cols)
    for r in range(3, rows - 4, 4):
        free[r : r + 2, 3 : cols - 3] = False
    for c in range(30, cols - 6, 30):
        free[1:-1, c : c + 3] = True
    south = rows - 2
    cs = np.flatnonzero(free[south])
    starts = tuple((south, int(cs[i])) for i in np.linspace(0, len(cs) - 1, docks).astype(int))
    return Floor(f"warehouse-{rows}x{cols}-{docks}", free, starts, dirt_seed=7)


def _keep_largest(free: BoolArray) -> BoolArray:
    g = Grid(free)
    if not free.any():
        return free
    comp = g.components()
    sizes = np.bincount(comp[free])
    out: BoolArray = free & (comp == int(sizes.argmax()))
    return out


@st.composite
def floors(draw: st.DrawFn) -> Floor:
    """A random walled floor (see the module docstring) with 1-5 robots whose starts are drawn
    anywhere, clustered in adjacent cells, or all in one pocket."""
    rows = draw(st.integers(18, 32))
    cols = draw(st.integers(18, 42))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    free = _walled(rows, cols)
    pockets: list[list[Cell]] = []
    # rooms along the north wall, each behind a door in its south wall
    n_rooms = draw(st.integers(0, 3))
    if n_rooms:
        depth = int(rng.integers(4, max(5, rows // 2)))
        edges = np.linspace(1, cols - 1, n_rooms + 1).astype(int)
        free[depth + 1, 1:-1] = False
        for a, b in itertools.pairwise(edges.tolist()):
            if b < cols - 1:
                free[1 : depth + 1, b] = False
            width = int(rng.integers(2, 4))
            lo = int(rng.integers(a + 1, max(a + 2, b - width)))
            free[depth + 1, lo : min(lo + width, b)] = True
            pockets.append([(r, c) for r in range(1, depth + 1) for c in range(a + 1, b)])
    top = (int(np.flatnonzero(~free[1:, 1]).max()) + 2) if n_rooms else 1
    # shelf rows or desk islands in the open part
    kind = draw(st.sampled_from(["open", "desks", "shelves"]))
    if kind == "desks":
        for _ in range(int(rng.integers(1, 6))):
            h, w = int(rng.integers(1, 3)), int(rng.integers(2, 6))
            r0 = int(rng.integers(top + 1, max(top + 2, rows - 1 - h)))
            c0 = int(rng.integers(2, max(3, cols - 1 - w)))
            free[r0 : r0 + h, c0 : c0 + w] = False
    elif kind == "shelves":
        aisle = int(rng.integers(1, 3))
        for r in range(top + 1, rows - 2, aisle + 1):
            free[r, 2 : cols - 2] = False
    # a bench along a wall leaving a one-row strip, and pockets cut into the walls
    if draw(st.booleans()) and rows > top + 4:
        r = rows - 3
        c0 = int(rng.integers(2, max(3, cols // 2)))
        c1 = int(rng.integers(c0 + 2, cols - 1))
        free[r, c0:c1] = False
        pockets.append([(rows - 2, c) for c in range(c0, c1)])
    # 2 x 2 alcoves through the south wall, into a band below it
    band = np.zeros((3, cols), dtype=bool)
    for _ in range(draw(st.integers(0, 2))):
        c = int(rng.integers(2, cols - 3))
        free[rows - 1, c : c + 2] = True
        band[0:2, c : c + 2] = True
        pockets.append([(rows + dr, c + dc) for dr in (0, 1) for dc in (0, 1)])
    free = np.vstack([free, band])
    free = _keep_largest(free)
    cells = np.argwhere(free)
    k = draw(st.integers(1, 5))
    mode = draw(st.sampled_from(["anywhere", "clustered", "pocket", "one_in_pocket"]))
    pockets = [[p for p in pk if free[p]] for pk in pockets]
    pockets = [pk for pk in pockets if pk]
    starts: list[Cell]
    if mode == "anywhere" or (mode in ("pocket", "one_in_pocket") and not pockets):
        picks = rng.choice(len(cells), size=min(k, len(cells)), replace=False)
        starts = [(int(cells[i, 0]), int(cells[i, 1])) for i in picks]
    elif mode == "clustered":
        # adjacent cells from one random cell outward (docks side by side)
        g = Grid(free)
        s = cells[int(rng.integers(len(cells)))]
        d = g.bfs((int(s[0]), int(s[1])))
        near = np.argwhere(d >= 0)
        near = near[np.argsort(d[d >= 0], kind="stable")]
        starts = [(int(r), int(c)) for r, c in near[:k]]
    elif mode == "pocket":
        pk = pockets[int(rng.integers(len(pockets)))]
        picks = rng.choice(len(pk), size=min(k, len(pk)), replace=False)
        starts = [pk[int(i)] for i in picks]
    else:
        pk = pockets[int(rng.integers(len(pockets)))]
        picks = rng.choice(len(cells), size=min(k, len(cells)) - 1, replace=False)
        starts = [pk[int(rng.integers(len(pk)))]]
        starts += [
            (int(cells[i, 0]), int(cells[i, 1])) for i in picks if tuple(cells[i]) not in starts
        ]
    return Floor(f"random-{seed}-{mode}", free, tuple(starts), dirt_seed=seed % 1000)
