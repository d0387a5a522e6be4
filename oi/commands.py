"""Create 2 OI command encoders, one per opcode, each returning the bytes to send.

Arguments are positional in the spec's byte order and checked against the spec's ranges:
anything out of range raises ValueError naming the argument and its range, nothing is clamped
(OI notes 22–24). Non-integers raise ValueError too; callers round explicitly, so a 0.4 mm/s
request never silently becomes 0. Each encoder returns one complete command, to be written as
one buffer (OI note 19: a partial command makes the OI swallow the next bytes as data).
"""

from __future__ import annotations

import enum
import operator
import struct
from collections.abc import Iterable, Sequence

from oi.packets import PACKETS, Buttons

# --- opcodes and constants ---------------------------------------------------------------------


class Opcode(enum.IntEnum):
    """Every opcode of the Create 2 OI (spec p.8–22, p.33)."""

    RESET = 7
    START = 128
    BAUD = 129
    CONTROL = 130
    SAFE = 131
    FULL = 132
    POWER = 133
    SPOT = 134
    CLEAN = 135
    MAX = 136
    DRIVE = 137
    MOTORS = 138
    LEDS = 139
    SONG = 140
    PLAY = 141
    SENSORS = 142
    SEEK_DOCK = 143
    PWM_MOTORS = 144
    DRIVE_DIRECT = 145
    DRIVE_PWM = 146
    STREAM = 148
    QUERY_LIST = 149
    PAUSE_RESUME_STREAM = 150
    SCHEDULING_LEDS = 162
    DIGIT_LEDS_RAW = 163
    DIGIT_LEDS_ASCII = 164
    BUTTONS = 165
    SCHEDULE = 167
    SET_DAY_TIME = 168
    STOP = 173


#: Data bytes after each opcode; None where the count is in the first data byte
#: (Song: 2 + 2·N; Stream and Query List: 1 + N). The device side frames commands with it.
DATA_BYTES: dict[Opcode, int | None] = {
    Opcode.RESET: 0,
    Opcode.START: 0,
    Opcode.BAUD: 1,
    Opcode.CONTROL: 0,
    Opcode.SAFE: 0,
    Opcode.FULL: 0,
    Opcode.POWER: 0,
    Opcode.SPOT: 0,
    Opcode.CLEAN: 0,
    Opcode.MAX: 0,
    Opcode.DRIVE: 4,
    Opcode.MOTORS: 1,
    Opcode.LEDS: 3,
    Opcode.SONG: None,
    Opcode.PLAY: 1,
    Opcode.SENSORS: 1,
    Opcode.SEEK_DOCK: 0,
    Opcode.PWM_MOTORS: 3,
    Opcode.DRIVE_DIRECT: 4,
    Opcode.DRIVE_PWM: 4,
    Opcode.STREAM: None,
    Opcode.QUERY_LIST: None,
    Opcode.PAUSE_RESUME_STREAM: 1,
    Opcode.SCHEDULING_LEDS: 2,
    Opcode.DIGIT_LEDS_RAW: 4,
    Opcode.DIGIT_LEDS_ASCII: 4,
    Opcode.BUTTONS: 1,
    Opcode.SCHEDULE: 15,
    Opcode.SET_DAY_TIME: 3,
    Opcode.STOP: 0,
}

# The spec's special Drive radii (p.13). 0x8000 is sent as the raw bytes 0x80 0x00; as an i16
# it is -32768, which is accepted as the same value.
RADIUS_STRAIGHT = 32768
RADIUS_STRAIGHT_ALT = 32767
RADIUS_TURN_IN_PLACE_CW = -1
RADIUS_TURN_IN_PLACE_CCW = 1
_RADIUS_SPECIAL = frozenset({RADIUS_STRAIGHT, -32768, RADIUS_STRAIGHT_ALT})

MAX_VELOCITY = 500  # mm/s
MAX_RADIUS = 2000  # mm
MAX_WHEEL_PWM = 255
MAX_BRUSH_PWM = 127
MAX_VACUUM_PWM = 127
MAX_SONG_NUMBER = 4  # the spec prints 0-4 although its text says "up to four songs"
MAX_SONG_NOTES = 16

#: Baud code (opcode 129) -> bits per second (spec p.9).
BAUD_RATES: dict[int, int] = {
    0: 300,
    1: 600,
    2: 1200,
    3: 2400,
    4: 4800,
    5: 9600,
    6: 14400,
    7: 19200,
    8: 28800,
    9: 38400,
    10: 57600,
    11: 115200,
}
BAUD_CODES: dict[int, int] = {rate: code for code, rate in BAUD_RATES.items()}
STREAM_PERIOD_S = 0.015


class MotorBits(enum.IntFlag):
    """Motors (138) data byte. Bits 3–4 pick the opposite of the default direction."""

    SIDE_BRUSH = 0x01
    VACUUM = 0x02
    MAIN_BRUSH = 0x04
    SIDE_BRUSH_CLOCKWISE = 0x08  # default counterclockwise
    MAIN_BRUSH_OUTWARD = 0x10  # default inward


class LedBits(enum.IntFlag):
    """LEDs (139) first data byte."""

    DEBRIS = 0x01
    SPOT = 0x02
    DOCK = 0x04
    CHECK_ROBOT = 0x08


class Weekday(enum.IntFlag):
    """Weekday LEDs (162) and Schedule (167) day bits."""

    SUN = 0x01
    MON = 0x02
    TUE = 0x04
    WED = 0x08
    THU = 0x10
    FRI = 0x20
    SAT = 0x40


class SchedulingLedBits(enum.IntFlag):
    """Scheduling LEDs (162) second data byte."""

    COLON = 0x01
    PM = 0x02
    AM = 0x04
    CLOCK = 0x08
    SCHEDULE = 0x10


# --- argument checking -------------------------------------------------------------------------


def _int(name: str, value: object) -> int:
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None


def _ranged(name: str, value: object, lo: int, hi: int, unit: str = "") -> int:
    v = _int(name, value)
    if not lo <= v <= hi:
        suffix = f" {unit}" if unit else ""
        raise ValueError(f"{name} must be in {lo}..{hi}{suffix}, got {v}")
    return v


def _u8(name: str, value: object, hi: int = 255) -> int:
    return _ranged(name, value, 0, hi)


_I16 = struct.Struct(">h")
_I16_PAIR = struct.Struct(">hh")

# --- no-data commands --------------------------------------------------------------------------


def reset() -> bytes:
    """Reset (7): like a battery change; the robot prints its boot banner and needs Start."""
    return bytes([Opcode.RESET])


def start() -> bytes:
    """Start (128): opens the OI in Passive mode; send before any other command."""
    return bytes([Opcode.START])


def control() -> bytes:
    """Control (130): the same as Safe (131)."""
    return bytes([Opcode.CONTROL])


def safe() -> bytes:
    """Safe (131): full control with the cliff, wheel-drop and charger safety features on."""
    return bytes([Opcode.SAFE])


def full() -> bytes:
    """Full (132): full control with the safety features off."""
    return bytes([Opcode.FULL])


def power() -> bytes:
    """Power (133): powers the robot down (the spec prints the mode after as Passive)."""
    return bytes([Opcode.POWER])


def spot() -> bytes:
    """Spot (134): starts spot cleaning; pauses a cycle already in progress (OI note 27)."""
    return bytes([Opcode.SPOT])


def clean() -> bytes:
    """Clean (135): starts the default cleaning; a second Clean pauses it (OI note 27)."""
    return bytes([Opcode.CLEAN])


def max_clean() -> bytes:
    """Max (136): cleans until the battery is dead; pauses a cycle in progress."""
    return bytes([Opcode.MAX])


max_ = max_clean


def seek_dock() -> bytes:
    """Seek Dock (143): docks at the next sighting of the dock beams; goes to Passive."""
    return bytes([Opcode.SEEK_DOCK])


def stop() -> bytes:
    """Stop (173): closes the OI; streams stop and the robot goes to Off."""
    return bytes([Opcode.STOP])


# --- commands with data ------------------------------------------------------------------------


def baud(baud_code: int) -> bytes:
    """Baud (129): switch rate; wait 100 ms before talking at the new rate (see BAUD_RATES)."""
    return bytes([Opcode.BAUD, _u8("baud_code", baud_code, 11)])


def drive(velocity: int, radius: int) -> bytes:
    """Drive (137): mean velocity in mm/s and turn radius in mm (positive turns left).

    Radius is -2000..2000 or one of the special values RADIUS_STRAIGHT (0x8000, also accepted
    as -32768), RADIUS_STRAIGHT_ALT (0x7FFF); ±1 turns in place (OI note 23).
    """
    v = _ranged("velocity", velocity, -MAX_VELOCITY, MAX_VELOCITY, "mm/s")
    r = _int("radius", radius)
    if r in _RADIUS_SPECIAL:
        raw = r & 0xFFFF
        return bytes([Opcode.DRIVE]) + _I16.pack(v) + raw.to_bytes(2, "big")
    if not -MAX_RADIUS <= r <= MAX_RADIUS:
        raise ValueError(
            f"radius must be in -{MAX_RADIUS}..{MAX_RADIUS} mm or 32768/-32768/32767 "
            f"(straight), got {r}"
        )
    return bytes([Opcode.DRIVE]) + _I16_PAIR.pack(v, r)


def motors(
    motor_bits: int = 0,
    *,
    side_brush: bool = False,
    vacuum: bool = False,
    main_brush: bool = False,
    side_brush_clockwise: bool = False,
    main_brush_outward: bool = False,
) -> bytes:
    """Motors (138): motors on at full duty, as MotorBits or keyword flags (ORed together)."""
    bits = _u8("motor_bits", motor_bits, 31)
    for flag, on in (
        (MotorBits.SIDE_BRUSH, side_brush),
        (MotorBits.VACUUM, vacuum),
        (MotorBits.MAIN_BRUSH, main_brush),
        (MotorBits.SIDE_BRUSH_CLOCKWISE, side_brush_clockwise),
        (MotorBits.MAIN_BRUSH_OUTWARD, main_brush_outward),
    ):
        if on:
            bits |= flag
    return bytes([Opcode.MOTORS, bits])


def leds(
    led_bits: int = 0,
    power_color: int = 0,
    power_intensity: int = 0,
    *,
    debris: bool = False,
    spot: bool = False,
    dock: bool = False,
    check_robot: bool = False,
) -> bytes:
    """LEDs (139): LedBits (or keyword flags), power LED colour 0 green..255 red, intensity."""
    bits = _u8("led_bits", led_bits)
    for flag, on in (
        (LedBits.DEBRIS, debris),
        (LedBits.SPOT, spot),
        (LedBits.DOCK, dock),
        (LedBits.CHECK_ROBOT, check_robot),
    ):
        if on:
            bits |= flag
    return bytes(
        [
            Opcode.LEDS,
            bits,
            _u8("power_color", power_color),
            _u8("power_intensity", power_intensity),
        ]
    )


def song(song_number: int, notes: Sequence[tuple[int, int]]) -> bytes:
    """Song (140): define a song of 1–16 (MIDI note, duration in 1/64 s) pairs.

    Every note byte is allowed: the spec plays 31–127 and treats other values as rests.
    Songs 0–3 are the reliable ones (OI note 20); the spec allows 0–4.
    """
    number = _u8("song_number", song_number, MAX_SONG_NUMBER)
    n = len(notes)
    if not 1 <= n <= MAX_SONG_NOTES:
        raise ValueError(f"notes must have 1..{MAX_SONG_NOTES} (note, duration) pairs, got {n}")
    out = bytearray([Opcode.SONG, number, n])
    for i, pair in enumerate(notes):
        if len(pair) != 2:
            raise ValueError(f"notes[{i}] must be a (note, duration) pair, got {pair!r}")
        out.append(_u8(f"notes[{i}] note", pair[0]))
        out.append(_u8(f"notes[{i}] duration", pair[1]))
    return bytes(out)


def play(song_number: int) -> bytes:
    """Play (141): play a defined song (Safe or Full only)."""
    return bytes([Opcode.PLAY, _u8("song_number", song_number, MAX_SONG_NUMBER)])


def _packet_id(name: str, packet_id: object) -> int:
    pid = _int(name, packet_id)
    if pid not in PACKETS:
        raise ValueError(f"{name} must be one of 0-6, 7-58, 100, 101, 106, 107, got {pid}")
    return pid


def sensors(packet_id: int) -> bytes:
    """Sensors (142): ask once for one packet or group; the reply is its bare data bytes."""
    return bytes([Opcode.SENSORS, _packet_id("packet_id", packet_id)])


def pwm_motors(main_brush: int, side_brush: int, vacuum: int) -> bytes:
    """PWM Motors (144): brushes -127..127 (negative reverses), vacuum 0..127 (OI note 24)."""
    main = _ranged("main_brush", main_brush, -MAX_BRUSH_PWM, MAX_BRUSH_PWM)
    side = _ranged("side_brush", side_brush, -MAX_BRUSH_PWM, MAX_BRUSH_PWM)
    vac = _ranged("vacuum", vacuum, 0, MAX_VACUUM_PWM)
    return bytes([Opcode.PWM_MOTORS, main & 0xFF, side & 0xFF, vac])


def drive_direct(right_velocity: int, left_velocity: int) -> bytes:
    """Drive Direct (145): wheel velocities in mm/s, RIGHT first."""
    right = _ranged("right_velocity", right_velocity, -MAX_VELOCITY, MAX_VELOCITY, "mm/s")
    left = _ranged("left_velocity", left_velocity, -MAX_VELOCITY, MAX_VELOCITY, "mm/s")
    return bytes([Opcode.DRIVE_DIRECT]) + _I16_PAIR.pack(right, left)


def drive_pwm(right_pwm: int, left_pwm: int) -> bytes:
    """Drive PWM (146): wheel duty -255..255, RIGHT first."""
    right = _ranged("right_pwm", right_pwm, -MAX_WHEEL_PWM, MAX_WHEEL_PWM)
    left = _ranged("left_pwm", left_pwm, -MAX_WHEEL_PWM, MAX_WHEEL_PWM)
    return bytes([Opcode.DRIVE_PWM]) + _I16_PAIR.pack(right, left)


def _packet_list(packet_ids: Iterable[int]) -> list[int]:
    ids = [_packet_id(f"packet_ids[{i}]", p) for i, p in enumerate(packet_ids)]
    if not 1 <= len(ids) <= 255:
        raise ValueError(f"packet_ids must have 1..255 ids, got {len(ids)}")
    return ids


def stream_frame_size(packet_ids: Iterable[int]) -> int:
    """Bytes of one stream frame: header, n-bytes, checksum, and an id byte plus data per id."""
    ids = [_packet_id(f"packet_ids[{i}]", p) for i, p in enumerate(packet_ids)]
    return 3 + sum(1 + PACKETS[p].size for p in ids)


def stream_budget(baud: int) -> int:
    """Most frame bytes one 15 ms stream period carries at ``baud`` (10 bits per byte, 8N1)."""
    rate = _int("baud", baud)
    if rate not in BAUD_CODES:
        raise ValueError(f"baud must be one of {sorted(BAUD_CODES)}, got {rate}")
    return rate * 15 // 10_000  # floor(0.015 s · baud / 10), exact in integers


def stream(packet_ids: Iterable[int], baud: int = 115200) -> bytes:
    """Stream (148): send these packets every 15 ms as checksummed frames.

    Refuses a list whose frame would not fit one period at ``baud`` (OI note 6): the robot would
    send it anyway and the stream would corrupt.
    """
    ids = _packet_list(packet_ids)
    frame = stream_frame_size(ids)
    budget = stream_budget(baud)
    if frame > budget:
        raise ValueError(
            f"packet_ids make a {frame}-byte frame; at {baud} baud a 15 ms period carries "
            f"at most {budget} bytes"
        )
    if frame - 3 > 255:
        raise ValueError(f"packet_ids make n-bytes {frame - 3}; it must be in 0..255")
    return bytes([Opcode.STREAM, len(ids), *ids])


def query_list(packet_ids: Iterable[int]) -> bytes:
    """Query List (149): ask once for several packets; the reply is their data, unframed."""
    ids = _packet_list(packet_ids)
    return bytes([Opcode.QUERY_LIST, len(ids), *ids])


def pause_resume_stream(resume: bool) -> bytes:
    """Pause/Resume Stream (150): 0 pauses keeping the list, 1 resumes the last list."""
    if not isinstance(resume, (bool, int)) or resume not in (0, 1):
        raise ValueError(f"resume must be in 0..1 (a bool), got {resume!r}")
    return bytes([Opcode.PAUSE_RESUME_STREAM, int(resume)])


def scheduling_leds(weekday_led_bits: int, scheduling_led_bits: int) -> bytes:
    """Scheduling LEDs (162): Weekday bits and SchedulingLedBits (Roomba 560/570 display)."""
    return bytes(
        [
            Opcode.SCHEDULING_LEDS,
            _u8("weekday_led_bits", weekday_led_bits),
            _u8("scheduling_led_bits", scheduling_led_bits),
        ]
    )


def digit_leds_raw(digit3: int, digit2: int, digit1: int, digit0: int) -> bytes:
    """Digit LEDs Raw (163): segment bits A..G per digit, leftmost first.

    The spec says this does not work on current firmware (OI note 21); it is encoded anyway.
    """
    return bytes(
        [
            Opcode.DIGIT_LEDS_RAW,
            _u8("digit3", digit3, 127),
            _u8("digit2", digit2, 127),
            _u8("digit1", digit1, 127),
            _u8("digit0", digit0, 127),
        ]
    )


def digit_leds_ascii(text: str | Sequence[int]) -> bytes:
    """Digit LEDs ASCII (164): four characters (codes 32..126), leftmost first."""
    codes = [ord(c) for c in text] if isinstance(text, str) else list(text)
    if len(codes) != 4:
        raise ValueError(f"text must be exactly 4 characters, got {len(codes)}")
    return bytes(
        [Opcode.DIGIT_LEDS_ASCII] + [_ranged(f"text[{i}]", c, 32, 126) for i, c in enumerate(codes)]
    )


def buttons(button_bits: int | Buttons) -> bytes:
    """Buttons (165): press buttons (packet 18 layout); they release after 1/6 s."""
    return bytes([Opcode.BUTTONS, _u8("button_bits", button_bits)])


_DAYS = ("sun", "mon", "tue", "wed", "thu", "fri", "sat")


def schedule(
    days: int,
    sun_hour: int = 0,
    sun_minute: int = 0,
    mon_hour: int = 0,
    mon_minute: int = 0,
    tue_hour: int = 0,
    tue_minute: int = 0,
    wed_hour: int = 0,
    wed_minute: int = 0,
    thu_hour: int = 0,
    thu_minute: int = 0,
    fri_hour: int = 0,
    fri_minute: int = 0,
    sat_hour: int = 0,
    sat_minute: int = 0,
) -> bytes:
    """Schedule (167): Weekday bits and a start time per day; all zeros disables it."""
    times = (
        sun_hour,
        sun_minute,
        mon_hour,
        mon_minute,
        tue_hour,
        tue_minute,
        wed_hour,
        wed_minute,
        thu_hour,
        thu_minute,
        fri_hour,
        fri_minute,
        sat_hour,
        sat_minute,
    )
    out = bytearray([Opcode.SCHEDULE, _u8("days", days, 127)])
    for i, value in enumerate(times):
        day = _DAYS[i // 2]
        if i % 2 == 0:
            out.append(_u8(f"{day}_hour", value, 23))
        else:
            out.append(_u8(f"{day}_minute", value, 59))
    return bytes(out)


def set_day_time(day: int, hour: int, minute: int) -> bytes:
    """Set Day/Time (168): day is a code 0 Sunday..6 Saturday (not a Weekday bit)."""
    return bytes(
        [
            Opcode.SET_DAY_TIME,
            _u8("day", day, 6),
            _u8("hour", hour, 23),
            _u8("minute", minute, 59),
        ]
    )
