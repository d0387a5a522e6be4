"""The fleet's durable memory, one SQLite database (WAL) in the state directory.

What the fleet learns must survive a crash (docs/design.md §6): dirt observations and cleaning
events feed the Poisson dirt model, which needs the whole history.  The event loop never
touches the disk: every write is queued and one dedicated thread owns the only connection.
The writer thread commits whatever has queued up each time it wakes, so writes are batched
under load and a committed batch is never more than one commit behind the caller — well
inside the one second a crash may lose.  In WAL mode with ``synchronous=NORMAL`` a commit is
durable against the process dying (``SIGKILL``); only a power loss can roll back to the last
checkpoint.

Reads go through the same thread (one connection, one order of operations), awaited via the
loop's executor so that a virtual-time loop knows work is in flight.

A process that dies mid-mission (``SIGKILL``, a power cut) leaves its ``missions`` row
``running``: opening the store closes every such row as ``interrupted`` (:attr:`Store.interrupted`),
so the next mission can tell a crash from a mission still under way and resume it.  A write that
fails (disk full, I/O error) is logged at error level with the rows it dropped, counted in
:meth:`Store.health`, and reported to every :meth:`Store.add_error_listener` listener: the mission
stops the robots once the store keeps failing, instead of cleaning on with nothing recorded.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
import structlog

from controller.runtime.storehealth import (
    RUNNING,
    InterruptedMission,
    StoreHealth,
    close_interrupted,
)
from controller.runtime.storeschema import SCHEMA, SCHEMA_VERSION, migrate

T = TypeVar("T")

log = structlog.get_logger("cleanfleet.store")


DB_NAME = "cleanfleet.sqlite3"


@dataclass(frozen=True)
class CellSeries:
    """Per-observation arrays for rebuilding a dirt model: ``cells`` is (N, 2) of (row, col)
    on the grid of the time; ``xy`` (N, 2) the centre of that cell in the map frame, NaN
    where it was not recorded (rows written before schema 2); ``cell_m`` (N,) that grid's
    cell size, NaN where not recorded (before schema 3)."""

    cells: npt.NDArray[np.int64]
    times: npt.NDArray[np.float64]
    values: npt.NDArray[np.float64]  # dirt readings, or cleaning durations
    robots: tuple[str, ...]
    xy: npt.NDArray[np.float64] | None = None
    cell_m: npt.NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return int(self.times.shape[0])


@dataclass(frozen=True)
class StoredMap:
    id: int
    name: str
    t: float
    yaml: str | None
    image: bytes | None
    path: str | None


class StoreClosedError(RuntimeError):
    """The store was closed; nothing more can be written."""


_Op = tuple[str, Sequence[Any]]  # (sql, params) queued for the writer

#: Rows a full disk holds back in memory, to be written when there is room again; past it
#: the oldest are dropped (and counted): ~100 bytes a row, so 20 MB at most.
MAX_HELD_ROWS = 200_000
#: Seconds between two tries of held rows while nothing new arrives.
HELD_RETRY_S = 1.0
#: SQLite errors that say the disk, not the row, is at fault: the rows are kept and retried.
_DISK_ERRORS = ("disk is full", "disk i/o error", "readonly", "unable to open", "locked")


def _disk_fault(exc: sqlite3.Error) -> bool:
    """True for an error of the disk (full, I/O, read-only), not of the row."""
    return isinstance(exc, sqlite3.OperationalError) and any(
        m in str(exc).lower() for m in _DISK_ERRORS
    )


class Store:
    """The fleet's database.  Writes never block; reads are awaited off the loop."""

    def __init__(
        self,
        state_dir: str | Path,
        *,
        max_batch: int = 5000,
        wrap_connection: Callable[[sqlite3.Connection], sqlite3.Connection] | None = None,
    ) -> None:
        """``wrap_connection`` wraps the writer's connection once it is set up: a test's
        fault hook (a disk that fills up), never needed otherwise."""
        if not 1 <= max_batch <= 1_000_000:
            raise ValueError(f"max_batch must be in 1..1000000, got {max_batch!r}")
        self.state_dir = Path(state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.state_dir / DB_NAME
        self._max_batch = max_batch
        self._queue: queue.SimpleQueue[_Op | Callable[[sqlite3.Connection], Any] | None] = (
            queue.SimpleQueue()
        )
        self._closed = False
        self.committed_batches = 0
        self.committed_rows = 0
        self.errors = 0
        self.failed_batches = 0
        self.consecutive_failed_batches = 0
        self.rows_dropped = 0
        #: Rows a disk fault held back, retried before every batch (oldest first).
        self._held: list[_Op] = []
        self.rows_held = 0
        self._failing_since: float | None = None  # monotonic start of the refusals in a row
        self.last_error: str | None = None
        self.last_error_wall_t: float | None = None
        self._wrap = wrap_connection
        self._listeners: list[Callable[[StoreHealth], None]] = []
        #: Missions found ``running`` at open (their process died) and closed as interrupted.
        self.interrupted: tuple[InterruptedMission, ...] = ()
        ready: Future[None] = Future()
        self._thread = threading.Thread(
            target=self._run, args=(ready,), name=f"store:{self.path.name}", daemon=True
        )
        self._thread.start()
        ready.result()  # schema errors surface here, in the caller

    # --- writer thread ------------------------------------------------------------------

    def _connect(self) -> sqlite3.Connection:
        con = sqlite3.connect(self.path, isolation_level=None, check_same_thread=True)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=NORMAL")
        con.execute("PRAGMA foreign_keys=ON")
        con.executescript(SCHEMA)
        migrate(con)
        con.execute(
            "INSERT INTO meta (key, value) VALUES ('schema_version', ?) "
            "ON CONFLICT(key) DO UPDATE SET value = excluded.value "
            "WHERE CAST(value AS INTEGER) < CAST(excluded.value AS INTEGER)",
            (str(SCHEMA_VERSION),),
        )
        self.interrupted = close_interrupted(con)
        for m in self.interrupted:
            log.warning(
                "mission_interrupted", mission_id=m.id, started_t=m.started_t, last_t=m.ended_t
            )
        return con if self._wrap is None else self._wrap(con)

    def _run(self, ready: Future[None]) -> None:
        try:
            con = self._connect()
        except BaseException as exc:
            ready.set_exception(exc)
            return
        ready.set_result(None)
        try:
            while True:
                try:
                    # Held rows are tried again even when nothing new arrives.
                    item = self._queue.get(timeout=HELD_RETRY_S if self._held else None)
                except queue.Empty:
                    if not self._apply(con, []):
                        return
                    continue
                batch = [item]
                # Whatever queued up while we slept or committed goes into one transaction.
                while len(batch) < self._max_batch:
                    try:
                        batch.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
                if not self._apply(con, batch):
                    return
        finally:
            con.close()

    def _apply(self, con: sqlite3.Connection, batch: list[Any]) -> bool:
        """Run one batch: writes in a transaction, then callables (reads, flush marks)."""
        keep_going = True
        writes = [*self._held, *(op for op in batch if isinstance(op, tuple))]
        self._held = []
        self.rows_held = 0
        if writes:
            try:
                con.execute("BEGIN")
                for sql, params in writes:
                    con.execute(sql, params)
                con.execute("COMMIT")
                self.committed_batches += 1
                self.committed_rows += len(writes)
                self.consecutive_failed_batches = 0
                self._failing_since = None
            except sqlite3.Error as exc:
                self.errors += 1
                if con.in_transaction:
                    with contextlib.suppress(sqlite3.Error):  # a full disk may refuse it too
                        con.execute("ROLLBACK")
                if _disk_fault(exc):
                    self._hold(writes, exc)
                else:
                    self._retry_rows(con, writes, exc)
        for op in batch:
            if op is None:
                keep_going = False
            elif callable(op):
                op(con)
        return keep_going

    def _hold(self, writes: list[_Op], exc: sqlite3.Error) -> None:
        """The disk refused the batch: keep its rows for the next try (the newest
        :data:`MAX_HELD_ROWS`; older ones are dropped and counted)."""
        dropped = max(0, len(writes) - MAX_HELD_ROWS)
        self._held = writes[dropped:]
        self.rows_held = len(self._held)
        self.rows_dropped += dropped
        self._failed(len(writes), dropped, exc)

    def _failed(self, rows: int, dropped: int, exc: sqlite3.Error) -> None:
        self.failed_batches += 1
        self.consecutive_failed_batches += 1
        if self._failing_since is None:
            self._failing_since = time.monotonic()
        self.last_error = f"{type(exc).__name__}: {exc}"
        self.last_error_wall_t = time.time()
        # At error level: rows lost are the fleet's memory lost.  Held rows are retried every
        # HELD_RETRY_S; a disk that stays full is logged at 1, 2, 4, 8 ... and every 64th try.
        n = self.consecutive_failed_batches
        if dropped == 0 and n & (n - 1) and n % 64:
            self._notify()
            return
        log.error(
            "store_write_failed",
            rows=rows,
            dropped=dropped,
            held=self.rows_held,
            rows_dropped_total=self.rows_dropped,
            consecutive=self.consecutive_failed_batches,
            error=self.last_error,
            path=str(self.path),
        )
        self._notify()

    def _notify(self) -> None:
        health = self.health()
        for listener in list(self._listeners):
            try:
                listener(health)
            except Exception:
                log.exception("store_error_listener_failed")

    def _retry_rows(self, con: sqlite3.Connection, writes: list[_Op], first: sqlite3.Error) -> None:
        """One bad row must not lose the batch: retry row by row, dropping the bad ones."""
        dropped = 0
        last: sqlite3.Error = first
        held: list[_Op] = []
        for i, (sql, params) in enumerate(writes):
            try:
                con.execute(sql, params)
                self.committed_rows += 1
            except sqlite3.Error as exc:
                self.errors += 1
                last = exc
                if _disk_fault(exc):  # the disk, not the row: hold this and the rest
                    held = writes[i:]
                    break
                dropped += 1
        if not dropped and not held:
            self.consecutive_failed_batches = 0
            self._failing_since = None
            return
        self.rows_dropped += dropped
        if held:
            self._held = held[-MAX_HELD_ROWS:]
            self.rows_held = len(self._held)
            self.rows_dropped += len(held) - len(self._held)
        self._failed(len(writes), dropped, last)

    # --- health -------------------------------------------------------------------------

    def health(self) -> StoreHealth:
        """The write counters now (read from any thread: each is one int or str)."""
        return StoreHealth(
            committed_batches=self.committed_batches,
            committed_rows=self.committed_rows,
            failed_batches=self.failed_batches,
            consecutive_failed_batches=self.consecutive_failed_batches,
            rows_dropped=self.rows_dropped,
            rows_held=self.rows_held,
            errors=self.errors,
            last_error=self.last_error,
            last_error_wall_t=self.last_error_wall_t,
            failing_for_s=(
                0.0 if self._failing_since is None else time.monotonic() - self._failing_since
            ),
        )

    def add_error_listener(self, fn: Callable[[StoreHealth], None]) -> None:
        """Call ``fn(health)`` after every failed batch -- on the writer thread: a listener on
        an event loop must hop to it (``loop.call_soon_threadsafe``)."""
        self._listeners.append(fn)

    def remove_error_listener(self, fn: Callable[[StoreHealth], None]) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(fn)

    # --- calling side -------------------------------------------------------------------

    def _put(self, sql: str, params: Sequence[Any]) -> None:
        if self._closed:
            raise StoreClosedError("store is closed")
        self._queue.put((sql, params))

    def _call_blocking(self, fn: Callable[[sqlite3.Connection], T]) -> T:
        """Run ``fn`` on the writer thread after everything queued before it; wait for it."""
        if self._closed:
            raise StoreClosedError("store is closed")
        fut: Future[T] = Future()

        def op(con: sqlite3.Connection) -> None:
            try:
                fut.set_result(fn(con))
            except BaseException as exc:
                fut.set_exception(exc)

        self._queue.put(op)
        return fut.result()

    async def _call(self, fn: Callable[[sqlite3.Connection], T]) -> T:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(None, self._call_blocking, fn)

    def flush_blocking(self) -> None:
        """Return once every write queued so far is committed (for threads and scripts)."""
        self._call_blocking(lambda con: None)

    async def flush(self) -> None:
        await self._call(lambda con: None)

    # writes: never block, safe to call from the event loop ---------------------------

    def add_dirt(
        self,
        robot: str,
        cell: tuple[int, int],
        t: float,
        reading: float,
        mission_id: int | None = None,
        xy: tuple[float, float] | None = None,
        cell_m: float | None = None,
    ) -> None:
        """One dirt reading of ``cell``; ``xy`` is the cell's centre in the map frame and
        ``cell_m`` its size, so the reading finds its floor again on a later grid (a new map,
        cells laid elsewhere or of another size)."""
        r, c = _cell(cell)
        x, y = _xy(xy)
        size = _cell_m(cell_m)
        self._put(
            "INSERT INTO dirt_observations (mission_id, robot, r, c, t, reading, x, y, cell_m) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (mission_id, robot, r, c, float(t), float(reading), x, y, size),
        )

    def add_cleaning(
        self,
        robot: str,
        cell: tuple[int, int],
        t: float,
        duration_s: float,
        mission_id: int | None = None,
        xy: tuple[float, float] | None = None,
        cell_m: float | None = None,
    ) -> None:
        r, c = _cell(cell)
        if not duration_s >= 0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s!r}")
        x, y = _xy(xy)
        size = _cell_m(cell_m)
        self._put(
            "INSERT INTO cleaning_events (mission_id, robot, r, c, t, duration_s, x, y, cell_m) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (mission_id, robot, r, c, float(t), float(duration_s), x, y, size),
        )

    def add_robot_event(
        self, robot: str, t: float, kind: str, detail: dict[str, Any] | None = None
    ) -> None:
        self._put(
            "INSERT INTO robot_events (robot, t, kind, detail) VALUES (?, ?, ?, ?)",
            (robot, float(t), kind, json.dumps(detail or {}, default=str)),
        )

    def set_meta(self, key: str, value: Any) -> None:
        """Keep ``value`` (JSON) under ``key``, replacing what was there: small learned
        settings that must survive a restart, e.g. the fleet's turn cost."""
        if key == "schema_version":
            raise ValueError("key 'schema_version' is the store's own")
        self._put(
            "INSERT INTO meta (key, value) VALUES (?, ?) "
            "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
            (str(key), json.dumps(value)),
        )

    async def backup(self, path: str | Path) -> None:
        """A consistent copy of the database at ``path``, as of everything queued before
        (SQLite's online backup, on the writer thread: what a crash at this moment leaves)."""
        dest = Path(path)

        def copy(con: sqlite3.Connection) -> None:
            out = sqlite3.connect(dest)
            try:
                con.backup(out)
            finally:
                out.close()

        await self._call(copy)

    def end_mission(self, mission_id: int, t: float, status: str = "done") -> None:
        self._put(
            "UPDATE missions SET ended_t = ?, status = ? WHERE id = ?",
            (float(t), status, int(mission_id)),
        )

    # writes that return an id, and reads: awaited ------------------------------------

    async def start_mission(self, t: float, config: dict[str, Any] | None = None) -> int:
        text = json.dumps(config or {}, default=str)

        def insert(con: sqlite3.Connection) -> int:
            cur = con.execute(
                "INSERT INTO missions (started_t, status, config) VALUES (?, ?, ?)",
                (float(t), RUNNING, text),
            )
            return int(cur.lastrowid or 0)

        return await self._call(insert)

    async def save_map(
        self,
        name: str,
        t: float,
        *,
        yaml: str | None = None,
        image: bytes | None = None,
        path: str | Path | None = None,
    ) -> int:
        if yaml is None and image is None and path is None:
            raise ValueError("save_map needs yaml/image or a path")

        def insert(con: sqlite3.Connection) -> int:
            cur = con.execute(
                "INSERT INTO maps (name, t, yaml, image, path) VALUES (?, ?, ?, ?, ?)",
                (name, float(t), yaml, image, None if path is None else str(path)),
            )
            return int(cur.lastrowid or 0)

        return await self._call(insert)

    async def latest_map(self, name: str | None = None) -> StoredMap | None:
        def query(con: sqlite3.Connection) -> StoredMap | None:
            sql = "SELECT id, name, t, yaml, image, path FROM maps"
            args: tuple[Any, ...] = ()
            if name is not None:
                sql += " WHERE name = ?"
                args = (name,)
            row = con.execute(sql + " ORDER BY t DESC, id DESC LIMIT 1", args).fetchone()
            return None if row is None else StoredMap(*row)

        return await self._call(query)

    async def meta(self, key: str) -> Any:
        """What :meth:`set_meta` kept under ``key`` (None if nothing)."""

        def query(con: sqlite3.Connection) -> Any:
            row = con.execute("SELECT value FROM meta WHERE key = ?", (str(key),)).fetchone()
            return None if row is None else json.loads(row[0])

        return await self._call(query)

    async def missions(self) -> list[dict[str, Any]]:
        def query(con: sqlite3.Connection) -> list[dict[str, Any]]:
            rows = con.execute(
                "SELECT id, started_t, ended_t, status, config FROM missions ORDER BY id"
            ).fetchall()
            return [
                {"id": i, "started_t": s, "ended_t": e, "status": st, "config": json.loads(c)}
                for i, s, e, st, c in rows
            ]

        return await self._call(query)

    async def robot_events(
        self, robot: str | None = None
    ) -> list[tuple[str, float, str, dict[str, Any]]]:
        def query(con: sqlite3.Connection) -> list[tuple[str, float, str, dict[str, Any]]]:
            sql = "SELECT robot, t, kind, detail FROM robot_events"
            args: tuple[Any, ...] = ()
            if robot is not None:
                sql += " WHERE robot = ?"
                args = (robot,)
            rows = con.execute(sql + " ORDER BY t, id", args).fetchall()
            return [(r, t, k, json.loads(d)) for r, t, k, d in rows]

        return await self._call(query)

    async def dirt_history(self, since: float | None = None) -> CellSeries:
        """Every dirt observation (optionally from ``since``), in time order."""
        return await self._call(lambda con: _series(con, "dirt_observations", "reading", since))

    async def cleaning_history(self, since: float | None = None) -> CellSeries:
        """Every cleaning event: when each cell was cleaned and for how long."""
        return await self._call(lambda con: _series(con, "cleaning_events", "duration_s", since))

    def dirt_history_blocking(self, since: float | None = None) -> CellSeries:
        return self._call_blocking(lambda con: _series(con, "dirt_observations", "reading", since))

    def cleaning_history_blocking(self, since: float | None = None) -> CellSeries:
        return self._call_blocking(lambda con: _series(con, "cleaning_events", "duration_s", since))

    # --- lifetime -----------------------------------------------------------------------

    def close(self) -> None:
        """Commit what is queued and stop the writer thread (blocks; call off the loop)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join()

    async def aclose(self) -> None:
        if self._closed:
            return
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self.close)

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _cell(cell: tuple[int, int]) -> tuple[int, int]:
    r, c = int(cell[0]), int(cell[1])
    if r < 0 or c < 0:
        raise ValueError(f"cell must have row, col >= 0, got {cell!r}")
    return r, c


def _series(con: sqlite3.Connection, table: str, column: str, since: float | None) -> CellSeries:
    sql = f"SELECT r, c, t, {column}, robot, x, y, cell_m FROM {table}"
    args: tuple[Any, ...] = ()
    if since is not None:
        sql += " WHERE t >= ?"
        args = (float(since),)
    rows = con.execute(sql + " ORDER BY t, id", args).fetchall()
    if not rows:
        return CellSeries(
            np.zeros((0, 2), np.int64),
            np.zeros(0, np.float64),
            np.zeros(0, np.float64),
            (),
            np.zeros((0, 2), np.float64),
            np.zeros(0, np.float64),
        )
    cells = np.array([(row[0], row[1]) for row in rows], dtype=np.int64)
    times = np.array([row[2] for row in rows], dtype=np.float64)
    values = np.array([row[3] for row in rows], dtype=np.float64)
    xy = np.array(
        [(np.nan, np.nan) if row[5] is None else (row[5], row[6]) for row in rows],
        dtype=np.float64,
    )
    size = np.array([np.nan if row[7] is None else row[7] for row in rows], dtype=np.float64)
    return CellSeries(cells, times, values, tuple(row[4] for row in rows), xy, size)


def _xy(xy: tuple[float, float] | None) -> tuple[float | None, float | None]:
    if xy is None:
        return None, None
    x, y = float(xy[0]), float(xy[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"xy must be two finite metres, got {xy!r}")
    return x, y


def _cell_m(cell_m: float | None) -> float | None:
    if cell_m is None:
        return None
    size = float(cell_m)
    if not (math.isfinite(size) and size > 0):
        raise ValueError(f"cell_m must be in (0, inf) m, got {cell_m!r}")
    return size
