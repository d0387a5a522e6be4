"""A small simulated hall for the fleet and mission tests, a fleet run on it in virtual time, and test-only links and truth."""

from __future__ import annotations

import json
import math
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np

from controller.eval.fleet_on_sim import Harness, fleet_on_sim
from controller.fleet.options import FleetOptions
from controller.runtime.clock import run_virtual
from controller.sim.inprocess import SimWorld
from controller.sim.worldfile import load_world
from oi.link import Link

RES = 0.05
W_M, H_M = 4.4, 3.2  # a small hall: 11 x 8 cleaning cells inside a 0.1 m wall


NIGHT_S = 3600.0  # the small world's dirt cycle


def write_small_world(
    d: Path,
    *,
    box: bool = True,
    hotspots: bool = True,
    cliff: list[float] | None = None,
    cabinet: bool = False,
) -> Path:
    """A ROS map + world file: walls round the edge, one box, three docks on the south wall.
    With ``cabinet`` a second box stands against the west wall: the hall with one box in the
    middle looks nearly the same turned half round, which no global search can tell apart."""
    w, h = round(W_M / RES), round(H_M / RES)
    img = np.full((h, w), 254, dtype=np.uint8)  # row 0 = top
    img[:2, :] = img[-2:, :] = 0
    img[:, :2] = img[:, -2:] = 0
    if box:
        # A machine in the middle: x 2.0..2.6, y 1.6..2.2.
        img[h - int(2.2 / RES) : h - int(1.6 / RES), int(2.0 / RES) : int(2.6 / RES)] = 0
    if cabinet:
        # x 0.1..0.5, y 1.9..2.7: against the west wall, north of the middle.
        img[h - int(2.7 / RES) : h - int(1.9 / RES), int(0.1 / RES) : int(0.5 / RES)] = 0
    (d / "small.pgm").write_bytes(f"P5\n{w} {h}\n255\n".encode() + img.tobytes())
    (d / "small.yaml").write_text(
        "image: small.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    spec: dict[str, Any] = {
        "name": "small",
        "map": "small.yaml",
        "resolution": RES,
        "docks": [
            {"name": f"d{i + 1}", "pose": [x, 0.36, -math.pi / 2]}
            for i, x in enumerate((1.0, 2.2, 3.4))
        ],
        "cliffs": [cliff] if cliff else [],
        "dirt": {
            # An hour's dirt on the floor at the start, little more during a 3-minute
            # mission: what the robots leave is what they failed to pick up.
            "cycle_s": 3600,
            "initial_cycles": 1,
            "pickup_tau_s": 0.1,  # a strong vacuum: one pass takes most of the swath
            "background": 12,
            "hotspots": [{"center": [1.0, 2.4], "peak": 360, "sigma": 0.4}] if hotspots else [],
        },
    }
    path = d / "small.json"
    path.write_text(json.dumps(spec))
    return path


def map_from_world(world_json: Path) -> tuple[np.ndarray, float, tuple[float, float, float]]:
    """The world's own map as the fleet would store it (ROS int8, row 0 bottom)."""
    from controller.mapping.mapfiles import load_ros_map

    occ, res, origin = load_ros_map(world_json.parent / "small.yaml")
    return occ[::-1].copy(), res, origin


Scenario = Callable[[Harness], Awaitable[Any]]


def run_fleet(
    world_json: Path,
    state_dir: Path,
    scenario: Scenario,
    *,
    robots: int = 3,
    seed: int = 1,
    options: FleetOptions | None = None,
    wrap_oi: Callable[[str, Link], Link] | None = None,
    start: float = 0.0,
) -> Any:
    """Run ``scenario`` against a fleet on an in-process SimWorld, in virtual time
    (:func:`controller.eval.fleet_on_sim.fleet_on_sim`, the experiment's harness)."""

    async def main() -> Any:
        world, dirt = load_world(world_json)
        sim = SimWorld(world, robots, seed=seed, dirt=dirt)
        try:
            # Calendar time = virtual time: a second run started later (``start``) continues
            # the first one's history, as a real restart does.
            async with fleet_on_sim(
                sim,
                state_dir,
                options
                or FleetOptions(
                    survey_passes=2,
                    seed=seed,
                    localization_workers=1,
                    # A night of dirt between the survey passes and before the clean, as
                    # ``cleanfleet sim`` runs it: each pass reads what fell since the last.
                    survey_interval_s=NIGHT_S,
                    wait_before_clean_s=NIGHT_S,
                ),
                nights=np.random.default_rng([seed, 7]),
                wrap_oi=wrap_oi,
            ) as h:
                return await scenario(h)
        finally:
            sim.close()

    return run_virtual(main, start=start)


class FaultyLink:
    """A host-side link with knobs: ``stalled`` swallows everything the robot sends (a dead
    TX line: silence, not end of stream), ``garbage`` is spliced into the next read once.
    Writes always go through, so the controller's stop commands still reach the robot."""

    def __init__(self, inner: Link) -> None:
        self.inner = inner
        self.url = inner.url  # a Link like any other (the supervisor logs and counts by it)
        self.dropped_bytes = 0
        self.stalled = False
        self.garbage = b""

    async def read(self, max_bytes: int = 4096) -> bytes:
        while True:
            data = await self.inner.read(max_bytes)
            if not data:
                return b""
            if self.stalled:
                continue  # keep draining: the robot's UART does not wait for us
            if self.garbage:
                k = len(data) // 2
                data, self.garbage = data[:k] + self.garbage + data[k:], b""
            return data

    async def write(self, data: bytes) -> None:
        await self.inner.write(data)

    async def drain(self) -> None:
        await self.inner.drain()

    def pending(self) -> int:
        return self.inner.pending()

    def close(self) -> None:
        self.inner.close()

    async def aclose(self) -> None:
        await self.inner.aclose()


def truth_dirt_on(
    sim: SimWorld, grid: Any, cells: set[tuple[int, int]], core_m: float = 0.125
) -> float:
    """True dirt on the cores of the given cleaning cells (evaluation only): every 5 cm pixel
    of the world's dirt field whose centre lies within ``core_m`` of a cell centre in x and
    y.  A robot driving through a cell in either direction passes its 0.3 m inlet over that
    square; the rest of a 0.4 m cell is only swept when a neighbour's lane is driven."""
    w = sim.world
    rows, cols = w.shape
    ys = w.origin[1] + (np.arange(rows) + 0.5) * w.resolution
    xs = w.origin[0] + (np.arange(cols) + 0.5) * w.resolution
    fx = (xs - grid.origin[0]) / grid.cell_size
    fk = (ys - grid.origin[1]) / grid.cell_size
    gx, gk = np.floor(fx).astype(int), np.floor(fk).astype(int)
    core_x = np.abs(fx - gx - 0.5) * grid.cell_size <= core_m
    core_y = np.abs(fk - gk - 0.5) * grid.cell_size <= core_m
    gr = grid.rows - 1 - gk
    ok_r = (gr >= 0) & (gr < grid.rows) & core_y
    ok_c = (gx >= 0) & (gx < grid.cols) & core_x
    mask = np.zeros((grid.rows, grid.cols), dtype=bool)
    for r, c in cells:
        mask[r, c] = True
    sub = mask[np.clip(gr, 0, grid.rows - 1)][:, np.clip(gx, 0, grid.cols - 1)]
    inside = sub & ok_r[:, None] & ok_c[None, :]
    return float(w.dirt.amount[inside].sum())
