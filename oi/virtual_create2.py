"""The virtual Create 2, the device side of the protocol.

:class:`VirtualCreate2` consumes host bytes (:meth:`~VirtualCreate2.receive`), advances in
time (:meth:`~VirtualCreate2.step`) and produces device bytes (:meth:`~VirtualCreate2.output`)
like h11 does for HTTP: it never touches a port or a clock.  A :class:`~oi.body.Body` is the
physics; :class:`~oi.body.OpenFloorBody` is the default.

What it does, from the spec (Aug 2016) and the field notes in ``docs/oi-notes.md``:

* Modes Off/Passive/Safe/Full with the spec's transitions; Safe drops to Passive on a cliff
  while moving forward (or backward on a tight turn), on a wheel drop and on a powered
  charger (OI note 3); actuator commands are ignored in Passive and Off.
* Commands are framed exactly by their data-byte counts, across ``receive`` calls, so a
  partial command swallows the next bytes as data, as on the robot (OI note 19).
* Sensors / Query List replies without framing; Stream frames on the device's own 15 ms
  clock; Pause/Resume; Reset prints a real boot banner (OI notes 17, 18).
* Passive sleeps after 5 min without a command, unless it is charging or running a built-in
  behaviour; asleep it is silent and deaf until :meth:`~VirtualCreate2.pulse_brc` (OI note 1),
  which wakes it in Off, so the host must send Start and its stream request again.
* Square-wave encoders: counts follow the commanded direction, 16-bit wrap (OI notes 9, 10);
  Distance/Angle in whole units, reset on every read (OI note 11).
* Battery: wheels, brushes, vacuum and electronics draw current; it charges on a powered dock
  only in Off or Passive (OI note 2).

Out-of-range command arguments are what a host bug sends a real robot: the device ignores
the command and counts it in :attr:`~VirtualCreate2.rejected_commands`.
"""

from __future__ import annotations

import functools
import math
import operator
import random
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace

from oi import packets
from oi.battery import CAPACITY_MAH, INITIAL_CHARGE_MAH, Battery
from oi.body import Actuators, Behaviour, Body, BodySense, OpenFloorBody
from oi.commands import BAUD_RATES, DATA_BYTES, STREAM_HEADER, MotorBits, Opcode
from oi.odometry import COUNTS_PER_REV, WHEEL_BASE_MM, WHEEL_DIAMETER_MM, wrap_counts
from oi.packets import (
    BumpsWheelDrops,
    ChargingSources,
    ChargingState,
    LightBumper,
    OIMode,
    PacketId,
    Stasis,
    WheelOvercurrents,
)

TICK_NS = 15_000_000  # sensors update and streams send every 15 ms (spec p.21)
SLEEP_AFTER_S = 300.0  # Passive sleeps after 5 minutes of inactivity (spec p.4, p.7)
COUNTS_PER_MM = COUNTS_PER_REV / (math.pi * WHEEL_DIAMETER_MM)
ROBOT_RADIUS_MM = 348.5 / 2.0  # bumper diameter from the spec's drawing (p.5)
MAX_OUTPUT_BYTES = 64 * 1024  # a full UART FIFO: later bytes are lost, never buffered forever
LIGHT_BUMP_THRESHOLD = 100  # signal at which packet 45 reports an obstacle (not in the spec)
BUTTON_HOLD_S = 1.0 / 6.0  # Buttons (165) presses auto-release (spec p.21)

# Current draw (mA).  With brushes and vacuum at full and the wheels at cleaning speed the
# total is ~1.2 A, so the 2068 mAh pack lasts ~1.7 h of cleaning.
ELECTRONICS_MA = 160.0
ELECTRONICS_OFF_MA = 60.0  # OI off: the main board still runs
SLEEP_MA = 8.0
WHEEL_BASE_MA = 60.0  # per moving wheel
WHEEL_MA_PER_MM_S = 0.5
MAIN_BRUSH_MA = 330.0  # at full PWM
SIDE_BRUSH_MA = 80.0
VACUUM_MA = 320.0

# The stm32 3.7.7 banner as a Create 2 printed it (pycreate2 #12).  A soft reset starts with
# one byte of line noise, kept because real drivers must survive it.
BOOT_BANNER = (
    b"Soft reset!\r\n\xfeRoomba by iRobot!\r\nstm32\r\n2018-07-19-1005-L   \r\n"
    b"battery-current-zero 253\r\n\r\n2018-07-19-1005-L   \r\n"
    b"r3-robot/tags/release-stm32-3.7.7:6913 CLEAN\r\n\r\n"
    b"bootloader id: 3163 C50C 8031 6880 \r\nassembly: 3.5-lite-batt\r\nrevision: 8\r\n"
    b"flash version: 10\r\nflash info crc passed: 1\r\n\r\nbattery-current-zero 254\r\n"
    b"initial-lithium-battery-capacity: set to 2068 mAH\r\n"
    b"initial-lithium-battery-level: set to 1902 mAH\r\nbbox vars restored!\r\n"
)

_ACTUATOR_OPCODES = frozenset(
    {
        Opcode.DRIVE,
        Opcode.MOTORS,
        Opcode.LEDS,
        Opcode.PLAY,
        Opcode.PWM_MOTORS,
        Opcode.DRIVE_DIRECT,
        Opcode.DRIVE_PWM,
        Opcode.SCHEDULING_LEDS,
        Opcode.DIGIT_LEDS_RAW,
        Opcode.DIGIT_LEDS_ASCII,
    }
)
_CLEANING = (Behaviour.CLEAN, Behaviour.SPOT, Behaviour.MAX)
_STRAIGHT = frozenset({-32768, 32767})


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


def _i16(hi: int, lo: int) -> int:
    v = (hi << 8) | lo
    return v - 0x10000 if v & 0x8000 else v


def _i8(b: int) -> int:
    return b - 0x100 if b & 0x80 else b


@dataclass(frozen=True)
class Song:
    """A stored song: (MIDI note, duration in 1/64 s) pairs."""

    notes: tuple[tuple[int, int], ...]

    @property
    def duration_s(self) -> float:
        return sum(d for _, d in self.notes) / 64.0


class VirtualCreate2:
    """A Create 2 as the spec describes it, bytes in and bytes out."""

    def __init__(
        self,
        body: Body | None = None,
        *,
        seed: int = 0,
        battery_capacity_mah: float = CAPACITY_MAH,
        battery_charge_mah: float = INITIAL_CHARGE_MAH,
        mode_report_offset: int = 0,
        charging_text: bool = False,
    ) -> None:
        if mode_report_offset not in (0, 1):
            raise ValueError(f"mode_report_offset must be 0 or 1, got {mode_report_offset!r}")
        self.body: Body = body if body is not None else OpenFloorBody()
        self._rng = random.Random(seed)
        self.battery = Battery(battery_capacity_mah, battery_charge_mah, rng=self._rng)
        # Emulates the 6xx firmware that streams mode + 1 (OI note 4).
        self.mode_report_offset = mode_report_offset
        # Print "bat: ..." status lines while charging in Passive, as docked robots do.
        self.charging_text = charging_text
        self._now_ns = 0
        self._next_tick_ns = TICK_NS
        self._rx = bytearray()
        self._out = bytearray()
        self.rejected_commands = 0
        self.dropped_output_bytes = 0
        self.internal_charger = False  # a wall plug in the robot's own socket
        self._asleep = False
        self._snap = [0] * _CONST + list(range(256))
        self._power_on()

    # --- state that tests and the simulator may read -----------------------------------------

    @property
    def mode(self) -> OIMode:
        return self._mode

    @property
    def asleep(self) -> bool:
        return self._asleep

    @property
    def behaviour(self) -> Behaviour:
        return self._act.behaviour

    @property
    def actuators(self) -> Actuators:
        """A copy of what the device asks of the body."""
        return replace(self._act)

    @property
    def time(self) -> float:
        """Seconds of device time since power-on."""
        return self._now_ns / 1e9

    @property
    def stream_ids(self) -> tuple[int, ...]:
        return self._stream_ids

    @property
    def stream_paused(self) -> bool:
        return self._stream_paused

    @property
    def baud(self) -> int:
        return self._baud

    @property
    def battery_charge_mah(self) -> float:
        return self.battery.charge_mah

    @property
    def battery_capacity_mah(self) -> float:
        return self.battery.capacity_mah

    @property
    def battery_current_ma(self) -> float:
        return self.battery.current_ma

    @property
    def charging_state(self) -> ChargingState:
        return self.battery.charging_state

    @property
    def charging(self) -> bool:
        return self.battery.current_ma > 0.0

    @property
    def encoder_counts(self) -> tuple[int, int]:
        """Left and right as the robot reports them (signed 16-bit, wrapped)."""
        return wrap_counts(math.floor(self._enc_left)), wrap_counts(math.floor(self._enc_right))

    @property
    def leds(self) -> tuple[int, int, int]:
        return self._leds

    # --- the three sans-I/O entry points ------------------------------------------------------

    def receive(self, data: bytes | bytearray | memoryview) -> None:
        """Consume host bytes; complete commands take effect at once, partial ones wait."""
        if self._asleep:
            return  # a sleeping robot hears nothing (OI note 1)
        self._rx += data
        while self._rx:
            try:
                op = Opcode(self._rx[0])
            except ValueError:
                # Not an opcode (removed ones such as Script included): one byte, ignored.
                del self._rx[0]
                self.rejected_commands += 1
                continue
            need = self._data_bytes(op)
            if need is None or len(self._rx) < 1 + need:
                return
            args = bytes(self._rx[1 : 1 + need])
            del self._rx[: 1 + need]
            self._execute(op, args)

    def step(self, dt: float) -> None:
        """Advance ``dt`` seconds: the body, the battery, the sleep timer and the stream."""
        if not (math.isfinite(dt) and 0.0 <= dt <= 86400.0):
            raise ValueError(f"dt must be in 0..86400 s, got {dt!r}")
        remaining = round(dt * 1e9)
        while remaining > 0:
            h = min(remaining, self._next_tick_ns - self._now_ns)
            self._advance(h / 1e9)
            self._now_ns += h
            remaining -= h
            if self._now_ns >= self._next_tick_ns:
                self._next_tick_ns += TICK_NS
                self._tick()

    def output(self) -> bytes:
        """Drain the bytes the device has sent since the last call."""
        out = bytes(self._out)
        self._out.clear()
        return out

    # --- hardware events that do not arrive as bytes ------------------------------------------

    def pulse_brc(self) -> None:
        """Pulse the BRC pin low: resets the sleep timer; wakes a sleeping robot in Off."""
        if self._asleep:
            self._asleep = False
            self._reset_oi()
        self._idle_s = 0.0

    def press_buttons(self, bits: int) -> None:
        """Press buttons (packet 18 layout) for 1/6 s, as the Buttons opcode does."""
        if not 0 <= bits <= 255:
            raise ValueError(f"bits must be in 0..255, got {bits!r}")
        self._buttons = bits
        self._buttons_until_ns = self._now_ns + round(BUTTON_HOLD_S * 1e9)
        b = packets.Buttons(bits)
        if b & packets.Buttons.CLEAN:
            self._start_behaviour(Behaviour.CLEAN)
        elif b & packets.Buttons.SPOT:
            self._start_behaviour(Behaviour.SPOT)
        elif b & packets.Buttons.DOCK:
            self._start_behaviour(Behaviour.SEEK_DOCK)

    # --- internals: power and modes -----------------------------------------------------------

    def _power_on(self) -> None:
        self._enc_left = 0.0
        self._enc_right = 0.0
        self._asleep = False
        self._reset_oi()

    def _reset_oi(self) -> None:
        """The OI as after power-on: Off, no stream, nothing requested."""
        self._mode = OIMode.OFF
        self._act = Actuators()
        self._rx.clear()
        self._stream_ids: tuple[int, ...] = ()
        self._stream_paused = False
        self._baud = 115200
        self._requested = (0, 0, 0, 0)  # velocity, radius, right, left
        self._leds = (0, 0, 0)
        self._songs: dict[int, Song] = {}
        self._song_number = 0
        self._song_until_ns = 0
        self._buttons = 0
        self._buttons_until_ns = 0
        self._idle_s = 0.0
        self._dist_mm = 0.0
        self._angle_deg = 0.0
        self._charging_text_s = 0.0
        self._last_left_mm = self.body.sense().left_mm
        self._last_right_mm = self.body.sense().right_mm

    def _stop_motion(self) -> None:
        self._act = Actuators()

    def _to_passive(self) -> None:
        self._mode = OIMode.PASSIVE
        self._stop_motion()

    def _start_behaviour(self, which: Behaviour) -> None:
        self._mode = OIMode.PASSIVE
        current = self._act.behaviour
        self._stop_motion()
        # Clean, Spot and Max pause a cycle in progress instead of starting one (OI note 27).
        if which in _CLEANING and current != Behaviour.NONE:
            return
        self._act.behaviour = which
        if which in _CLEANING:
            self._act.main_brush = self._act.side_brush = self._act.vacuum = 127

    # --- internals: command execution ---------------------------------------------------------

    def _data_bytes(self, op: Opcode) -> int | None:
        fixed = DATA_BYTES[op]
        if fixed is not None:
            return fixed
        if len(self._rx) < 2:
            return None
        if op == Opcode.SONG:
            if len(self._rx) < 3:
                return None
            return 2 + 2 * self._rx[2]
        return 1 + self._rx[1]  # Stream, Query List

    def _execute(self, op: Opcode, a: bytes) -> None:
        if op == Opcode.RESET:
            # As if the battery were pulled and put back: encoders restart at zero too.
            self._power_on()
            self._emit(BOOT_BANNER)
            return
        if self._mode == OIMode.OFF:
            if op == Opcode.START:
                self._mode = OIMode.PASSIVE
                self._idle_s = 0.0
            return  # Off listens only for Start (and Reset)
        self._idle_s = 0.0
        if op in _ACTUATOR_OPCODES and self._mode == OIMode.PASSIVE:
            return  # Passive does not accept actuator commands (OI note 3)
        handler = _HANDLERS.get(op)
        if handler is not None:
            handler(self, a)

    def _reject(self) -> None:
        self.rejected_commands += 1

    def _op_start(self, a: bytes) -> None:
        self._to_passive()

    def _op_baud(self, a: bytes) -> None:
        if a[0] not in BAUD_RATES:
            self._reject()
            return
        self._baud = BAUD_RATES[a[0]]

    def _op_safe(self, a: bytes) -> None:
        self._stop_motion()
        self.battery.interrupt()
        self._mode = OIMode.SAFE
        self._leds = (0, 0, 0)  # Safe turns off all LEDs (spec p.10)

    def _op_full(self, a: bytes) -> None:
        self._stop_motion()
        self.battery.interrupt()
        self._mode = OIMode.FULL

    def _op_power(self, a: bytes) -> None:
        self._to_passive()

    def _op_spot(self, a: bytes) -> None:
        self._start_behaviour(Behaviour.SPOT)

    def _op_clean(self, a: bytes) -> None:
        self._start_behaviour(Behaviour.CLEAN)

    def _op_max(self, a: bytes) -> None:
        self._start_behaviour(Behaviour.MAX)

    def _op_seek_dock(self, a: bytes) -> None:
        self._start_behaviour(Behaviour.SEEK_DOCK)

    def _op_stop(self, a: bytes) -> None:
        self._reset_oi_keep_hardware()

    def _reset_oi_keep_hardware(self) -> None:
        songs = self._songs
        self._reset_oi()
        self._songs = songs  # Stop ends the OI session; stored songs survive until Reset

    def _set_wheels(self, left: float, right: float) -> None:
        self._act.behaviour = Behaviour.NONE
        self._act.left_mm_s, self._act.right_mm_s = float(left), float(right)

    def _op_drive(self, a: bytes) -> None:
        v, r = _i16(a[0], a[1]), _i16(a[2], a[3])
        if not -500 <= v <= 500 or not (r in _STRAIGHT or -2000 <= r <= 2000):
            self._reject()
            return
        half = WHEEL_BASE_MM / 2.0
        if r in _STRAIGHT:
            left = right = float(v)
        elif r in (0, 1):
            # +1 spins counter-clockwise in place; 0 has no other meaning, so it does too.
            left, right = -float(v), float(v)
        elif r == -1:
            left, right = float(v), -float(v)
        else:
            left, right = v * (r - half) / r, v * (r + half) / r
        self._requested = (v, r, self._requested[2], self._requested[3])
        self._set_wheels(left, right)

    def _op_drive_direct(self, a: bytes) -> None:
        right, left = _i16(a[0], a[1]), _i16(a[2], a[3])
        if not (-500 <= right <= 500 and -500 <= left <= 500):
            self._reject()
            return
        self._requested = (self._requested[0], self._requested[1], right, left)
        self._set_wheels(left, right)

    def _op_drive_pwm(self, a: bytes) -> None:
        right, left = _i16(a[0], a[1]), _i16(a[2], a[3])
        if not (-255 <= right <= 255 and -255 <= left <= 255):
            self._reject()
            return
        # Unloaded, full PWM runs the wheel at about its 500 mm/s top speed.
        self._set_wheels(left * 500.0 / 255.0, right * 500.0 / 255.0)

    def _op_motors(self, a: bytes) -> None:
        if a[0] > 0x1F:
            self._reject()
            return
        bits = MotorBits(a[0])
        side = 127 if bits & MotorBits.SIDE_BRUSH else 0
        main = 127 if bits & MotorBits.MAIN_BRUSH else 0
        self._act.side_brush = -side if bits & MotorBits.SIDE_BRUSH_CLOCKWISE else side
        self._act.main_brush = -main if bits & MotorBits.MAIN_BRUSH_OUTWARD else main
        self._act.vacuum = 127 if bits & MotorBits.VACUUM else 0

    def _op_pwm_motors(self, a: bytes) -> None:
        main, side, vacuum = _i8(a[0]), _i8(a[1]), a[2]
        if not (-127 <= main <= 127 and -127 <= side <= 127 and vacuum <= 127):
            self._reject()
            return
        self._act.main_brush, self._act.side_brush, self._act.vacuum = main, side, vacuum

    def _op_leds(self, a: bytes) -> None:
        self._leds = (a[0], a[1], a[2])

    def _op_song(self, a: bytes) -> None:
        number, length = a[0], a[1]
        if number > 4 or not 1 <= length <= 16:
            self._reject()
            return
        notes = tuple((a[2 + 2 * i], a[3 + 2 * i]) for i in range(length))
        self._songs[number] = Song(notes)

    def _op_play(self, a: bytes) -> None:
        song = self._songs.get(a[0])
        if song is None:
            self._reject()
            return
        self._song_number = a[0]
        self._song_until_ns = self._now_ns + round(song.duration_s * 1e9)

    def _valid_ids(self, ids: Iterable[int]) -> bool:
        return all(pid in packets.PACKETS for pid in ids)

    def _op_sensors(self, a: bytes) -> None:
        if not self._valid_ids(a):
            self._reject()
            return
        self._emit(self._encode(a, framed=False))

    def _op_query_list(self, a: bytes) -> None:
        ids = a[1:]
        if not self._valid_ids(ids):
            self._reject()
            return
        self._emit(self._encode(ids, framed=False))

    def _op_stream(self, a: bytes) -> None:
        ids = tuple(a[1:])
        # Packet 38 reports the list length, documented 0-108.
        if not self._valid_ids(ids) or len(ids) > 108:
            self._reject()
            return
        self._stream_ids = ids  # [148][0] stops the stream (PyRoombaAdapter relies on it)
        self._stream_paused = False

    def _op_pause_resume(self, a: bytes) -> None:
        if a[0] > 1:
            self._reject()
            return
        self._stream_paused = a[0] == 0

    def _op_buttons(self, a: bytes) -> None:
        self.press_buttons(a[0])

    def _op_ignored(self, a: bytes) -> None:
        """Scheduling and display commands: accepted, nothing the host can read back."""

    # --- internals: time ----------------------------------------------------------------------

    def _advance(self, h: float) -> None:
        act = self._act
        self.body.step(h, act)
        s = self.body.sense()
        self._count_encoders(s)
        if self._mode == OIMode.SAFE and self._safety_tripped(s):
            self._to_passive()
        if s.behaviour_done and act.behaviour != Behaviour.NONE:
            self._stop_motion()
        charger = s.on_home_base or self.internal_charger
        may_charge = self._mode in (OIMode.OFF, OIMode.PASSIVE) or self._asleep
        self.battery.step(h, self._load_ma(s), charger, may_charge)
        if self.battery.empty and self._mode != OIMode.OFF:
            self._reset_oi_keep_hardware()  # brown-out: the OI stops with the motors
        if self._mode == OIMode.PASSIVE and not self._asleep:
            busy = self.charging or act.behaviour != Behaviour.NONE
            self._idle_s = 0.0 if busy else self._idle_s + h
            if self._idle_s >= SLEEP_AFTER_S:
                self._asleep = True
                self._rx.clear()
                self._stop_motion()
        if self.charging_text and self.charging and self._mode == OIMode.PASSIVE:
            self._charging_text_s += h
            if self._charging_text_s >= 60.0:
                self._charging_text_s = 0.0
                self._emit(self._charging_line())

    def _count_encoders(self, s: BodySense) -> None:
        dl = s.left_mm - self._last_left_mm
        dr = s.right_mm - self._last_right_mm
        self._last_left_mm, self._last_right_mm = s.left_mm, s.right_mm
        # Square-wave encoders: the count direction is the commanded one, and a wheel spun
        # with no command counts up (spec p.30-31, OI note 10).
        self._enc_left += abs(dl) * COUNTS_PER_MM * (-1.0 if s.left_mm_s < 0 else 1.0)
        self._enc_right += abs(dr) * COUNTS_PER_MM * (-1.0 if s.right_mm_s < 0 else 1.0)
        self._dist_mm += 0.5 * (dl + dr)
        self._angle_deg += math.degrees((dr - dl) / WHEEL_BASE_MM)

    def _safety_tripped(self, s: BodySense) -> bool:
        if s.wheel_drop_left or s.wheel_drop_right:
            return True
        if s.on_home_base or self.internal_charger:
            return True
        if not (s.cliff_left or s.cliff_front_left or s.cliff_front_right or s.cliff_right):
            return False
        vl, vr = self._act.left_mm_s, self._act.right_mm_s
        v = 0.5 * (vl + vr)
        if v > 0:
            return True
        if v < 0:
            # Backing up only trips on a turn tighter than the robot's own radius.
            if vr == vl:
                return False
            radius = abs(0.5 * WHEEL_BASE_MM * (vr + vl) / (vr - vl))
            return radius < ROBOT_RADIUS_MM
        return False

    def _load_ma(self, s: BodySense) -> float:
        if self._asleep:
            return SLEEP_MA + max(0.0, s.extra_current_ma)
        base = ELECTRONICS_OFF_MA if self._mode == OIMode.OFF else ELECTRONICS_MA
        vacuum = VACUUM_MA * self._act.vacuum / 127.0
        return base + sum(self._motor_currents(s)) + vacuum + max(0.0, s.extra_current_ma)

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

    def _tick(self) -> None:
        if self._buttons and self._now_ns >= self._buttons_until_ns:
            self._buttons = 0
        if (
            self._stream_ids
            and not self._stream_paused
            and not self._asleep
            and self._mode != OIMode.OFF
        ):
            self._emit(self._encode(self._stream_ids, framed=True))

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

    def _charging_line(self) -> bytes:
        voltage, current, temperature, charge = self.battery.reading()
        minutes, seconds = divmod(int(self.time), 60)
        return (
            f"bat:   min {minutes} sec {seconds} mV {voltage} mA {current} "
            f"tenths-deg-C {temperature * 10} mAH {charge} state "
            f"{int(self.battery.charging_state)}\r\n"
        ).encode("ascii")

    def _emit(self, data: bytes) -> None:
        room = MAX_OUTPUT_BYTES - len(self._out)
        if len(data) > room:
            self.dropped_output_bytes += len(data)
            return
        self._out += data


_HANDLERS = {
    Opcode.START: VirtualCreate2._op_start,
    Opcode.BAUD: VirtualCreate2._op_baud,
    Opcode.CONTROL: VirtualCreate2._op_safe,
    Opcode.SAFE: VirtualCreate2._op_safe,
    Opcode.FULL: VirtualCreate2._op_full,
    Opcode.POWER: VirtualCreate2._op_power,
    Opcode.SPOT: VirtualCreate2._op_spot,
    Opcode.CLEAN: VirtualCreate2._op_clean,
    Opcode.MAX: VirtualCreate2._op_max,
    Opcode.DRIVE: VirtualCreate2._op_drive,
    Opcode.MOTORS: VirtualCreate2._op_motors,
    Opcode.LEDS: VirtualCreate2._op_leds,
    Opcode.SONG: VirtualCreate2._op_song,
    Opcode.PLAY: VirtualCreate2._op_play,
    Opcode.SENSORS: VirtualCreate2._op_sensors,
    Opcode.SEEK_DOCK: VirtualCreate2._op_seek_dock,
    Opcode.PWM_MOTORS: VirtualCreate2._op_pwm_motors,
    Opcode.DRIVE_DIRECT: VirtualCreate2._op_drive_direct,
    Opcode.DRIVE_PWM: VirtualCreate2._op_drive_pwm,
    Opcode.STREAM: VirtualCreate2._op_stream,
    Opcode.QUERY_LIST: VirtualCreate2._op_query_list,
    Opcode.PAUSE_RESUME_STREAM: VirtualCreate2._op_pause_resume,
    Opcode.SCHEDULING_LEDS: VirtualCreate2._op_ignored,
    Opcode.DIGIT_LEDS_RAW: VirtualCreate2._op_ignored,
    Opcode.DIGIT_LEDS_ASCII: VirtualCreate2._op_ignored,
    Opcode.BUTTONS: VirtualCreate2._op_buttons,
    Opcode.SCHEDULE: VirtualCreate2._op_ignored,
    Opcode.SET_DAY_TIME: VirtualCreate2._op_ignored,
    Opcode.STOP: VirtualCreate2._op_stop,
}
