"""Defines the store's tables and brings a store made by older code up to them, in place."""

from __future__ import annotations

import sqlite3

SCHEMA_VERSION = 3

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS missions (
    id INTEGER PRIMARY KEY,
    started_t REAL NOT NULL,
    ended_t REAL,
    status TEXT NOT NULL,
    config TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS dirt_observations (
    id INTEGER PRIMARY KEY,
    mission_id INTEGER REFERENCES missions(id),
    robot TEXT NOT NULL,
    r INTEGER NOT NULL,
    c INTEGER NOT NULL,
    t REAL NOT NULL,
    reading REAL NOT NULL,
    x REAL,
    y REAL,
    cell_m REAL
);
CREATE INDEX IF NOT EXISTS dirt_by_cell ON dirt_observations (r, c, t);
CREATE TABLE IF NOT EXISTS cleaning_events (
    id INTEGER PRIMARY KEY,
    mission_id INTEGER REFERENCES missions(id),
    robot TEXT NOT NULL,
    r INTEGER NOT NULL,
    c INTEGER NOT NULL,
    t REAL NOT NULL,
    duration_s REAL NOT NULL,
    x REAL,
    y REAL,
    cell_m REAL
);
CREATE INDEX IF NOT EXISTS cleaning_by_cell ON cleaning_events (r, c, t);
CREATE TABLE IF NOT EXISTS maps (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    t REAL NOT NULL,
    yaml TEXT,
    image BLOB,
    path TEXT
);
CREATE TABLE IF NOT EXISTS robot_events (
    id INTEGER PRIMARY KEY,
    robot TEXT NOT NULL,
    t REAL NOT NULL,
    kind TEXT NOT NULL,
    detail TEXT NOT NULL DEFAULT '{}'
);
"""


def migrate(con: sqlite3.Connection) -> None:
    """Bring a store made by older code up to this schema: schema 1 had no cell centres
    (x, y), schema 2 no cell size (cell_m). Their rows keep NULL there: read by (row, col)
    without a centre, and as a cell of today's size without a size."""
    for table in ("dirt_observations", "cleaning_events"):
        have = {row[1] for row in con.execute(f"PRAGMA table_info({table})")}
        for col in ("x", "y", "cell_m"):
            if col not in have:
                con.execute(f"ALTER TABLE {table} ADD COLUMN {col} REAL")
