"""Pure pursuit on a polyline, with the speed limits and the rate limiter it drives through.

:class:`PurePursuit` steers towards a point a lookahead ahead on the path (turning in place
when that point is far off the heading); :class:`Twist` keeps the commanded velocities within
the acceleration limits of :class:`MotionLimits`; :class:`WheelSpeeds` turns them into the
Drive Direct arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from oi.odometry import Pose2D

MAX_SPEED_M_S = 0.5  # the Create 2's top wheel speed (spec: Drive Direct ±500 mm/s)
DEFAULT_CLEAN_SPEED_M_S = 0.25
# Slowest slow pass: below it the robot stands at the cell's centre for the rest of the dwell.
MIN_PASS_SPEED_M_S = 0.05
WHEEL_BASE_M = 0.235


@dataclass(frozen=True)
class MotionLimits:
    """Speed and acceleration limits of the follower."""

    max_speed: float = DEFAULT_CLEAN_SPEED_M_S  # m/s, forward
    max_accel: float = 0.5  # m/s², linear, both ways
    max_turn_rate: float = 1.5  # rad/s
    max_turn_accel: float = 4.0  # rad/s²
    wheel_base: float = WHEEL_BASE_M
    max_wheel_speed: float = MAX_SPEED_M_S

    def __post_init__(self) -> None:
        checks = (
            ("max_speed", self.max_speed, 0.0, MAX_SPEED_M_S),
            ("max_accel", self.max_accel, 0.0, 10.0),
            ("max_turn_rate", self.max_turn_rate, 0.0, 10.0),
            ("max_turn_accel", self.max_turn_accel, 0.0, 50.0),
            ("wheel_base", self.wheel_base, 0.0, 2.0),
            ("max_wheel_speed", self.max_wheel_speed, 0.0, MAX_SPEED_M_S),
        )
        for name, value, lo, hi in checks:
            if not (math.isfinite(value) and lo < value <= hi):
                raise ValueError(f"{name} must be in ({lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class WheelSpeeds:
    """Drive Direct arguments, mm/s, already within ±500."""

    left_mm_s: int
    right_mm_s: int

    @classmethod
    def from_twist(cls, v: float, omega: float, limits: MotionLimits) -> WheelSpeeds:
        half = 0.5 * limits.wheel_base * omega
        left, right = v - half, v + half
        # Scale both wheels together so the curvature survives the wheel-speed limit.
        peak = max(abs(left), abs(right))
        if peak > limits.max_wheel_speed:
            k = limits.max_wheel_speed / peak
            left, right = left * k, right * k
        return cls(round(left * 1000.0), round(right * 1000.0))


STOPPED = WheelSpeeds(0, 0)


class Twist:
    """Acceleration-limited linear and angular velocity (the state of the rate limiter)."""

    def __init__(self, limits: MotionLimits) -> None:
        self.limits = limits
        self.v = 0.0
        self.omega = 0.0

    def toward(self, v: float, omega: float, dt: float) -> tuple[float, float]:
        lim = self.limits
        dv = lim.max_accel * dt
        dw = lim.max_turn_accel * dt
        v = min(max(v, -lim.max_speed), lim.max_speed)
        omega = min(max(omega, -lim.max_turn_rate), lim.max_turn_rate)
        self.v += min(max(v - self.v, -dv), dv)
        self.omega += min(max(omega - self.omega, -dw), dw)
        return self.v, self.omega

    def reset(self) -> None:
        self.v = self.omega = 0.0


def arc_lengths(points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Arc length from the first point to every point of a polyline (n x 2)."""
    return np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PurePursuit:
    """Pure pursuit on a polyline, with rotate-in-place for large heading errors."""

    def __init__(
        self, lookahead_m: float = 0.3, rotate_above_rad: float = math.radians(60)
    ) -> None:
        if not 0.02 <= lookahead_m <= 5.0:
            raise ValueError(f"lookahead_m must be in [0.02, 5] m, got {lookahead_m!r}")
        if not 0.0 < rotate_above_rad <= math.pi:
            raise ValueError(f"rotate_above_rad must be in (0, pi], got {rotate_above_rad!r}")
        self.lookahead = lookahead_m
        self.rotate_above = rotate_above_rad

    @staticmethod
    def progress(
        points: npt.NDArray[np.float64],
        x: float,
        y: float,
        start_seg: int,
        window: int = 12,
        cum: npt.NDArray[np.float64] | None = None,
        horizon: float | None = None,
    ) -> tuple[int, float]:
        """Closest segment and arc length of the closest point, searching forward only.

        Progress is monotonic (from ``start_seg``, at most ``window`` segments on) so that a
        path that doubles back past itself is never short-cut.  ``horizon`` (m) also stops
        the search at segments that begin more than that far along the path beyond the
        closest point on ``start_seg``: a path that comes back to where the robot stands
        within the window (a tour up one aisle lane and back down the next, 12 cells later)
        would otherwise jump to the return and count the loop as driven.  ``cum`` (the arc
        length at every point, as :func:`arc_lengths` gives) spares measuring the path on
        every call.
        """
        if horizon is not None and not (horizon >= 0):
            raise ValueError(f"horizon must be in [0, inf) m, got {horizon!r}")
        n = len(points) - 1
        if n <= 0:
            return 0, 0.0
        lo, hi = min(start_seg, n - 1), min(start_seg + window, n)
        if cum is not None:
            along = float(cum[lo])
        else:
            along = float(arc_lengths(points[: lo + 1])[-1]) if lo else 0.0
        # Plain floats over the few segments of the window: this runs on every motion step,
        # and a dozen numpy calls on a dozen segments cost more than the loop.
        pts = points[lo : hi + 1].tolist()
        ax, ay = pts[0]
        best_d, best_k, best_s = math.inf, 0, along
        limit = math.inf
        for k in range(hi - lo):
            if along > limit:
                break
            bx, by = pts[k + 1]
            abx, aby = bx - ax, by - ay
            l2 = abx * abx + aby * aby
            t = ((x - ax) * abx + (y - ay) * aby) / l2 if l2 > 0 else 0.0
            t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
            seg = math.sqrt(l2)
            d = math.hypot(ax + t * abx - x, ay + t * aby - y)
            if d < best_d:  # the first of equals, as argmin
                best_d, best_k, best_s = d, k, along + t * seg
            if k == 0 and horizon is not None:
                limit = along + t * seg + horizon
            along += seg
            ax, ay = bx, by
        return lo + best_k, best_s

    @staticmethod
    def point_at(
        points: npt.NDArray[np.float64], s: float, cum: npt.NDArray[np.float64] | None = None
    ) -> tuple[float, float]:
        """The point ``s`` metres along the path (its end beyond it); ``cum`` as for
        :meth:`progress`."""
        if len(points) == 1:
            return float(points[0, 0]), float(points[0, 1])
        if cum is None:
            cum = arc_lengths(points)
        if s >= cum[-1]:
            return float(points[-1, 0]), float(points[-1, 1])
        i = int(np.searchsorted(cum, s, side="right") - 1)
        seg = float(cum[i + 1] - cum[i])
        t = 0.0 if seg == 0 else (s - float(cum[i])) / seg
        (x0, y0), (x1, y1) = points[i], points[i + 1]
        return float(x0 + t * (x1 - x0)), float(y0 + t * (y1 - y0))

    @staticmethod
    def heading_error(pose: Pose2D, target: tuple[float, float]) -> float:
        """Angle (rad, CCW positive) from the robot's heading to the direction of ``target``."""
        dx, dy = target[0] - pose.x, target[1] - pose.y
        if dx * dx + dy * dy < 1e-12:
            return 0.0
        return _wrap(math.atan2(dy, dx) - pose.theta)

    def steer(
        self,
        pose: Pose2D,
        target: tuple[float, float],
        remaining_m: float,
        limits: MotionLimits,
        v_cap: float | None = None,
    ) -> tuple[float, float]:
        """Desired (v, omega) towards a lookahead ``target`` with ``remaining_m`` to the stop,
        at most ``v_cap`` forward (a slow pass)."""
        dx, dy = target[0] - pose.x, target[1] - pose.y
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        xl, yl = c * dx + s * dy, -s * dx + c * dy
        d2 = xl * xl + yl * yl
        if d2 < 1e-12:
            return 0.0, 0.0
        alpha = math.atan2(yl, xl)
        if abs(alpha) > self.rotate_above:
            return 0.0, math.copysign(limits.max_turn_rate, alpha)
        # Slow down so that the stop point is reached at the deceleration limit.
        v = min(limits.max_speed, math.sqrt(2.0 * limits.max_accel * max(remaining_m, 0.0)))
        if v_cap is not None:
            v = min(v, v_cap)
        v *= max(0.2, math.cos(alpha))
        omega = v * 2.0 * yl / d2
        if abs(omega) > limits.max_turn_rate:
            v *= limits.max_turn_rate / abs(omega)
            omega = math.copysign(limits.max_turn_rate, omega)
        return v, omega
