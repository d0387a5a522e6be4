"""Tests one robot agent end to end: supervisor, safety, state table, motion on a VirtualCreate2."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np

from controller.motion.cells import CellCenters, steps_from
from controller.motion.reservations import CellReservations
from controller.robot.agent import AgentConfig, RobotAgent
from controller.robot.linkconfig import SupervisorConfig
from controller.robot.state import Event, State
from controller.runtime.clock import LoopClock, run_virtual
from controller.runtime.store import Store
from oi import commands
from oi.body import OpenFloorBody
from oi.odometry import Pose2D
from oi.virtual_create2 import VirtualCreate2
from planner.grid import Grid
from tests.controller.robot.test_supervisor import TICK, DevicePump, until

GRID = Grid(np.ones((4, 8), dtype=bool), cell_size=0.4)
ROW = [(1, c) for c in range(8)]


def _start() -> Pose2D:
    x, y = GRID.center_of(1, 0)
    return Pose2D(x, y, 0.0)


Scenario = Callable[[RobotAgent, DevicePump, OpenFloorBody], Awaitable[None]]


def run_agent(
    scenario: Scenario, store_dir: Path | None = None, config: AgentConfig | None = None
) -> RobotAgent:
    async def main() -> RobotAgent:
        clock = LoopClock()
        x, y = GRID.center_of(1, 0)
        body = OpenFloorBody(x * 1000.0, y * 1000.0, 0.0)
        pump = DevicePump(VirtualCreate2(body, seed=2), clock)
        store = Store(store_dir) if store_dir is not None else None
        agent = RobotAgent(
            "r1",
            SupervisorConfig("memory://r1"),
            GRID,
            clock=clock,
            reservations=CellReservations(),
            neighbors=GRID.neighbors,
            cell_of=GRID.cell_of,
            start_pose=_start(),
            store=store,
            opener=pump.opener,
            config=config,
            centres=CellCenters(GRID.center_of),
        )
        agent.supervisor.writes = []
        task = asyncio.create_task(agent.run())
        try:
            await until(lambda: agent.state is State.IDLE, clock)
            await scenario(agent, pump, body)
        finally:
            await agent.shutdown()
            await clock.sleep(0.1)
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            if store is not None:
                await store.aclose()
        return agent

    return run_virtual(main)


def test_cleans_a_row_with_dwell_and_records_it(tmp_path: Path) -> None:
    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        dwell = [0.0, 0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.5]
        agent.assign(steps_from(ROW, dwell))
        agent.command(Event.CLEAN)
        assert agent.state is State.CLEAN
        await until(lambda: agent.state is State.IDLE, agent.clock, timeout=60.0)
        dev = pump.device
        assert dev.actuators.main_brush == 0 and dev.actuators.vacuum == 0
        # The robot really moved: the body sits at the last cell's centre.
        ex, ey = GRID.center_of(*ROW[-1])
        assert abs(body.x_mm / 1000.0 - ex) < 0.08 and abs(body.y_mm / 1000.0 - ey) < 0.08

    agent = run_agent(scenario, tmp_path)
    assert agent.cells_done == ROW and agent.cells_skipped == []
    with Store(tmp_path) as s:
        clean = s.cleaning_history_blocking()
        assert [tuple(c) for c in clean.cells.tolist()] == ROW
        assert clean.values.tolist() == [0.0, 0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.5]
    # Brushes and vacuum were commanded on while cleaning.
    assert any(commands.pwm_motors(127, 127, 127) == d for _, d in agent.supervisor.writes or [])


def test_cliff_faults_and_stops_within_one_period() -> None:
    seen: dict[str, float] = {}

    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        agent.assign(steps_from(ROW))
        agent.command(Event.CLEAN)
        await agent.clock.sleep(1.5)
        assert pump.device.actuators.left_mm_s > 0  # cruising
        frames: list[float] = []
        agent.supervisor.on_frame = _tap(agent.supervisor.on_frame, frames, agent)
        agent.supervisor.writes = []
        body.cliff = True
        await until(lambda: agent.state is State.FAULT, agent.clock)
        seen["cliff_frame_t"] = frames[0]
        stops = [t for t, d in agent.supervisor.writes if d.startswith(commands.drive_direct(0, 0))]
        seen["stop_t"] = stops[0]
        n = len(agent.supervisor.writes)
        await agent.clock.sleep(1.0)
        # FAULT never drives: nothing but zero wheel speeds after the stop.
        for _, d in agent.supervisor.writes[n:]:
            assert not (d[0] == commands.Opcode.DRIVE_DIRECT and d[1:5] != b"\0\0\0\0")
        assert pump.device.actuators.left_mm_s == 0
        body.cliff = False
        agent.command(Event.RESET)
        assert agent.state is State.IDLE

    run_agent(scenario)
    assert 0.0 <= seen["stop_t"] - seen["cliff_frame_t"] <= TICK


def _tap(
    inner: Callable[..., None] | None, frames: list[float], agent: RobotAgent
) -> Callable[..., None]:
    from oi.packets import PacketId

    def on_frame(f: object) -> None:
        sf = f  # SensorFrame
        if any(sf.get(p) for p in (PacketId.CLIFF_FRONT_LEFT, PacketId.CLIFF_FRONT_RIGHT)):  # type: ignore[attr-defined]
            frames.append(sf.t)  # type: ignore[attr-defined]
        assert inner is not None
        inner(f)

    return on_frame


def test_estop_beats_cleaning_and_holds_until_reset() -> None:
    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        agent.assign(steps_from(ROW))
        agent.command(Event.CLEAN)
        await agent.clock.sleep(1.0)
        agent.command(Event.ESTOP)
        await agent.clock.sleep(0.05)
        assert pump.device.actuators.left_mm_s == 0
        for e in (Event.CLEAN, Event.RESUME, Event.SURVEY, Event.DOCK):
            agent.command(e)
            await agent.clock.sleep(0.3)
            assert agent.state is State.ESTOP and pump.device.actuators.left_mm_s == 0
        agent.command(Event.RESET)
        assert agent.state is State.IDLE

    run_agent(scenario)


def test_a_robot_stopped_mid_row_holds_only_the_cell_it_stands_in() -> None:
    """STOP, a cliff and an emergency stop end a task where the robot stands: it keeps the
    cells its body may be in, and the cell it was heading for goes back to the others once it
    is a cell away (before, it stayed held until the next task)."""
    seen: dict[str, list[object]] = {"ahead": [], "held": [], "here": [], "taken": []}

    def stop_by(event: Event) -> Scenario:
        async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
            agent.assign(steps_from(ROW))
            agent.command(Event.CLEAN)
            res = agent.reservations
            assert res is not None

            def just_past_a_centre() -> bool:
                # The body (0.174 m) wholly in one 0.4 m cell: just past the cell's centre,
                # so the cell after it is the one headed for.
                r, c = GRID.cell_of(body.x_mm / 1000.0, body.y_mm / 1000.0)
                past = body.x_mm / 1000.0 - GRID.center_of(r, c)[0]
                return c > 0 and 0.0 < past < 0.015 and agent.remaining[0].cell == (r, c + 1)

            await agent.clock.sleep(1.0)
            await until(just_past_a_centre, agent.clock)
            ahead = agent.remaining[0].cell
            assert res.holder(ahead) == "r1"  # heading for it
            if event is Event.CLIFF:
                body.cliff = True
                await until(lambda: agent.state is State.FAULT, agent.clock)
            else:
                agent.command(event)
            await agent.clock.sleep(0.2)
            seen["ahead"].append(ahead)
            seen["held"].append(res.held_by("r1"))
            seen["here"].append(GRID.cell_of(body.x_mm / 1000.0, body.y_mm / 1000.0))
            seen["taken"].append(res.try_reserve("r2", ahead))
            body.cliff = False

        return scenario

    for event in (Event.STOP, Event.CLIFF, Event.ESTOP):
        run_agent(stop_by(event))
    for ahead, held, here, taken in zip(*seen.values(), strict=True):
        assert held == frozenset({here}) and ahead != here
        assert taken  # another robot may head for it now


def test_stall_mid_clean_stops_recovers_and_finishes() -> None:
    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        agent.assign(steps_from(ROW))
        agent.command(Event.CLEAN)
        await agent.clock.sleep(2.0)
        pump.stalled = True
        await until(lambda: agent.state is State.STALE, agent.clock)
        await agent.clock.sleep(0.3)
        assert pump.device.actuators.left_mm_s == 0
        pump.stalled = False
        await until(lambda: agent.state is State.CLEAN, agent.clock)
        await until(lambda: agent.state is State.IDLE, agent.clock, timeout=60.0)

    agent = run_agent(scenario)
    assert agent.cells_done == ROW
    assert agent.supervisor.stats.stale_episodes == 1


def test_docking_goes_passive() -> None:
    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        agent.command(Event.DOCK)
        assert agent.state is State.DOCKING
        await agent.clock.sleep(0.2)
        body.on_home_base = True
        await until(lambda: agent.state is State.CHARGING, agent.clock)
        await agent.clock.sleep(0.2)
        from oi.packets import OIMode

        assert pump.device.mode is OIMode.PASSIVE
        await agent.clock.sleep(TICK)

    run_agent(scenario)


def test_charged_is_reported_once_per_stay_on_the_dock() -> None:
    seen: list[Event] = []

    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        handle = agent._handle

        def counting(event: Event) -> object:
            seen.append(event)
            return handle(event)

        agent._handle = counting  # type: ignore[method-assign]
        agent.command(Event.DOCK)
        await agent.clock.sleep(0.2)
        body.on_home_base = True
        await until(lambda: agent.state is State.CHARGING, agent.clock)
        await agent.clock.sleep(2.0)  # ~130 frames on the dock, every one "charged"
        assert seen.count(Event.CHARGED) == 1, seen.count(Event.CHARGED)

    # Any battery counts as charged: the condition holds on every frame.
    run_agent(scenario, config=AgentConfig(charged_frac=0.01))


def test_dirt_is_read_only_with_the_vacuum_on(tmp_path: Path) -> None:
    # A clean of the row reads one observation per cell left behind; driving the same row
    # under Seek Dock (vacuum off) reads nothing: the dirt sensor only hears what it sucks.
    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        agent.assign(steps_from(ROW))
        agent.command(Event.CLEAN)
        await until(lambda: agent.state is State.IDLE, agent.clock, timeout=60.0)
        seen = agent.dirt_observations
        assert seen >= len(ROW) - 1
        agent.command(Event.DOCK)
        assert agent.state is State.DOCKING
        x, y = GRID.center_of(*ROW[-1])
        for k in range(40):  # back along the row, as if Seek Dock drove it there
            agent.pose_source = lambda k=k: Pose2D(x - 0.07 * k, y, np.pi)
            await agent.clock.sleep(0.05)
        assert agent.dirt_observations == seen

    agent = run_agent(scenario, tmp_path)
    with Store(tmp_path) as s:
        dirt = s.dirt_history_blocking()
        cleaned = s.cleaning_history_blocking()
    assert len(dirt) == agent.dirt_observations
    # Each row carries its cell's centre, so a later grid can find the floor it was read on.
    for series in (dirt, cleaned):
        assert series.xy is not None and len(series) > 0
        for (r, c), xy in zip(series.cells, series.xy, strict=True):
            assert tuple(xy) == GRID.center_of(int(r), int(c))
    # Calendar time: the store's stamps are Unix seconds, comparable across restarts.
    assert dirt.times.min() > 1.7e9


def test_a_robot_sent_home_by_a_low_battery_takes_no_task_until_charged() -> None:
    from types import SimpleNamespace

    from controller.fleet.unit import RobotUnit

    seen: dict[str, object] = {}

    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        battery = pump.device.battery
        assert not agent.recharging
        battery.charge_mah = 0.1 * battery.capacity_mah  # under dock_below (20 %)
        await until(lambda: agent.state is State.DOCKING, agent.clock)
        assert agent.recharging
        body.on_home_base = True
        await until(lambda: agent.state is State.CHARGING, agent.clock)
        await agent.clock.sleep(1.0)
        seen["on_dock"] = agent.recharging  # still low: it waits on the dock
        battery.charge_mah = 0.9 * battery.capacity_mah  # the config's resume_above_pct
        await agent.clock.sleep(0.5)
        seen["charged"] = agent.recharging

    agent = run_agent(scenario, config=AgentConfig(charged_frac=0.85))
    assert seen == {"on_dock": True, "charged": False}
    # The fleet does not hand a recharging robot a task (RobotUnit.available).
    unit = SimpleNamespace(
        enabled=True,
        failed=None,
        state=State.CHARGING,
        agent=SimpleNamespace(crashed=None, recharging=True),
    )
    assert RobotUnit.available.fget(unit) is False  # type: ignore[attr-defined]
    unit.agent.recharging = False
    assert RobotUnit.available.fget(unit) is True  # type: ignore[attr-defined]
    assert agent.snapshot()["recharging"] is False
