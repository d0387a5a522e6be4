"""Simulates the Create 2's built-in behaviours Clean, Spot and Seek Dock in the world.

They drive the wheels from what the robot itself senses (bumps, cliffs, light bumpers, the wall
sensor, the dock's IR), as a Roomba 600 does, so the paper's single-robot baseline can run.

* Clean: an outward spiral, then straight runs that bounce off obstacles at random angles,
  with spells of wall following; after its cleaning time it seeks the dock.
* Spot: a spiral out to about half a metre and back in.
* Seek Dock: wander until a buoy is seen, then follow the edge of the red/green overlap down
  the dock's axis onto the contacts.  The directional receivers give the dock's bearing
  within their field of view (an idealisation of their angular sensitivity).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from controller.sim.dock import IR_FORCE_FIELD, IR_GREEN, IR_RED, wrap

WHEEL_BASE_MM = 235.0


@dataclass
class Percept:
    """The robot's own senses, as the behaviours use them."""

    bump_left: bool = False
    bump_right: bool = False
    cliff_left: bool = False  # left or front-left
    cliff_right: bool = False  # right or front-right
    light: tuple[int, int, int, int, int, int] = (0, 0, 0, 0, 0, 0)
    wall_signal: int = 0
    ir_code: int = 0  # beam bits seen by the omni receiver (without the 160 base)
    dock_bearing: float | None = None  # when a directional receiver sees the dock
    on_home_base: bool = False


@dataclass
class Drive:
    left_mm_s: float = 0.0
    right_mm_s: float = 0.0
    cleaning: bool = False  # brushes and vacuum on
    done: bool = False


def _arc(v: float, omega: float) -> tuple[float, float]:
    """Wheel speeds (mm/s) for forward speed v (mm/s) and turn rate omega (rad/s)."""
    half = 0.5 * WHEEL_BASE_MM * omega
    return v - half, v + half


class _Escape:
    """Back off, then turn in place by a given angle: the answer to a bump or a cliff."""

    BACK_S = 0.3
    BACK_MM_S = 150.0
    TURN_MM_S = 150.0

    def __init__(self, angle: float) -> None:
        self.t = 0.0
        self.turn_s = abs(angle) * 0.5 * WHEEL_BASE_MM / self.TURN_MM_S
        self.sign = 1.0 if angle >= 0 else -1.0

    def update(self, dt: float) -> tuple[float, float] | None:
        self.t += dt
        if self.t <= self.BACK_S:
            return -self.BACK_MM_S, -self.BACK_MM_S
        if self.t <= self.BACK_S + self.turn_s:
            w = self.sign * self.TURN_MM_S
            return -w, w
        return None


def _escape_angle(p: Percept, rng: random.Random) -> float:
    """Turn away from what was hit, by a random angle (the Roomba's random bounce)."""
    left = p.bump_left or p.cliff_left
    right = p.bump_right or p.cliff_right
    a = rng.uniform(math.radians(50), math.radians(170))
    if left and not right:
        return -a
    if right and not left:
        return a
    return a if rng.random() < 0.5 else -a


def _hit(p: Percept) -> bool:
    return p.bump_left or p.bump_right or p.cliff_left or p.cliff_right


class Spot:
    """Spiral out to ``radius_m`` and back in, with ``pitch_m`` between turns."""

    SPEED_MM_S = 200.0

    def __init__(self, radius_m: float = 0.5, pitch_m: float = 0.15) -> None:
        if not radius_m > 0.1:
            raise ValueError(f"radius_m must be > 0.1 m, got {radius_m!r}")
        if not pitch_m > 0:
            raise ValueError(f"pitch_m must be > 0 m, got {pitch_m!r}")
        self.r_max = radius_m * 1000.0
        self.pitch = pitch_m * 1000.0
        self.r = 60.0
        self.outward = True
        self.escape: _Escape | None = None

    def update(self, dt: float, p: Percept, rng: random.Random) -> Drive:
        if self.escape is not None:
            w = self.escape.update(dt)
            if w is not None:
                return Drive(*w, cleaning=True)
            self.escape = None
        if _hit(p):
            self.escape = _Escape(_escape_angle(p, rng))
            return Drive(0.0, 0.0, cleaning=True)
        # dr/dt = pitch per turn x turns per second (v / 2 pi r).
        dr = self.pitch * self.SPEED_MM_S / (2.0 * math.pi * self.r) * dt
        self.r += dr if self.outward else -dr
        if self.r >= self.r_max:
            self.outward = False
        if not self.outward and self.r <= 60.0:
            return Drive(done=True)
        return Drive(*_arc(self.SPEED_MM_S, self.SPEED_MM_S / self.r), cleaning=True)


class _Wander:
    """Straight runs with random bounces; the search pattern of Clean and Seek Dock."""

    SPEED_MM_S = 300.0
    SLOW_MM_S = 150.0

    def __init__(self) -> None:
        self.escape: _Escape | None = None

    def update(self, dt: float, p: Percept, rng: random.Random) -> tuple[float, float]:
        if self.escape is not None:
            w = self.escape.update(dt)
            if w is not None:
                return w
            self.escape = None
        if _hit(p):
            self.escape = _Escape(_escape_angle(p, rng))
            return 0.0, 0.0
        # Light bumpers see the obstacle coming: slow down before touching it.
        v = self.SLOW_MM_S if max(p.light) > 400 else self.SPEED_MM_S
        return v, v


class SeekDock:
    """Find a dock's beams and drive onto its contacts; gives up after ``timeout_s``."""

    APPROACH_MM_S = 180.0
    FINAL_MM_S = 70.0

    def __init__(self, timeout_s: float = 900.0) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0 s, got {timeout_s!r}")
        self.timeout_s = timeout_s
        self.t = 0.0
        self.wander = _Wander()
        self.escape: _Escape | None = None
        self.docked = False

    def update(self, dt: float, p: Percept, rng: random.Random) -> Drive:
        self.t += dt
        if p.on_home_base:
            self.docked = True
            return Drive(done=True)
        if self.t >= self.timeout_s:
            return Drive(done=True)
        if self.escape is not None:
            w = self.escape.update(dt)
            if w is not None:
                return Drive(*w)
            self.escape = None
        buoys = p.ir_code & (IR_RED | IR_GREEN)
        if not buoys:
            if p.ir_code & IR_FORCE_FIELD and p.dock_bearing is not None:
                # Beside or behind the dock: back away from it to pick up a buoy.
                if _hit(p):
                    self.escape = _Escape(math.pi * 0.75)
                    return Drive()
                return Drive(*_arc(self.APPROACH_MM_S, 2.0 * wrap(p.dock_bearing - math.pi)))
            return Drive(*self.wander.update(dt, p, rng))
        near = bool(p.ir_code & IR_FORCE_FIELD)
        if p.dock_bearing is None:
            # A buoy is seen by the omni receiver only: turn on the spot to face the dock.
            return Drive(-100.0, 100.0)
        if _hit(p) and not p.on_home_base:
            # Bumped the tower off-centre (or something in the way): back off and retry.
            self.escape = _Escape(0.0)
            return Drive()
        offset = math.radians(12.0 if near else 35.0)
        if buoys == IR_GREEN:
            target = offset  # left of the axis: keep the dock on our left, drift right
        elif buoys == IR_RED:
            target = -offset
        else:
            target = 0.0
        err = wrap(p.dock_bearing - target)
        v = self.FINAL_MM_S if near else self.APPROACH_MM_S
        if abs(err) > math.radians(45.0):
            v = 0.0
        return Drive(*_arc(v, 3.0 * err))


class Clean:
    """Roomba-style cleaning for ``duration_s``, then Seek Dock."""

    SPIRAL_MM_S = 250.0
    WALL_MM_S = 200.0

    def __init__(self, duration_s: float, seek_timeout_s: float = 900.0) -> None:
        if not duration_s > 0:
            raise ValueError(f"duration_s must be > 0 s, got {duration_s!r}")
        self.duration_s = duration_s
        self.t = 0.0
        self.mode = "spiral"
        self.mode_t = 0.0
        self.spiral_r = 60.0
        self.mode_len = 0.0
        self.wander = _Wander()
        self.seek = SeekDock(seek_timeout_s)

    def _set(self, mode: str, length: float = 0.0) -> None:
        self.mode, self.mode_t, self.mode_len = mode, 0.0, length

    def update(self, dt: float, p: Percept, rng: random.Random) -> Drive:
        self.t += dt
        self.mode_t += dt
        if self.t >= self.duration_s:
            return self.seek.update(dt, p, rng)
        if self.mode == "spiral":
            if _hit(p) or max(p.light) > 600 or self.spiral_r > 1200.0:
                self._set("bounce", rng.uniform(20.0, 40.0))
                return Drive(*self.wander.update(dt, p, rng), cleaning=True)
            self.spiral_r += 150.0 * self.SPIRAL_MM_S / (2 * math.pi * self.spiral_r) * dt
            return Drive(*_arc(self.SPIRAL_MM_S, self.SPIRAL_MM_S / self.spiral_r), cleaning=True)
        if self.mode == "wall":
            if self.mode_t >= self.mode_len:
                self._set("bounce", rng.uniform(20.0, 40.0))
            else:
                return Drive(*self._follow_wall(p), cleaning=True)
        # Bounce mode; each bounce may start a spell of wall following, a long run a spiral.
        hit_now = _hit(p) and self.wander.escape is None
        wheels = self.wander.update(dt, p, rng)
        if hit_now and (p.bump_left or p.bump_right) and rng.random() < 0.25:
            self._set("wall", rng.uniform(8.0, 20.0))
            self.wander.escape = None
        elif self.mode_t >= self.mode_len and self.wander.escape is None:
            self.spiral_r = 60.0
            self._set("spiral")
        return Drive(*wheels, cleaning=True)

    def _follow_wall(self, p: Percept) -> tuple[float, float]:
        """Keep the wall on the right at a wall-sensor reading of about 300."""
        if p.cliff_left or p.cliff_right:
            return -100.0, 100.0
        if p.bump_left or p.bump_right or max(p.light[1:5]) > 1500:
            return -100.0, 100.0  # turn left in place, away from the wall ahead
        if p.wall_signal == 0 and max(p.light[4:]) < 50:
            return _arc(self.WALL_MM_S, -self.WALL_MM_S / 250.0)  # lost it: arc right
        err = (300.0 - p.wall_signal) / 300.0
        return _arc(self.WALL_MM_S, -1.5 * max(-1.0, min(1.0, err)))
