"""Cell reservations shared by a fleet's robots, and the detour round a blocked cell.

:class:`CellReservations` is shared by every agent of a fleet (one event loop, so plain dicts
are atomic).  A robot may only head for a cell it has reserved, so two robots never head for
the same cell.  A robot that cannot reserve its next cell stops and waits; if the wait forms a
cycle (A waits for B waits for A) or lasts longer than ``wait_timeout_s``, it re-routes around
the blocked cell (:func:`detour`), and if there is no way round it gives the cell up and
reports it skipped, so waiting can never deadlock the fleet (the waiting and re-routing are
:class:`~controller.motion.follower.CellPathFollower`'s).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable

from controller.motion.cells import Cell


def clearance_offsets(cell_size: float, clearance_m: float) -> tuple[Cell, ...]:
    """Cell offsets whose centres lie closer than ``clearance_m`` to a cell's centre.

    Two robots in cells that close could touch: with 0.3 m cells and a 0.34 m body, robots
    in side-by-side cells overlap by 4 cm; with 0.4 m cells no neighbour is that close."""
    for name, v in (("cell_size", cell_size), ("clearance_m", clearance_m)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be in [0, inf) m, got {v!r}")
    if cell_size <= 0:
        raise ValueError(f"cell_size must be in (0, inf) m, got {cell_size!r}")
    k = math.ceil(clearance_m / cell_size)
    return tuple(
        (dr, dc)
        for dr in range(-k, k + 1)
        for dc in range(-k, k + 1)
        if (dr, dc) != (0, 0) and cell_size * math.hypot(dr, dc) < clearance_m
    )


class CellReservations:
    """Which robot may head for which cell.  One instance per fleet, used from one loop.

    ``spread``: offsets of cells a reserved cell keeps other robots out of as well (see
    :func:`clearance_offsets`), so that robots in the cells they hold never touch."""

    def __init__(self, spread: Iterable[Cell] = ()) -> None:
        self._holder: dict[Cell, str] = {}
        self._held: dict[str, set[Cell]] = {}
        self._waiting: dict[str, Cell] = {}
        self.spread = tuple((int(dr), int(dc)) for dr, dc in spread)

    def holder(self, cell: Cell) -> str | None:
        return self._holder.get(cell)

    def shadow(self, robot: str) -> set[Cell]:
        """The cells ``robot`` keeps the others out of: those it holds and their spread."""
        held = self._held.get(robot, set())
        return set(held) | {(r + dr, c + dc) for r, c in held for dr, dc in self.spread}

    def blocker(self, robot: str, cell: Cell) -> str | None:
        """Another robot holding ``cell`` or a cell within the spread of it, else None."""
        owner = self._holder.get(cell)
        if owner is not None and owner != robot:
            return owner
        r, c = cell
        for dr, dc in self.spread:
            owner = self._holder.get((r + dr, c + dc))
            if owner is not None and owner != robot:
                return owner
        return None

    def held_by(self, robot: str) -> frozenset[Cell]:
        return frozenset(self._held.get(robot, ()))

    def waiting_for(self, robot: str) -> Cell | None:
        return self._waiting.get(robot)

    def try_reserve(self, robot: str, cell: Cell) -> bool:
        """Reserve ``cell`` for ``robot``; False (and ``robot`` is marked waiting) if another
        robot holds it or a cell within its spread."""
        if self.blocker(robot, cell) is None:
            self._holder[cell] = robot
            self._held.setdefault(robot, set()).add(cell)
            if self._waiting.get(robot) == cell:
                del self._waiting[robot]
            return True
        self._waiting[robot] = cell
        return False

    def stop_waiting(self, robot: str) -> None:
        self._waiting.pop(robot, None)

    def release(self, robot: str, cell: Cell) -> None:
        if self._holder.get(cell) == robot:
            del self._holder[cell]
            self._held[robot].discard(cell)

    def release_all(self, robot: str, keep: Iterable[Cell] = ()) -> None:
        keep_set = set(keep)
        for cell in list(self._held.get(robot, ())):
            if cell not in keep_set:
                self.release(robot, cell)
        self._waiting.pop(robot, None)

    def deadlock_cycle(self, robot: str) -> tuple[str, ...] | None:
        """The robots of a wait-for cycle through ``robot`` (A waits for B waits for A)."""
        chain: list[str] = []
        current = robot
        while current not in chain:
            chain.append(current)
            cell = self._waiting.get(current)
            owner = None if cell is None else self.blocker(current, cell)
            if owner is None:
                return None
            if owner == robot:
                return tuple(chain)
            current = owner
        return None  # a cycle that does not pass through ``robot``: theirs to break

    def deadlocked(self, robot: str) -> bool:
        return self.deadlock_cycle(robot) is not None


def detour(
    start: Cell,
    goal: Cell,
    neighbors: Callable[[int, int], Iterable[Cell]],
    blocked: Callable[[Cell], bool],
    max_cells: int = 10_000,
) -> list[Cell] | None:
    """Shortest 4-connected path start→goal (inclusive) avoiding blocked cells, or None."""
    if start == goal:
        return [start]
    prev: dict[Cell, Cell] = {start: start}
    todo: deque[Cell] = deque([start])
    while todo and len(prev) <= max_cells:
        cell = todo.popleft()
        for nb in neighbors(*cell):
            nb = (int(nb[0]), int(nb[1]))
            if nb in prev or (nb != goal and blocked(nb)):
                continue
            prev[nb] = cell
            if nb == goal:
                path = [nb]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                return path[::-1]
            todo.append(nb)
    return None
