"""Adopts the fleet's map (the localizers' map and the cleaning grid laid on it), saves it as
map_server files in the store, and loads the latest stored one."""

from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.fleet.fleet import Fleet
from controller.mapping.explore import cleaning_grid
from controller.mapping.sweep import strip_cells, sweep_points
from planner.grid import Grid

F64 = npt.NDArray[np.float64]
I8 = npt.NDArray[np.int8]


def set_map(
    fleet: Fleet, occupancy: I8, resolution: float, origin: tuple[float, float, float]
) -> Grid:
    """Adopt a map (ROS int8, row 0 at the bottom): the localizers' and the cleaning grid."""
    grid, points = map_cells(fleet, occupancy, resolution, origin)
    adopt_map(fleet, occupancy, resolution, origin, grid, points)
    return grid


def map_cells(
    fleet: Fleet,
    occupancy: I8,
    resolution: float,
    origin: tuple[float, float, float],
    cell_size_m: float | None = None,
) -> tuple[Grid, F64 | None]:
    """The cleaning grid of a map and where each cell is driven through (None: the centres),
    of the fleet's cell size or of ``cell_size_m``.  Reads the fleet's options and docks
    only, so a worker thread may run it (the grid's placement search and the sweep points
    take ~80 ms on a factory map)."""
    opts = fleet.options
    grid = cleaning_grid(
        occupancy,
        resolution,
        origin,
        cell_size=opts.cell_size_m if cell_size_m is None else cell_size_m,
        robot_radius=opts.robot_radius_m,
        keepout=opts.keepout,
        align=opts.align_grid,
    )
    if opts.hug_margin_m <= 0:
        return grid, None
    points = sweep_points(
        grid,
        occupancy,
        resolution,
        origin,
        robot_radius=opts.robot_radius_m,
        margin=opts.hug_margin_m,
        avoid=[u.spec.dock[:2] for u in fleet.units.values()],
        keepout=opts.keepout,
        reach=opts.hug_reach_m,
    )
    return grid, points


def strips_again(fleet: Fleet, grid: Grid) -> npt.NDArray[np.bool_] | None:
    """The cells of ``grid``, the fleet's current one, whose wall-hugging point leaves a strip of their
    floor unswept (``FleetOptions.strip_again_m``): an edge pass's tour drives them again.
    None when there are none to find (no map, another grid, no moved points, or the option
    is 0).  Reads
    the fleet's map and grid only, so a worker thread may run it."""
    opts = fleet.options
    state = fleet.grid.state()
    if opts.strip_again_m <= 0 or fleet.occupancy is None or state.grid is None:
        return None
    if state.points is None or state.grid is not grid:
        return None
    occ, res, origin = fleet.occupancy
    return strip_cells(
        state.grid,
        state.points,
        occ,
        res,
        origin,
        robot_radius=opts.robot_radius_m,
        margin=opts.hug_margin_m,
        min_strip=opts.strip_again_m,
    )


def adopt_map(
    fleet: Fleet,
    occupancy: I8,
    resolution: float,
    origin: tuple[float, float, float],
    grid: Grid,
    points: F64 | None,
) -> None:
    """Make ``map_cells``' result the fleet's map and cleaning grid (on the event loop), and
    give every robot a localizer on it (:meth:`Fleet.map_adopted`): whatever set the map,
    every task that moves a robot on it runs localized."""
    fleet.occupancy = (np.asarray(occupancy, dtype=np.int8), float(resolution), origin)
    fleet.grid.grid = grid
    if points is not None:
        fleet.grid.set_points(points)
    fleet.map_adopted()


async def save_map(fleet: Fleet, path: str | None) -> dict[str, Any]:
    """Write the map as map_server YAML + PGM (``path``, or the store's directory) and record
    it in the store."""
    from controller.mapping.mapfiles import save_ros_map

    if fleet.occupancy is None:
        raise ValueError("no map yet: survey first")
    occ, res, origin = fleet.occupancy
    target = Path(path) if path is not None else fleet.store.state_dir / "maps" / "map.yaml"
    target.parent.mkdir(parents=True, exist_ok=True)
    # map_server images have row 0 at the top; the fleet keeps ROS grids with row 0 at the bottom.
    pgm = await asyncio.to_thread(save_ros_map, target, occ[::-1], res, origin)
    await fleet.store.save_map(
        "map", fleet.clock.wall(), yaml=target.read_text(), image=pgm.read_bytes(), path=target
    )
    return {"yaml": str(target), "pgm": str(pgm)}


async def load_stored_map(fleet: Fleet) -> bool:
    """Adopt the latest map in the store; False when there is none."""
    from controller.mapping.mapfiles import load_ros_map

    stored = await fleet.store.latest_map()
    if stored is None:
        return False
    if stored.yaml is not None and stored.image is not None:
        with tempfile.TemporaryDirectory() as d:
            y = Path(d) / "map.yaml"
            y.write_text(stored.yaml)
            image = next(
                (
                    line.split(":", 1)[1].strip()
                    for line in stored.yaml.splitlines()
                    if line.startswith("image:")
                ),
                "map.pgm",
            )
            (Path(d) / Path(image).name).write_bytes(stored.image)
            occ, res, origin = load_ros_map(y)
    elif stored.path is not None:
        occ, res, origin = load_ros_map(stored.path)
    else:
        return False
    set_map(fleet, occ[::-1].copy(), res, (origin[0], origin[1], origin[2]))
    return True
