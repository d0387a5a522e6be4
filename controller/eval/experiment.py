"""The paper's experiment as a harness — arms, runs, measurements, results.

Le, Pham and La compare one Create 2 running its built-in Clean with three Create 2s that use
the learned dirt map (Fig. 6: duration and total battery).  Here every run ``i`` has its own
seed; all arms of a run get the SAME world and the SAME dirt deposit (the world's initial
deposit for that seed), and each arm is a simulated mission on
:func:`controller.runtime.clock.run_virtual`, so it runs as fast as the CPU allows and replays to the
same numbers.  Arms:

* ``a`` — the baseline: one robot, OI Clean (135) over its link, timed from the Clean command
  until it sits on its dock again.  The sim's Clean seeks the dock when its cleaning time is
  up; if the robot ends a behaviour off the dock (Seek Dock gave up) the harness sends Seek
  Dock (143) again, at most :data:`RESEEK_LIMIT` times, and records it.
* ``b`` — the paper's system (``method="paper"``: Algorithm 1 partition, nearest-neighbour
  tours, the paper's dwell table), N robots.
* ``c`` — cleanfleet's default planner, N robots.

Each fleet arm surveys first, on its own grid (the paper's 0.4 m cells at 0.25 m/s,
cleanfleet's 0.3 m at 0.4 m/s: a reading is a count per cell of the grid it was made on):
the :class:`~controller.fleet.fleet.Fleet` is given the floor plan (walls, machines, dock towers —
what its laser would map; ``explore=True`` lets the first robot map instead), drives its dirt
passes on a world with the run's survey seed (the same for both arms), docks, and leaves its
store.  The arm then copies that store into a fresh world with the run's deposit, robots on
their docks, and its clock set one dirt cycle (the deposit's age) after the survey, so the learned model predicts the dirt that is there.  The timed phase is plan →
clean → dock: from the plan phase's start (the planner runs on a thread, which costs no
virtual time) to the moment the last robot is back on its dock — as arm (a) is timed from
Clean to its dock.  Battery comes from the packets the fleet itself receives.

Measurements per arm: duration of the timed phase, battery used per robot and summed (% of
capacity as the paper reports it, and mAh) from the OI battery packets 25/26 the robot
streams, dirt removed / remaining and coverage from the world's ground truth.

Dirt during the timed phase: by default no new dirt falls while an arm cleans (the paper's
runs last minutes while dirt gathers over hours; the sim's one-hour cycle would otherwise add
~half a deposit during the baseline and favour the faster arm twice).  ``live_dirt=True``
keeps the world's deposits running; ``dirt_remaining_frac`` is then relative to what was on
the floor at the start plus what fell during the phase.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from controller.eval.dirtbound import (
    HEAD_AREA_M2,
    head_time_for,
    least_remaining,
    single_pass_remaining,
)
from controller.runtime.clock import Clock, LoopClock, run_virtual
from controller.sim.body import FOOTPRINT
from controller.sim.dirt import PAPER_CELL_M, block_sum
from controller.sim.dock import TOWER_RADIUS_M
from controller.sim.inprocess import TICK_S, SimWorld
from controller.sim.world import ROBOT_RADIUS_M, World
from controller.sim.worldfile import DEFAULT_WORLD, dock_count, keepout_of, load_world
from oi import commands
from oi.packets import ChargingSources, ChargingState
from oi.stream import Frame, StreamParser
from planner.dwell import DEFAULT_SPEED_M_S, PAPER_DWELL

SCHEMA = "cleanfleet.experiment/1"
ARMS: dict[str, str] = {
    "a": "built-in Clean, 1 robot",
    "b": "paper system",
    "c": "cleanfleet",
}
# Battery (25 charge, 26 capacity), charger (21 state, 34 sources), OI mode (35), wheel and
# main-brush motor currents (54, 55, 56): enough to time a built-in cycle from the host.
BUILTIN_STREAM = (21, 25, 26, 34, 35, 54, 55, 56)
# The charger's handshake takes 2 s; holding the contacts this long means the robot is home,
# not brushing past a dock.
DOCK_CONFIRM_S = 3.0
RESEEK_LIMIT = 2
# A behaviour that has stopped the wheels for this long without docking has given up.
GAVE_UP_S = 5.0
# Half-width of the vacuum inlet (controller.sim.body.FOOTPRINT spans +-0.15 m).
INLET_HALF_M = max(abs(py) for _, py in FOOTPRINT)
MAX_SEED = 2**31 - 1


def run_seeds(seed: int, runs: int) -> list[int]:
    """The seed of each run: independent streams from one master seed, stable in ``runs``
    (run i has the same seed whether 2 or 10 runs are asked for)."""
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed must be in 0..{MAX_SEED}, got {seed!r}")
    if not 1 <= runs <= 1000:
        raise ValueError(f"runs must be in 1..1000, got {runs!r}")
    ss = np.random.SeedSequence(seed)
    return [int(s.generate_state(1)[0] & MAX_SEED) for s in ss.spawn(runs)]


# -- ground truth helpers ------------------------------------------------------------------------


def cleanable_floor(world: World, starts: Sequence[tuple[float, float]]) -> npt.NDArray[np.bool_]:
    """Fine cells some part of the inlet can pass over: floor within the inlet's half-width of a
    place the robot's centre fits, in the free space connected to one of ``starts``."""
    free = world.free_area_mask()
    res = world.resolution
    fits = ndimage.distance_transform_edt(free) * res >= ROBOT_RADIUS_M
    labels, _ = ndimage.label(fits)
    keep = set()
    for x, y in starts:
        r, c = world.cell_of(np.array([x]), np.array([y]))
        lab = int(labels[int(r[0]), int(c[0])])
        if lab == 0:
            # A docked robot's centre may sit a little closer to the wall than the lattice of
            # fitting cells: take the nearest component.
            near = ndimage.distance_transform_edt(labels == 0, return_indices=True)[1]
            lab = int(labels[near[0][int(r[0]), int(c[0])], near[1][int(r[0]), int(c[0])]])
        keep.add(lab)
    centres = np.isin(labels, sorted(keep)) & (labels > 0)
    reach = ndimage.distance_transform_edt(~centres) * res <= INLET_HALF_M + 0.5 * res
    out: npt.NDArray[np.bool_] = reach & free
    return out


class CoverageTracker:
    """Marks the fine cells under each robot's inlet on every world tick the vacuum runs.

    A tick only notes the pose; the footprints are marked in batches (numpy, not 35 Python
    steps per robot and tick) whenever :attr:`covered` or :attr:`coverage` is read."""

    # Poses noted between two batches: bounds the memory a long phase holds.
    BATCH = 8192

    def __init__(self, sim: SimWorld) -> None:
        self.world = sim.world
        self._bodies = sim.bodies
        self._devices = sim.devices
        self._covered = np.zeros(sim.world.shape, dtype=bool)
        self._flat = self._covered.reshape(-1)  # a view: marks land in ``_covered``
        self.cleanable = cleanable_floor(sim.world, [(b.x, b.y) for b in self._bodies])
        self._poses: list[tuple[float, float, float]] = []
        self.cleaning_ticks = 0  # robot-ticks with the motors on, for the dirt bound
        fp = np.array(FOOTPRINT, dtype=np.float64)
        self._px, self._py = fp[:, 0], fp[:, 1]

    def on_tick(self, sim: SimWorld) -> None:
        poses = self._poses
        for body, device in zip(self._bodies, self._devices, strict=True):
            act = device.actuators
            if act.vacuum <= 0 and act.main_brush == 0:
                continue
            poses.append((body.x, body.y, body.theta))
            self.cleaning_ticks += 1
        if len(poses) >= self.BATCH:
            self._mark()

    def _mark(self) -> None:
        if not self._poses:
            return
        p = np.array(self._poses, dtype=np.float64)
        self._poses = []
        w = self.world
        res, (gx, gy), ncols = w.resolution, w.origin, w.shape[1]
        x, y = p[:, 0:1], p[:, 1:2]
        c, s = np.cos(p[:, 2:3]), np.sin(p[:, 2:3])
        # The same arithmetic, in the same order, as one point at a time; int() truncates
        # toward zero as astype does.
        wx = x + c * self._px - s * self._py
        wy = y + s * self._px + c * self._py
        rows = ((wy - gy) / res).astype(np.intp)
        cols = ((wx - gx) / res).astype(np.intp)
        self._flat[(rows * ncols + cols).ravel()] = True

    @property
    def covered(self) -> npt.NDArray[np.bool_]:
        """Fine cells the inlet has passed over (padded grid, row 0 at the bottom)."""
        self._mark()
        return self._covered

    @property
    def unpassed(self) -> npt.NDArray[np.bool_]:
        """Cleanable fine cells the inlet has not passed over."""
        return self.cleanable & ~self.covered

    @property
    def cleaning_s(self) -> float:
        """Robot-seconds with the vacuum or the main brush running."""
        return self.cleaning_ticks * TICK_S

    @property
    def coverage(self) -> float:
        """Fraction of the cleanable floor the inlet has passed over."""
        n = int(self.cleanable.sum())
        return float((self.covered & self.cleanable).sum()) / n if n else 0.0


def freeze_deposits(sim: SimWorld) -> None:
    """No new dirt falls from now on (the true rates stay readable in the returned world)."""
    # Rebinding, not zeroing in place: nothing else sees a changed rate array.
    sim.world.dirt.rate = np.zeros_like(sim.world.dirt.rate)


@dataclass
class DirtLedger:
    """The world's dirt counters at the start of a phase, to report the phase's own share."""

    remaining0: float
    deposited0: float
    picked0: float
    out_of_reach0: float  # on floor no inlet can pass over (corners, under dock towers)

    @classmethod
    def start(cls, sim: SimWorld, cleanable: npt.NDArray[np.bool_]) -> DirtLedger:
        d = sim.world.dirt
        return cls(d.remaining, d.deposited, d.picked, float(d.amount[~cleanable].sum()))

    def report(
        self, sim: SimWorld, unpassed: npt.NDArray[np.bool_] | None = None
    ) -> dict[str, float]:
        """The phase's dirt; with ``unpassed`` (the cleanable fine cells no inlet passed
        over) also how much of what is left lies there, which no dwell could have reached."""
        d = sim.world.dirt
        fell = d.deposited - self.deposited0
        removed = d.picked - self.picked0
        total = self.remaining0 + fell
        out = {
            "initial": self.remaining0,
            "deposited_during": fell,
            "removed": removed,
            "remaining": d.remaining,
            "remaining_frac": d.remaining / total if total > 0 else 0.0,
            "out_of_reach": self.out_of_reach0,
            "removed_frac": removed / total if total > 0 else 0.0,
        }
        if unpassed is not None:
            left = float(d.amount[unpassed].sum())
            out["remaining_unpassed"] = left
            out["remaining_unpassed_frac"] = left / total if total > 0 else 0.0
        return out


@dataclass
class DirtBound:
    """The deposit per 0.4 m cell at the start of a phase (dirt on cleanable floor and that
    floor's area; the last entry holds the dirt no inlet reaches), for controller.eval.dirtbound."""

    dirt: npt.NDArray[np.float64]
    area_m2: npt.NDArray[np.float64]
    tau_s: float

    @classmethod
    def start(cls, sim: SimWorld, cleanable: npt.NDArray[np.bool_], tau_s: float) -> DirtBound:
        w = sim.world
        p, k = w.pad, round(PAPER_CELL_M / w.resolution)
        inner = (slice(p, w.shape[0] - p), slice(p, w.shape[1] - p))
        amount, ok = w.dirt.amount[inner], cleanable[inner]
        dirt = block_sum(np.where(ok, amount, 0.0), k).ravel()
        area = block_sum(ok.astype(np.float64), k).ravel() * w.resolution**2
        unreached = float(w.dirt.amount.sum() - dirt.sum())
        return cls(np.append(dirt, unreached), np.append(area, 0.0), tau_s)

    def report(self, cleaning_s: float, target_frac: float = 0.02) -> dict[str, float]:
        """The least dirt the phase's own cleaning robot-seconds could have left, and the
        cleaning robot-seconds ``target_frac`` left needs at the least."""
        head = HEAD_AREA_M2 * cleaning_s
        need = head_time_for(self.dirt, self.area_m2, self.tau_s, target_frac) / HEAD_AREA_M2
        # The paper's table driven perfectly, each cell's class from its true dirt: what the
        # table can do at all on this world's floor (controller.eval.dirtbound).
        table = single_pass_remaining(
            self.dirt,
            self.area_m2,
            self.tau_s,
            PAPER_DWELL.dwell_seconds(self.dirt),
            cell_m=PAPER_CELL_M,
            speed_m_s=DEFAULT_SPEED_M_S,
        )
        return {
            "cleaning_robot_s": cleaning_s,
            "least_remaining_frac": least_remaining(self.dirt, self.area_m2, self.tau_s, head),
            "target_frac": target_frac,
            "robot_s_for_target": need,
            "paper_table_pass_frac": table,
        }


# -- arm (a): the built-in Clean ------------------------------------------------------------------


@dataclass
class BatteryReading:
    """One robot's battery as its own OI packets report it (25 charge, 26 capacity)."""

    start_mah: int | None = None
    end_mah: int | None = None
    capacity_mah: int | None = None

    def observe(self, frame: Frame) -> None:
        if self.start_mah is None:
            self.start_mah = frame[25]
        self.capacity_mah = frame[26]

    def report(self, name: str, docked: bool) -> dict[str, Any]:
        if self.start_mah is None or self.end_mah is None or not self.capacity_mah:
            raise RuntimeError(f"{name}: no battery packets were received")
        used = self.start_mah - self.end_mah
        return {
            "name": name,
            "battery_start_mah": self.start_mah,
            "battery_end_mah": self.end_mah,
            "battery_capacity_mah": self.capacity_mah,
            "battery_used_mah": used,
            "battery_used_pct": 100.0 * used / self.capacity_mah,
            "docked": docked,
        }


@dataclass
class _BuiltinRun:
    """Host-side state of one built-in cycle, fed one stream frame at a time."""

    clock: Clock
    t0: float
    battery: BatteryReading = field(default_factory=BatteryReading)
    left_dock: bool = False
    home_since: float | None = None
    home_battery: int | None = None
    stopped_since: float | None = None
    reseeks: int = 0
    seeking: bool = False
    done: bool = False
    docked: bool = False
    end_t: float | None = None

    def feed(self, frame: Frame) -> bytes:
        """Update from a frame; returns a command to send (Seek Dock) or b""."""
        now = self.clock.now()
        self.battery.observe(frame)
        home = bool(frame[34] & ChargingSources.HOME_BASE)
        if not home:
            self.left_dock = True
            self.home_since = self.home_battery = None
        elif self.left_dock and self.home_since is None:
            self.home_since, self.home_battery = now, frame[25]
        if self.home_since is not None:
            charging = ChargingState(frame[21]) != ChargingState.NOT_CHARGING
            if now - self.home_since >= DOCK_CONFIRM_S and charging:
                self.end_t, self.battery.end_mah = self.home_since, self.home_battery
                self.done = self.docked = True
            return b""
        wheels_still = frame[54] == 0 and frame[55] == 0
        # Clean keeps the main brush on until its cycle ends; Seek Dock never runs it.
        ended = wheels_still and (self.seeking or frame[56] == 0)
        if not ended or not self.left_dock:
            self.stopped_since = None
            return b""
        if self.stopped_since is None:
            self.stopped_since = now
        if now - self.stopped_since < GAVE_UP_S:
            return b""
        self.stopped_since = None
        if self.reseeks >= RESEEK_LIMIT:
            self.end_t, self.battery.end_mah = now, frame[25]
            self.done = True
            return b""
        self.reseeks += 1
        self.seeking = True
        return commands.seek_dock()


async def builtin_phase(
    sim: SimWorld,
    clock: Clock,
    on_tick: Callable[[SimWorld], None] | None = None,
    max_s: float = 6 * 3600.0,
) -> dict[str, Any]:
    """Run robot r1's built-in Clean from its dock until it is home again; host side only
    sees the OI bytes.  Returns duration, battery and whether it docked."""
    if not max_s > 0:
        raise ValueError(f"max_s must be > 0 s, got {max_s!r}")
    robot = sim.robots[0]
    parser = StreamParser(BUILTIN_STREAM)
    world_task = asyncio.create_task(sim.run(clock, on_tick=on_tick))
    try:
        # Start, stream and Clean at once: a robot left on its powered dock would begin to
        # charge after the 2 s handshake and spoil the battery reading.
        await robot.oi.write(commands.start() + commands.stream(BUILTIN_STREAM))
        await robot.oi.write(commands.clean())
        state = _BuiltinRun(clock, clock.now())
        while not state.done:
            data = await robot.oi.read(4096)
            if not data:
                raise RuntimeError(f"{robot.name}: the OI link closed")
            for ev in parser.feed(data):
                if isinstance(ev, Frame):
                    cmd = state.feed(ev)
                    if cmd:
                        await robot.oi.write(cmd)
                    if state.done:
                        break
            if clock.now() - state.t0 > max_s:
                state.end_t = clock.now()
                state.battery.end_mah = state.battery.end_mah or state.battery.start_mah
                break
    finally:
        world_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await world_task
    end = state.end_t if state.end_t is not None else clock.now()
    return {
        "duration_s": end - state.t0,
        "robots": [
            {**state.battery.report(robot.name, state.docked), "home_after_s": end - state.t0}
        ],
        "reseeks": state.reseeks,
        "parser": {
            "frames": parser.stats.frames,
            "checksum_errors": parser.stats.checksum_errors,
        },
    }


# -- one arm of one run ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmSpec:
    """Everything that determines one arm of one run (and so its numbers)."""

    arm: str
    seed: int
    robots: int = 3
    world: str = str(DEFAULT_WORLD)
    live_dirt: bool = False
    survey_dir: str | None = None  # where this fleet arm's survey of this run is kept
    explore: bool = False  # the fleet maps the world itself instead of being given the plan

    def __post_init__(self) -> None:
        if self.arm not in ARMS:
            raise ValueError(f"arm must be one of {sorted(ARMS)}, got {self.arm!r}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be in 0..{MAX_SEED}, got {self.seed!r}")
        if not 1 <= self.robots <= 32:
            raise ValueError(f"robots must be in 1..32, got {self.robots!r}")
        if self.arm != "a":
            _check_docks(self.world, self.robots)


def _check_docks(world: str, robots: int) -> None:
    """A fleet arm needs a dock per robot: one the world starts on free floor would be given
    a dock at the map's origin and sent home there."""
    try:
        docks = dock_count(world)
    except (OSError, ValueError):
        return  # not readable here: loading the world reports it properly
    if robots > docks:
        raise ValueError(
            f"robots must be in 1..{docks} for {Path(world).name} (a dock per robot), got {robots}"
        )


def _battery_totals(robots: list[dict[str, Any]]) -> dict[str, float]:
    return {
        "battery_used_mah": float(sum(r["battery_used_mah"] for r in robots)),
        "battery_used_pct": float(sum(r["battery_used_pct"] for r in robots)),
    }


def _truth_arrays(
    sim: SimWorld, dirt0: npt.NDArray[np.float64], tracker: CoverageTracker
) -> dict[str, npt.NDArray[Any]]:
    """Ground-truth maps of a phase for the figures, each with its extent in metres.

    ``dirt_*`` are 0.4 m cells from the map's lower-left corner, ``covered`` / ``cleanable``
    the padded fine grid; row 0 at the bottom for all of them."""
    w = sim.world
    rows, cols = dirt0.shape
    x0, y0 = w.bounds[0], w.bounds[1]
    cell = sim.world.resolution * round(PAPER_CELL_M / sim.world.resolution)
    fy, fx = w.shape
    return {
        "dirt_start": dirt0,
        "dirt_end": sim.dirt_grid(),
        "dirt_extent": np.array([x0, x0 + cols * cell, y0, y0 + rows * cell]),
        "covered": tracker.covered & tracker.cleanable,
        "cleanable": tracker.cleanable,
        "fine_extent": np.array(
            [
                w.origin[0],
                w.origin[0] + fx * w.resolution,
                w.origin[1],
                w.origin[1] + fy * w.resolution,
            ]
        ),
    }


def run_builtin(spec: ArmSpec) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    """Arm (a): returns the measurements and the arrays for figures."""
    world, settings = load_world(spec.world)
    sim = SimWorld(world, 1, seed=spec.seed, dirt=settings)
    if not spec.live_dirt:
        freeze_deposits(sim)
    tracker = CoverageTracker(sim)
    ledger = DirtLedger.start(sim, tracker.cleanable)
    bound = DirtBound.start(sim, tracker.cleanable, settings.pickup_tau_s)
    dirt0 = sim.dirt_grid()

    async def main() -> dict[str, Any]:
        return await builtin_phase(sim, LoopClock(), tracker.on_tick)

    try:
        out = run_virtual(main)
    finally:
        sim.close()
    result = {
        "arm": spec.arm,
        "label": ARMS[spec.arm],
        "seed": spec.seed,
        "n_robots": 1,
        "duration_s": out["duration_s"],
        **_battery_totals(out["robots"]),
        "dirt": ledger.report(sim, tracker.unpassed),
        "dirt_bound": bound.report(tracker.cleaning_s),
        "coverage": tracker.coverage,
        "all_docked": all(r["docked"] for r in out["robots"]),
        "robots": out["robots"],
        "reseeks": out["reseeks"],
        "sim_s": sim.time,
    }
    return result, _truth_arrays(sim, dirt0, tracker)


# -- arms (b) and (c): the fleet ------------------------------------------------------------------

# The survey learns the dirt map and the map; then the floor is given the run's deposit and
# the timed phase runs plan -> clean -> dock from the docks, as arm (a) runs Clean -> dock.
SURVEY_PHASES = ("survey", "dock")
CLEAN_PHASES = ("plan", "clean", "dock")
METHODS = {"b": "paper", "c": "default"}
SURVEY_FILE = "survey.json"
# Bounds on a fleet that gets stuck (a tour that never ends, a dock never found), so that an
# experiment always finishes and says so instead of hanging.
TASK_TIMEOUT_S = 1200.0
MISSION_MAX_S = 3 * 3600.0


def survey_seed(seed: int) -> int:
    """The survey's world seed: its own dirt, independent of the deposit the arms clean."""
    return int(np.random.SeedSequence([seed, 1]).generate_state(1)[0] & MAX_SEED)


def fleet_options(world: str, seed: int, method: str) -> Any:
    from controller.fleet.options import FleetOptions

    # The paper's arm plans what the paper plans -- partition, tours and dwell over its grid
    # of whole cells -- on cleanfleet's controller, which drives each planned cell (hugging
    # walls inside it).  Reaching past a cell into the partial cells the grid drops decides
    # which floor is cleaned, a planning choice the paper does not make: cleanfleet's only.
    reach = 0.0 if method == "paper" else FleetOptions.hug_reach_m
    # ... on its own 0.4 m cells (its dwell table counts dirt per 0.4 m cell), driven at the
    # 0.25 m/s of a slow cleaning pass.  cleanfleet's default lays 0.3 m cells, driven at
    # 0.4 m/s: lanes closer than the head, so no strip of floor lies between two of them.
    paper = method == "paper"
    cell = PAPER_CELL_M if paper else FleetOptions.cell_size_m
    speed = DEFAULT_SPEED_M_S if paper else FleetOptions.clean_speed_m_s
    # One localization worker: scan matches then finish in a fixed order, so a seed replays
    # to the same numbers (two workers would race, and the fleet would see them in either order).
    return FleetOptions(
        plan_method=method,
        cell_size_m=cell,
        clean_speed_m_s=speed,
        hug_reach_m=reach,
        seed=seed,
        keepout=keepout_of(world),
        localization_workers=1,
        task_timeout_s=TASK_TIMEOUT_S,
    )


async def _mission(fleet: Any, phases: Sequence[str], max_s: float) -> tuple[Any, dict[str, Any]]:
    """Run one mission to its end, or cancel it after ``max_s`` simulated seconds."""
    from controller.app.commands import start_mission

    mission = start_mission(fleet, phases)
    try:
        summary: dict[str, Any] = await asyncio.wait_for(fleet.wait_mission(), max_s)
    except TimeoutError:
        summary = mission.summary()
        summary["status"] = "timeout"
    return mission, summary


@dataclass
class _DockWatch:
    """Each robot's battery and dock arrivals, from the OI frames the fleet itself receives."""

    units: list[Any]
    start_mah: dict[str, int] = field(default_factory=dict)
    capacity_mah: dict[str, int] = field(default_factory=dict)
    left: dict[str, bool] = field(default_factory=dict)
    home: dict[str, bool] = field(default_factory=dict)
    arrival: dict[str, tuple[float, int]] = field(default_factory=dict)
    last: dict[str, tuple[float, int]] = field(default_factory=dict)

    def mark_start(self) -> None:
        """Battery at the start of the timed phase (robots still on their docks)."""
        for u in self.units:
            f = u.agent.supervisor.latest
            if f is None or 25 not in f.values:
                raise RuntimeError(f"{u.name}: no battery packets before the timed phase")
            self.start_mah[u.name] = int(f.values[25])
            self.capacity_mah[u.name] = int(f.values[26])
            self.home[u.name] = bool(f.values.get(34, 0) & ChargingSources.HOME_BASE)
            self.left[u.name] = False

    def poll(self) -> None:
        for u in self.units:
            f = u.agent.supervisor.latest
            if f is None:
                continue
            home = bool(f.values.get(34, 0) & ChargingSources.HOME_BASE)
            self.last[u.name] = (f.t, int(f.values[25]))
            if not home:
                self.left[u.name] = True
            elif not self.home.get(u.name, False) and self.left.get(u.name, False):
                # The last arrival counts: brushing past a dock mid-clean is not the end.
                self.arrival[u.name] = (f.t, int(f.values[25]))
            self.home[u.name] = home

    def report(self, t0: float) -> tuple[float, list[dict[str, Any]]]:
        robots = []
        end = t0
        for u in self.units:
            docked = u.name in self.arrival and self.home.get(u.name, False)
            t, mah = self.arrival[u.name] if docked else self.last[u.name]
            end = max(end, t)
            b = BatteryReading(self.start_mah[u.name], mah, self.capacity_mah[u.name])
            # When it was home: the mission docks every robot once the last tour is done, so
            # one that finished its share early waits on the floor first.
            robots.append({**b.report(u.name, docked), "home_after_s": t - t0})
        return end - t0, robots


@dataclass
class _PoseAudit:
    """Each robot's localization error against the world's truth, sampled once a second while
    the fleet has an estimate (the experiment's numbers mean little if a robot was lost)."""

    units: list[Any]
    sim: SimWorld
    period_s: float = 1.0
    errors: dict[str, list[float]] = field(default_factory=dict)

    def sample(self) -> None:
        truth = {r.name: b for r, b in zip(self.sim.robots, self.sim.bodies, strict=True)}
        for u in self.units:
            est = u.agent.pose()
            body = truth.get(u.name)
            if est is None or body is None:
                continue
            err = float(np.hypot(est.x - body.x, est.y - body.y))
            self.errors.setdefault(u.name, []).append(err)

    async def run(self, clock: Clock) -> None:
        while True:
            self.sample()
            await clock.sleep(self.period_s)

    def report(self) -> dict[str, dict[str, float | int | None]]:
        out: dict[str, dict[str, float | int | None]] = {}
        for u in self.units:
            e = np.asarray(self.errors.get(u.name, []), dtype=np.float64)
            out[u.name] = {
                "samples": int(e.size),
                "rmse_m": float(np.sqrt(np.mean(e**2))) if e.size else None,
                "max_m": float(e.max()) if e.size else None,
            }
        return out


@contextlib.asynccontextmanager
async def _fleet_on_sim(
    sim: SimWorld,
    state_dir: Path,
    options: Any,
    on_tick: Callable[[SimWorld], None] | None,
    nights: np.random.Generator | None = None,
) -> Any:
    """A Fleet on ``sim``'s in-memory links, running, on the loop's (virtual) clock.

    Calendar time is virtual time (plus the nights skipped), so that the clean, started at
    the survey's calendar end plus the deposit's age, sees the dirt model's own time line.
    With ``nights`` the fleet's waits for dirt are skipped: the world's dirt falls for that
    long (drawn from ``nights``) and calendar time jumps, as ``cleanfleet sim`` does."""
    from controller.fleet.fleet import Fleet
    from controller.fleet.links import memory_openers
    from controller.fleet.options import RobotSpec
    from controller.runtime.store import Store

    clock = LoopClock(wall_offset=0.0)
    oi = {f"memory://{r.name}/oi": r.oi for r in sim.robots}
    laser = {f"memory://{r.name}/laser": r.laser for r in sim.robots}
    open_oi, open_laser = memory_openers(oi, laser)
    specs = [
        RobotSpec(r.name, f"memory://{r.name}/oi", f"memory://{r.name}/laser",
                  r.dock_pose or (0.0, 0.0, 0.0))
        for r in sim.robots
    ]  # fmt: skip
    store = Store(state_dir)
    fleet = Fleet(
        specs, store, clock=clock, options=options, oi_opener=open_oi, laser_opener=open_laser
    )
    if nights is not None:
        rng = nights  # bound here: mypy keeps the Optional on ``nights`` inside the closure

        async def night(seconds: float) -> None:
            sim.world.dirt.deposit(seconds, rng)
            clock.skip_wall(seconds)

        fleet.skip_time = night
    world_task = asyncio.create_task(sim.run(clock, on_tick=on_tick))
    fleet_task = asyncio.create_task(fleet.run())
    try:
        await fleet.started()
        yield fleet
    finally:
        await fleet.shutdown()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await asyncio.wait_for(fleet_task, 5.0)
        world_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await world_task
        await store.aclose()


def floor_plan(sim: SimWorld) -> tuple[npt.NDArray[np.int8], float, tuple[float, float, float]]:
    """The world's walls, machines and dock towers as a ROS occupancy grid (100 solid, 0 free,
    row 0 at the bottom): the floor plan an operator would hand the fleet instead of a mapping
    run — what the laser would have mapped, towers included."""
    w = sim.world
    solid = w.occupied.copy()
    rows, cols = solid.shape
    xs = w.origin[0] + (np.arange(cols) + 0.5) * w.resolution
    ys = w.origin[1] + (np.arange(rows) + 0.5) * w.resolution
    for d in sim.docks:
        near = np.hypot(xs[None, :] - d.ex, ys[:, None] - d.ey) <= TOWER_RADIUS_M + w.resolution
        solid |= near
    occ = np.where(solid, 100, 0).astype(np.int8)
    return occ, w.resolution, (w.origin[0], w.origin[1], 0.0)


def run_survey(
    world: str,
    robots: int,
    seed: int,
    out_dir: Path,
    explore: bool = False,
    method: str = "default",
) -> dict[str, Any]:
    """The fleet's survey on its own world — given the floor plan (or, with ``explore``, the
    first robot maps it), dirt passes, then dock; leaves the fleet's store in
    ``out_dir/state`` and a summary in ``out_dir/survey.json``.

    ``method`` is the arm's planner: each fleet arm surveys with its own options, because the
    readings are counts per cell of its own grid (the paper's 0.4 m, cleanfleet's 0.3 m)."""
    t, cpu = time.perf_counter(), time.process_time()
    w, settings = load_world(world)
    sim = SimWorld(w, robots, seed=survey_seed(seed), dirt=settings)
    state = out_dir / "state"
    if state.exists():
        shutil.rmtree(state)
    # Survey passes a dirt cycle apart: each reads a cycle's dirt, not what the last pass
    # left behind seconds earlier (that inflated the rates ~36-fold).
    options = replace(fleet_options(world, seed, method), survey_interval_s=settings.cycle_s)
    nights = np.random.default_rng([survey_seed(seed), 7])

    async def main() -> dict[str, Any]:
        async with _fleet_on_sim(sim, state, options, None, nights) as fleet:
            if not explore:
                from controller.fleet.fleet_map import save_map, set_map

                set_map(fleet, *floor_plan(sim))
                await save_map(fleet, None)
            _, summary = await _mission(fleet, SURVEY_PHASES, MISSION_MAX_S)
            return {"summary": summary, "end_t": fleet.clock.now(), "end_wall": fleet.clock.wall()}

    try:
        out = run_virtual(main)
    finally:
        sim.close()
    map_err = None
    if explore:
        from controller.eval.runreport import map_error
        from controller.mapping.mapfiles import load_ros_map

        # The fleet's own map against the world (see runreport.map_error), turned about the
        # mapping robot's dock.
        occ, res, origin = load_ros_map(state / "maps" / "map.yaml")
        map_err = map_error(occ[::-1], res, origin, sim.world, sim.robots[0].dock_pose or (0, 0))
    info = {
        "seed": seed,
        "survey_seed": survey_seed(seed),
        "map_error": map_err,
        "world": world,
        "robots": robots,
        "explore": explore,
        "method": method,
        "end_t": out["end_t"],
        "end_wall": out["end_wall"],
        "survey_interval_s": options.survey_interval_s,
        "status": out["summary"]["status"],
        "mission": out["summary"],
        "wall_s": time.perf_counter() - t,
        "cpu_s": time.process_time() - cpu,
    }
    (out_dir / SURVEY_FILE).write_text(json.dumps(info, indent=1, default=float))
    return info


def _cached_survey(survey_dir: Path, spec: ArmSpec) -> dict[str, Any] | None:
    path = survey_dir / SURVEY_FILE
    if not path.is_file():
        return None
    info: dict[str, Any] = json.loads(path.read_text())
    key: tuple[Any, ...] = (info["seed"], info["world"], info["robots"], info.get("explore", False))
    key += (info.get("method"),)  # a survey made before each arm had its own has none
    want = (spec.seed, spec.world, spec.robots, spec.explore, METHODS[spec.arm])
    same = key == want and "end_wall" in info
    return info if same and (survey_dir / "state").is_dir() else None


def run_fleet(spec: ArmSpec) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    """Arms (b) and (c): survey (kept in ``spec.survey_dir`` when given, and reused from there
    when it is this arm's), then the timed plan -> clean -> dock on a fresh world with the
    run's deposit."""
    method = METHODS[spec.arm]
    with tempfile.TemporaryDirectory(prefix="cleanfleet-exp-") as tmp:
        survey_dir = Path(spec.survey_dir) if spec.survey_dir else Path(tmp) / "survey"
        info = _cached_survey(survey_dir, spec)
        if info is None:
            survey_dir.mkdir(parents=True, exist_ok=True)
            info = run_survey(spec.world, spec.robots, spec.seed, survey_dir, spec.explore, method)
        if info["status"] not in ("done", "timeout"):
            raise RuntimeError(f"the survey ended {info['status']!r}")
        state = Path(tmp) / "state"
        shutil.copytree(survey_dir / "state", state)
        return _timed_clean(spec, method, state, info)


def _timed_clean(
    spec: ArmSpec, method: str, state: Path, survey: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    from controller.fleet.fleet_map import load_stored_map

    world, settings = load_world(spec.world)
    sim = SimWorld(world, spec.robots, seed=spec.seed, dirt=settings)
    if not spec.live_dirt:
        freeze_deposits(sim)
    tracker = CoverageTracker(sim)
    ledger = DirtLedger.start(sim, tracker.cleanable)
    bound = DirtBound.start(sim, tracker.cleanable, settings.pickup_tau_s)
    dirt0 = sim.dirt_grid()
    options = fleet_options(spec.world, spec.seed, method)
    # The deposit is what gathers over the world's initial cycles: the fleet cleans that long
    # after its survey, so its dirt model predicts the dirt that is really there.
    start = float(survey["end_wall"]) + settings.initial_cycles * settings.cycle_s

    # The battery watch looks at the fleet's latest frames once per world tick (one stream
    # period), from the world's own tick hook rather than from a timer task of its own.
    watches: list[_DockWatch] = []

    def on_tick(s: SimWorld) -> None:
        tracker.on_tick(s)
        for w in watches:
            w.poll()

    async def main() -> dict[str, Any]:
        async with _fleet_on_sim(sim, state, options, on_tick) as fleet:
            missing = await fleet.wait_connected()
            if missing:
                raise RuntimeError(f"robots never connected: {missing}")
            if not await load_stored_map(fleet):
                raise RuntimeError("the survey stored no map")
            fleet.set_localizers(fleet.active_units())
            watch = _DockWatch(list(fleet.units.values()))
            watch.mark_start()
            watches.append(watch)
            audit = _PoseAudit(list(fleet.units.values()), sim)
            auditor = asyncio.create_task(audit.run(fleet.clock))
            try:
                mission, summary = await _mission(fleet, CLEAN_PHASES, MISSION_MAX_S)
            finally:
                watches.clear()
                auditor.cancel()
            watch.poll()
            t0 = float(summary["phases"]["plan"]["start"])
            duration, robots = watch.report(t0)
            plan = mission.plan
            return {
                "duration_s": duration,
                "robots": robots,
                "mission": summary,
                "localization": audit.report(),
                "plan": None if plan is None else plan.to_json(),
                "expected": None if mission.expected is None else np.asarray(mission.expected),
            }

    try:
        out = run_virtual(main, start=start)
    finally:
        sim.close()
    mission = out["mission"]
    result: dict[str, Any] = {
        "arm": spec.arm,
        "label": ARMS[spec.arm],
        "seed": spec.seed,
        "n_robots": spec.robots,
        "method": method,
        "duration_s": out["duration_s"],
        **_battery_totals(out["robots"]),
        "dirt": ledger.report(sim, tracker.unpassed),
        "dirt_bound": bound.report(tracker.cleaning_s),
        "coverage": tracker.coverage,
        "all_docked": all(r["docked"] for r in out["robots"]),
        "robots": out["robots"],
        "localization": out["localization"],
        "mission": {
            "status": mission["status"],
            "cell_coverage": mission["coverage"],
            "cells_total": mission["cells_total"],
            "replans": mission["replans"],
            "sweep_rounds": mission["sweep_rounds"],
            "failures": mission["failures"],
            "phases": mission["phases"],
        },
        "plan_makespan_s": None if out["plan"] is None else out["plan"]["makespan_s"],
        "survey": {k: survey[k] for k in ("survey_seed", "end_t", "status")},
        "clean_start_t": start,
        "sim_s": sim.time,
    }
    arrays = _truth_arrays(sim, dirt0, tracker)
    if out["expected"] is not None:
        arrays["expected_dirt"] = out["expected"]
    if out["plan"] is not None:
        result["plan"] = out["plan"]
    return result, arrays


def run_arm(spec: ArmSpec) -> tuple[dict[str, Any], dict[str, npt.NDArray[Any]]]:
    """One arm of one run, in this process, in virtual time."""
    t, cpu = time.perf_counter(), time.process_time()
    if spec.arm == "a":
        result, arrays = run_builtin(spec)
    else:
        result, arrays = run_fleet(spec)
    result["world"] = spec.world
    result["live_dirt"] = spec.live_dirt
    result["wall_s"] = time.perf_counter() - t
    # CPU of this process, all threads: what the experiment's time budget is made of.
    result["cpu_s"] = time.process_time() - cpu
    return result, arrays


def save_arm(out_dir: Path, result: dict[str, Any], arrays: dict[str, npt.NDArray[Any]]) -> Path:
    """Write ``arm-<a>.json`` (and ``arm-<a>.npz`` for figures) into a run directory."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = result.pop("plan", None)
    if plan is not None:
        (out_dir / f"plan-{result['arm']}.json").write_text(json.dumps(plan))
    path = out_dir / f"arm-{result['arm']}.json"
    path.write_text(json.dumps(result, indent=1, sort_keys=True))
    if arrays:
        np.savez_compressed(out_dir / f"arm-{result['arm']}.npz", **arrays)  # type: ignore[arg-type]
    return path


# -- the whole experiment ---------------------------------------------------------------------------


MAX_JOBS = 64


def default_jobs() -> int:
    """One arm process per CPU this process may run on (the numbers do not depend on it:
    every arm is its own process on its own virtual clock); each takes ~150 MB."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_JOBS, cpus))


@dataclass(frozen=True)
class ExperimentConfig:
    runs: int = 10
    robots: int = 3
    world: str = str(DEFAULT_WORLD)
    seed: int = 0
    arms: tuple[str, ...] = ("a", "b", "c")
    jobs: int = field(default_factory=default_jobs)
    live_dirt: bool = False
    explore: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.runs <= 1000:
            raise ValueError(f"runs must be in 1..1000, got {self.runs!r}")
        if not 1 <= self.robots <= 32:
            raise ValueError(f"robots must be in 1..32, got {self.robots!r}")
        if any(a != "a" for a in self.arms):
            _check_docks(self.world, self.robots)
        if not 1 <= self.jobs <= MAX_JOBS:
            raise ValueError(f"jobs must be in 1..{MAX_JOBS}, got {self.jobs!r}")
        if not self.arms or any(a not in ARMS for a in self.arms):
            raise ValueError(
                f"arms must be a non-empty subset of {sorted(ARMS)}, got {self.arms!r}"
            )
        run_seeds(self.seed, self.runs)  # validates the seed


def survey_dir_of(out_dir: Path, arm: str) -> Path:
    """Where a fleet arm's survey of a run lives: each arm surveys on its own grid."""
    return out_dir / f"survey-{arm}"


def replay_argv(spec: ArmSpec, out_dir: Path, survey_only: bool = False) -> list[str]:
    """The command that runs (or replays) one arm of one run on its own; fleet arms reuse
    their survey in ``survey_dir_of(out_dir, arm)`` when it is there and make it when not."""
    argv = [
        sys.executable, "-m", "controller", "experiment",
        "--replay", str(spec.seed), "--robots", str(spec.robots),
        "--world", spec.world, "--out", str(out_dir),
    ]  # fmt: skip
    argv += ["--arm", spec.arm] + (["--survey-only"] if survey_only else [])
    if spec.live_dirt and not survey_only:
        argv.append("--live-dirt")
    if spec.explore:
        argv.append("--explore")
    return argv


def _subprocess(argv: list[str], what: str) -> None:
    env = dict(os.environ)
    # One core per process: numpy's threads would fight over the two cores.
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    proc = subprocess.run(argv, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{what} failed (exit {proc.returncode}):\n{' '.join(argv)}\n{proc.stderr[-4000:]}"
        )


def _run_job(spec: ArmSpec, out_dir: Path, log: Callable[[str], None]) -> dict[str, Any]:
    _subprocess(replay_argv(spec, out_dir), f"arm {spec.arm} seed {spec.seed}")
    result: dict[str, Any] = json.loads((out_dir / f"arm-{spec.arm}.json").read_text())
    loc = ""
    if result.get("localization"):
        worst = LOC_METRICS["worst_loc_rmse_cm"][1](result)
        loc = f", worst localization RMSE {worst:.1f} cm"
    log(
        f"  {out_dir.name} arm {spec.arm}: {result['duration_s']:.0f} s, "
        f"battery {result['battery_used_pct']:.1f} %, "
        f"dirt left {100 * result['dirt']['remaining_frac']:.1f} %, "
        f"coverage {100 * result['coverage']:.0f} %{loc} "
        f"(wall {result['wall_s']:.0f} s, cpu {result.get('cpu_s', 0.0):.0f} s)"
    )
    return result


def run_experiment(
    cfg: ExperimentConfig, out_dir: Path, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Every arm of every run as its own process, ``cfg.jobs`` at a time; writes results.json.

    Each fleet arm of a run surveys on its own grid, then cleans: one job, two processes.
    The order is the fleet arms, then the built-in arms (the shortest jobs last)."""
    t = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = run_seeds(cfg.seed, cfg.runs)
    fleet_arms = [a for a in cfg.arms if a != "a"]
    by_run: list[dict[str, Any]] = [
        {"run": i, "seed": s, "arms": {}, "replay": {}} for i, s in enumerate(seeds)
    ]
    with ThreadPoolExecutor(max_workers=cfg.jobs) as pool:

        def survey_then_arm(spec: ArmSpec, d: Path) -> dict[str, Any]:
            _subprocess(replay_argv(spec, d, survey_only=True), f"survey seed {spec.seed}")
            info = json.loads((survey_dir_of(d, spec.arm) / SURVEY_FILE).read_text())
            log(
                f"  {d.name} survey for {spec.arm}: {info['end_t']:.0f} s "
                f"(wall {info['wall_s']:.0f} s, cpu {info.get('cpu_s', 0.0):.0f} s)"
            )
            return _run_job(spec, d, log)

        done: list[tuple[int, ArmSpec, Future[dict[str, Any]]]] = []
        for i, s in enumerate(seeds):
            d = out_dir / f"run-{i:02d}"
            for a in fleet_arms:
                spec = ArmSpec(a, s, cfg.robots, cfg.world, cfg.live_dirt, explore=cfg.explore)
                done.append((i, spec, pool.submit(survey_then_arm, spec, d)))
        singles = [
            (i, ArmSpec("a", s, 1, cfg.world, cfg.live_dirt), out_dir / f"run-{i:02d}")
            for i, s in enumerate(seeds)
            if "a" in cfg.arms
        ]
        # The short built-in arms queue last, behind every fleet arm: they fill the gaps at
        # the end instead of leaving one long fleet arm running alone.
        done += [(i, spec, pool.submit(_run_job, spec, d, log)) for i, spec, d in singles]
        for i, spec, f in done:
            d = out_dir / f"run-{i:02d}"
            by_run[i]["replay"][spec.arm] = " ".join(replay_argv(spec, d))
            try:
                by_run[i]["arms"][spec.arm] = f.result()
            except RuntimeError as exc:
                # A failed arm is recorded, not fatal: the other runs still make the table.
                by_run[i].setdefault("errors", {})[spec.arm] = str(exc)[-2000:]
                log(f"  run-{i:02d} arm {spec.arm} FAILED (see results.json)")
    for run in by_run:
        run["arms"] = {a: run["arms"][a] for a in cfg.arms if a in run["arms"]}
    summary = summarise(by_run, cfg.arms)
    results = {
        "schema": SCHEMA,
        "config": {
            "runs": cfg.runs,
            "robots": cfg.robots,
            "world": cfg.world,
            "seed": cfg.seed,
            "arms": list(cfg.arms),
            "jobs": cfg.jobs,
            "live_dirt": cfg.live_dirt,
            "explore": cfg.explore,
        },
        "runs": by_run,
        "summary": summary,
        "targets": check_targets(summary),
        "wall_s": time.perf_counter() - t,
    }
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, sort_keys=False))
    return results


# -- summary, targets, table -----------------------------------------------------------------------

METRICS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "duration_s": ("duration (s)", lambda r: float(r["duration_s"])),
    "battery_used_pct": ("total battery (%)", lambda r: float(r["battery_used_pct"])),
    "battery_used_mah": ("total battery (mAh)", lambda r: float(r["battery_used_mah"])),
    "dirt_removed": ("dirt removed (units)", lambda r: float(r["dirt"]["removed"])),
    "dirt_remaining_pct": ("dirt remaining (%)", lambda r: 100.0 * r["dirt"]["remaining_frac"]),
    # Of what is left, the share on floor the inlet never passed over: what coverage, not
    # dwell, has to answer for.  Results written before this key summarise as NaN.
    "dirt_unpassed_pct": (
        "of it on floor never passed (%)",
        lambda r: 100.0 * float(r["dirt"].get("remaining_unpassed_frac", math.nan)),
    ),
    "coverage_pct": ("coverage (%)", lambda r: 100.0 * float(r["coverage"])),
}
# Reported where an arm has it (controller.eval.dirtbound): not in the table's every row.
BOUND_METRICS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "least_dirt_pct": (
        "least dirt its cleaning time could leave (%)",
        lambda r: 100.0 * float(r["dirt_bound"]["least_remaining_frac"]),
    ),
    "cleaning_robot_s": ("robot-s cleaning", lambda r: float(r["dirt_bound"]["cleaning_robot_s"])),
    "robot_s_for_target": (
        "robot-s of cleaning the dirt target needs at the least",
        lambda r: float(r["dirt_bound"]["robot_s_for_target"]),
    ),
    "paper_table_pass_pct": (
        "dirt the paper's dwell table leaves driven perfectly (%)",
        # Results written before this key existed summarise as NaN, not a KeyError.
        lambda r: 100.0 * float(r["dirt_bound"].get("paper_table_pass_frac", math.nan)),
    ),
}
# Fleet arms only: the worst robot's localization RMSE against the world's truth.
LOC_METRICS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "worst_loc_rmse_cm": (
        "worst robot's localization RMSE (cm)",
        lambda r: 100.0 * max((v["rmse_m"] or 0.0) for v in r["localization"].values()),
    ),
}


def summarise(by_run: list[dict[str, Any]], arms: Sequence[str]) -> dict[str, Any]:
    """Mean and sample standard deviation of every metric over the runs, per arm."""
    out: dict[str, Any] = {}
    for arm in arms:
        results = [r["arms"][arm] for r in by_run if arm in r["arms"]]
        if not results:
            continue  # every run of this arm failed: nothing to summarise
        stats: dict[str, Any] = {"label": ARMS[arm], "n": len(results)}
        metrics = dict(METRICS)
        if all("dirt_bound" in r for r in results):
            metrics.update(BOUND_METRICS)
        if all(r.get("localization") for r in results):
            metrics.update(LOC_METRICS)
        for key, (_, get) in metrics.items():
            v = np.array([get(r) for r in results], dtype=np.float64)
            std = float(v.std(ddof=1)) if v.size > 1 else 0.0
            stats[key] = {"mean": float(v.mean()), "std": std, "values": v.tolist()}
        stats["all_docked"] = all(bool(r["all_docked"]) for r in results)
        stats["robots"] = int(results[0].get("n_robots", 1))
        out[arm] = stats
    return out


def check_targets(summary: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets on the means: the paper's shape for (b), (c) better than (b)."""

    def m(arm: str, key: str) -> float:
        return float(summary[arm][key]["mean"])

    out: dict[str, Any] = {}
    if "a" in summary and "b" in summary:
        ratio = m("b", "duration_s") / m("a", "duration_s")
        battery = m("b", "battery_used_pct") / m("a", "battery_used_pct")
        out["b_duration_over_a"] = {"value": ratio, "target": "<= 0.4", "met": ratio <= 0.4}
        out["b_battery_over_a"] = {
            "value": battery,
            "target": "0.75 .. 1.25",
            "met": 0.75 <= battery <= 1.25,
        }
    if "b" in summary:
        left = m("b", "dirt_remaining_pct")
        out["b_dirt_remaining_pct"] = {"value": left, "target": "<= 2", "met": left <= 2.0}
        if "least_dirt_pct" in summary["b"]:
            # What the head's physics allows: the least dirt (b)'s own cleaning time could
            # leave, and how long (b)'s robots would have to clean, doing nothing else, to
            # leave 2 % -- against the duration (b) may take.
            need = m("b", "robot_s_for_target") / float(summary["b"].get("robots", 1))
            out["b_dirt_remaining_pct"]["bound"] = {
                "least_possible_pct": m("b", "least_dirt_pct"),
                "paper_table_pass_pct": m("b", "paper_table_pass_pct"),
                "makespan_for_2pct_s": need,
                "duration_limit_s": 0.4 * m("a", "duration_s") if "a" in summary else None,
            }
    if "b" in summary and "c" in summary:
        for key in ("duration_s", "battery_used_pct"):
            v = m("c", key) / m("b", key)
            out[f"c_{key}_over_b"] = {"value": v, "target": "< 1", "met": v < 1.0}
        dl = m("c", "dirt_remaining_pct") - m("b", "dirt_remaining_pct")
        out["c_minus_b_dirt_remaining_pct"] = {"value": dl, "target": "<= 0", "met": dl <= 0.0}
    return out


def markdown_table(summary: dict[str, Any]) -> str:
    """Mean ± std over the runs, one row per arm."""
    names = {k: v[0] for k, v in METRICS.items()}
    if summary and all("least_dirt_pct" in s for s in summary.values()):
        names["least_dirt_pct"] = "least possible dirt (%)"
    if any("worst_loc_rmse_cm" in s for s in summary.values()):
        names["worst_loc_rmse_cm"] = "worst robot's localization RMSE (cm)"  # fleet arms
    keys = list(names)
    head = "| arm | runs | " + " | ".join(names[k] for k in keys) + " |"
    rule = "|" + "---|" * (len(keys) + 2)
    rows = [head, rule]
    for arm, s in summary.items():
        cells = []
        for k in keys:
            if k not in s:
                cells.append("—")
                continue
            mean, std = s[k]["mean"], s[k]["std"]
            if math.isnan(mean):
                cells.append("—")  # results from before the metric existed
                continue
            digits = 0 if abs(mean) >= 100 else 1
            cells.append(f"{mean:.{digits}f} ± {std:.{digits}f}")
        rows.append(f"| ({arm}) {s['label']} | {s['n']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def targets_text(targets: dict[str, Any]) -> str:
    lines = []
    for key, t in targets.items():
        mark = "met" if t["met"] else "NOT met"
        lines.append(f"- {key}: {t['value']:.3f} (target {t['target']}) — {mark}")
        b = t.get("bound")
        if b:
            limit = b["duration_limit_s"]
            lines.append(
                f"  - the head's physics: (b)'s cleaning time could leave no less than "
                f"{b['least_possible_pct']:.1f} % even spread perfectly over the cells; 2 % "
                f"needs its robots to clean {b['makespan_for_2pct_s']:.0f} s each without a "
                "break"
                + (f" (the duration target allows {limit:.0f} s)" if limit is not None else "")
            )
            table = b.get("paper_table_pass_pct")
            if table is not None and math.isfinite(table):
                lines.append(
                    "  - the paper's dwell table: every cleanable point passed once under the "
                    "head at cleaning speed, with the table's dwell for its cell's true dirt, "
                    f"would leave {table:.1f} % (its cells below 13 counts get no dwell)"
                )
    return "\n".join(lines)
