"""Servos the distance to a wall on the robot's right from the wall signal and light bumpers.

The Create 2 has an IR wall sensor looking out to the right (packet 27, 0..1023) and six light
bumpers round its front (packets 46..51, 0..4095); its own Clean follows walls on them.  This
module turns their readings into a body-to-wall distance (:class:`ProximityModel`, the inverse
of the reflected-IR model: the signal falls off with the square of the gap along the ray,
half signal at ``half_signal_gap_m``) and a distance into wheel commands
(:class:`WallFollower`).  The fleet's follower (controller/motion/follower.py) hands it the
stretches of a planned path that run along a wall on the right; the path gives the direction
and where a stretch ends, the sensors the distance.

The law, with ``e`` the distance error (positive: too far) and ``psi`` the heading towards the
wall (from the pose and the path's direction, the wall assumed parallel to the path):
``psi* = clip(k_lateral · e, ±max_approach)`` and ``omega = -k_heading · (psi* - psi)``.  Near
the set-point it is ``e'' + k_h·e' + v·k_h·k_lat·e = 0``: with the defaults (5 1/s, 5 rad/m)
critically to slightly under-damped (ζ 0.7-0.8) at 0.4-0.5 m/s and over-damped slower, and the
approach angle is bounded so that a signal that jumps never swings the nose into the wall.

The set-point (``set_point_m``, 2 cm body to wall) comes from the side brush, the inlet and
the sensors.  The brush's bristles reach 0.205 m right of the axle (a 0.085 m disc on a hub
0.12 m ahead and 0.12 m right), 3.5 cm beyond the 0.17 m body: the wall-floor joint is swept
only while the body runs within 3.5 cm of the wall, and at 2 cm the bristles overlap it by
1.5 cm.  The inlet's edge lies 2 cm inside the body's, and the map's points lay the wall lane
for the body at the fleet's 2 cm margin and the lanes after it for where that lane's inlet
ends (controller/mapping/sweep.py): closer than that widens the strip the next lane leaves
by the difference (1 cm measured no better, docs/results.md §6).  And the bumper registers a
touch at 4 mm: 2 cm leaves 16 mm for the law's overshoot and a real wall's reflectivity.  At
2 cm the wall sensor's ray is 2.7 cm long, where the modelled signal (≈ 370 of 1023) moves
5 % per millimetre against its 3 % noise: the distance is read to better than a millimetre.

Never into a wall: the approach angle is capped, turned away once the body is within
``guard_m``; the forward speed is capped so the body can stop short of a wall seen ahead by
the centre light bumpers (an inner corner); a signal lost (an outer corner, a gap in the wall)
returns ``None``, and the caller goes back to its path.

The model's constants are those of the simulator's sensors (controller/sim/body.py, which
this package may not import); a real robot's IR return depends on the wall's colour, and
``ProximityModel`` is where a calibration would go.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

from oi.packets import PacketId
from planner.edges import right_of

Cell = tuple[int, int]

#: The packets a wall follower reads (the stream must carry them).
WALL_PACKETS: tuple[int, ...] = (
    PacketId.WALL_SIGNAL,
    PacketId.LIGHT_BUMP_CENTER_LEFT_SIGNAL,
    PacketId.LIGHT_BUMP_CENTER_RIGHT_SIGNAL,
    PacketId.LIGHT_BUMP_FRONT_RIGHT_SIGNAL,
    PacketId.LIGHT_BUMP_RIGHT_SIGNAL,
)


@dataclass(frozen=True)
class WallReading:
    """One frame's proximity signals: the wall sensor and the light bumpers it uses."""

    wall: int  # packet 27, 0..1023
    right: int  # packet 51, light bumper right (65 degrees right of the heading), 0..4095
    front_right: int  # packet 50 (35 degrees right)
    center_right: int  # packet 49 (10 degrees right)
    center_left: int  # packet 48 (10 degrees left)

    @classmethod
    def from_packets(cls, values: Mapping[int, int]) -> WallReading | None:
        """From a sensor frame's values; None when the stream does not carry packet 27."""
        if PacketId.WALL_SIGNAL not in values:
            return None
        g = values.get
        return cls(
            int(g(PacketId.WALL_SIGNAL, 0)),
            int(g(PacketId.LIGHT_BUMP_RIGHT_SIGNAL, 0)),
            int(g(PacketId.LIGHT_BUMP_FRONT_RIGHT_SIGNAL, 0)),
            int(g(PacketId.LIGHT_BUMP_CENTER_RIGHT_SIGNAL, 0)),
            int(g(PacketId.LIGHT_BUMP_CENTER_LEFT_SIGNAL, 0)),
        )


@dataclass(frozen=True)
class ProximityModel:
    """The IR proximity sensors' signal against distance, and its inverse.

    Every sensor casts a ray from the robot's centre at its angle; the signal is
    ``full / (1 + (gap / half_signal_gap_m)²)`` with ``gap`` the ray's length beyond the body.
    """

    half_signal_gap_m: float = 0.02
    wall_full: int = 1023
    light_full: int = 4095
    #: The radius the rays' gaps are measured from (the fleet's and simulator's 0.17 m body).
    body_radius_m: float = 0.17
    wall_angle_rad: float = math.radians(75.0)  # to the right of the heading
    right_angle_rad: float = math.radians(65.0)
    center_angle_rad: float = math.radians(10.0)
    #: Below this many counts a reading is noise, not a wall (the light bumpers' 2-count
    #: noise; gaps of 18 cm and more).
    floor_counts: int = 8
    #: The two side rays' distances may differ this much on a straight wall: a 2-degree
    #: heading error moves them 2-3 mm apart, noise less than 1 mm.
    straight_tol_m: float = 0.01

    def __post_init__(self) -> None:
        if not 0.001 <= self.half_signal_gap_m <= 0.5:
            raise ValueError(
                f"half_signal_gap_m must be in [0.001, 0.5] m, got {self.half_signal_gap_m!r}"
            )
        if not (self.wall_full > 0 and self.light_full > 0):
            raise ValueError("wall_full and light_full must be > 0")
        for name, a in (
            ("wall_angle_rad", self.wall_angle_rad),
            ("right_angle_rad", self.right_angle_rad),
            ("center_angle_rad", self.center_angle_rad),
        ):
            if not 0.0 <= a < math.pi / 2:
                raise ValueError(f"{name} must be in [0, pi/2), got {a!r}")

    def gap(self, signal: int, full: int) -> float | None:
        """The ray's length beyond the body (m) for a signal; None when nothing is seen."""
        if signal < self.floor_counts:
            return None
        if signal >= full:
            return 0.0
        return self.half_signal_gap_m * math.sqrt(full / signal - 1.0)

    def signal(self, gap_m: float, full: int) -> float:
        """The model's signal at a gap (m) along the ray (no noise)."""
        return full / (1.0 + (max(gap_m, 0.0) / self.half_signal_gap_m) ** 2)

    def wall_distance(self, reading: WallReading, psi: float) -> float | None:
        """Body-to-wall distance (m) of a straight wall on the right parallel to the path,
        the nose turned ``psi`` (rad) towards it: the mean of what the wall sensor and the
        right light bumper read.  None unless both see a wall and agree within
        ``straight_tol_m``: their rays meet a straight wall 5 and 8 cm ahead of the axle, so
        where it ends (an outer corner), bends or has a gap the bumper's ray sees it first."""
        r = self.body_radius_m
        est: list[float] = []
        for signal, full, angle in (
            (reading.wall, self.wall_full, self.wall_angle_rad),
            (reading.right, self.light_full, self.right_angle_rad),
        ):
            g = self.gap(signal, full)
            s = math.sin(angle + psi)
            if g is None or s <= 0.2:
                return None
            est.append((g + r) * s - r)
        if abs(est[0] - est[1]) > self.straight_tol_m:
            return None
        return 0.5 * (est[0] + est[1])

    def ahead(self, reading: WallReading) -> float | None:
        """Free distance (m) in front of the body, from the centre light bumpers (the nearer
        of the two); None when neither sees anything."""
        gaps = [
            g
            for g in (
                self.gap(reading.center_left, self.light_full),
                self.gap(reading.center_right, self.light_full),
            )
            if g is not None
        ]
        if not gaps:
            return None
        return min(gaps) * math.cos(self.center_angle_rad)


@dataclass(frozen=True)
class WallCommand:
    """What the wall follower asks for, before the rate limiter."""

    v: float  # m/s forward
    omega: float  # rad/s, counter-clockwise (away from the wall)
    distance_m: float  # the body-to-wall distance it read


@dataclass(frozen=True)
class WallFollower:
    """The closed-loop wall-distance law (module docstring); stateless, one call a tick."""

    model: ProximityModel = ProximityModel()
    set_point_m: float = 0.02
    #: Beyond this (body to wall) the signal counts as lost: the path takes over again.  At
    #: 8 cm the wall sensor still reads ≈ 50 counts (its ray 9 cm long), a clean reading; further off the wall is
    #: not the one the path runs along (a cell the map calls a wall may hold its machine
    #: further in).
    engage_below_m: float = 0.08
    k_lateral: float = 5.0  # rad of approach angle per m of distance error
    k_heading: float = 5.0  # 1/s
    max_approach_rad: float = math.radians(8.0)
    #: Within this of the wall the nose always turns away (the bumper touches at 4 mm).
    guard_m: float = 0.006
    #: Stop this far short of a wall seen ahead.
    stop_ahead_m: float = 0.03
    #: m/s² for the stop short of a wall ahead: under the follower's 0.5, for the rate
    #: limiter's lag.  The light bumpers see 25 cm beyond the body, which stops the robot
    #: from up to 0.45 m/s (0.22 m at 0.45 m/s²); faster it relies on the path's turn.
    max_decel: float = 0.45

    def __post_init__(self) -> None:
        if not 0.0 < self.set_point_m < self.engage_below_m <= 0.25:
            raise ValueError(
                "need 0 < set_point_m < engage_below_m <= 0.25 m, got "
                f"{self.set_point_m!r}, {self.engage_below_m!r}"
            )
        if not 0.0 <= self.guard_m < self.set_point_m:
            raise ValueError(f"guard_m must be in [0, set_point_m), got {self.guard_m!r}")
        for name, v in (
            ("k_lateral", self.k_lateral),
            ("k_heading", self.k_heading),
            ("max_decel", self.max_decel),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if not 0.0 < self.max_approach_rad <= math.radians(45.0):
            raise ValueError(
                f"max_approach_rad must be in (0, 45 deg], got {self.max_approach_rad!r}"
            )
        if not self.stop_ahead_m >= 0:
            raise ValueError(f"stop_ahead_m must be >= 0 m, got {self.stop_ahead_m!r}")

    def command(
        self, reading: WallReading, psi: float, v_wanted: float, max_turn_rate: float
    ) -> WallCommand | None:
        """Wheel command along the wall on the right, or None when its signal is lost.

        ``psi`` (rad) is the heading towards the wall (0 along it, positive nose in),
        ``v_wanted`` the forward speed the path's schedule allows.
        """
        if abs(psi) > math.radians(30.0):
            return None  # not running along this wall: the path knows better
        d = self.model.wall_distance(reading, psi)
        if d is None or d > self.engage_below_m:
            return None
        err = d - self.set_point_m
        target = max(-self.max_approach_rad, min(self.max_approach_rad, self.k_lateral * err))
        if d <= self.guard_m:
            target = -self.max_approach_rad  # about to touch: away, whatever the heading says
        omega = -self.k_heading * (target - psi)
        omega = max(-max_turn_rate, min(max_turn_rate, omega))
        v = max(0.0, v_wanted)
        ahead = self.model.ahead(reading)
        if ahead is not None:
            room = max(0.0, ahead - self.stop_ahead_m)
            v = min(v, math.sqrt(2.0 * self.max_decel * room))
        if psi > 0 and d <= self.guard_m:
            v = 0.0  # nose in and touching: turn away on the spot first
        return WallCommand(v, omega, d)


def wall_on_right(a: Cell, b: Cell, neighbors: Callable[[int, int], Iterable[Cell]]) -> bool:
    """The step from cell ``a`` to its 4-neighbour ``b`` has a cell that is not free (a wall,
    a machine, the map's edge) on its right at both ends: a stretch to follow the wall along.
    Row ``r - 1`` is north (+y), column ``c + 1`` east (+x), as in planner.grid."""
    d = (b[0] - a[0], b[1] - a[1])
    if abs(d[0]) + abs(d[1]) != 1:
        return False
    right = right_of(d)
    for cell in (a, b):
        try:
            free = {(int(r), int(c)) for r, c in neighbors(*cell)}
        except ValueError:
            return False
        if (cell[0] + right[0], cell[1] + right[1]) in free:
            return False
    return True


def stretch_ends(
    cells: Sequence[Cell], neighbors: Callable[[int, int], Iterable[Cell]]
) -> list[int]:
    """Per step ``k`` of a path (from ``cells[k]`` to ``cells[k + 1]``): the index of the last
    step of the straight wall stretch it belongs to (:func:`wall_on_right`, same direction),
    or -1 where it is not on one."""
    n = len(cells) - 1
    out = [-1] * max(n, 0)
    for k in range(n - 1, -1, -1):
        a, b = cells[k], cells[k + 1]
        if not wall_on_right(a, b, neighbors):
            continue
        out[k] = k
        if k + 1 < n and out[k + 1] >= 0:
            c = cells[k + 2]
            if (c[0] - b[0], c[1] - b[1]) == (b[0] - a[0], b[1] - a[1]):
                out[k] = out[k + 1]
    return out


def heading_of(a: Cell, b: Cell) -> float:
    """World heading (rad) of the grid step from ``a`` to ``b``."""
    return math.atan2(-(b[0] - a[0]), b[1] - a[1])
