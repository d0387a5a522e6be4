"""The robot state table and the safety layer under it."""

from __future__ import annotations

import pytest
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from controller.robot.safety import Hazard, SafetyConfig, assess, hazards_of
from controller.robot.state import (
    _DROP_ONLY,
    DRIVING_ACTIONS,
    DRIVING_STATES,
    PREVIOUS,
    SAME,
    TABLE,
    Action,
    Event,
    RobotStateMachine,
    State,
    lookup,
)
from oi.packets import BumpsWheelDrops, OIMode, PacketId, WheelOvercurrents

# --- the table -----------------------------------------------------------------------------


def test_every_state_reachable_and_every_event_used() -> None:
    used_events = {row[1] for row in TABLE}
    assert used_events == set(Event)
    targets = {row[2] for row in TABLE if isinstance(row[2], State)}
    assert targets | {State.CONNECTING, State.STALE, State.PAUSED} >= set(State)


def test_estop_reachable_from_every_state_and_only_reset_leaves() -> None:
    for s in State:
        row = lookup(s, Event.ESTOP)
        assert row is not None and row[0] is State.ESTOP
        assert Action.DRIVE_ZERO in row[1]
    for e in Event:
        row = lookup(State.ESTOP, e)
        if e is Event.RESET:
            assert row is not None and row[0] is State.IDLE
        elif e is not Event.ESTOP:
            assert row is None, e


def test_cliff_stops_and_faults_from_driving_states() -> None:
    for s in DRIVING_STATES:
        m = RobotStateMachine(state=s)
        t = m.handle(Event.CLIFF)
        assert t.target is State.FAULT
        assert Action.DRIVE_ZERO in t.actions and Action.BRUSHES_OFF in t.actions
        assert not m.may_drive


def test_interruptions_nest_and_resume() -> None:
    m = RobotStateMachine()
    m.handle(Event.LINK_UP)
    m.handle(Event.CLEAN)
    assert m.state is State.CLEAN
    m.handle(Event.PAUSE)
    m.handle(Event.LINK_STALE)
    assert m.state is State.STALE
    t = m.handle(Event.LINK_UP)
    # Back into the pause, and the pause must not start the wheels.
    assert t.target is State.PAUSED and not set(t.actions) & DRIVING_ACTIONS
    t = m.handle(Event.RESUME)
    assert t.target is State.CLEAN and Action.RESUME_TASK in t.actions


def test_stale_during_clean_resumes_clean() -> None:
    m = RobotStateMachine(state=State.CLEAN)
    assert m.handle(Event.LINK_STALE).actions[:1] == (Action.DRIVE_ZERO,)
    assert m.handle(Event.LINK_UP).target is State.CLEAN


def test_docking_goes_passive_to_charge() -> None:
    m = RobotStateMachine(state=State.IDLE)
    t = m.handle(Event.DOCK)
    assert t.target is State.DOCKING and Action.SEEK_DOCK in t.actions
    t = m.handle(Event.DOCKED)
    assert t.target is State.CHARGING and Action.GO_PASSIVE in t.actions
    assert m.desired_mode is OIMode.PASSIVE
    t = m.handle(Event.CLEAN)
    assert t.target is State.CLEAN and Action.UNDOCK in t.actions
    assert m.desired_mode is OIMode.SAFE


def test_low_battery_in_clean_finishes_the_cell() -> None:
    m = RobotStateMachine(state=State.CLEAN)
    t = m.handle(Event.LOW_BATTERY)
    assert t.target is State.CLEAN and t.actions == (Action.FINISH_CELL_THEN_DOCK,)


def test_bump_backs_off_and_carries_on() -> None:
    m = RobotStateMachine(state=State.SURVEY)
    t = m.handle(Event.BUMP)
    assert t.target is State.SURVEY and t.actions == (Action.DRIVE_ZERO, Action.BACK_OFF)


class RobotTable(RuleBasedStateMachine):
    """Random event sequences against an independent reading of the table."""

    def __init__(self) -> None:
        super().__init__()
        self.m = RobotStateMachine()
        self.estopped = False

    @rule(event=st.sampled_from(list(Event)))
    def send(self, event: Event) -> None:
        before = self.m.state
        t = self.m.handle(event)
        assert t.source is before
        if t.event is not event:  # a drop past its tries is a fault
            assert (event, t.event) == (Event.MODE_DROPPED, Event.DROP_LIMIT)
        row = lookup(before, t.event)
        if row is not None and event in _DROP_ONLY and t.actions == () and t.target is before:
            row = None  # guarded: an operator's pause ignores the drop rows
        if row is None:
            assert t.target is before and t.actions == ()
        else:
            target, actions = row
            if isinstance(target, State):
                assert t.target is target
            elif target is SAME:
                assert t.target is before
            else:
                assert target is PREVIOUS
            assert set(t.actions) <= set(actions)
        if t.target not in DRIVING_STATES:
            assert not set(t.actions) & DRIVING_ACTIONS
        if event is Event.ESTOP:
            self.estopped = True
        elif event is Event.RESET and before is State.ESTOP:
            self.estopped = False

    @precondition(lambda self: self.m.state is State.FAULT)
    @rule(event=st.sampled_from([e for e in Event if e not in (Event.ESTOP, Event.RESET)]))
    def fault_holds(self, event: Event) -> None:
        t = self.m.handle(event)
        assert t.target is State.FAULT and not set(t.actions) & DRIVING_ACTIONS

    @invariant()
    def in_table(self) -> None:
        assert isinstance(self.m.state, State)

    @invariant()
    def estop_absorbs(self) -> None:
        assert (self.m.state is State.ESTOP) == self.estopped

    @invariant()
    def stopped_states_never_drive(self) -> None:
        if self.m.state in (State.FAULT, State.ESTOP, State.STALE, State.PAUSED):
            assert not self.m.may_drive

    @invariant()
    def resume_stack_bounded(self) -> None:
        # Only PAUSED then STALE can nest, so the stack never exceeds two.
        assert len(self.m.resume) <= 2


TestRobotTable = RobotTable.TestCase


# --- safety ---------------------------------------------------------------------------------


def _frame(**kw: int) -> dict[int, int]:
    f = {
        PacketId.BUMPS_WHEEL_DROPS: 0,
        PacketId.CLIFF_LEFT: 0,
        PacketId.CLIFF_FRONT_LEFT: 0,
        PacketId.CLIFF_FRONT_RIGHT: 0,
        PacketId.CLIFF_RIGHT: 0,
        PacketId.WHEEL_OVERCURRENTS: 0,
        PacketId.BATTERY_CHARGE: 2000,
        PacketId.BATTERY_CAPACITY: 2696,
    }
    for k, v in kw.items():
        f[PacketId[k]] = v
    return {int(k): v for k, v in f.items()}


def test_quiet_frame_is_safe() -> None:
    v = assess(_frame())
    assert v.hazards is Hazard.NONE and not v.stop and v.events == ()


@pytest.mark.parametrize(
    "pid", ["CLIFF_LEFT", "CLIFF_FRONT_LEFT", "CLIFF_FRONT_RIGHT", "CLIFF_RIGHT"]
)
def test_any_cliff_stops_and_faults(pid: str) -> None:
    v = assess(_frame(**{pid: 1}))
    assert v.stop and v.fault and v.brushes_off and not v.back_off
    assert v.events == (Event.CLIFF,)


def test_wheel_drop_faults() -> None:
    v = assess(_frame(BUMPS_WHEEL_DROPS=int(BumpsWheelDrops.WHEEL_DROP_LEFT)))
    assert v.fault and v.events == (Event.WHEEL_DROP,)


def test_bump_is_edge_triggered() -> None:
    f = _frame(BUMPS_WHEEL_DROPS=int(BumpsWheelDrops.BUMP_RIGHT))
    first = assess(f)
    assert first.stop and first.back_off and first.events == (Event.BUMP,)
    held = assess(f, previous=first.hazards)
    assert held.stop and not held.back_off and held.events == ()


def test_overcurrent_turns_brushes_off() -> None:
    v = assess(_frame(WHEEL_OVERCURRENTS=int(WheelOvercurrents.MAIN_BRUSH)))
    assert v.brushes_off and not v.stop and v.events == (Event.OVERCURRENT,)
    w = assess(_frame(WHEEL_OVERCURRENTS=int(WheelOvercurrents.LEFT_WHEEL)))
    assert w.stop and w.brushes_off and w.events == (Event.BUMP, Event.OVERCURRENT)


def test_low_battery_threshold() -> None:
    cfg = SafetyConfig(low_battery_frac=0.25)
    assert Hazard.LOW_BATTERY in hazards_of(_frame(BATTERY_CHARGE=600), cfg)
    assert Hazard.LOW_BATTERY not in hazards_of(_frame(BATTERY_CHARGE=700), cfg)
    assert Hazard.LOW_BATTERY not in hazards_of({}, cfg)  # no battery packets: unknown
    with pytest.raises(ValueError, match="low_battery_frac"):
        SafetyConfig(low_battery_frac=1.5)


def test_estop_beats_everything() -> None:
    v = assess(_frame(CLIFF_LEFT=1, BUMPS_WHEEL_DROPS=3), estop=True)
    assert v.events[0] is Event.ESTOP and v.stop and v.brushes_off
