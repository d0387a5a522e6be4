"""Tests odometry's 16-bit encoder wrap, arc geometry, and firmware banners."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from oi.odometry import (
    COUNTS_PER_REV,
    WHEEL_DIAMETER_MM,
    FirmwareVersion,
    Odometry,
    Pose2D,
    encoder_delta,
    parse_firmware,
    wrap_counts,
)

MM_PER_COUNT = math.pi * WHEEL_DIAMETER_MM / COUNTS_PER_REV


def test_reference_wrap_vectors() -> None:
    # The cases libcreate gets wrong (OI note 9): forward wrap +11, reverse wrap -11.
    assert encoder_delta(65530, 5) == 11
    assert encoder_delta(5, 65530) == -11
    assert encoder_delta(0, 65535) == -1
    assert encoder_delta(32767, -32768) == 1  # signed reading of the same rollover
    assert encoder_delta(-32768, 32767) == -1


@given(
    start=st.integers(-(2**40), 2**40),
    step=st.integers(-32768, 32767),
    unsigned=st.booleans(),
)
def test_delta_recovers_any_small_motion_across_wrap(start: int, step: int, unsigned: bool) -> None:
    prev, cur = wrap_counts(start), wrap_counts(start + step)
    if unsigned:  # pycreate2-style decoding of the same bytes
        prev, cur = prev & 0xFFFF, cur & 0xFFFF
    assert encoder_delta(prev, cur) == step


@given(st.integers(), st.integers())
def test_delta_rejects_values_the_wire_cannot_carry(prev: int, cur: int) -> None:
    ok = all(-32768 <= v <= 65535 for v in (prev, cur))
    if ok:
        assert -32768 <= encoder_delta(prev, cur) <= 32767
    else:
        with pytest.raises(ValueError, match=r"prev|cur"):
            encoder_delta(prev, cur)


def test_first_update_only_initialises() -> None:
    odo = Odometry()
    assert odo.update(1000, -5000) == Pose2D()
    assert odo.update(1000, -5000) == Pose2D()


@given(
    start_l=st.integers(-32768, 32767),
    start_r=st.integers(-32768, 32767),
    mm=st.floats(-3000.0, 3000.0),
    chunks=st.integers(1, 40),
)
def test_straight_line_any_start_counts(start_l: int, start_r: int, mm: float, chunks: int) -> None:
    odo = Odometry()
    odo.update(start_l, start_r)
    total = round(mm / MM_PER_COUNT)
    done = 0
    for i in range(1, chunks + 1):
        target = total * i // chunks
        pose = odo.update(wrap_counts(start_l + target), wrap_counts(start_r + target))
        done = target
    assert done == total
    assert pose.x == pytest.approx(total * MM_PER_COUNT / 1000.0, abs=1e-9)
    assert pose.y == pytest.approx(0.0, abs=1e-9)
    assert pose.theta == pytest.approx(0.0, abs=1e-12)


@given(turns=st.floats(-3.0, 3.0), chunks=st.integers(8, 64))
def test_in_place_turn_stays_put_and_turns_by_wheel_arc(turns: float, chunks: int) -> None:
    odo = Odometry()
    odo.update(0, 0)
    # A full turn in place moves each wheel by pi * wheel base.
    counts = round(turns * math.pi * 235.0 / MM_PER_COUNT)
    for i in range(1, chunks + 1):
        c = counts * i // chunks
        pose = odo.update(wrap_counts(-c), wrap_counts(c))
    expected = 2.0 * counts * MM_PER_COUNT / 235.0
    assert math.hypot(pose.x, pose.y) < 1e-9
    wrapped = (expected + math.pi) % (2 * math.pi) - math.pi
    assert math.cos(pose.theta - wrapped) == pytest.approx(1.0, abs=1e-9)


def test_quarter_circle_arc_is_exact() -> None:
    # Left wheel on a 1 m radius circle's inner track, right wheel outer: 90° CCW.
    odo = Odometry()
    r_mm, half = 1000.0, 117.5
    odo.advance_mm(0.0, 0.0)
    pose = odo.advance_mm(math.pi / 2 * (r_mm - half), math.pi / 2 * (r_mm + half))
    assert pose.x == pytest.approx(1.0, abs=1e-12)
    assert pose.y == pytest.approx(1.0, abs=1e-12)
    assert pose.theta == pytest.approx(math.pi / 2, abs=1e-12)


def test_geometry_is_configurable_and_validated() -> None:
    odo = Odometry(wheel_diameter_mm=78.0)
    odo.update(0, 0)
    assert odo.update(508, 508).x == pytest.approx(math.pi * 78.0 * 508 / 508.8 / 1000.0)
    with pytest.raises(ValueError, match="wheel_base_mm"):
        Odometry(wheel_base_mm=0.0)
    with pytest.raises(ValueError, match="counts_per_rev"):
        Odometry(counts_per_rev=float("nan"))


def test_firmware_from_reference_banners(shared_dir) -> None:  # type: ignore[no-untyped-def]
    import json

    ref = json.loads((shared_dir / "reference" / "oi_reference.json").read_text())
    found = [parse_firmware(ex["text"]) for ex in ref["firmware"]["boot_message_examples"]]
    assert found[0] == FirmwareVersion(3, 7, 7, 6913, stm32=True)
    assert found[1] == FirmwareVersion(3, 2, 6, 4975, stm32=False)
    assert found[2] is None  # a bootloader banner cut short carries no version


def test_firmware_formats_and_bug_flags() -> None:
    spec = parse_firmware("... r3_robot/tags/release-3.3.0 ...")
    assert spec == FirmwareVersion(3, 3, 0)
    assert spec is not None and spec.angle_packet_broken and not spec.distance_packet_broken
    old = parse_firmware("r3_robot/tags/release-3.2.6:4975 CLEAN")
    assert old is not None and old.distance_packet_broken
    new = parse_firmware("\r\nr3-robot/tags/release-stm32-3.7.7:6913 CLEAN\r\n")
    assert new is not None and not new.angle_packet_broken and str(new) == "stm32-3.7.7:6913"
    assert parse_firmware("r3_robot/trunk") is None
