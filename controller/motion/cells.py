"""Turns the planner's tour into a cell path of ``(row, col)`` cells with dwell times, and says
where cells lie.

A :class:`PathStep` is one cell of the tour and the seconds to dwell in it;
:class:`CellGeometry` is anything that gives a cell's centre in world metres (the motion code
never needs more of a grid than that).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Container, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

Cell = tuple[int, int]


class CellGeometry(Protocol):
    """Anything that knows where a cell's centre is in world metres (planner.grid.Grid does)."""

    def center_of(self, r: int, c: int) -> tuple[float, float]: ...


class CellCenters:
    """Adapts a bare ``center_of(r, c)`` function to :class:`CellGeometry`."""

    def __init__(self, center_of: Callable[[int, int], tuple[float, float]]) -> None:
        self._center_of = center_of

    def center_of(self, r: int, c: int) -> tuple[float, float]:
        return self._center_of(r, c)


@dataclass(frozen=True)
class PathStep:
    cell: Cell
    dwell_s: float = 0.0
    #: Drive through the cell's plain centre even where its point is moved (wall hugging).
    plain: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dwell_s) and self.dwell_s >= 0):
            raise ValueError(f"dwell_s must be in [0, inf) seconds, got {self.dwell_s!r}")


def steps_from(
    cells: Iterable[Cell],
    dwell_s: Iterable[float] | None = None,
    plain: Iterable[bool] | None = None,
) -> list[PathStep]:
    """A cell path from the planner's tour cells and (optionally) per-cell dwell seconds and
    which steps take their cell's plain centre."""
    cs = [(int(r), int(c)) for r, c in cells]
    ds = [0.0] * len(cs) if dwell_s is None else [float(d) for d in dwell_s]
    if len(ds) != len(cs):
        raise ValueError(f"dwell_s must have one value per cell ({len(cs)}), got {len(ds)}")
    ps = [False] * len(cs) if plain is None else [bool(p) for p in plain]
    if len(ps) != len(cs):
        raise ValueError(f"plain must have one value per cell ({len(cs)}), got {len(ps)}")
    return [PathStep(c, d, p) for c, d, p in zip(cs, ds, ps, strict=True)]


def plain_passes(cells: Sequence[Cell], again: Container[Cell]) -> list[bool]:
    """Per step of a path: the last pass of a cell of ``again`` that the path drives more than
    once.  An edge pass comes first and its tour after (planner.edges.walk_first), so that is
    the tour's pass of a cell the edge pass left partly unswept, which takes the centre; the
    walk's own passes keep the wall-hugging point, also where the walk comes back by a cell."""
    last: dict[Cell, int] = {}
    count: dict[Cell, int] = {}
    for k, c in enumerate(cells):
        last[c] = k
        count[c] = count.get(c, 0) + 1
    out = [False] * len(cells)
    for c, k in last.items():
        if count[c] > 1 and c in again:
            out[k] = True
    return out
