"""Resumes a mission a crash interrupted from the cells the store already records cleaned.

A process killed mid-clean leaves its ``missions`` row ``running``; the store closes it as
``interrupted`` when it is next opened (:attr:`controller.runtime.store.Store.interrupted`).
The next mission with a clean phase resumes it: it plans only the cells not cleaned since the
interrupted mission started.  A cell counts as cleaned only where the store recorded it (a
``cleaning_events`` row): what the dead process did but never committed is cleaned again,
never forgotten.  A chain of crashes resumes from the first mission's start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.motion.cells import Cell
from controller.runtime.store import Store
from controller.runtime.storehealth import INTERRUPTED
from planner.grid import Grid

#: An interrupted mission older than this is not resumed: the floor it cleaned is dirty
#: again, and a fresh plan is the right one.
RESUME_WITHIN_S = 12 * 3600.0


@dataclass(frozen=True)
class Resume:
    """The mission this one resumes, and since when a cleaning record counts as done."""

    mission_id: int
    since_t: float  # calendar time: the interrupted chain's first start

    def to_json(self) -> dict[str, Any]:
        return {"resumes": self.mission_id, "since_t": self.since_t}


async def find_resume(store: Store, phases: tuple[str, ...], wall_now: float) -> Resume | None:
    """The interrupted mission a new mission of ``phases`` resumes, if any: the latest mission
    with a clean phase, when it was interrupted (not done, cancelled or failed) and recent."""
    if "clean" not in phases:
        return None
    for row in reversed(await store.missions()):
        cfg = row["config"] if isinstance(row["config"], dict) else {}
        if "clean" not in cfg.get("phases", ()):
            continue  # a survey or a plan alone: it neither cleaned nor ended a clean
        if row["status"] != INTERRUPTED:
            return None
        since = cfg.get("since_t", row["started_t"])
        if not isinstance(since, int | float) or not math.isfinite(since):
            since = row["started_t"]
        if wall_now - float(since) > RESUME_WITHIN_S:
            return None
        return Resume(int(row["id"]), float(since))
    return None


async def cleaned_since(store: Store, grid: Grid, since_t: float) -> set[Cell]:
    """The free cells of ``grid`` the store records cleaned from ``since_t`` on.  A record
    made on a grid of another cell size finds its cell by its centre; one without a centre
    then is left out (cleaned again rather than assumed done)."""
    series = await store.cleaning_history(since=since_t)
    out: set[Cell] = set()
    if not len(series):
        return out
    sizes = series.cell_m if series.cell_m is not None else np.full(len(series), np.nan)
    xy = series.xy if series.xy is not None else np.full((len(series), 2), np.nan)
    for (r, c), size, (x, y) in zip(
        series.cells.tolist(), sizes.tolist(), xy.tolist(), strict=True
    ):
        cell: Cell | None = None
        if math.isnan(size) or math.isclose(size, grid.cell_size, rel_tol=1e-9):
            cell = (int(r), int(c))
        elif math.isfinite(x) and math.isfinite(y):
            try:
                cell = grid.cell_of(x, y)
            except ValueError:
                cell = None
        inside = cell is not None and 0 <= cell[0] < grid.rows and 0 <= cell[1] < grid.cols
        if inside and cell is not None and grid.free[cell]:
            out.add(cell)
    return out
