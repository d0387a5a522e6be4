"""The SQLite store round-trips, never blocks the loop, and survives SIGKILL."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import structlog
import structlog.testing

from controller.runtime.clock import run_virtual
from controller.runtime.store import DB_NAME, Store, StoreClosedError
from controller.runtime.storehealth import INTERRUPTED, StoreHealth
from tests.support.fulldisk import FullDisks


def test_round_trip_in_virtual_time(tmp_path: Path) -> None:
    async def main() -> None:
        store = Store(tmp_path)
        mid = await store.start_mission(0.0, {"robots": 3})
        for i in range(50):
            store.add_dirt("r1", (i % 5, i // 5), float(i), float(i % 7), mission_id=mid)
        store.add_cleaning("r2", (1, 2), 3.5, 12.0, mission_id=mid)
        store.add_robot_event("r1", 1.0, "fault", {"why": "cliff"})
        store.end_mission(mid, 99.0)
        dirt = await store.dirt_history()
        assert len(dirt) == 50
        assert dirt.cells.shape == (50, 2) and dirt.cells.dtype == np.int64
        assert np.array_equal(dirt.times, np.arange(50.0))
        assert dirt.values[8] == 1.0 and dirt.robots[0] == "r1"
        late = await store.dirt_history(since=40.0)
        assert len(late) == 10
        clean = await store.cleaning_history()
        assert clean.cells.tolist() == [[1, 2]] and clean.values.tolist() == [12.0]
        (m,) = await store.missions()
        assert m["status"] == "done" and m["ended_t"] == 99.0 and m["config"] == {"robots": 3}
        ev = await store.robot_events("r1")
        assert ev == [("r1", 1.0, "fault", {"why": "cliff"})]
        map_id = await store.save_map("factory", 5.0, yaml="image: m.pgm\n", image=b"P5 ...")
        got = await store.latest_map("factory")
        assert got is not None and got.id == map_id and got.image == b"P5 ..."
        assert await store.latest_map("other") is None
        await store.aclose()
        with pytest.raises(StoreClosedError):
            store.add_dirt("r1", (0, 0), 0.0, 1.0)

    run_virtual(main)


def test_reopen_sees_everything(tmp_path: Path) -> None:
    with Store(tmp_path) as s:
        for i in range(10):
            s.add_dirt("a", (i, i), float(i), 1.0)
    with Store(tmp_path) as s:
        assert len(s.dirt_history_blocking()) == 10
        assert (tmp_path / DB_NAME).exists()


def test_meta_keeps_the_last_value_per_key_across_a_reopen(tmp_path: Path) -> None:
    async def write() -> None:
        store = Store(tmp_path)
        assert await store.meta("turn_cost/0.300m/0.400m_s") is None
        store.set_meta("turn_cost/0.300m/0.400m_s", {"turns": 10.0})
        store.set_meta("turn_cost/0.300m/0.400m_s", {"turns": 12.5, "tours": 2})
        store.set_meta("other", [1, 2])
        with pytest.raises(ValueError, match="schema_version"):
            store.set_meta("schema_version", 99)
        await store.aclose()

    async def read() -> tuple[object, object, object]:
        store = Store(tmp_path)
        got = (
            await store.meta("turn_cost/0.300m/0.400m_s"),
            await store.meta("other"),
            await store.meta("schema_version"),
        )
        await store.aclose()
        return got

    run_virtual(write)
    kept, other, version = run_virtual(read)
    assert kept == {"turns": 12.5, "tours": 2} and other == [1, 2] and version == 3


def test_rejects_bad_arguments(tmp_path: Path) -> None:
    with Store(tmp_path) as s:
        with pytest.raises(ValueError, match="cell"):
            s.add_dirt("a", (-1, 0), 0.0, 1.0)
        with pytest.raises(ValueError, match="duration_s"):
            s.add_cleaning("a", (0, 0), 0.0, -1.0)
    with pytest.raises(ValueError, match="max_batch"):
        Store(tmp_path, max_batch=0)


_WRITER = textwrap.dedent(
    """
    import sys
    from controller.runtime.store import Store
    store = Store(sys.argv[1])
    # Phase 1: explicit flushes, reporting what is known committed.
    for i in range(2000):
        store.add_dirt("w", (i % 40, i // 40), float(i), 1.0)
        if i % 500 == 499:
            store.flush_blocking()
            print("flushed", i + 1, flush=True)
    # Phase 2: more writes, never flushed or closed: the writer thread must commit them.
    for i in range(2000, 2300):
        store.add_dirt("w", (i % 40, i // 40), float(i), 1.0)
    print("queued", 2300, flush=True)
    sys.stdin.read()  # hang until killed
    """
)


def _count(db: Path) -> int:
    con = sqlite3.connect(db)
    try:
        return int(con.execute("SELECT count(*) FROM dirt_observations").fetchone()[0])
    finally:
        con.close()


def test_survives_sigkill(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(tmp_path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        flushed = 0
        for line in proc.stdout:
            word, n = line.split()
            if word == "flushed":
                flushed = int(n)
            else:
                break
        assert flushed == 2000
        # Unflushed writes must reach the disk on their own, well within a second; poll a
        # concurrent WAL reader for up to 20 s so a loaded CI machine cannot fail this.
        db = tmp_path / DB_NAME
        deadline = time.monotonic() + 20.0
        while _count(db) < 2300 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    with Store(tmp_path) as s:
        series = s.dirt_history_blocking()
    assert len(series) == 2300
    assert np.array_equal(series.times, np.arange(2300.0))


# -- cell centres: readings that outlive their grid ------------------------------------------
_SCHEMA_1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE missions (id INTEGER PRIMARY KEY, started_t REAL NOT NULL, ended_t REAL,
    status TEXT NOT NULL, config TEXT NOT NULL DEFAULT '{}');
CREATE TABLE dirt_observations (id INTEGER PRIMARY KEY, mission_id INTEGER REFERENCES
    missions(id), robot TEXT NOT NULL, r INTEGER NOT NULL, c INTEGER NOT NULL,
    t REAL NOT NULL, reading REAL NOT NULL);
CREATE TABLE cleaning_events (id INTEGER PRIMARY KEY, mission_id INTEGER REFERENCES
    missions(id), robot TEXT NOT NULL, r INTEGER NOT NULL, c INTEGER NOT NULL,
    t REAL NOT NULL, duration_s REAL NOT NULL);
INSERT INTO meta VALUES ('schema_version', '1');
INSERT INTO dirt_observations (robot, r, c, t, reading) VALUES ('r1', 2, 3, 10.0, 7.0);
INSERT INTO cleaning_events (robot, r, c, t, duration_s) VALUES ('r1', 2, 3, 11.0, 1.5);
"""


def test_a_store_from_schema_1_is_migrated_and_keeps_its_rows(tmp_path: Path) -> None:
    con = sqlite3.connect(tmp_path / DB_NAME)
    con.executescript(_SCHEMA_1)
    con.close()
    with Store(tmp_path) as s:
        s.add_dirt("r2", (4, 5), 20.0, 3.0, xy=(1.8, 2.6))
        s.add_cleaning("r2", (4, 5), 21.0, 0.5, xy=(1.8, 2.6))
        dirt = s.dirt_history_blocking()
        cleaned = s.cleaning_history_blocking()
    assert dirt.cells.tolist() == [[2, 3], [4, 5]] and dirt.values.tolist() == [7.0, 3.0]
    assert dirt.xy is not None and np.isnan(dirt.xy[0]).all()  # the old row has no centre
    assert dirt.xy[1].tolist() == [1.8, 2.6]
    assert cleaned.xy is not None and np.isnan(cleaned.xy[0]).all()
    assert cleaned.xy[1].tolist() == [1.8, 2.6] and cleaned.values.tolist() == [1.5, 0.5]
    assert dirt.cell_m is not None and np.isnan(dirt.cell_m).all()  # no size given either
    con = sqlite3.connect(tmp_path / DB_NAME)
    assert con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("3",)
    con.close()


def test_a_store_from_schema_2_gains_the_cell_size(tmp_path: Path) -> None:
    con = sqlite3.connect(tmp_path / DB_NAME)
    con.executescript(_SCHEMA_1)
    for table in ("dirt_observations", "cleaning_events"):
        con.execute(f"ALTER TABLE {table} ADD COLUMN x REAL")
        con.execute(f"ALTER TABLE {table} ADD COLUMN y REAL")
    con.execute("UPDATE dirt_observations SET x = 1.4, y = 1.0")
    con.execute("UPDATE meta SET value = '2'")
    con.commit()
    con.close()
    with Store(tmp_path) as s:
        s.add_dirt("r2", (4, 5), 20.0, 3.0, xy=(1.8, 2.6), cell_m=0.3)
        s.add_cleaning("r2", (4, 5), 21.0, 0.5, xy=(1.8, 2.6), cell_m=0.3)
        dirt = s.dirt_history_blocking()
        cleaned = s.cleaning_history_blocking()
    assert dirt.xy is not None and dirt.xy.tolist() == [[1.4, 1.0], [1.8, 2.6]]
    assert dirt.cell_m is not None and np.isnan(dirt.cell_m[0]) and dirt.cell_m[1] == 0.3
    assert cleaned.cell_m is not None and cleaned.cell_m[1] == 0.3


def test_a_cell_size_must_be_positive(tmp_path: Path) -> None:
    with Store(tmp_path) as s:
        for bad in (0.0, -0.3, float("nan")):
            with pytest.raises(ValueError, match="cell_m must be in"):
                s.add_dirt("r1", (0, 0), 0.0, 1.0, xy=(0.2, 0.2), cell_m=bad)
        with pytest.raises(ValueError, match="cell_m must be in"):
            s.add_cleaning("r1", (0, 0), 0.0, 1.0, xy=(0.2, 0.2), cell_m=float("inf"))
        assert len(s.dirt_history_blocking()) == 0


def test_a_newer_schema_version_is_not_lowered(tmp_path: Path) -> None:
    with Store(tmp_path):
        pass
    con = sqlite3.connect(tmp_path / DB_NAME)
    con.execute("UPDATE meta SET value = '9' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with Store(tmp_path):
        pass
    con = sqlite3.connect(tmp_path / DB_NAME)
    assert con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone() == ("9",)
    con.close()


def test_a_centre_must_be_finite(tmp_path: Path) -> None:
    with Store(tmp_path) as s:
        with pytest.raises(ValueError, match="xy must be two finite metres"):
            s.add_dirt("r1", (0, 0), 0.0, 1.0, xy=(float("nan"), 0.0))
        with pytest.raises(ValueError, match="xy must be two finite metres"):
            s.add_cleaning("r1", (0, 0), 0.0, 1.0, xy=(0.0, float("inf")))
        assert len(s.dirt_history_blocking()) == 0


# -- crash recovery: missions left running ---------------------------------------------------
def test_a_mission_left_running_is_closed_as_interrupted_on_the_next_open(tmp_path: Path) -> None:
    async def first() -> tuple[int, int]:
        store = Store(tmp_path)
        done = await store.start_mission(1.0, {"phases": ["clean"]})
        store.end_mission(done, 5.0)
        dead = await store.start_mission(10.0, {"phases": ["clean"]})
        store.add_cleaning("r1", (1, 1), 12.0, 2.0, mission_id=dead)
        store.add_dirt("r1", (1, 2), 14.5, 3.0, mission_id=dead)
        # The process dies here: its mission never ends (closing the store does not end it).
        await store.aclose()
        return done, dead

    done, dead = run_virtual(first)
    with Store(tmp_path) as s:
        (m,) = s.interrupted
        assert (m.id, m.started_t, m.ended_t, m.config) == (dead, 10.0, 14.5, {"phases": ["clean"]})
        rows = run_virtual(s.missions)
    by_id = {r["id"]: r for r in rows}
    assert by_id[done]["status"] == "done" and by_id[done]["ended_t"] == 5.0
    assert by_id[dead]["status"] == INTERRUPTED and by_id[dead]["ended_t"] == 14.5
    with Store(tmp_path) as s:
        assert s.interrupted == ()  # closed once


# -- store errors: a full disk ---------------------------------------------------------------


def test_a_full_disk_holds_rows_logs_and_reports_and_writes_them_when_room_returns(
    tmp_path: Path,
) -> None:
    disks = wrap = FullDisks()

    heard: list[StoreHealth] = []
    with structlog.testing.capture_logs() as logs, Store(tmp_path, wrap_connection=wrap) as s:
        s.add_error_listener(heard.append)
        s.add_dirt("r1", (0, 0), 0.0, 1.0)
        s.flush_blocking()
        assert s.health().ok and s.health().committed_rows == 1
        disks[0].full = True
        for i in range(200):
            s.add_dirt("r1", (i % 7, 0), float(i), 1.0)
        s.flush_blocking()
        h = s.health()
        # Nothing lost: the rows wait in memory for room.
        assert h.rows_held == 200 and h.rows_dropped == 0 and h.committed_rows == 1
        assert h.failed_batches >= 1 and h.consecutive_failed_batches == h.failed_batches
        assert not h.ok and h.last_error is not None and "disk is full" in h.last_error
        assert heard and heard[-1].rows_held == h.rows_held and not heard[-1].ok
        failed = [e for e in logs if e["event"] == "store_write_failed"]
        # Logged on the 1st, 2nd, 4th, 8th ... refusal in a row, not on every retry.
        assert 1 <= len(failed) <= h.failed_batches
        assert all(e["log_level"] == "error" for e in failed)
        assert failed[-1]["held"] == 200 and "disk is full" in failed[-1]["error"]
        # Room again: the held rows go first, with no new write needed to trigger them.
        disks[0].full = False
        deadline = time.monotonic() + 10
        while s.health().rows_held and time.monotonic() < deadline:
            time.sleep(0.05)
        s.flush_blocking()
        h = s.health()
        assert h.ok and h.rows_held == 0 and h.committed_rows == 201 and h.rows_dropped == 0
        assert h.as_dict()["ok"] is True
        assert len(s.dirt_history_blocking()) == 201


def test_a_disk_full_for_long_drops_only_the_oldest_past_the_cap(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import controller.runtime.store as store_mod

    monkeypatch.setattr(store_mod, "MAX_HELD_ROWS", 50)
    disks = wrap = FullDisks()

    with Store(tmp_path, wrap_connection=wrap) as s:
        disks[0].full = True
        for i in range(120):
            s.add_dirt("r1", (i, 0), float(i), 1.0)
            if i % 10 == 9:
                s.flush_blocking()
        s.flush_blocking()
        assert s.health().rows_held == 50 and s.health().rows_dropped == 70
        disks[0].full = False
        s.add_dirt("r1", (999, 0), 999.0, 1.0)
        s.flush_blocking()
        kept = s.dirt_history_blocking()
        # The newest 50 held rows and the new one.
        assert len(kept) == 51
