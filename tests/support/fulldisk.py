"""A store connection whose disk can be made full: writes fail while its ``full`` flag is set."""

from __future__ import annotations

import sqlite3
from typing import Any, cast


class FullDisk:
    """The store writer's connection on a disk that fills up: writes fail while ``full``."""

    def __init__(self, con: sqlite3.Connection) -> None:
        self.con = con
        self.full = False

    def execute(self, sql: str, params: Any = ()) -> sqlite3.Cursor:
        if self.full and sql.lstrip().upper().startswith(("INSERT", "UPDATE")):
            raise sqlite3.OperationalError("database or disk is full")
        return self.con.execute(sql, params)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.con, name)


class FullDisks:
    """A ``wrap_connection`` for Store that keeps every wrapped connection for the test."""

    def __init__(self) -> None:
        self.disks: list[FullDisk] = []

    def __call__(self, con: sqlite3.Connection) -> sqlite3.Connection:
        self.disks.append(FullDisk(con))
        return cast(sqlite3.Connection, self.disks[-1])

    def __getitem__(self, i: int) -> FullDisk:
        return self.disks[i]
