"""Defines the physical side of a virtual Create 2, what the device asks of the world and what
it senses.

:class:`oi.virtual_create2.VirtualCreate2` speaks the protocol; a :class:`Body` is the robot's physics.
The device hands the body its actuator commands every step; the body moves, collides and
senses, and the device turns the :class:`BodySense` into sensor packets (encoder counts,
bump bits, cliff signals, …).  The world simulator (``controller.sim``) supplies a rich body;
:class:`OpenFloorBody` here is an endless empty floor so the device is useful on its own.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Protocol


class Behaviour(enum.IntEnum):
    """Who drives the wheels: the host (NONE) or one of the robot's built-in behaviours."""

    NONE = 0
    CLEAN = 1
    SPOT = 2
    MAX = 3
    SEEK_DOCK = 4


@dataclass
class Actuators:
    """What the device asks of the body during one step."""

    left_mm_s: float = 0.0  # requested wheel velocities (host commands), mm/s
    right_mm_s: float = 0.0
    main_brush: int = 0  # PWM -127..127
    side_brush: int = 0  # PWM -127..127
    vacuum: int = 0  # PWM 0..127
    behaviour: Behaviour = Behaviour.NONE


@dataclass
class BodySense:
    """What the body senses after a step. Distances are cumulative wheel travel in mm."""

    left_mm: float = 0.0
    right_mm: float = 0.0
    # Velocities actually commanded to the wheels (differ from Actuators under a behaviour).
    left_mm_s: float = 0.0
    right_mm_s: float = 0.0
    bump_left: bool = False
    bump_right: bool = False
    wheel_drop_left: bool = False
    wheel_drop_right: bool = False
    cliff_left: bool = False
    cliff_front_left: bool = False
    cliff_front_right: bool = False
    cliff_right: bool = False
    # Raw cliff signals 0..4095 (left, front-left, front-right, right).
    cliff_signals: tuple[int, int, int, int] = (2000, 2000, 2000, 2000)
    wall: bool = False
    wall_signal: int = 0  # 0..1023
    virtual_wall: bool = False
    # Light bumper signals 0..4095: left, front-left, center-left, center-right, front-right, right.
    light_bumper_signals: tuple[int, int, int, int, int, int] = (0, 0, 0, 0, 0, 0)
    dirt_detect: int = 0  # 0..255, packet 15
    ir_omni: int = 0  # IR character codes (packets 17, 52, 53), 0 = none
    ir_left: int = 0
    ir_right: int = 0
    on_home_base: bool = False  # charging contacts touch a powered dock
    wheel_overcurrent_left: bool = False
    wheel_overcurrent_right: bool = False
    main_brush_overcurrent: bool = False
    side_brush_overcurrent: bool = False
    stasis: bool = False  # the caster wheel is turning (robot moving forward)
    # Extra current the body draws beyond the device's own model (mA, positive = discharge).
    extra_current_ma: float = 0.0
    # A built-in behaviour finished (Seek Dock reached the dock, Clean ended): device -> Passive.
    behaviour_done: bool = False
    extra: dict[str, float] = field(default_factory=dict)


class Body(Protocol):
    """The robot's physics, as the virtual device sees it."""

    def step(self, dt: float, cmd: Actuators) -> None:
        """Advance ``dt`` seconds under the given commands."""
        ...

    def sense(self) -> BodySense:
        """The sensors after the last step."""
        ...


WHEEL_BASE_MM = 235.0
ROBOT_RADIUS_MM = 348.5 / 2.0  # bumper diameter from the spec's drawing (p.5)


class OpenFloorBody:
    """An endless, empty, clean floor: exact differential-drive kinematics, nothing to hit.

    Tests can set ``cliff`` / ``bump`` / ``wheel_drop`` / ``on_home_base`` directly to
    exercise the device's reactions.
    """

    def __init__(self, x_mm: float = 0.0, y_mm: float = 0.0, theta: float = 0.0) -> None:
        self.x_mm, self.y_mm, self.theta = x_mm, y_mm, theta
        self.cliff = False
        self.bump = False
        self.wheel_drop = False
        self.on_home_base = False
        self._sense = BodySense()

    def step(self, dt: float, cmd: Actuators) -> None:
        s = self._sense
        # Built-in behaviours on an empty floor: drive straight slowly (Clean/Spot/Max) or
        # stop (Seek Dock has no dock to find); a real world body replaces this.
        if cmd.behaviour in (Behaviour.CLEAN, Behaviour.SPOT, Behaviour.MAX):
            vl = vr = 200.0
        elif cmd.behaviour == Behaviour.SEEK_DOCK:
            vl = vr = 0.0
        else:
            vl, vr = cmd.left_mm_s, cmd.right_mm_s
        if self.wheel_drop:
            vl = vr = 0.0
        dl, dr = vl * dt, vr * dt
        d = 0.5 * (dl + dr)
        dth = (dr - dl) / WHEEL_BASE_MM
        self.x_mm += d * math.cos(self.theta + 0.5 * dth)
        self.y_mm += d * math.sin(self.theta + 0.5 * dth)
        self.theta = (self.theta + dth + math.pi) % (2 * math.pi) - math.pi
        s.left_mm += dl
        s.right_mm += dr
        s.left_mm_s, s.right_mm_s = vl, vr
        s.cliff_front_left = s.cliff_front_right = self.cliff
        s.bump_left = s.bump_right = self.bump
        s.wheel_drop_left = s.wheel_drop_right = self.wheel_drop
        s.on_home_base = self.on_home_base
        s.stasis = d > 0

    def sense(self) -> BodySense:
        return self._sense
