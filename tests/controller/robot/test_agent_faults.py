"""Tests one robot agent under faults (a link that ends, a drop to Passive) and the state table's
drop recovery as a property over random event sequences."""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.motion.cells import steps_from
from controller.robot.agent import AgentConfig, RobotAgent
from controller.robot.linkfaults import STOP_SEQUENCE, LinkLoss
from controller.robot.state import (
    DRIVING_ACTIONS,
    DropRecovery,
    Event,
    RobotStateMachine,
    State,
)
from oi import commands
from oi.body import OpenFloorBody
from oi.packets import OIMode
from tests.controller.robot.test_agent import ROW, run_agent
from tests.controller.robot.test_supervisor import DevicePump, until

# --- a link that ends ---------------------------------------------------------------------


def test_a_link_that_ends_mid_clean_stops_the_task_like_silence_and_resumes_with_a_stop() -> None:
    """The issue's case: an EOF and a 4.3 s outage.  Before, the agent stayed in CLEAN the
    whole time (no STALE) and the robot drove on unheard."""
    seen: dict[str, Any] = {}

    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        agent.assign(steps_from(ROW))
        agent.command(Event.CLEAN)
        await agent.clock.sleep(1.5)
        t0 = agent.clock.now()
        pump.refuse = True
        pump.hang_up()
        await until(lambda: agent.state is State.STALE, agent.clock)
        seen["stale_after_s"] = agent.clock.now() - t0
        seen["lost_since"] = agent.link_lost_since
        seen["loss"] = agent.link_loss
        states = set()
        t_end = agent.clock.now() + 4.3
        while agent.clock.now() < t_end:
            states.add(agent.state)
            await agent.clock.sleep(0.05)
        seen["states_during"] = states
        pump.refuse = False
        await until(lambda: agent.state is State.CLEAN, agent.clock, timeout=10.0)
        seen["back_after_s"] = agent.clock.now() - t0
        seen["lost_since_after"] = agent.link_lost_since
        await until(lambda: agent.state is State.IDLE, agent.clock, timeout=60.0)
        seen["again"] = bytes(pump.received[-1])

    agent = run_agent(scenario)
    assert seen["stale_after_s"] <= 0.1
    assert seen["loss"] is LinkLoss.ENDED and seen["lost_since"] is not None
    assert seen["states_during"] == {State.STALE}  # fail_after_s counts from the first loss
    assert seen["back_after_s"] >= 4.3 and seen["lost_since_after"] is None
    again: bytes = seen["again"]
    assert again.startswith(STOP_SEQUENCE)
    # The resumed task's first drive comes after the stop, the Start and Safe and the stream.
    first_drive = next(
        i
        for i in range(len(STOP_SEQUENCE), len(again) - 4)
        if again[i] == commands.Opcode.DRIVE_DIRECT and again[i + 1 : i + 5] != b"\0\0\0\0"
    )
    assert first_drive > again.index(commands.safe())
    assert agent.cells_done == ROW  # the clean went on to the end


# --- a drop to Passive --------------------------------------------------------------------


def test_a_drop_to_passive_mid_clean_resumes_by_itself() -> None:
    seen: dict[str, Any] = {}

    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        agent.assign(steps_from(ROW))
        agent.command(Event.CLEAN)
        await agent.clock.sleep(1.5)
        pump.device.receive(commands.start())  # Safe drops to Passive (a glitch, no cause)
        await until(lambda: agent.state is State.PAUSED, agent.clock)
        t0 = agent.clock.now()
        await until(lambda: agent.state is State.CLEAN, agent.clock, timeout=10.0)
        seen["paused_s"] = agent.clock.now() - t0
        seen["mode"] = pump.device.mode
        await until(lambda: agent.state is State.IDLE, agent.clock, timeout=60.0)

    agent = run_agent(scenario)
    # Settled 0.5 s in Safe, then on: not parked for an hour.
    assert 0.5 <= seen["paused_s"] <= 1.5
    assert seen["mode"] is OIMode.SAFE
    assert agent.cells_done == ROW


def test_repeated_drops_end_in_a_fault_the_operator_resets() -> None:
    seen: dict[str, Any] = {}
    cfg = AgentConfig(drop_recovery=DropRecovery(settle_s=0.5, retry_s=2.0, max_tries=3))

    async def scenario(agent: RobotAgent, pump: DevicePump, body: OpenFloorBody) -> None:
        agent.assign(steps_from(ROW))
        agent.command(Event.CLEAN)
        await agent.clock.sleep(1.5)
        t0 = agent.clock.now()
        while agent.state is not State.FAULT and agent.clock.now() < t0 + 30.0:
            if pump.device.mode is OIMode.SAFE:
                pump.device.receive(commands.start())  # it will not stay in Safe
            await agent.clock.sleep(0.1)
        seen["fault_after_s"] = agent.clock.now() - t0
        seen["state"] = agent.state
        seen["wheels"] = pump.device.actuators.left_mm_s
        agent.command(Event.RESET)
        seen["reset"] = agent.state

    run_agent(scenario, config=cfg)
    assert seen["state"] is State.FAULT
    assert seen["fault_after_s"] <= cfg.drop_recovery.bound_s + 1.0
    assert seen["wheels"] == 0
    assert seen["reset"] is State.IDLE


def test_an_operator_pause_is_not_ended_by_the_drop_recovery() -> None:
    m = RobotStateMachine(state=State.CLEAN)
    m.handle(Event.PAUSE)
    for k in range(100):
        assert m.tick(float(k), safe_ok=True) is None
    m.handle(Event.MODE_DROPPED)
    assert m.tick(200.0, safe_ok=False) is None and m.state is State.PAUSED


def test_drop_recovery_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="max_tries"):
        DropRecovery(max_tries=0)
    with pytest.raises(ValueError, match="settle_s"):
        DropRecovery(settle_s=6.0, retry_s=5.0)


# --- the property -------------------------------------------------------------------------

_REC = DropRecovery(settle_s=0.5, retry_s=2.0, max_tries=3, clear_s=5.0)
_TICK = st.tuples(st.just("tick"), st.floats(0.0, 3.0), st.booleans())
_STEP = st.one_of(
    st.tuples(st.just("event"), st.sampled_from(list(Event))),
    # Drops, tasks and time passing are what this is about: make them common.
    st.tuples(st.just("event"), st.sampled_from([Event.MODE_DROPPED, Event.CLEAN, Event.SURVEY])),
    _TICK,
    _TICK,
    _TICK,
    _TICK,
)


@settings(max_examples=500, deadline=None)
@given(steps=st.lists(_STEP, max_size=80))
def test_state_table_under_random_events_and_time(steps: list[tuple[Any, ...]]) -> None:
    """E-stop always wins; no driving in FAULT or ESTOP; a pause after a drop never lasts past
    the bound without a transition."""
    m = RobotStateMachine(state=State.IDLE, recovery=_REC)
    m.handle(Event.CLEAN)
    now = 0.0
    estopped = False
    paused_since: float | None = None
    for step in steps:
        before = m.state
        if step[0] == "event":
            t = m.handle(step[1])
            if step[1] is Event.ESTOP:
                estopped = True
                assert m.state is State.ESTOP and not set(t.actions) & DRIVING_ACTIONS
            elif step[1] is Event.RESET and before is State.ESTOP:
                estopped = False
            transitions = [t]
        else:
            now += step[1]
            tt = m.tick(now, step[2])
            transitions = [] if tt is None else [tt]
        assert (m.state is State.ESTOP) == estopped  # nothing but RESET leaves an e-stop
        for t in transitions:
            if t.target in (State.FAULT, State.ESTOP) or t.source in (State.FAULT, State.ESTOP):
                assert not set(t.actions) & DRIVING_ACTIONS, t
        if m.state in (State.FAULT, State.ESTOP):
            assert not m.may_drive
        drop_paused = m.state is State.PAUSED and m.drop_paused
        if not drop_paused:
            paused_since = None
        elif before is not State.PAUSED or paused_since is None:
            paused_since = m.now  # entered now (as of the machine's last tick)
        if drop_paused and step[0] == "tick":
            assert paused_since is not None
            assert now - paused_since < _REC.bound_s, (now, paused_since, m.drop_tries)
