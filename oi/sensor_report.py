"""Builds the sensor packet values the virtual Create 2 reports and the bytes of its replies
and frames.

:class:`SensorReport` is the part of :class:`~oi.virtual_create2.VirtualCreate2` that turns
the body's senses and the device's state into packet values (one snapshot list, indexed by
packet id) and packs them with a layout compiled once per packet list (:func:`_layout`).
It also holds the device's output buffer, which drops what overflows as a full UART FIFO does.
"""

from __future__ import annotations

import functools
import math
import operator
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from oi import packets
from oi.battery import Battery
from oi.body import Actuators, Body, BodySense
from oi.odometry import wrap_counts
from oi.packets import (
    BumpsWheelDrops,
    ChargingSources,
    LightBumper,
    OIMode,
    PacketId,
    Stasis,
    WheelOvercurrents,
)
from oi.stream import STREAM_HEADER

MAX_OUTPUT_BYTES = 64 * 1024  # a full UART FIFO: later bytes are lost, never buffered forever
LIGHT_BUMP_THRESHOLD = 100  # signal at which packet 45 reports an obstacle (not in the spec)

# Motor currents (mA), reported in packets 54-57 and drawn from the battery (the rest of the
# current draw is in oi/virtual_create2.py).
WHEEL_BASE_MA = 60.0  # per moving wheel
WHEEL_MA_PER_MM_S = 0.5
MAIN_BRUSH_MA = 330.0  # at full PWM
SIDE_BRUSH_MA = 80.0


# Packet bits as plain ints: IntFlag arithmetic costs microseconds, and a stream frame is
# built 67 times a second per robot.
_BUMP_RIGHT = int(BumpsWheelDrops.BUMP_RIGHT)
_BUMP_LEFT = int(BumpsWheelDrops.BUMP_LEFT)
_DROP_RIGHT = int(BumpsWheelDrops.WHEEL_DROP_RIGHT)
_DROP_LEFT = int(BumpsWheelDrops.WHEEL_DROP_LEFT)
_OC_SIDE = int(WheelOvercurrents.SIDE_BRUSH)
_OC_MAIN = int(WheelOvercurrents.MAIN_BRUSH)
_OC_RIGHT = int(WheelOvercurrents.RIGHT_WHEEL)
_OC_LEFT = int(WheelOvercurrents.LEFT_WHEEL)
_SRC_INTERNAL = int(ChargingSources.INTERNAL_CHARGER)
_SRC_HOME = int(ChargingSources.HOME_BASE)
_LIGHT_BITS = tuple(int(b) for b in LightBumper)
_STASIS_TOGGLING = int(Stasis.TOGGLING)

# The snapshot list: slot p holds single packet p's value (0..58; 0..6 are groups and stay
# unused) and slot _CONST + k the constant k, so that one itemgetter pulls a frame's fixed
# bytes (header, length, packet ids) and its sensor values in wire order.
_CONST = 59
_CHECKSUM = tuple(bytes((k,)) for k in range(256))
_WIRE_RANGE = {"B": (0, 255), "b": (-128, 127), "H": (0, 65535), "h": (-32768, 32767)}


@dataclass(frozen=True)
class _Layout:
    """A Sensors / Query List reply or a stream frame, compiled once per packet list."""

    struct: struct.Struct
    values: Callable[[Sequence[int]], tuple[int, ...]]  # snapshot -> the struct's arguments
    # (argument index, lo, hi) where the documented range is narrower than the wire type's;
    # struct.pack checks the wire range itself.
    checks: tuple[tuple[int, int, int], ...]
    reads_motion: bool  # Distance or Angle is in the list: both restart from zero
    fits: bool  # the length fits the frame's one length byte


@functools.lru_cache(maxsize=256)
def _layout(ids: tuple[int, ...], framed: bool) -> _Layout:
    fmt = ">"
    fits = True
    slots: list[int] = []
    checks: list[tuple[int, int, int]] = []
    if framed:
        size = sum(1 + packets.size(pid) for pid in ids)
        fits = size <= 255
        fmt += "BB"
        slots += [_CONST + STREAM_HEADER, _CONST + size if fits else 0]
    reads_motion = False
    for pid in ids:
        members = packets.members(pid)
        strict = pid != PacketId.OI_MODE and PacketId.OI_MODE not in members
        if framed:
            fmt += "B"
            slots.append(_CONST + pid)
        for m in members:
            row = packets.PACKETS[m]
            code = packets.struct_format(m)
            if strict and (row.min, row.max) != _WIRE_RANGE[code]:
                checks.append((len(slots), row.min, row.max))
            fmt += code
            slots.append(m)
        reads_motion = reads_motion or PacketId.DISTANCE in members or PacketId.ANGLE in members
    getter: Callable[[Sequence[int]], tuple[int, ...]]
    if len(slots) == 1:
        only = slots[0]
        getter = lambda snap: (snap[only],)  # noqa: E731 - itemgetter(i) returns no tuple
    else:
        getter = operator.itemgetter(*slots) if slots else lambda snap: ()
    return _Layout(struct.Struct(fmt), getter, tuple(checks), reads_motion, fits)


class SensorReport:
    """Packet values and reply bytes of a virtual Create 2 (a base of
    :class:`~oi.virtual_create2.VirtualCreate2`, which sets the state read here)."""

    body: Body
    battery: Battery
    internal_charger: bool
    mode_report_offset: int
    dropped_output_bytes: int
    _out: bytearray
    _snap: list[int]
    _act: Actuators
    _mode: OIMode
    _buttons: int
    _dist_mm: float
    _angle_deg: float
    _requested: tuple[int, int, int, int]
    _song_number: int
    _now_ns: int
    _song_until_ns: int
    _stream_ids: tuple[int, ...]
    _enc_left: float
    _enc_right: float

    @property
    def encoder_counts(self) -> tuple[int, int]:
        """Left and right as the robot reports them (signed 16-bit, wrapped)."""
        return wrap_counts(math.floor(self._enc_left)), wrap_counts(math.floor(self._enc_right))

    def _motor_currents(self, s: BodySense) -> tuple[float, float, float, float]:
        """Left wheel, right wheel, main brush, side brush (mA); the vacuum has no packet."""
        act = self._act
        vl, vr = s.left_mm_s, s.right_mm_s
        return (
            0.0 if vl == 0 else WHEEL_BASE_MA + WHEEL_MA_PER_MM_S * abs(vl),
            0.0 if vr == 0 else WHEEL_BASE_MA + WHEEL_MA_PER_MM_S * abs(vr),
            MAIN_BRUSH_MA * abs(act.main_brush) / 127.0,
            SIDE_BRUSH_MA * abs(act.side_brush) / 127.0,
        )

    # --- internals: sensor packets ------------------------------------------------------------

    def _snapshot(self) -> list[int]:
        """Every single packet's value as a plain int, indexed by packet id (see _SLOTS)."""
        s = self.body.sense()
        bumps = (
            (_BUMP_RIGHT if s.bump_right else 0)
            | (_BUMP_LEFT if s.bump_left else 0)
            | (_DROP_RIGHT if s.wheel_drop_right else 0)
            | (_DROP_LEFT if s.wheel_drop_left else 0)
        )
        over = (
            (_OC_SIDE if s.side_brush_overcurrent else 0)
            | (_OC_MAIN if s.main_brush_overcurrent else 0)
            | (_OC_RIGHT if s.wheel_overcurrent_right else 0)
            | (_OC_LEFT if s.wheel_overcurrent_left else 0)
        )
        sources = (_SRC_INTERNAL if self.internal_charger else 0) | (
            _SRC_HOME if s.on_home_base else 0
        )
        lb = s.light_bumper_signals
        light = 0
        for bit, signal in zip(_LIGHT_BITS, lb, strict=True):
            if signal >= LIGHT_BUMP_THRESHOLD:
                light |= bit
        voltage, current, temperature, charge = self.battery.reading()
        left, right = self.encoder_counts
        ml, mr, mb, sb = self._motor_currents(s)
        v, r, rv, lv = self._requested
        cliffs = s.cliff_signals
        mode = self._mode
        snap = self._snap
        # Slot order is packet id order, 7..58.
        snap[7:59] = (
            bumps,
            int(s.wall),
            int(s.cliff_left),
            int(s.cliff_front_left),
            int(s.cliff_front_right),
            int(s.cliff_right),
            int(s.virtual_wall),
            over,
            s.dirt_detect,
            0,
            s.ir_omni,
            self._buttons,
            max(-32768, min(32767, math.trunc(self._dist_mm))),
            max(-32768, min(32767, math.trunc(self._angle_deg))),
            self.battery.charging_state,
            voltage,
            current,
            temperature,
            charge,
            min(65535, round(self.battery.capacity_mah)),
            s.wall_signal,
            cliffs[0],
            cliffs[1],
            cliffs[2],
            cliffs[3],
            0,
            0,
            sources,
            mode + (self.mode_report_offset if mode != OIMode.OFF else 0),
            self._song_number,
            int(self._now_ns < self._song_until_ns),
            len(self._stream_ids),
            v,
            r,
            rv,
            lv,
            left,
            right,
            light,
            lb[0],
            lb[1],
            lb[2],
            lb[3],
            lb[4],
            lb[5],
            s.ir_left,
            s.ir_right,
            round(ml),
            round(mr),
            round(mb),
            round(sb),
            _STASIS_TOGGLING if s.stasis else 0,
        )
        return snap

    def _encode(self, ids: Iterable[int], *, framed: bool) -> bytes:
        ids = tuple(ids)
        snap = self._snapshot()
        lay = _layout(ids, framed)
        try:
            if not lay.fits:
                raise struct.error
            values = lay.values(snap)
            for i, lo, hi in lay.checks:
                if not lo <= values[i] <= hi:
                    raise struct.error
            data = lay.struct.pack(*values)
        except struct.error:
            # Let the table's own encoder name the packet and the range that was broken.
            data = self._encode_checked(ids, snap, framed)
        if lay.reads_motion:
            # Distance and Angle count "since the last request"; the fraction is lost.
            self._dist_mm = 0.0
            self._angle_deg = 0.0
        if not framed:
            return data
        return data + _CHECKSUM[-sum(data) & 0xFF]

    def _encode_checked(self, ids: tuple[int, ...], snap: Sequence[int], framed: bool) -> bytes:
        """The packet table's encoder, one packet at a time: slow, but its errors are precise."""
        body = bytearray()
        for pid in ids:
            if framed:
                body.append(pid)
            body += self._packet_bytes(pid, snap)
        if not framed:
            return bytes(body)
        return bytes((STREAM_HEADER, len(body))) + body

    def _packet_bytes(self, pid: int, snap: Sequence[int]) -> bytes:
        members = packets.members(pid)
        strict = pid != PacketId.OI_MODE and PacketId.OI_MODE not in members
        if len(members) == 1 and packets.PACKETS[pid].kind != "group":
            return packets.encode(pid, snap[pid], strict=strict)
        return packets.encode(pid, {m: snap[m] for m in members}, strict=strict)

    def _emit(self, data: bytes) -> None:
        room = MAX_OUTPUT_BYTES - len(self._out)
        if len(data) > room:
            self.dropped_output_bytes += len(data)
            return
        self._out += data
