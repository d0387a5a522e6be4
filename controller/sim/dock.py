"""Simulates the world's docks with their IR beams and charging contacts.

Beam geometry after the spec's figure "Dock beam configuration" (oi_reference.json
``ir_characters.beam_geometry``): a force field all round the dock, and two buoy beams leaving
the front, the Green Buoy on the left and the Red Buoy on the right of a robot approaching
head-on, overlapping in a narrow band on the dock's axis.  What a receiver sees is the Roomba
600 character ``160 | red 8 | green 4 | force field 1`` (0 when nothing).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from controller.sim.world import ROBOT_RADIUS_M, DockSpec

IR_BASE = 160
IR_FORCE_FIELD = 1
IR_GREEN = 4
IR_RED = 8

# The emitter tower stands just in front of a docked robot's bumper.
TOWER_RADIUS_M = 0.03
EMITTER_OFFSET_M = ROBOT_RADIUS_M + TOWER_RADIUS_M + 0.01  # 1 cm clear of the bumper
BUOY_RANGE_M = 2.5
BUOY_HALF_ANGLE = math.radians(65.0)
OVERLAP_HALF_ANGLE = math.radians(4.0)
FORCE_FIELD_RANGE_M = 0.6
# Directional receivers on the bumper (packets 52/53) look forward-left / forward-right.
RECEIVER_LEFT = (math.radians(-10.0), math.radians(75.0))
RECEIVER_RIGHT = (math.radians(-75.0), math.radians(10.0))
# Charging contacts close when the robot sits on the dock within these tolerances.
CONTACT_LATERAL_M = 0.03
CONTACT_ALONG_M = 0.03
CONTACT_HEADING = math.radians(25.0)
_CONTACT_REACH_M = 1.01 * math.hypot(CONTACT_ALONG_M, CONTACT_LATERAL_M)


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class DockIR(NamedTuple):
    """What one dock's beams look like from one robot position.

    A named tuple: every robot asks every dock several times a second, and a frozen
    dataclass costs several times as much to build.
    """

    code: int  # bits without IR_BASE; 0 = not in any beam
    bearing: float  # emitter direction relative to the robot's heading (rad)
    distance: float  # to the emitter (m)


class Dock:
    """A placed dock: its beams, its emitter tower and its contacts."""

    def __init__(self, spec: DockSpec) -> None:
        self.spec = spec
        self.ex = spec.x + EMITTER_OFFSET_M * math.cos(spec.theta)
        self.ey = spec.y + EMITTER_OFFSET_M * math.sin(spec.theta)
        self.out_dir = wrap(spec.theta + math.pi)
        self._cos, self._sin = math.cos(spec.theta), math.sin(spec.theta)

    def beams_at(self, x: float, y: float, heading: float) -> DockIR:
        """Beam bits a receiver at (x, y) is inside (ignoring occlusion), and where the dock is."""
        vx, vy = x - self.ex, y - self.ey
        d = math.hypot(vx, vy)
        bearing = wrap(math.atan2(-vy, -vx) - heading)
        code = 0
        if d <= FORCE_FIELD_RANGE_M:
            code |= IR_FORCE_FIELD
        if d <= BUOY_RANGE_M and d > 1e-9:
            # phi < 0: on the left of a robot that approaches head-on.
            phi = wrap(math.atan2(vy, vx) - self.out_dir)
            if -BUOY_HALF_ANGLE <= phi <= OVERLAP_HALF_ANGLE:
                code |= IR_GREEN
            if -OVERLAP_HALF_ANGLE <= phi <= BUOY_HALF_ANGLE:
                code |= IR_RED
        return DockIR(code, bearing, d)

    def contacts(self, x: float, y: float, heading: float) -> bool:
        """The robot's charging contacts touch this dock's."""
        dx, dy = x - self.spec.x, y - self.spec.y
        # Within both tolerances |dx| and |dy| are at most sqrt(2) x 3 cm: most robots are
        # far away, and this test spares them the rotation.
        if abs(dx) > _CONTACT_REACH_M or abs(dy) > _CONTACT_REACH_M:
            return False
        c, s = self._cos, self._sin
        along = dx * c + dy * s
        lateral = -dx * s + dy * c
        return (
            abs(along) <= CONTACT_ALONG_M
            and abs(lateral) <= CONTACT_LATERAL_M
            and abs(wrap(heading - self.spec.theta)) <= CONTACT_HEADING
        )


def receivers(ir: DockIR) -> tuple[int, int, int]:
    """(omni, left, right) characters for one dock's beams; 0 where a receiver sees nothing."""
    if ir.code == 0:
        return 0, 0, 0
    ch = IR_BASE | ir.code
    left = ch if RECEIVER_LEFT[0] <= ir.bearing <= RECEIVER_LEFT[1] else 0
    right = ch if RECEIVER_RIGHT[0] <= ir.bearing <= RECEIVER_RIGHT[1] else 0
    return ch, left, right
