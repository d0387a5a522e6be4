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

This file holds the device's state, its time and its entry points; its two bases hold the
rest: :class:`~oi.command_interpreter.CommandInterpreter` (what each command does, the modes
and the built-in behaviours) and :class:`~oi.sensor_report.SensorReport` (the packet values
and the bytes of replies and stream frames).
"""

from __future__ import annotations

import math
import random
from dataclasses import replace

from oi.battery import CAPACITY_MAH, INITIAL_CHARGE_MAH, Battery
from oi.body import ROBOT_RADIUS_MM, Actuators, Behaviour, Body, BodySense, OpenFloorBody
from oi.command_interpreter import CommandInterpreter
from oi.commands import Opcode
from oi.odometry import COUNTS_PER_REV, WHEEL_BASE_MM, WHEEL_DIAMETER_MM
from oi.packets import ChargingState, OIMode
from oi.sensor_report import _CONST

TICK_NS = 15_000_000  # sensors update and streams send every 15 ms (spec p.21)
SLEEP_AFTER_S = 300.0  # Passive sleeps after 5 minutes of inactivity (spec p.4, p.7)
COUNTS_PER_MM = COUNTS_PER_REV / (math.pi * WHEEL_DIAMETER_MM)

# Current draw (mA).  With brushes and vacuum at full and the wheels at cleaning speed the
# total is ~1.2 A, so the 2068 mAh pack lasts ~1.7 h of cleaning (the motors' share is in
# oi/sensor_report.py, whose packets report it).
ELECTRONICS_MA = 160.0
ELECTRONICS_OFF_MA = 60.0  # OI off: the main board still runs
SLEEP_MA = 8.0
VACUUM_MA = 320.0


class VirtualCreate2(CommandInterpreter):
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

    def _charging_line(self) -> bytes:
        voltage, current, temperature, charge = self.battery.reading()
        minutes, seconds = divmod(int(self.time), 60)
        return (
            f"bat:   min {minutes} sec {seconds} mV {voltage} mA {current} "
            f"tenths-deg-C {temperature * 10} mAH {charge} state "
            f"{int(self.battery.charging_state)}\r\n"
        ).encode("ascii")
