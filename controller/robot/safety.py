"""The safety layer, a pure function from one sensor frame to safety actions.

It runs under every behaviour state on every stream frame (every 15 ms) before anything
else looks at the frame.  Level-triggered outputs (``stop``, ``brushes_off``) hold for as long
as the hazard is present, so the agent re-asserts them on each frame; edge-triggered
``events`` fire once per rising hazard so the state machine sees one ``BUMP`` per bump, not
one per frame.  An operator e-stop is not a sensor reading but is folded in here so that
there is exactly one place that decides whether the wheels may turn.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

from controller.robot.state import Event
from oi.packets import BumpsWheelDrops, PacketId, WheelOvercurrents


class Hazard(enum.Flag):
    NONE = 0
    ESTOP = enum.auto()
    CLIFF = enum.auto()
    WHEEL_DROP = enum.auto()
    BUMP = enum.auto()
    WHEEL_OVERCURRENT = enum.auto()
    BRUSH_OVERCURRENT = enum.auto()
    LOW_BATTERY = enum.auto()


#: Rising hazards → state-machine events, most urgent first (the agent applies them in order).
_EVENTS: tuple[tuple[Hazard, Event], ...] = (
    (Hazard.ESTOP, Event.ESTOP),
    (Hazard.CLIFF, Event.CLIFF),
    (Hazard.WHEEL_DROP, Event.WHEEL_DROP),
    (Hazard.BUMP, Event.BUMP),
    # A stalled wheel is the robot pushing against something it did not bump into.
    (Hazard.WHEEL_OVERCURRENT, Event.BUMP),
    (Hazard.BRUSH_OVERCURRENT, Event.OVERCURRENT),
    (Hazard.WHEEL_OVERCURRENT, Event.OVERCURRENT),
    (Hazard.LOW_BATTERY, Event.LOW_BATTERY),
)

_STOP = Hazard.ESTOP | Hazard.CLIFF | Hazard.WHEEL_DROP | Hazard.BUMP | Hazard.WHEEL_OVERCURRENT
_BRUSHES_OFF = (
    Hazard.ESTOP
    | Hazard.CLIFF
    | Hazard.WHEEL_DROP
    | Hazard.BRUSH_OVERCURRENT
    | Hazard.WHEEL_OVERCURRENT
)

_CLIFFS = (
    PacketId.CLIFF_LEFT,
    PacketId.CLIFF_FRONT_LEFT,
    PacketId.CLIFF_FRONT_RIGHT,
    PacketId.CLIFF_RIGHT,
)
_BRUSH_OC = WheelOvercurrents.SIDE_BRUSH | WheelOvercurrents.MAIN_BRUSH
_WHEEL_OC = WheelOvercurrents.LEFT_WHEEL | WheelOvercurrents.RIGHT_WHEEL


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the safety layer."""

    low_battery_frac: float = 0.2  # charge / capacity under which the robot finishes and docks

    def __post_init__(self) -> None:
        if not 0.0 <= self.low_battery_frac <= 1.0:
            raise ValueError(f"low_battery_frac must be in [0, 1], got {self.low_battery_frac!r}")


@dataclass(frozen=True)
class SafetyVerdict:
    hazards: Hazard  # present in this frame
    rising: Hazard  # present now, absent in the previous frame
    events: tuple[Event, ...]  # for the state machine, from the rising hazards only

    @property
    def stop(self) -> bool:
        """Drive 0 now, before any behaviour runs."""
        return bool(self.hazards & _STOP)

    @property
    def brushes_off(self) -> bool:
        return bool(self.hazards & _BRUSHES_OFF)

    @property
    def fault(self) -> bool:
        return bool(self.hazards & (Hazard.CLIFF | Hazard.WHEEL_DROP))

    @property
    def back_off(self) -> bool:
        return bool(self.rising & (Hazard.BUMP | Hazard.WHEEL_OVERCURRENT)) and not self.fault


_BUMP_BITS = int(BumpsWheelDrops.BUMP_LEFT | BumpsWheelDrops.BUMP_RIGHT)
_DROP_BITS = int(BumpsWheelDrops.WHEEL_DROP_LEFT | BumpsWheelDrops.WHEEL_DROP_RIGHT)
_BRUSH_OC_BITS = int(_BRUSH_OC)
_WHEEL_OC_BITS = int(_WHEEL_OC)
_ALL_CLEAR = SafetyVerdict(Hazard.NONE, Hazard.NONE, ())


def _flag(frame: Mapping[int, object], pid: int) -> int:
    v = frame.get(pid, 0)
    return int(v) if isinstance(v, int | bool | float) else 0


def hazards_of(
    frame: Mapping[int, object], config: SafetyConfig = SafetyConfig(), *, estop: bool = False
) -> Hazard:
    """The hazards present in one frame.  Packets absent from the frame read as safe."""
    h = Hazard.ESTOP if estop else Hazard.NONE
    # Plain-int masks: this runs on every frame of every robot, and Flag arithmetic is slow.
    bumps = _flag(frame, PacketId.BUMPS_WHEEL_DROPS)
    if bumps & _BUMP_BITS:
        h |= Hazard.BUMP
    if bumps & _DROP_BITS:
        h |= Hazard.WHEEL_DROP
    if any(_flag(frame, pid) for pid in _CLIFFS):
        h |= Hazard.CLIFF
    oc = _flag(frame, PacketId.WHEEL_OVERCURRENTS)
    if oc & _BRUSH_OC_BITS:
        h |= Hazard.BRUSH_OVERCURRENT
    if oc & _WHEEL_OC_BITS:
        h |= Hazard.WHEEL_OVERCURRENT
    capacity = _flag(frame, PacketId.BATTERY_CAPACITY)
    charge = _flag(frame, PacketId.BATTERY_CHARGE)
    if (
        capacity > 0
        and PacketId.BATTERY_CHARGE in frame
        and charge < config.low_battery_frac * capacity
    ):
        h |= Hazard.LOW_BATTERY
    return h


def assess(
    frame: Mapping[int, object],
    previous: Hazard = Hazard.NONE,
    config: SafetyConfig = SafetyConfig(),
    *,
    estop: bool = False,
) -> SafetyVerdict:
    """Judge one frame given the hazards of the frame before it."""
    now = hazards_of(frame, config, estop=estop)
    if not now and not previous:
        return _ALL_CLEAR  # the common case, without Flag arithmetic
    rising = now & ~previous
    events: list[Event] = []
    for hazard, event in _EVENTS:
        if rising & hazard and event not in events:
            events.append(event)
    return SafetyVerdict(now, rising, tuple(events))
