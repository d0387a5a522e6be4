"""Dwell time per cell from its expected dirt (the paper's table), and speeds.

The paper gives integer dirt classes 0–12 → 0 s, 13–26 → 1 s, 27–39 → 1.5 s, 40–51 → 2 s,
52–64 → 2.5 s, 65 and up → 3 s. Expected dirt is real-valued, so the classes are read as
half-open bins [0, 13) → 0 s, [13, 27) → 1 s, …, [65, ∞) → 3 s.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

DEFAULT_SPEED_M_S = 0.25
"""Cleaning speed used for travel time (the paper drives slowly while cleaning)."""

MAX_SPEED_M_S = 0.5
"""The Create 2's top speed (Open Interface: 500 mm/s)."""


PAPER_CELL_M = 0.4
"""The paper's cell (the table's dirt classes are counts per 0.4 m x 0.4 m cell)."""


@dataclass(frozen=True)
class DwellTable:
    """Piecewise-constant dwell seconds over half-open dirt bins.

    ``seconds[0]`` applies below ``edges[0]``, ``seconds[i]`` on ``[edges[i-1], edges[i])`` and
    ``seconds[-1]`` from ``edges[-1]`` up.
    """

    edges: tuple[float, ...] = (13, 27, 40, 52, 65)
    seconds: tuple[float, ...] = (0, 1, 1.5, 2, 2.5, 3)

    def __post_init__(self) -> None:
        edges = tuple(float(e) for e in self.edges)
        seconds = tuple(float(s) for s in self.seconds)
        if len(seconds) != len(edges) + 1:
            raise ValueError(
                f"seconds must have len(edges) + 1 = {len(edges) + 1} entries, got {len(seconds)}"
            )
        if not all(math.isfinite(e) for e in edges):
            raise ValueError(f"edges must be finite, got {edges}")
        if any(b <= a for a, b in itertools.pairwise(edges)):
            raise ValueError(f"edges must be strictly increasing, got {edges}")
        if not all(math.isfinite(s) and s >= 0 for s in seconds):
            raise ValueError(f"seconds must each be in [0, inf), got {seconds}")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "seconds", seconds)

    def dwell_seconds(self, expected_dirt: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Dwell seconds for each expected-dirt value (any shape). NaN (a cell never observed)
        dwells like zero dirt; negative values are an error."""
        dirt = np.asarray(expected_dirt, dtype=np.float64)
        if np.any(dirt < 0):
            raise ValueError("expected_dirt must be in [0, inf)")
        if np.any(np.isposinf(dirt)):
            raise ValueError("expected_dirt must be finite or NaN")
        bins = np.searchsorted(np.asarray(self.edges), np.nan_to_num(dirt, nan=0.0), side="right")
        out: npt.NDArray[np.float64] = np.asarray(self.seconds, dtype=np.float64)[bins]
        return out

    def to_dict(self) -> dict[str, list[float]]:
        return {"edges": list(self.edges), "seconds": list(self.seconds)}

    def for_cell(self, cell_size: float, table_cell: float = PAPER_CELL_M) -> DwellTable:
        """The same table for cells of ``cell_size`` metres instead of ``table_cell``.

        Dirt counts and dwell both scale with a cell's area: a cell a quarter the size reads a
        quarter of the dirt at the same density and needs a quarter of the time, so the time
        per square metre at each dirt density stays the paper's.
        """
        for name, v in (("cell_size", cell_size), ("table_cell", table_cell)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be in (0, inf) m, got {v!r}")
        k = (cell_size / table_cell) ** 2
        return DwellTable(tuple(e * k for e in self.edges), tuple(t * k for t in self.seconds))


PAPER_DWELL = DwellTable()
"""The paper's table."""
