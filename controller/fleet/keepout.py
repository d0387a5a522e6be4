"""Keeps the fleet's no-go zones: the config's ``[[keepout]]`` and the operator's own, stored.

The config's zones are the site's (a pit, a stairwell), set by whoever wrote the file; an
operator adds their own at run time (a wet floor, a pallet parked for the day) with the
``keepout`` control command, which keeps them in the store (meta ``keepout:operator``) so
they outlive a restart.  The zones in effect are both; changing them rebuilds the cleaning
grid on the current map, between missions only (a running plan was made without them).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Protocol

import numpy as np

from controller.fleet.options import FleetOptions
from controller.runtime.config import Keepout, KeepoutPolygon
from controller.runtime.store import Store

#: Where the operator's zones are kept in the store.
KEEPOUT_KEY = "keepout:operator"
#: More zones than this is a mistake (a script gone wrong), not a floor.
MAX_ZONES = 256
#: A config polygon is kept out of as rectangles this tall (rows of the map's own 5 cm cells):
#: the fleet's grids take rectangles, and a polygon's bounding box would also close the floor
#: beside a slanted or L-shaped zone.
POLYGON_STEP_M = 0.05

Zone = tuple[float, float, float, float]  # x0, y0, x1, y1 in map metres


class KeepoutHost(Protocol):
    """What changing the zones uses of the fleet."""

    options: FleetOptions
    config_keepout: tuple[Zone, ...]
    operator_keepout: tuple[Zone, ...]


def parse_zones(raw: Any) -> tuple[Zone, ...]:
    """Zones from JSON (``[[x0, y0, x1, y1], ...]``); ValueError naming the bad one."""
    if not isinstance(raw, list):
        raise ValueError("zones must be a list of [x0, y0, x1, y1]")
    if len(raw) > MAX_ZONES:
        raise ValueError(f"at most {MAX_ZONES} zones, got {len(raw)}")
    out = []
    for i, z in enumerate(raw):
        if not (isinstance(z, list | tuple) and len(z) == 4):
            raise ValueError(f"zone {i}: must be [x0, y0, x1, y1], got {z!r}")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in z):
            raise ValueError(f"zone {i}: coordinates must be numbers, got {z!r}")
        x0, y0, x1, y1 = (float(v) for v in z)
        if not all(math.isfinite(v) and abs(v) <= 1e5 for v in (x0, y0, x1, y1)):
            raise ValueError(f"zone {i}: coordinates must be finite metres, got {z!r}")
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"zone {i}: needs x0 < x1 and y0 < y1, got {z!r}")
        out.append((x0, y0, x1, y1))
    return tuple(out)


async def stored_zones(store: Store) -> tuple[Zone, ...]:
    """The operator's zones kept in the store (none if absent; unreadable ones are an error:
    a zone silently lost could send a robot into a pit)."""
    raw = await store.meta(KEEPOUT_KEY)
    if raw is None:
        return ()
    try:
        return parse_zones(raw)
    except ValueError as e:
        raise ValueError(f"store meta {KEEPOUT_KEY!r}: {e}") from None


def in_effect(host: KeepoutHost) -> tuple[Zone, ...]:
    return host.config_keepout + host.operator_keepout


def set_operator_zones(host: KeepoutHost, zones: tuple[Zone, ...]) -> None:
    """Make ``zones`` the operator's: the fleet's options then carry config + operator zones
    (the caller rebuilds the grid on the current map)."""
    host.operator_keepout = zones
    host.options = dataclasses.replace(host.options, keepout=in_effect(host))


def as_json(zones: tuple[Zone, ...]) -> list[list[float]]:
    return [list(z) for z in zones]


def config_zones(keepouts: tuple[Keepout, ...], step: float = POLYGON_STEP_M) -> tuple[Zone, ...]:
    """The config's ``[[keepout]]`` as rectangles: each rectangle itself, each polygon as
    :func:`polygon_rectangles`."""
    out: list[Zone] = []
    for k in keepouts:
        if isinstance(k, KeepoutPolygon):
            out.extend(polygon_rectangles(k.points, step))
        else:
            out.append(k.bounds())
    return tuple(out)


def polygon_rectangles(points: tuple[tuple[float, float], ...], step: float) -> list[Zone]:
    """Rectangles, one per run of ``step`` squares in a row, that together cover the polygon:
    every square whose centre lies inside it (even-odd rule) or that one of its edges crosses.
    All of the polygon is covered, and at most a square's width beyond its outline."""
    if len(points) < 3 or not step > 0:
        raise ValueError(f"a polygon needs 3 or more points and step > 0, got {points!r}")
    pts = np.asarray(points, dtype=np.float64)
    x0, y0 = pts.min(axis=0)
    cols = max(1, math.ceil((pts[:, 0].max() - x0) / step))
    rows = max(1, math.ceil((pts[:, 1].max() - y0) / step))
    cx = x0 + (np.arange(cols) + 0.5) * step
    cy = y0 + (np.arange(rows) + 0.5) * step
    gx, gy = np.meshgrid(cx, cy)  # [row, col], row 0 at the bottom
    inside = np.zeros(gx.shape, dtype=bool)
    on_edge = np.zeros(gx.shape, dtype=bool)
    for (ax, ay), (bx, by) in zip(pts, np.roll(pts, -1, axis=0), strict=True):
        crosses = (ay > gy) != (by > gy)  # the edge spans this row's height (half-open)
        with np.errstate(divide="ignore", invalid="ignore"):
            at_x = ax + (gy - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (gx < at_x)
        # The edge's own squares, so a sliver thinner than a square is never missed.
        n = max(2, math.ceil(math.hypot(bx - ax, by - ay) / (step / 4)) + 1)
        ex, ey = np.linspace(ax, bx, n), np.linspace(ay, by, n)
        c = np.clip(((ex - x0) / step).astype(np.int64), 0, cols - 1)
        r = np.clip(((ey - y0) / step).astype(np.int64), 0, rows - 1)
        on_edge[r, c] = True
    inside |= on_edge
    out: list[Zone] = []
    for r in range(rows):
        row = np.concatenate(([False], inside[r], [False]))
        edges = np.flatnonzero(row[1:] != row[:-1])
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            lo_x, hi_x = float(x0 + a * step), float(x0 + b * step)
            out.append((lo_x, float(y0 + r * step), hi_x, float(y0 + (r + 1) * step)))
    return out
