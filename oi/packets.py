"""The Create 2 sensor packet table (7–58, groups 0–6, 100, 101, 106, 107) and its codec.

Table-driven like libcreate's packet registry: every packet is one :class:`PacketSpec` row in
``_ROWS``; sizes, offsets, struct formats and decoders are derived from the rows.  Sizes,
signedness, ranges and bit layouts follow the Create 2 OI spec (Roomba 600, August 2016).

Where the spec's packet text and its membership table (p.39) print different ranges
(packets 14, 21, 36) the packet's own text wins: it is the more detailed statement.

Decoding never raises for a value the wire can carry: bitfields become :class:`enum.IntFlag`
(unknown bits are kept), enumerations become :class:`enum.IntEnum` and a value outside the
enumeration (e.g. OI mode 4 from buggy 6xx firmware, OI note 4) stays a plain ``int``.
Encoding (the device side) checks the documented range unless ``strict=False``.
"""

from __future__ import annotations

import enum
import operator
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal, TypeAlias

Kind = Literal["scalar", "flags", "enum", "group"]
#: A decoded packet: an int (possibly an IntFlag/IntEnum) or, for a group, its members.
Value: TypeAlias = "int | dict[int, int]"


# --- bitfields ---------------------------------------------------------------------------------


class BumpsWheelDrops(enum.IntFlag):
    """Packet 7. No caster wheel-drop bit on Create 2 (removed, spec p.40)."""

    BUMP_RIGHT = 0x01
    BUMP_LEFT = 0x02
    WHEEL_DROP_RIGHT = 0x04
    WHEEL_DROP_LEFT = 0x08


class WheelOvercurrents(enum.IntFlag):
    """Packet 14; bit 1 is reserved.

    The spec and libcreate put main brush at bit 2 and the wheels at bits 3–4; pycreate2's
    masks (0x02/0x04/0x08) are off by one bit (disagreement, spec p.24 followed).
    """

    SIDE_BRUSH = 0x01
    MAIN_BRUSH = 0x04
    RIGHT_WHEEL = 0x08
    LEFT_WHEEL = 0x10


class Buttons(enum.IntFlag):
    """Packet 18 and the Buttons opcode (165). SCHEDULE and CLOCK do not work on 600 firmware."""

    CLEAN = 0x01
    SPOT = 0x02
    DOCK = 0x04
    MINUTE = 0x08
    HOUR = 0x10
    DAY = 0x20
    SCHEDULE = 0x40
    CLOCK = 0x80


class ChargingSources(enum.IntFlag):
    """Packet 34: a source is set when it is present and powered."""

    INTERNAL_CHARGER = 0x01
    HOME_BASE = 0x02


class LightBumper(enum.IntFlag):
    """Packet 45: binary versions of the light bump signals 46–51."""

    LEFT = 0x01
    FRONT_LEFT = 0x02
    CENTER_LEFT = 0x04
    CENTER_RIGHT = 0x08
    FRONT_RIGHT = 0x10
    RIGHT = 0x20


class Stasis(enum.IntFlag):
    """Packet 58 (quick-reference bitfield): TOGGLING = making forward progress."""

    TOGGLING = 0x01
    DISABLED = 0x02  # stasis wheel too dirty to read


# --- enumerations ------------------------------------------------------------------------------


class OIMode(enum.IntEnum):
    """Packet 35. Some 6xx firmware reports mode + 1 (OI note 4); 4 then decodes to plain int."""

    OFF = 0
    PASSIVE = 1
    SAFE = 2
    FULL = 3


class ChargingState(enum.IntEnum):
    """Packet 21."""

    NOT_CHARGING = 0
    RECONDITIONING = 1
    FULL_CHARGING = 2
    TRICKLE_CHARGING = 3
    WAITING = 4
    CHARGING_FAULT = 5


class IRCharacter(enum.IntEnum):
    """Packets 17, 52, 53: characters from remotes, virtual walls and docks (spec p.26–27).

    The spec calls both 137 and 141 "Stop"; enum names must differ, so 137 takes libcreate's
    name PAUSE. Roomba 600 dock codes are 0xA0 | red 0x08 | green 0x04 | force field 0x01; the
    older Discovery dock uses 0xF0 | red 0x08 | green 0x04 | force field 0x02.
    """

    NONE = 0
    # IR remote
    LEFT = 129
    FORWARD = 130
    RIGHT = 131
    SPOT = 132
    MAX = 133
    SMALL = 134
    MEDIUM = 135
    LARGE_CLEAN = 136
    PAUSE = 137
    POWER = 138
    ARC_LEFT = 139
    ARC_RIGHT = 140
    STOP = 141
    # scheduling remote
    DOWNLOAD = 142
    SEEK_DOCK = 143
    # Roomba 600 dock and virtual wall
    RESERVED = 160
    FORCE_FIELD = 161
    VIRTUAL_WALL = 162
    GREEN_BUOY = 164
    GREEN_BUOY_FORCE_FIELD = 165
    RED_BUOY = 168
    RED_BUOY_FORCE_FIELD = 169
    RED_BUOY_GREEN_BUOY = 172
    RED_BUOY_GREEN_BUOY_FORCE_FIELD = 173
    # Roomba Discovery dock
    DISCOVERY_RESERVED = 240
    DISCOVERY_FORCE_FIELD = 242
    DISCOVERY_GREEN_BUOY = 244
    DISCOVERY_GREEN_BUOY_FORCE_FIELD = 246
    DISCOVERY_RED_BUOY = 248
    DISCOVERY_RED_BUOY_FORCE_FIELD = 250
    DISCOVERY_RED_BUOY_GREEN_BUOY = 252
    DISCOVERY_RED_BUOY_GREEN_BUOY_FORCE_FIELD = 254


class DockBeam(enum.IntFlag):
    """Which dock beams an IR character reports, independent of the dock family."""

    FORCE_FIELD = 0x01
    GREEN_BUOY = 0x04
    RED_BUOY = 0x08


def dock_beams(ir_character: int) -> DockBeam | None:
    """The dock beams seen in an IR character, or None when it is not a dock code.

    Both families are decoded (OI note 26): Roomba 600 (160–173 without the virtual-wall 162
    and the undefined 163, 166, 167, 170, 171) and Discovery (240–254, even values).
    """
    if ir_character in _DOCK_600:
        return DockBeam(ir_character & 0x0D)
    if ir_character in _DOCK_DISCOVERY:
        ff = DockBeam.FORCE_FIELD if ir_character & 0x02 else DockBeam(0)
        return DockBeam(ir_character & 0x0C) | ff
    return None


_DOCK_600 = frozenset({160, 161, 164, 165, 168, 169, 172, 173})
_DOCK_DISCOVERY = frozenset(range(240, 255, 2))


# --- the table ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class PacketSpec:
    """One row of the packet table. ``min``/``max`` are the documented range of the value."""

    id: int
    name: str
    size: int
    signed: bool
    unit: str | None
    min: int
    max: int
    kind: Kind
    members: tuple[int, ...] = ()
    value_type: type[enum.IntFlag] | type[enum.IntEnum] | None = None


def _s(
    pid: int,
    name: str,
    size: int,
    signed: bool,
    lo: int,
    hi: int,
    unit: str | None = None,
    kind: Kind = "scalar",
    value_type: type[enum.IntFlag] | type[enum.IntEnum] | None = None,
) -> PacketSpec:
    return PacketSpec(pid, name, size, signed, unit, lo, hi, kind, (), value_type)


def _flags(pid: int, name: str, hi: int, value_type: type[enum.IntFlag]) -> PacketSpec:
    return _s(pid, name, 1, False, 0, hi, kind="flags", value_type=value_type)


def _enum(pid: int, name: str, hi: int, value_type: type[enum.IntEnum]) -> PacketSpec:
    return _s(pid, name, 1, False, 0, hi, kind="enum", value_type=value_type)


I16 = (-32768, 32767)
U16 = (0, 65535)

_SINGLE_ROWS: tuple[PacketSpec, ...] = (
    _flags(7, "bumps_wheel_drops", 15, BumpsWheelDrops),
    _s(8, "wall", 1, False, 0, 1),
    _s(9, "cliff_left", 1, False, 0, 1),
    _s(10, "cliff_front_left", 1, False, 0, 1),
    _s(11, "cliff_front_right", 1, False, 0, 1),
    _s(12, "cliff_right", 1, False, 0, 1),
    _s(13, "virtual_wall", 1, False, 0, 1),
    # 0-31 from the packet text (the membership table prints 0-29).
    _flags(14, "wheel_overcurrents", 31, WheelOvercurrents),
    # Unsigned per the spec's 0-255 range; pycreate2 decodes it signed.
    _s(15, "dirt_detect", 1, False, 0, 255),
    # "Always 0" describes behaviour; the membership table gives the byte's range 0-255.
    _s(16, "unused_16", 1, False, 0, 255),
    _enum(17, "ir_omni", 255, IRCharacter),
    _flags(18, "buttons", 255, Buttons),
    _s(19, "distance", 2, True, *I16, unit="mm"),
    _s(20, "angle", 2, True, *I16, unit="deg"),
    # 0-5 from the packet text (the membership table prints 0-6).
    _enum(21, "charging_state", 5, ChargingState),
    _s(22, "voltage", 2, False, *U16, unit="mV"),
    _s(23, "current", 2, True, *I16, unit="mA"),
    _s(24, "temperature", 1, True, -128, 127, unit="degC"),
    _s(25, "battery_charge", 2, False, *U16, unit="mAh"),
    _s(26, "battery_capacity", 2, False, *U16, unit="mAh"),
    _s(27, "wall_signal", 2, False, 0, 1023),
    _s(28, "cliff_left_signal", 2, False, 0, 4095),
    _s(29, "cliff_front_left_signal", 2, False, 0, 4095),
    _s(30, "cliff_front_right_signal", 2, False, 0, 4095),
    _s(31, "cliff_right_signal", 2, False, 0, 4095),
    # Sizes 1 and 2 from the membership table (p.39) and libcreate; pycreate2 says 3 and 3.
    _s(32, "unused_32", 1, False, 0, 255),
    _s(33, "unused_33", 2, False, *U16),
    _flags(34, "charging_sources", 3, ChargingSources),
    _enum(35, "oi_mode", 3, OIMode),
    # 0-15 from the packet text (the membership table prints 0-4).
    _s(36, "song_number", 1, False, 0, 15),
    _s(37, "song_playing", 1, False, 0, 1),
    _s(38, "stream_packets", 1, False, 0, 108),
    _s(39, "requested_velocity", 2, True, -500, 500, unit="mm/s"),
    _s(40, "requested_radius", 2, True, *I16, unit="mm"),
    _s(41, "requested_right_velocity", 2, True, -500, 500, unit="mm/s"),
    _s(42, "requested_left_velocity", 2, True, -500, 500, unit="mm/s"),
    # Signed per the spec; pycreate2 decodes them unsigned. They wrap (OI note 9).
    _s(43, "left_encoder_counts", 2, True, *I16, unit="counts"),
    _s(44, "right_encoder_counts", 2, True, *I16, unit="counts"),
    _flags(45, "light_bumper", 127, LightBumper),
    _s(46, "light_bump_left_signal", 2, False, 0, 4095),
    _s(47, "light_bump_front_left_signal", 2, False, 0, 4095),
    _s(48, "light_bump_center_left_signal", 2, False, 0, 4095),
    _s(49, "light_bump_center_right_signal", 2, False, 0, 4095),
    _s(50, "light_bump_front_right_signal", 2, False, 0, 4095),
    _s(51, "light_bump_right_signal", 2, False, 0, 4095),
    _enum(52, "ir_left", 255, IRCharacter),
    _enum(53, "ir_right", 255, IRCharacter),
    # The header says signed, the body "unsigned"; the printed range is signed, so signed.
    _s(54, "left_motor_current", 2, True, *I16, unit="mA"),
    _s(55, "right_motor_current", 2, True, *I16, unit="mA"),
    _s(56, "main_brush_motor_current", 2, True, *I16, unit="mA"),
    _s(57, "side_brush_motor_current", 2, True, *I16, unit="mA"),
    _flags(58, "stasis", 3, Stasis),
)

# Group id -> members, in wire order (ascending ids, data concatenated without ids).
# 106 and 107 per the spec; Create2Control calls them 102 and 103.
_GROUP_MEMBERS: dict[int, tuple[int, ...]] = {
    0: tuple(range(7, 27)),
    1: tuple(range(7, 17)),
    2: tuple(range(17, 21)),
    3: tuple(range(21, 27)),
    4: tuple(range(27, 35)),
    5: tuple(range(35, 43)),
    6: tuple(range(7, 43)),
    100: tuple(range(7, 59)),
    101: tuple(range(43, 59)),
    106: tuple(range(46, 52)),
    107: tuple(range(54, 59)),
}


_GROUP_ROWS: tuple[PacketSpec, ...] = tuple(
    PacketSpec(
        gid,
        f"group_{gid}",
        sum(row.size for row in _SINGLE_ROWS if row.id in members),
        False,
        None,
        0,
        0,
        "group",
        members,
    )
    for gid, members in _GROUP_MEMBERS.items()
)

#: Every packet and group by id.
PACKETS: dict[int, PacketSpec] = {
    row.id: row for row in sorted((*_GROUP_ROWS, *_SINGLE_ROWS), key=lambda r: r.id)
}


class PacketId(enum.IntEnum):
    """Packet and group ids; each name is its table row's name upper-cased."""

    GROUP_0 = 0
    GROUP_1 = 1
    GROUP_2 = 2
    GROUP_3 = 3
    GROUP_4 = 4
    GROUP_5 = 5
    GROUP_6 = 6
    BUMPS_WHEEL_DROPS = 7
    WALL = 8
    CLIFF_LEFT = 9
    CLIFF_FRONT_LEFT = 10
    CLIFF_FRONT_RIGHT = 11
    CLIFF_RIGHT = 12
    VIRTUAL_WALL = 13
    WHEEL_OVERCURRENTS = 14
    DIRT_DETECT = 15
    UNUSED_16 = 16
    IR_OMNI = 17
    BUTTONS = 18
    DISTANCE = 19
    ANGLE = 20
    CHARGING_STATE = 21
    VOLTAGE = 22
    CURRENT = 23
    TEMPERATURE = 24
    BATTERY_CHARGE = 25
    BATTERY_CAPACITY = 26
    WALL_SIGNAL = 27
    CLIFF_LEFT_SIGNAL = 28
    CLIFF_FRONT_LEFT_SIGNAL = 29
    CLIFF_FRONT_RIGHT_SIGNAL = 30
    CLIFF_RIGHT_SIGNAL = 31
    UNUSED_32 = 32
    UNUSED_33 = 33
    CHARGING_SOURCES = 34
    OI_MODE = 35
    SONG_NUMBER = 36
    SONG_PLAYING = 37
    STREAM_PACKETS = 38
    REQUESTED_VELOCITY = 39
    REQUESTED_RADIUS = 40
    REQUESTED_RIGHT_VELOCITY = 41
    REQUESTED_LEFT_VELOCITY = 42
    LEFT_ENCODER_COUNTS = 43
    RIGHT_ENCODER_COUNTS = 44
    LIGHT_BUMPER = 45
    LIGHT_BUMP_LEFT_SIGNAL = 46
    LIGHT_BUMP_FRONT_LEFT_SIGNAL = 47
    LIGHT_BUMP_CENTER_LEFT_SIGNAL = 48
    LIGHT_BUMP_CENTER_RIGHT_SIGNAL = 49
    LIGHT_BUMP_FRONT_RIGHT_SIGNAL = 50
    LIGHT_BUMP_RIGHT_SIGNAL = 51
    IR_LEFT = 52
    IR_RIGHT = 53
    LEFT_MOTOR_CURRENT = 54
    RIGHT_MOTOR_CURRENT = 55
    MAIN_BRUSH_MOTOR_CURRENT = 56
    SIDE_BRUSH_MOTOR_CURRENT = 57
    STASIS = 58
    GROUP_100 = 100
    GROUP_101 = 101
    GROUP_106 = 106
    GROUP_107 = 107


# --- derived layouts ---------------------------------------------------------------------------

_STRUCT_CHAR = {(1, False): "B", (1, True): "b", (2, False): "H", (2, True): "h"}
_VALID_IDS = "0-6, 7-58, 100, 101, 106, 107"


def _typed_table(row: PacketSpec) -> tuple[int, ...] | None:
    """All 256 decoded values of a 1-byte flags/enum packet, so decoding is one index."""
    if row.value_type is None:
        return None
    out: list[int] = []
    for raw in range(256):
        try:
            out.append(row.value_type(raw))
        except ValueError:
            out.append(raw)  # outside the enumeration: keep the plain int
    return tuple(out)


#: Decoded value for each raw byte of the flags/enum packets (the others decode to themselves).
TYPED_TABLES: dict[int, tuple[int, ...]] = {
    row.id: table for row in _SINGLE_ROWS if (table := _typed_table(row)) is not None
}


def spec(packet_id: int) -> PacketSpec:
    """The table row of a packet or group; ValueError for an id the Create 2 does not define."""
    row = PACKETS.get(packet_id) if isinstance(packet_id, int) else None
    if row is None:
        raise ValueError(f"packet_id must be one of {_VALID_IDS}, got {packet_id!r}")
    return row


def size(packet_id: int) -> int:
    """Data bytes of a packet or group (a group's members concatenated)."""
    return spec(packet_id).size


def members(packet_id: int) -> tuple[int, ...]:
    """The single packets a packet or group carries, in wire order."""
    row = spec(packet_id)
    return row.members if row.kind == "group" else (row.id,)


def struct_format(packet_id: int) -> str:
    """struct format characters (no byte-order prefix) for the data of a packet or group."""
    return "".join(_STRUCT_CHAR[PACKETS[m].size, PACKETS[m].signed] for m in members(packet_id))


def typed(packet_id: int, raw: int) -> int:
    """The typed value of a single packet's raw integer (IntFlag, IntEnum or the int itself)."""
    table = TYPED_TABLES.get(packet_id)
    return raw if table is None else table[raw]


_STRUCTS: dict[int, struct.Struct] = {
    pid: struct.Struct(">" + struct_format(pid)) for pid in PACKETS
}


def decode(packet_id: int, raw: bytes | bytearray | memoryview) -> Value:
    """Decode one packet's data bytes; a group gives ``{member_id: value}`` in wire order."""
    row = spec(packet_id)
    if len(raw) != row.size:
        raise ValueError(
            f"raw for packet {row.id} ({row.name}) must be {row.size} bytes, got {len(raw)}"
        )
    values = _STRUCTS[row.id].unpack(raw)
    if row.kind != "group":
        return typed(row.id, values[0])
    return {m: typed(m, v) for m, v in zip(row.members, values, strict=True)}


def in_range(packet_id: int, value: int) -> bool:
    """Whether a single packet's value lies in its documented range."""
    row = spec(packet_id)
    if row.kind == "group":
        raise ValueError(f"packet_id must be a single packet (7-58), got group {row.id}")
    return row.min <= int(value) <= row.max


def _check_value(row: PacketSpec, value: object, strict: bool) -> int:
    try:
        value = operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(
            f"value for packet {row.id} ({row.name}) must be an int, got {value!r}"
        ) from None
    if strict:
        lo, hi = row.min, row.max
    else:
        # Anything the wire type can carry, so a device can emulate firmware bugs (OI note 4).
        bits = 8 * row.size
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if row.signed else (0, (1 << bits) - 1)
    if not lo <= value <= hi:
        raise ValueError(
            f"value for packet {row.id} ({row.name}) must be in {lo}..{hi}, got {value}"
        )
    return value


def encode(packet_id: int, value: int | Mapping[int, int], *, strict: bool = True) -> bytes:
    """Data bytes of one packet (the device side). A group takes ``{member_id: value}``.

    ``strict`` checks the documented range; ``strict=False`` only the wire type's range.
    """
    row = spec(packet_id)
    if row.kind != "group":
        if isinstance(value, Mapping):
            raise ValueError(
                f"value for packet {row.id} ({row.name}) must be an int, got a mapping"
            )
        return _STRUCTS[row.id].pack(_check_value(row, value, strict))
    if not isinstance(value, Mapping):
        raise ValueError(
            f"value for group {row.id} must be a mapping of its members, got {value!r}"
        )
    missing = [m for m in row.members if m not in value]
    extra = [k for k in value if k not in row.members]
    if missing or extra:
        raise ValueError(
            f"value for group {row.id} must have exactly members "
            f"{row.members[0]}..{row.members[-1]}: missing {missing}, unexpected {extra}"
        )
    return _STRUCTS[row.id].pack(*(_check_value(PACKETS[m], value[m], strict) for m in row.members))
