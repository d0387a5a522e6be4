"""Carries out host commands on the virtual Create 2 with modes, behaviours and one handler per
opcode.

:class:`CommandInterpreter` is the part of :class:`~oi.virtual_create2.VirtualCreate2` that
executes complete commands (framed by their data-byte counts in
:meth:`~oi.virtual_create2.VirtualCreate2.receive`): the mode transitions, the actuator
commands Passive ignores, the built-in behaviours (Clean, Spot, Max, Seek Dock) and the
Buttons opcode.  Out-of-range arguments are rejected and counted.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from oi import packets
from oi.body import Actuators, Behaviour
from oi.commands import BAUD_RATES, DATA_BYTES, MotorBits, Opcode
from oi.odometry import WHEEL_BASE_MM
from oi.packets import OIMode
from oi.sensor_report import SensorReport

BUTTON_HOLD_S = 1.0 / 6.0  # Buttons (165) presses auto-release (spec p.21)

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


class CommandInterpreter(SensorReport):
    """Commands of a virtual Create 2 (a base of :class:`~oi.virtual_create2.VirtualCreate2`)."""

    _rx: bytearray
    rejected_commands: int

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
        self._stream_ids = ()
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


_HANDLERS = {
    Opcode.START: CommandInterpreter._op_start,
    Opcode.BAUD: CommandInterpreter._op_baud,
    Opcode.CONTROL: CommandInterpreter._op_safe,
    Opcode.SAFE: CommandInterpreter._op_safe,
    Opcode.FULL: CommandInterpreter._op_full,
    Opcode.POWER: CommandInterpreter._op_power,
    Opcode.SPOT: CommandInterpreter._op_spot,
    Opcode.CLEAN: CommandInterpreter._op_clean,
    Opcode.MAX: CommandInterpreter._op_max,
    Opcode.DRIVE: CommandInterpreter._op_drive,
    Opcode.MOTORS: CommandInterpreter._op_motors,
    Opcode.LEDS: CommandInterpreter._op_leds,
    Opcode.SONG: CommandInterpreter._op_song,
    Opcode.PLAY: CommandInterpreter._op_play,
    Opcode.SENSORS: CommandInterpreter._op_sensors,
    Opcode.SEEK_DOCK: CommandInterpreter._op_seek_dock,
    Opcode.PWM_MOTORS: CommandInterpreter._op_pwm_motors,
    Opcode.DRIVE_DIRECT: CommandInterpreter._op_drive_direct,
    Opcode.DRIVE_PWM: CommandInterpreter._op_drive_pwm,
    Opcode.STREAM: CommandInterpreter._op_stream,
    Opcode.QUERY_LIST: CommandInterpreter._op_query_list,
    Opcode.PAUSE_RESUME_STREAM: CommandInterpreter._op_pause_resume,
    Opcode.SCHEDULING_LEDS: CommandInterpreter._op_ignored,
    Opcode.DIGIT_LEDS_RAW: CommandInterpreter._op_ignored,
    Opcode.DIGIT_LEDS_ASCII: CommandInterpreter._op_ignored,
    Opcode.BUTTONS: CommandInterpreter._op_buttons,
    Opcode.SCHEDULE: CommandInterpreter._op_ignored,
    Opcode.SET_DAY_TIME: CommandInterpreter._op_ignored,
    Opcode.STOP: CommandInterpreter._op_stop,
}
