"""Tests oi.commands on spec examples, byte layouts over the full ranges, and range refusals."""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from oi import commands as C
from oi.commands import Opcode
from oi.packets import PACKETS


def test_spec_examples() -> None:
    assert C.drive(-200, 500) == bytes([137, 255, 56, 1, 244])
    assert C.leds(4, 0, 128) == bytes([139, 4, 0, 128])
    assert C.leds(power_intensity=128, dock=True) == bytes([139, 4, 0, 128])
    assert C.motors(C.MotorBits.MAIN_BRUSH | C.MotorBits.SIDE_BRUSH_CLOCKWISE | 1) == bytes(
        [138, 13]
    )
    assert C.motors(main_brush=True, side_brush=True, side_brush_clockwise=True) == bytes([138, 13])
    assert C.stream([29, 13]) == bytes([148, 2, 29, 13])
    assert C.query_list([7, 13]) == bytes([149, 2, 7, 13])
    assert C.sensors(35) == bytes([142, 35])  # OI mode is read, not commanded (OI note 5)
    assert C.schedule(
        C.Weekday.WED | C.Weekday.FRI, wed_hour=15, fri_hour=10, fri_minute=36
    ) == bytes([167, 40, 0, 0, 0, 0, 0, 0, 15, 0, 0, 0, 10, 36, 0, 0])
    assert C.digit_leds_ascii("ABCD") == bytes([164, 65, 66, 67, 68])
    assert C.digit_leds_ascii([97, 98, 99, 100]) == bytes([164, 97, 98, 99, 100])


def test_single_byte_commands() -> None:
    table: dict[Callable[[], bytes], int] = {
        C.reset: 7,
        C.start: 128,
        C.control: 130,
        C.safe: 131,
        C.full: 132,
        C.power: 133,
        C.spot: 134,
        C.clean: 135,
        C.max_clean: 136,
        C.max_: 136,
        C.seek_dock: 143,
        C.stop: 173,
    }
    for encoder, opcode in table.items():
        assert encoder() == bytes([opcode])


def test_special_radii_are_exact() -> None:
    assert C.drive(100, C.RADIUS_STRAIGHT) == bytes([137, 0, 100, 0x80, 0x00])
    assert C.drive(100, -32768) == C.drive(100, C.RADIUS_STRAIGHT)
    assert C.drive(100, C.RADIUS_STRAIGHT_ALT) == bytes([137, 0, 100, 0x7F, 0xFF])
    assert C.drive(100, C.RADIUS_TURN_IN_PLACE_CW) == bytes([137, 0, 100, 0xFF, 0xFF])
    assert C.drive(100, C.RADIUS_TURN_IN_PLACE_CCW) == bytes([137, 0, 100, 0x00, 0x01])
    for bad in (2001, -2001, 32766, 40000, -32769):
        with pytest.raises(ValueError, match=r"radius must be in -2000\.\.2000 mm"):
            C.drive(0, bad)


def test_wheel_order_and_negative_bytes() -> None:
    assert C.drive_direct(100, -100) == bytes([145, 0, 100, 0xFF, 0x9C])  # right first
    assert C.drive_pwm(-255, 255) == bytes([146, 0xFF, 0x01, 0x00, 0xFF])
    assert C.pwm_motors(-1, -127, 127) == bytes([144, 255, 129, 127])  # 256 + x (OI note 24)


def test_error_messages_name_the_argument_and_range() -> None:
    with pytest.raises(ValueError, match=r"^velocity must be in -500\.\.500 mm/s, got 600$"):
        C.drive(600, 0)
    with pytest.raises(ValueError, match=r"vacuum must be in 0\.\.127, got -1"):
        C.pwm_motors(0, 0, -1)
    with pytest.raises(ValueError, match="velocity must be an integer"):
        C.drive(1.5, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"notes must have 1\.\.16"):
        C.song(0, [])
    with pytest.raises(ValueError, match=r"notes must have 1\.\.16"):
        C.song(0, [(60, 8)] * 17)
    with pytest.raises(ValueError, match=r"notes\[1\] duration must be in 0\.\.255"):
        C.song(0, [(60, 8), (60, 256)])
    with pytest.raises(ValueError, match="text must be exactly 4"):
        C.digit_leds_ascii("ABC")
    with pytest.raises(ValueError, match=r"text\[3\] must be in 32\.\.126, got 127"):
        C.digit_leds_ascii("ABC\x7f")
    with pytest.raises(ValueError, match=r"packet_ids\[1\] must be one of"):
        C.stream([7, 59])
    with pytest.raises(ValueError, match=r"packet_ids must have 1\.\.255"):
        C.query_list([])
    with pytest.raises(ValueError, match=r"resume must be in 0\.\.1"):
        C.pause_resume_stream(2)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="baud must be one of"):
        C.stream_budget(12345)


def test_stream_budget() -> None:
    assert C.stream_budget(115200) == 172
    assert C.stream_budget(19200) == 28
    assert C.stream_budget(57600) == 86
    assert C.stream_frame_size([100]) == 84  # ID 100 costs 81 bytes (OI note 6)
    assert C.stream_frame_size([29, 13]) == 8
    assert C.stream([100, 100]) == bytes([148, 2, 100, 100])  # 168 bytes: fits
    with pytest.raises(ValueError, match="172 bytes"):
        C.stream([100, 100, 101])
    with pytest.raises(ValueError, match="at 19200 baud"):
        C.stream([100], baud=19200)
    libcreate = [7, 8, 9, 10, 11, 12, 13, 14, 15, 17, 18, 21, 22, 23, 24, 25, 26, 35]
    libcreate += [43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 58]
    assert C.stream_frame_size(libcreate) == 75  # libcreate's Create 2 request


@given(
    st.lists(st.sampled_from(sorted(PACKETS)), min_size=1, max_size=12),
    st.sampled_from(sorted(C.BAUD_CODES)),
)
def test_stream_refuses_exactly_when_over_budget(ids: list[int], baud: int) -> None:
    size = 3 + sum(1 + PACKETS[p].size for p in ids)
    assert C.stream_frame_size(ids) == size
    if size <= baud * 15 // 10_000:
        assert C.stream(ids, baud) == bytes([148, len(ids), *ids])
    else:
        with pytest.raises(ValueError, match="15 ms period"):
            C.stream(ids, baud)


def test_opcodes_match_reference(shared_dir: Path) -> None:
    ref: dict[str, Any] = json.loads((shared_dir / "reference" / "oi_reference.json").read_text())
    assert {int(o) for o in Opcode} == {o["opcode"] for o in ref["opcodes"]}
    for entry in ref["opcodes"]:
        fixed = C.DATA_BYTES[Opcode(entry["opcode"])]
        if "total_data_bytes" in entry:
            assert fixed is None
        else:
            width = {"i16": 2, "u16": 2}
            total = sum(width.get(field["type"], 1) for field in entry["data_bytes"])
            assert fixed == total, entry["name"]
    assert {b["code"]: b["baud"] for b in ref["baud_codes"]} == C.BAUD_RATES


# --- layout properties ---------------------------------------------------------------------

i16 = struct.Struct(">h")


@given(st.integers(-500, 500), st.integers(-2000, 2000))
def test_drive_layout(velocity: int, radius: int) -> None:
    out = C.drive(velocity, radius)
    assert out[0] == Opcode.DRIVE and len(out) == 5
    assert struct.unpack(">hh", out[1:]) == (velocity, radius)


@given(st.integers(-500, 500), st.integers(-500, 500))
def test_drive_direct_layout(right: int, left: int) -> None:
    out = C.drive_direct(right, left)
    assert out[0] == Opcode.DRIVE_DIRECT
    assert struct.unpack(">hh", out[1:]) == (right, left)


@given(st.integers(-255, 255), st.integers(-255, 255))
def test_drive_pwm_layout(right: int, left: int) -> None:
    out = C.drive_pwm(right, left)
    assert out[0] == Opcode.DRIVE_PWM
    assert struct.unpack(">hh", out[1:]) == (right, left)


@given(st.integers(-127, 127), st.integers(-127, 127), st.integers(0, 127))
def test_pwm_motors_layout(main: int, side: int, vacuum: int) -> None:
    out = C.pwm_motors(main, side, vacuum)
    assert out[0] == Opcode.PWM_MOTORS
    assert struct.unpack(">bbB", out[1:]) == (main, side, vacuum)


@given(
    st.integers(0, 4),
    st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255)), min_size=1, max_size=16),
)
def test_song_layout(number: int, notes: list[tuple[int, int]]) -> None:
    out = C.song(number, notes)
    assert out[:3] == bytes([Opcode.SONG, number, len(notes)])
    assert len(out) == 3 + 2 * len(notes) <= 35  # the longest command (OI note 19)
    assert list(zip(out[3::2], out[4::2], strict=True)) == notes


@given(st.integers(0, 6), st.integers(0, 23), st.integers(0, 59))
def test_set_day_time_layout(day: int, hour: int, minute: int) -> None:
    assert C.set_day_time(day, hour, minute) == bytes([168, day, hour, minute])


@given(
    st.integers(0, 127),
    st.lists(st.integers(0, 23), min_size=7, max_size=7),
    st.lists(st.integers(0, 59), min_size=7, max_size=7),
)
def test_schedule_layout(days: int, hours: list[int], minutes: list[int]) -> None:
    times = [v for pair in zip(hours, minutes, strict=True) for v in pair]
    assert C.schedule(days, *times) == bytes([167, days, *times])


# Every ranged argument: (encoder, arguments in range, index of the argument, name, lo, hi).
RANGED: list[tuple[Callable[..., bytes], tuple[int, ...], int, str, int, int]] = [
    (C.baud, (11,), 0, "baud_code", 0, 11),
    (C.drive, (0, 0), 0, "velocity", -500, 500),
    (C.motors, (0,), 0, "motor_bits", 0, 31),
    (C.leds, (0, 0, 0), 0, "led_bits", 0, 255),
    (C.leds, (0, 0, 0), 1, "power_color", 0, 255),
    (C.leds, (0, 0, 0), 2, "power_intensity", 0, 255),
    (C.play, (0,), 0, "song_number", 0, 4),
    (C.pwm_motors, (0, 0, 0), 0, "main_brush", -127, 127),
    (C.pwm_motors, (0, 0, 0), 1, "side_brush", -127, 127),
    (C.pwm_motors, (0, 0, 0), 2, "vacuum", 0, 127),
    (C.drive_direct, (0, 0), 0, "right_velocity", -500, 500),
    (C.drive_direct, (0, 0), 1, "left_velocity", -500, 500),
    (C.drive_pwm, (0, 0), 0, "right_pwm", -255, 255),
    (C.drive_pwm, (0, 0), 1, "left_pwm", -255, 255),
    (C.scheduling_leds, (0, 0), 0, "weekday_led_bits", 0, 255),
    (C.scheduling_leds, (0, 0), 1, "scheduling_led_bits", 0, 255),
    (C.digit_leds_raw, (0, 0, 0, 0), 0, "digit3", 0, 127),
    (C.digit_leds_raw, (0, 0, 0, 0), 3, "digit0", 0, 127),
    (C.buttons, (0,), 0, "button_bits", 0, 255),
    (C.schedule, (0,) * 15, 0, "days", 0, 127),
    (C.schedule, (0,) * 15, 1, "sun_hour", 0, 23),
    (C.schedule, (0,) * 15, 14, "sat_minute", 0, 59),
    (C.set_day_time, (0, 0, 0), 0, "day", 0, 6),
    (C.set_day_time, (0, 0, 0), 1, "hour", 0, 23),
    (C.set_day_time, (0, 0, 0), 2, "minute", 0, 59),
]


@given(st.sampled_from(RANGED), st.data())
def test_in_range_encodes_out_of_range_raises(case: Any, data: st.DataObject) -> None:
    encoder, base, index, name, lo, hi = case
    args = list(base)
    args[index] = data.draw(st.integers(lo, hi))
    out = encoder(*args)
    assert out[0] in set(Opcode)
    assert len(out) == 1 + (C.DATA_BYTES[Opcode(out[0])] or 0)
    args[index] = data.draw(st.integers(hi + 1, hi + 70_000) | st.integers(lo - 70_000, lo - 1))
    with pytest.raises(ValueError, match=rf"^{name} must be in {lo}\.\.{hi}"):
        encoder(*args)


@given(st.integers().filter(lambda p: p not in PACKETS))
def test_unknown_packet_ids_refused(pid: int) -> None:
    with pytest.raises(ValueError, match="packet_id must be one of"):
        C.sensors(pid)
    with pytest.raises(ValueError, match=r"packet_ids\[0\] must be one of"):
        C.query_list([pid])
