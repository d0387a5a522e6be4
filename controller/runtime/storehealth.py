"""Reports what the store knows of its own state, namely missions a crash left running and how
its writes stand.

Split from :mod:`controller.runtime.store` (the store's one writer thread and its tables): the
types ``status`` and the mission read, and the crash-recovery step run when the store opens.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import asdict, dataclass
from typing import Any, Final

#: A mission row's status while its mission runs, and once a later open found it still so.
RUNNING: Final = "running"
INTERRUPTED: Final = "interrupted"


@dataclass(frozen=True)
class InterruptedMission:
    """A mission whose process died while it ran: its row, closed as ``interrupted`` when the
    store was next opened.  ``ended_t`` is its last recorded observation or cleaning (the
    moment it was last known alive), or its start where it recorded nothing."""

    id: int
    started_t: float
    ended_t: float
    config: dict[str, Any]


@dataclass(frozen=True)
class StoreHealth:
    """How the store's writes stand, for ``status`` and the mission's threshold.

    A batch *failed* when at least one of its rows could not be written; a row SQLite
    refuses (a constraint) is dropped, rows a disk fault refused (full, I/O error, read-only)
    are *held* in memory and written with the next batch once there is room, dropped only
    past :data:`controller.runtime.store.MAX_HELD_ROWS`.  ``consecutive_failed_batches``
    counts failed batches since the last one that committed whole.  ``errors`` is every
    SQLite error met."""

    committed_batches: int
    committed_rows: int
    failed_batches: int
    consecutive_failed_batches: int
    rows_dropped: int
    rows_held: int
    errors: int
    last_error: str | None
    last_error_wall_t: float | None  # time.time() of the last error
    #: Seconds since the first of the refused batches in a row (0 while writes go through).
    failing_for_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.consecutive_failed_batches == 0

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ok": self.ok}


def close_interrupted(con: sqlite3.Connection) -> tuple[InterruptedMission, ...]:
    """Close every mission row still ``running``: no process has this store open but the one
    opening it, so their missions died with an earlier process."""
    rows = con.execute(
        "SELECT id, started_t, config FROM missions WHERE status = ? ORDER BY id", (RUNNING,)
    ).fetchall()
    out = []
    for mid, started, config in rows:
        last = started
        for table in ("dirt_observations", "cleaning_events"):
            (t,) = con.execute(
                f"SELECT max(t) FROM {table} WHERE mission_id = ?", (mid,)
            ).fetchone()
            if t is not None:
                last = max(last, t)
        con.execute(
            "UPDATE missions SET status = ?, ended_t = ? WHERE id = ?", (INTERRUPTED, last, mid)
        )
        try:
            cfg = json.loads(config)
        except ValueError:
            cfg = {}
        out.append(
            InterruptedMission(
                int(mid), float(started), float(last), cfg if isinstance(cfg, dict) else {}
            )
        )
    return tuple(out)
