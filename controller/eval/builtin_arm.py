"""Runs arm (a) of the experiment, one robot's built-in Clean, timed from the host until it
is home.

The baseline: one robot, OI Clean (135) over its link, timed from the Clean command until it
sits on its dock again.  The sim's Clean seeks the dock when its cleaning time is up; if the
robot ends a behaviour off the dock (Seek Dock gave up) the harness sends Seek Dock (143)
again, at most :data:`RESEEK_LIMIT` times, and records it.  The host sees only the OI bytes.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy.typing as npt

from controller.eval.arms import ARMS, ArmSpec
from controller.eval.measure import (
    BatteryReading,
    CoverageTracker,
    DirtBound,
    DirtLedger,
    _battery_totals,
    _truth_arrays,
    freeze_deposits,
)
from controller.runtime.clock import Clock, LoopClock, run_virtual
from controller.sim.inprocess import SimWorld
from controller.sim.worldfile import load_world
from oi import commands
from oi.packets import ChargingSources, ChargingState
from oi.stream import Frame, StreamParser

# Battery (25 charge, 26 capacity), charger (21 state, 34 sources), OI mode (35), wheel and
# main-brush motor currents (54, 55, 56): enough to time a built-in cycle from the host.
BUILTIN_STREAM = (21, 25, 26, 34, 35, 54, 55, 56)
# The charger's handshake takes 2 s; holding the contacts this long means the robot is home,
# not brushing past a dock.
DOCK_CONFIRM_S = 3.0
RESEEK_LIMIT = 2
# A behaviour that has stopped the wheels for this long without docking has given up.
GAVE_UP_S = 5.0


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
