"""Handles the simulator's world files, each a map (ROS YAML+PGM or MovingAI) plus JSON.

The JSON says what a map cannot::

    {
      "name": "factory",
      "map": "factory.yaml",            # ROS map_server YAML, or a MovingAI ".map"
      "map_cell_m": 0.4,                # MovingAI only: metres per map cell
      "resolution": 0.05,               # simulation grid (m); the map is resampled to it
      "walls": [[x1, y1, x2, y2], ...], # extra walls (segments), "wall_thickness" m thick
      "obstacles": [[xmin, ymin, xmax, ymax], ...],
      "cliffs": [[xmin, ymin, xmax, ymax], ...],   # drop-offs
      "docks": [{"name": "d1", "pose": [x, y, theta]}, ...],  # docked robot pose, rad
      "floor": "hard",                  # "hard" (default) or "carpet": the whole floor...
      "floors": [{"rect": [xmin, ymin, xmax, ymax], "floor": "carpet"}, ...],  # ...and regions
      "dirt": {"cycle_s": 3600, "background": 2, "initial_cycles": 1,
               "head": "calibrated",    # or "legacy" (controller.sim.dirt, docs/physics.md)
               "pickup_tau_s": 0.5,     # the legacy head's time constant
               "hotspots": [{"rect": [...], "peak": 60, "sigma": 0.35},
                            {"center": [x, y], "peak": 40, "sigma": 0.5}]}
    }

Dirt figures are dirt units per 0.4 m cell per cycle (see :mod:`controller.sim.dirt`).
Relative paths resolve against the JSON file's directory.  The factory floor ships as package
data (``controller/sim/worlds/``), so a regular ``pip install .`` runs ``cleanfleet sim`` too.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import math
from dataclasses import dataclass
from importlib.resources import as_file, files
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.mapping import mapfiles as maps
from controller.sim.dirt import FLOOR_ORDER, DirtField, FloorKind, HeadKind, HeadModel, rate_grid
from controller.sim.world import ROBOT_RADIUS_M, DockSpec, World

BoolGrid = npt.NDArray[np.bool_]

# Copies of the worlds folder made for a zipped install, removed at exit.
_EXTRACTED = contextlib.ExitStack()
atexit.register(_EXTRACTED.close)


def shipped_worlds() -> Path:
    """The folder of the worlds shipped as package data, as a real directory.

    A world file names its map relative to itself, so the whole folder must be on disk: in a
    source tree or a wheel install it already is (``files()`` is a plain path); from a zip,
    ``as_file`` copies the folder out (Python 3.12+) for the life of the process."""
    res = files("controller.sim") / "worlds"
    if isinstance(res, Path):
        return res
    return _EXTRACTED.enter_context(as_file(res))


DEFAULT_WORLD = shipped_worlds() / "factory.json"


@dataclass(frozen=True)
class DirtSettings:
    cycle_s: float = 3600.0
    initial_cycles: float = 1.0
    pickup_tau_s: float = 0.5
    head: HeadKind = HeadKind.CALIBRATED


@dataclass(frozen=True)
class FloorMap:
    """A map file as the simulator reads it: solid cells, row 0 at the bottom (world y up)."""

    occupied: BoolGrid  # True = occupied or unknown: a simulated floor has no unknown
    resolution: float  # metres per map cell
    origin: tuple[float, float]  # world position of the lower-left corner


def load_floor_map(path: Path, map_cell_m: float = 0.4) -> FloorMap:
    """A ROS map_server YAML (map_server's own semantics, via :mod:`controller.mapping.mapfiles`) or a
    MovingAI ``.map`` (``map_cell_m`` metres per cell, lower-left corner at the origin)."""
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        occ, res, origin = maps.load_ros_map(path)
        # controller.mapping.mapfiles keeps image order (row 0 at the top); the world's row 0 is y = 0.
        return FloorMap(np.flipud(occ != 0).copy(), res, (origin[0], origin[1]))
    if suffix == ".map":
        if not map_cell_m > 0:
            raise ValueError(f"map_cell_m must be > 0 m, got {map_cell_m!r}")
        grid = maps.load_grid(path, cell_size=map_cell_m)
        return FloorMap(np.flipud(~grid.free).copy(), map_cell_m, grid.origin)
    raise ValueError(f"map must be a ROS .yaml or a MovingAI .map, got {path.name!r}")


def _resample(m: FloorMap, resolution: float) -> BoolGrid:
    """Nearest-cell resampling of a map onto the simulation grid."""
    if math.isclose(m.resolution, resolution, rel_tol=1e-9):
        return m.occupied
    rows, cols = m.occupied.shape
    R = round(rows * m.resolution / resolution)
    C = round(cols * m.resolution / resolution)
    src_r = np.minimum(((np.arange(R) + 0.5) * resolution / m.resolution).astype(int), rows - 1)
    src_c = np.minimum(((np.arange(C) + 0.5) * resolution / m.resolution).astype(int), cols - 1)
    picked: npt.NDArray[np.bool_] = m.occupied[np.ix_(src_r, src_c)]
    return picked


def _fill_rects(
    grid: BoolGrid, origin: tuple[float, float], res: float, rects: list[list[float]], what: str
) -> None:
    rows, cols = grid.shape
    for i, rect in enumerate(rects):
        if len(rect) != 4:
            raise ValueError(f"{what}[{i}] must be [xmin, ymin, xmax, ymax], got {rect!r}")
        x0, y0, x1, y1 = rect
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"{what}[{i}] needs xmax > xmin and ymax > ymin, got {rect!r}")
        c0 = max(math.floor((x0 - origin[0]) / res + 1e-9), 0)
        c1 = min(math.ceil((x1 - origin[0]) / res - 1e-9), cols)
        r0 = max(math.floor((y0 - origin[1]) / res + 1e-9), 0)
        r1 = min(math.ceil((y1 - origin[1]) / res - 1e-9), rows)
        grid[r0:r1, c0:c1] = True


def _draw_walls(
    grid: BoolGrid, origin: tuple[float, float], res: float, walls: list[list[float]], thick: float
) -> None:
    rows, cols = grid.shape
    xs = origin[0] + (np.arange(cols) + 0.5) * res
    ys = origin[1] + (np.arange(rows) + 0.5) * res
    X, Y = np.meshgrid(xs, ys)
    for i, wall in enumerate(walls):
        if len(wall) != 4:
            raise ValueError(f"walls[{i}] must be [x1, y1, x2, y2], got {wall!r}")
        x1, y1, x2, y2 = wall
        vx, vy = x2 - x1, y2 - y1
        L2 = vx * vx + vy * vy
        u = np.clip(((X - x1) * vx + (Y - y1) * vy) / L2, 0.0, 1.0) if L2 > 0 else 0.0
        d2 = (X - (x1 + u * vx)) ** 2 + (Y - (y1 + u * vy)) ** 2
        grid[d2 <= (0.5 * thick) ** 2] = True


def world_from_dict(spec: dict[str, Any], base: Path) -> tuple[World, DirtSettings]:
    """Build a :class:`World` from a parsed world file; ``base`` resolves relative paths."""
    res = float(spec.get("resolution", 0.05))
    if not 0 < res <= 0.2:
        raise ValueError(f"resolution must be in (0, 0.2] m, got {res!r}")
    map_name = spec.get("map")
    if not map_name:
        raise ValueError("world file needs a 'map'")
    map_path = Path(map_name) if Path(map_name).is_absolute() else base / map_name
    m = load_floor_map(map_path, float(spec.get("map_cell_m", 0.4)))
    return build_world(
        _resample(m, res),
        res,
        m.origin,
        obstacles=spec.get("obstacles", []),
        walls=spec.get("walls", []),
        wall_thickness=float(spec.get("wall_thickness", 0.05)),
        cliffs=spec.get("cliffs", []),
        docks=spec.get("docks", []),
        dirt=spec.get("dirt", {}),
        name=str(spec.get("name", "world")),
        floor=spec.get("floor", FloorKind.HARD.value),
        floors=spec.get("floors", []),
    )


def build_world(
    inner: BoolGrid,
    res: float,
    origin: tuple[float, float],
    *,
    obstacles: list[list[float]] = (),  # type: ignore[assignment]
    walls: list[list[float]] = (),  # type: ignore[assignment]
    wall_thickness: float = 0.05,
    cliffs: list[list[float]] = (),  # type: ignore[assignment]
    docks: list[dict[str, Any]] = (),  # type: ignore[assignment]
    dirt: dict[str, Any] | None = None,
    name: str = "world",
    floor: str = FloorKind.HARD.value,
    floors: list[dict[str, Any]] = (),  # type: ignore[assignment]
) -> tuple[World, DirtSettings]:
    """A world from an occupancy grid (row 0 at the bottom, True = solid) plus world-file
    items (same meaning as the JSON keys)."""
    # A solid border wider than a robot keeps every lookup in range.
    pad = math.ceil(ROBOT_RADIUS_M / res) + 2
    occupied = np.pad(np.asarray(inner, dtype=bool), pad, constant_values=True)
    origin = (origin[0] - pad * res, origin[1] - pad * res)
    _fill_rects(occupied, origin, res, list(obstacles), "obstacles")
    _draw_walls(occupied, origin, res, list(walls), wall_thickness)
    cliff = np.zeros_like(occupied)
    _fill_rects(cliff, origin, res, list(cliffs), "cliffs")
    cliff &= ~occupied

    dock_specs = []
    for i, d in enumerate(docks):
        pose = d.get("pose")
        if not (isinstance(pose, list | tuple) and len(pose) == 3):
            raise ValueError(f"docks[{i}].pose must be [x, y, theta], got {pose!r}")
        dock_specs.append(DockSpec(str(d.get("name", f"d{i + 1}")), *(float(v) for v in pose)))

    ds = dirt or {}
    settings = DirtSettings(
        cycle_s=float(ds.get("cycle_s", 3600.0)),
        initial_cycles=float(ds.get("initial_cycles", 1.0)),
        pickup_tau_s=float(ds.get("pickup_tau_s", 0.5)),
        head=_enum(HeadKind, ds.get("head", HeadKind.CALIBRATED.value), "dirt.head"),
    )
    if not settings.initial_cycles >= 0:
        raise ValueError(f"dirt.initial_cycles must be >= 0, got {settings.initial_cycles!r}")
    if not settings.pickup_tau_s > 0:
        raise ValueError(f"dirt.pickup_tau_s must be > 0 s, got {settings.pickup_tau_s!r}")
    rate = rate_grid(
        occupied.shape,
        res,
        origin,
        settings.cycle_s,
        float(ds.get("background", 2.0)),
        list(ds.get("hotspots", [])),
        ~occupied & ~cliff,
    )
    world = World(
        occupied=occupied,
        resolution=res,
        origin=origin,
        cliff=cliff,
        docks=dock_specs,
        dirt=DirtField(
            rate,
            head=HeadModel(settings.head),
            floor=_floor_grid(occupied.shape, origin, res, floor, list(floors)),
        ),
        name=name,
        pad=pad,
    )
    for dock in dock_specs:
        if world.clearance(dock.x, dock.y)[0] < ROBOT_RADIUS_M:
            raise ValueError(f"dock {dock.name!r} at ({dock.x}, {dock.y}) is inside an obstacle")
    return world, settings


def _enum(kind: Any, value: object, key: str) -> Any:
    """The member of enum ``kind`` named by a world-file string, or an error naming ``key``."""
    try:
        return kind(value)
    except ValueError:
        known = " | ".join(repr(m.value) for m in kind)
        raise ValueError(f"{key} must be {known}, got {value!r}") from None


def _floor_grid(
    shape: tuple[int, int],
    origin: tuple[float, float],
    res: float,
    floor: object,
    floors: list[dict[str, Any]],
) -> npt.NDArray[np.int8]:
    """Per cell, the floor type's index in FLOOR_ORDER: ``floor`` everywhere, then each of
    ``floors`` (later regions over earlier ones)."""
    base = _enum(FloorKind, floor, "floor")
    grid = np.full(shape, FLOOR_ORDER.index(base), dtype=np.int8)
    for i, region in enumerate(floors):
        if not isinstance(region, dict) or "rect" not in region or "floor" not in region:
            raise ValueError(f"floors[{i}] must be {{'rect': [...], 'floor': ...}}, got {region!r}")
        kind = _enum(FloorKind, region["floor"], f"floors[{i}].floor")
        mask = np.zeros(shape, dtype=bool)
        _fill_rects(mask, origin, res, [list(region["rect"])], f"floors[{i}].rect")
        grid[mask] = FLOOR_ORDER.index(kind)
    return grid


def load_world(path: Path | str | None = None) -> tuple[World, DirtSettings]:
    """Load a world JSON file (the shipped factory floor by default)."""
    p = Path(path) if path is not None else DEFAULT_WORLD
    spec = json.loads(p.read_text())
    if not isinstance(spec, dict):
        raise ValueError(f"{p}: a world file is a JSON object")
    return world_from_dict(spec, p.parent)


def keepout_of(path: Path | str) -> tuple[tuple[float, float, float, float], ...]:
    """The world file's drop-offs as no-go rectangles (xmin, ymin, xmax, ymax): what an
    operator marks for a pit the laser cannot see, as a Roomba owner sets a virtual wall.
    The fleet reads nothing else of the simulator's geometry."""
    spec = json.loads(Path(path).read_text())
    return tuple((float(a), float(b), float(c), float(d)) for a, b, c, d in spec.get("cliffs", []))


def dock_count(path: Path | str) -> int:
    """How many docks a world file places (a fleet needs one per robot); OSError or
    ValueError when the file cannot be read as a world."""
    p = Path(path)
    spec = json.loads(p.read_text())
    if not isinstance(spec, dict):
        raise ValueError(f"{p}: a world file is a JSON object")
    return len(spec.get("docks", []))
