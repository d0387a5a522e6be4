"""Wheel odometry from encoder counts and the firmware version.

Odometry integrates the left/right encoder packets (43/44) rather than Distance/Angle
(19/20), which are wrong on older firmware and lose slow rotations to whole-degree rounding
(OI note 11).  Encoders are signed 16-bit counters that roll over after ~14.5 m, so every
delta is taken modulo 2^16 (OI note 9, where libcreate's wrap handler is off by one and gets
reverse wraps wrong).  Geometry defaults are the spec's but stay configurable (OI note 12).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

WHEEL_DIAMETER_MM = 72.0
WHEEL_BASE_MM = 235.0
COUNTS_PER_REV = 508.8

_ENCODER_MIN = -32768  # the spec calls 43/44 signed; some drivers decode them unsigned
_ENCODER_MAX = 65535


def encoder_delta(prev: int, cur: int) -> int:
    """Counts travelled from ``prev`` to ``cur``, across the 16-bit rollover either way.

    Accepts the raw counter read as signed (-32768..32767) or unsigned (0..65535); the
    result is in -32768..32767, so a step of more than half the counter is read as the
    short way round, which at 15 ms per frame means > 1 km/s: never a real motion.
    """
    for name, value in (("prev", prev), ("cur", cur)):
        if not _ENCODER_MIN <= value <= _ENCODER_MAX:
            raise ValueError(f"{name} must be in {_ENCODER_MIN}..{_ENCODER_MAX}, got {value!r}")
    return ((cur - prev + 32768) % 65536) - 32768


def wrap_counts(counts: int) -> int:
    """A cumulative count folded onto the signed 16-bit counter the robot reports."""
    return ((counts + 32768) % 65536) - 32768


def wrap_angle(theta: float) -> float:
    """An angle folded into [-pi, pi)."""
    return (theta + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Pose2D:
    """A planar pose: metres and radians (counter-clockwise from +x), theta in [-pi, pi)."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0


class Odometry:
    """Dead reckoning from successive encoder readings, with an exact arc model per update."""

    def __init__(
        self,
        wheel_diameter_mm: float = WHEEL_DIAMETER_MM,
        wheel_base_mm: float = WHEEL_BASE_MM,
        counts_per_rev: float = COUNTS_PER_REV,
        start: Pose2D | None = None,
    ) -> None:
        for name, value in (
            ("wheel_diameter_mm", wheel_diameter_mm),
            ("wheel_base_mm", wheel_base_mm),
            ("counts_per_rev", counts_per_rev),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        self.wheel_diameter_mm = float(wheel_diameter_mm)
        self.wheel_base_mm = float(wheel_base_mm)
        self.counts_per_rev = float(counts_per_rev)
        self.mm_per_count = math.pi * self.wheel_diameter_mm / self.counts_per_rev
        self._pose = start if start is not None else Pose2D()
        self._prev: tuple[int, int] | None = None
        self.distance_m = 0.0  # path length, forward minus backward

    @property
    def pose(self) -> Pose2D:
        return self._pose

    def reset(self, pose: Pose2D | None = None) -> None:
        """Start again from ``pose``; the next update only re-reads the encoders."""
        self._pose = pose if pose is not None else Pose2D()
        self._prev = None
        self.distance_m = 0.0

    def update(self, left_counts: int, right_counts: int) -> Pose2D:
        """Advance by the motion since the previous reading; the first call only initialises."""
        if self._prev is None:
            # Validate through encoder_delta so a bad first reading fails like any other.
            encoder_delta(left_counts, left_counts)
            encoder_delta(right_counts, right_counts)
            self._prev = (left_counts, right_counts)
            return self._pose
        dl_counts = encoder_delta(self._prev[0], left_counts)
        dr_counts = encoder_delta(self._prev[1], right_counts)
        self._prev = (left_counts, right_counts)
        return self.advance_mm(dl_counts * self.mm_per_count, dr_counts * self.mm_per_count)

    def advance_mm(self, left_mm: float, right_mm: float) -> Pose2D:
        """Advance by known wheel travel (mm): the arc between two readings."""
        d = 0.5 * (left_mm + right_mm) / 1000.0
        dth = (right_mm - left_mm) / self.wheel_base_mm
        p = self._pose
        if abs(dth) < 1e-9:
            dx, dy = d * math.cos(p.theta), d * math.sin(p.theta)
        else:
            # Exact circular arc: the chord length is 2 R sin(dth/2) along the mean heading.
            chord = 2.0 * (d / dth) * math.sin(0.5 * dth)
            mid = p.theta + 0.5 * dth
            dx, dy = chord * math.cos(mid), chord * math.sin(mid)
        self.distance_m += d
        self._pose = Pose2D(p.x + dx, p.y + dy, wrap_angle(p.theta + dth))
        return self._pose


# Real banners: "r3_robot/tags/release-3.2.6:4975 CLEAN" (STR730) and
# "r3-robot/tags/release-stm32-3.7.7:6913 CLEAN" (stm32); the spec prints no build number.
_FIRMWARE_RE = re.compile(
    r"r3[-_]robot/tags/release-(?P<stm32>stm32-)?(?P<major>\d+)\.(?P<minor>\d+)\.(?P<patch>\d+)"
    r"(?::(?P<build>\d+))?"
)


@dataclass(frozen=True, order=True)
class FirmwareVersion:
    """The main-board firmware release, as printed in the boot banner."""

    major: int
    minor: int
    patch: int
    build: int | None = None
    stm32: bool = False

    @property
    def angle_packet_broken(self) -> bool:
        """Angle (20) must be divided by 0.324056 on 3.4.0 and older (spec p.27, p.41)."""
        return (self.major, self.minor, self.patch) <= (3, 4, 0)

    @property
    def distance_packet_broken(self) -> bool:
        """Distance (19) and Requested Radius (40) are wrong before 3.3.0 (spec p.41)."""
        return (self.major, self.minor, self.patch) < (3, 3, 0)

    def __str__(self) -> str:
        core = f"{self.major}.{self.minor}.{self.patch}"
        return (
            ("stm32-" if self.stm32 else "")
            + core
            + (f":{self.build}" if self.build is not None else "")
        )


def parse_firmware(text: str) -> FirmwareVersion | None:
    """The firmware version in a boot banner (or any text containing one), else ``None``."""
    m = _FIRMWARE_RE.search(text)
    if m is None:
        return None
    build = m.group("build")
    return FirmwareVersion(
        int(m.group("major")),
        int(m.group("minor")),
        int(m.group("patch")),
        int(build) if build is not None else None,
        m.group("stm32") is not None,
    )
