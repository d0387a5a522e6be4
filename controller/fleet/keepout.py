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

from controller.fleet.options import FleetOptions
from controller.runtime.store import Store

#: Where the operator's zones are kept in the store.
KEEPOUT_KEY = "keepout:operator"
#: More zones than this is a mistake (a script gone wrong), not a floor.
MAX_ZONES = 256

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
