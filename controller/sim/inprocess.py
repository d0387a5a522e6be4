"""Runs the simulated world in one process, with bodies, devices and byte links on a clock.

:class:`SimWorld` owns the floor, one :class:`~controller.sim.body.SimBody`, one
:class:`~oi.virtual_create2.VirtualCreate2` and one :class:`~controller.lidar.urg.VirtualURG04LX` per
robot, and a pair of in-memory links for each device.  The host ends are what a controller
gets: the same bytes a real robot and laser send, nothing else (docs/design.md §5).

One world tick is 15 ms of simulated time: dirt falls, then every device steps (and with it
its body, in robot order, so contacts between robots resolve the same way every run), then
every laser; output bytes go onto the links.  On :func:`controller.runtime.clock.run_virtual` a run is
deterministic for a seed.  :meth:`SimWorld.truth` is ground truth for evaluation only.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.lidar.urg import VirtualURG04LX
from controller.runtime.clock import Clock
from controller.sim.body import SimBody
from controller.sim.dirt import PAPER_CELL_M, block_sum
from controller.sim.dock import TOWER_RADIUS_M, Dock
from controller.sim.raycast import Fan, scan_fan
from controller.sim.world import ROBOT_RADIUS_M, World
from controller.sim.worldfile import DirtSettings
from oi.link import Link, memory_link_pair
from oi.virtual_create2 import VirtualCreate2

TICK_S = 0.015
DIRT_PERIOD_S = 1.0
# Running behind, bytes go out (and commands come in) every this many ticks (30 ms of
# simulated time): latency like a USB serial adapter's 16 ms latency timer on top of the
# OI's 15 ms frames, and half the socket writes.
FLUSH_TICKS = 2
LASER_MAX_RANGE_M = 6.0
# Builtin Clean runs about this long per square metre of floor before it heads home.
CLEAN_S_PER_M2 = 25.0


@dataclass
class SimRobot:
    """What a controller may use of a simulated robot: its two byte links and where its dock is."""

    name: str
    oi: Link  # host side of the Create 2's serial line
    laser: Link  # host side of the URG-04LX
    dock_pose: tuple[float, float, float] | None


@dataclass
class _Unit:
    robot: SimRobot
    body: SimBody
    device: VirtualCreate2
    laser: VirtualURG04LX
    oi_dev: Link
    laser_dev: Link


class SimWorld:
    """A world with ``n_robots`` robots, each starting on its dock (extra robots on free floor)."""

    def __init__(
        self,
        world: World,
        n_robots: int,
        seed: int = 0,
        *,
        dirt: DirtSettings | None = None,
        clean_duration_s: float | None = None,
        max_pending: int = 64 * 1024,
    ) -> None:
        if not 1 <= n_robots <= 256:
            raise ValueError(f"n_robots must be in 1..256, got {n_robots!r}")
        self.world = world
        self.seed = seed
        self.settings = dirt if dirt is not None else DirtSettings()
        self.time = 0.0
        self.ticks = 0
        self._rng = np.random.default_rng(seed)
        self._dirt_t = 0.0
        self.docks = [Dock(d) for d in world.docks]
        floor_m2 = float(world.free_area_mask().sum()) * world.resolution**2
        duration = clean_duration_s if clean_duration_s is not None else CLEAN_S_PER_M2 * floor_m2
        self._bodies: list[SimBody] = []
        self._units: list[_Unit] = []
        extra = _free_starts(world, self.docks, n_robots - len(self.docks))
        for i in range(n_robots):
            name = f"r{i + 1}"
            if i < len(self.docks):
                spec = self.docks[i].spec
                pose: tuple[float, float, float] = (spec.x, spec.y, spec.theta)
                dock_pose: tuple[float, float, float] | None = pose
            else:
                pose, dock_pose = extra[i - len(self.docks)], None
            body = SimBody(
                world,
                pose,
                seed=seed * 1000 + i,
                fleet=self._bodies,
                docks=self.docks,
                clean_duration_s=duration,
                pickup_tau_s=self.settings.pickup_tau_s,
                name=name,
            )
            device = VirtualCreate2(body, seed=seed * 1000 + i)
            laser = VirtualURG04LX(self._range_fn(body), seed=seed * 1000 + 500 + i)
            oi_host, oi_dev = memory_link_pair(max_pending, name=f"sim-{name}-oi")
            la_host, la_dev = memory_link_pair(max_pending, name=f"sim-{name}-laser")
            robot = SimRobot(name, oi_host, la_host, dock_pose)
            self._units.append(_Unit(robot, body, device, laser, oi_dev, la_dev))
        # The dirt that gathered since the last cleaning.
        initial = self.settings.initial_cycles * self.settings.cycle_s
        if initial > 0:
            self.world.dirt.deposit(initial, self._rng)

    @property
    def robots(self) -> list[SimRobot]:
        return [u.robot for u in self._units]

    def device(self, name: str) -> VirtualCreate2:
        """The virtual Create 2 of robot ``name`` (KeyError naming the robots otherwise)."""
        for u in self._units:
            if u.robot.name == name:
                return u.device
        raise KeyError(
            f"no robot {name!r} (robots: {', '.join(u.robot.name for u in self._units)})"
        )

    @property
    def bodies(self) -> list[SimBody]:
        return list(self._bodies)

    @property
    def devices(self) -> list[VirtualCreate2]:
        return [u.device for u in self._units]

    @property
    def lasers(self) -> list[VirtualURG04LX]:
        return [u.laser for u in self._units]

    def _range_fn(
        self, body: SimBody
    ) -> Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]]:
        # The laser asks with the same angle array every revolution: its sorted fan is kept
        # (and rebuilt should it ever ask with another array).
        fans: list[tuple[npt.NDArray[np.float64], Fan]] = []

        def ranges_mm(angles: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
            if not fans or fans[0][0] is not angles:
                fans[:] = [(angles, Fan(angles))]
            out = self._scan_from(body, fans[0][1])
            out *= 1000.0
            return out.reshape(np.shape(angles))

        return ranges_mm

    def _scan_from(self, body: SimBody, fan: Fan) -> npt.NDArray[np.float64]:
        others = [(b.x, b.y, ROBOT_RADIUS_M) for b in self._bodies if b is not body]
        others += [(d.ex, d.ey, TOWER_RADIUS_M) for d in self.docks]
        circles = np.array(others) if others else None
        return scan_fan(self.world, body.x, body.y, body.theta, fan, LASER_MAX_RANGE_M, circles)

    # -- stepping ---------------------------------------------------------------------------
    def step(self) -> None:
        """One world tick (15 ms of simulated time), without any I/O."""
        self._dirt_t += TICK_S
        if self._dirt_t >= DIRT_PERIOD_S - 1e-9:
            self.world.dirt.deposit(self._dirt_t, self._rng)
            self._dirt_t = 0.0
        for u in self._units:
            u.device.step(TICK_S)
        for u in self._units:
            u.laser.step(TICK_S)
        self.ticks += 1
        self.time = self.ticks * TICK_S

    async def _pump_in(self, link: Link, receive: Callable[[bytes], Any]) -> None:
        while True:
            data = await link.read(4096)
            if not data:
                return
            receive(data)

    async def _flush(self) -> None:
        for u in self._units:
            out = u.device.output()
            if out:
                await u.oi_dev.write(out)
            out = u.laser.output()
            if out:
                await u.laser_dev.write(out)

    async def run(
        self,
        clock: Clock,
        duration: float | None = None,
        on_tick: Callable[[SimWorld], None] | None = None,
    ) -> None:
        """Step the world on ``clock`` for ``duration`` simulated seconds (None: until cancelled)."""
        if duration is not None and not duration >= 0:
            raise ValueError(f"duration must be >= 0 s, got {duration!r}")
        end_tick = None if duration is None else self.ticks + round(duration / TICK_S)
        async with asyncio.TaskGroup() as tg:
            pumps = []
            for u in self._units:
                pumps.append(tg.create_task(self._pump_in(u.oi_dev, u.device.receive)))
                pumps.append(tg.create_task(self._pump_in(u.laser_dev, u.laser.receive)))
            try:
                start = clock.now()
                first = self.ticks
                last_flush = self.ticks
                while end_tick is None or self.ticks < end_tick:
                    self.step()
                    if on_tick is not None:
                        on_tick(self)
                    # Absolute schedule: a slow tick is caught up, not accumulated as drift.
                    wait = start + (self.ticks - first) * TICK_S - clock.now()
                    if wait > 0 or self.ticks - last_flush >= FLUSH_TICKS:
                        await self._flush()
                        last_flush = self.ticks
                        await clock.sleep(wait if wait > 0 else 0.0)
                await self._flush()
            finally:
                for p in pumps:
                    p.cancel()

    def close(self) -> None:
        for u in self._units:
            for link in (u.robot.oi, u.robot.laser, u.oi_dev, u.laser_dev):
                link.close()

    # -- ground truth ---------------------------------------------------------------------------
    def dirt_grid(self, cell_m: float = PAPER_CELL_M) -> npt.NDArray[np.float64]:
        """True dirt (units) summed over ``cell_m`` cells aligned with the map's lower-left
        corner; row 0 at the bottom."""
        factor = cell_m / self.world.resolution
        k = round(factor)
        if k < 1 or not math.isclose(factor, k, rel_tol=1e-6):
            raise ValueError(
                f"cell_m must be a whole multiple of the world resolution "
                f"{self.world.resolution} m, got {cell_m!r}"
            )
        p = self.world.pad
        inner = self.world.dirt.amount[p : self.world.shape[0] - p, p : self.world.shape[1] - p]
        return block_sum(inner, k)

    def truth(self, with_grid: bool = False) -> dict[str, Any]:
        """Poses, batteries and dirt as they really are (never shown to a controller)."""
        d = self.world.dirt
        robots = []
        for u in self._units:
            b, dev = u.body, u.device
            robots.append(
                {
                    "name": u.robot.name,
                    "pose": [b.x, b.y, b.theta],
                    "dock": list(u.robot.dock_pose) if u.robot.dock_pose else None,
                    "mode": int(dev.mode),
                    "on_home_base": bool(b.sense().on_home_base),
                    "charging_state": int(dev.charging_state),
                    "battery_mah": dev.battery_charge_mah,
                    "battery_capacity_mah": dev.battery_capacity_mah,
                    "battery_current_ma": dev.battery_current_ma,
                    "odometer_m": b.odometer_m,
                    "dirt_picked": b.dirt_picked,
                    "fallen": b.fallen,
                    # Where the laser's time stamps count from, in world time: scoring the
                    # controller's matched poses by their scans' stamps needs no clock alignment.
                    "laser_timer_origin_s": u.laser.server.timer_origin_ms / 1000.0,
                }
            )
        out: dict[str, Any] = {
            "t": self.time,
            "robots": robots,
            "dirt": {"deposited": d.deposited, "picked": d.picked, "remaining": d.remaining},
        }
        if with_grid:
            out["dirt_grid"] = {
                "cell_m": PAPER_CELL_M,
                "origin": list(self.world.bounds[:2]),
                "rows_from_bottom": self.dirt_grid().round(3).tolist(),
            }
        return out


def _free_starts(world: World, docks: list[Dock], n: int) -> list[tuple[float, float, float]]:
    """``n`` start poses on free floor, on a lattice, clear of docks and each other."""
    if n <= 0:
        return []
    xmin, ymin, xmax, ymax = world.bounds
    spacing = 2.5 * ROBOT_RADIUS_M
    out: list[tuple[float, float, float]] = []
    y = ymin + spacing
    while y < ymax - spacing and len(out) < n:
        x = xmin + spacing
        while x < xmax - spacing and len(out) < n:
            clear = world.clearance(x, y, 0.5)[0] >= ROBOT_RADIUS_M + 0.05
            no_cliff = world.cliff_bound(x, y) > ROBOT_RADIUS_M + 0.05
            off_dock = all(math.hypot(d.spec.x - x, d.spec.y - y) > 0.8 for d in docks)
            if clear and no_cliff and off_dock:
                out.append((x, y, 0.0))
            x += spacing
        y += spacing
    if len(out) < n:
        raise ValueError(f"the world has room for only {len(out)} more robots, asked for {n}")
    return out
