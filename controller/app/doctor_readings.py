"""Judges what a robot reports -- its battery, every sensor against its documented range, its
dock -- and reads the FTDI latency timer of a local USB serial port.

Pure functions of the stream frames :mod:`controller.app.doctor_oi` collected (and of sysfs
for the latency timer), so each rule is tested on frames built for it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from controller.app.doctor_checks import (
    Check,
    CheckResult,
    DoctorOptions,
    Emit,
    Report,
    Status,
    Value,
)
from controller.runtime.config import RobotConfig
from oi.packets import (
    PACKETS,
    BumpsWheelDrops,
    ChargingSources,
    ChargingState,
    DockBeam,
    PacketId,
    dock_beams,
    members,
)
from oi.stream import Frame

_TTY_USB = re.compile(r"^ttyUSB\d+$")


def report_latency(robot: RobotConfig, options: DoctorOptions, report: Report) -> None:
    """The FTDI latency timer of a local USB serial port, read from sysfs."""

    def result(status: Status, summary: str, fix: str = "", **values: Value) -> None:
        report(CheckResult(robot.name, Check.LATENCY, status, summary, fix, dict(values)))

    if "://" in robot.oi:
        result(
            Status.SKIP,
            "a network bridge: set the FTDI latency timer to 1 ms on the bridge's computer "
            "(config/99-cleanfleet.rules)",
        )
        return
    dev = os.path.basename(os.path.realpath(robot.oi))
    if not _TTY_USB.match(dev):
        result(Status.SKIP, f"{robot.oi} ({dev}) is not a USB serial (ttyUSB) device")
        return
    path = Path(options.sysfs, dev, "latency_timer")
    try:
        ms = int(path.read_text().strip())
    except (OSError, ValueError) as exc:
        result(Status.SKIP, f"{path} not readable ({exc}): not an FTDI adapter?")
        return
    if ms > 1:
        result(
            Status.WARN,
            f"FTDI latency timer of {dev} is {ms} ms",
            f"the adapter holds received bytes up to {ms} ms before sending a USB packet, so "
            "the 15 ms frames arrive late and in bunches; set it to 1 ms "
            f"(config/99-cleanfleet.rules, or: echo 1 | sudo tee {path})",
            latency_ms=ms,
        )
    else:
        result(Status.PASS, f"FTDI latency timer of {dev} is {ms} ms", latency_ms=ms)


def judge_battery(frame: Frame, options: DoctorOptions, result: Emit) -> None:
    charge = frame.get(PacketId.BATTERY_CHARGE, 0)
    capacity = frame.get(PacketId.BATTERY_CAPACITY, 0)
    state_raw = frame.get(PacketId.CHARGING_STATE, 0)
    mv = frame.get(PacketId.VOLTAGE, 0)
    ma = frame.get(PacketId.CURRENT, 0)
    deg = frame.get(PacketId.TEMPERATURE, 0)
    state = state_raw if isinstance(state_raw, ChargingState) else None
    state_name = state.name.lower().replace("_", " ") if state is not None else f"{state_raw}?"
    pct = 100.0 * charge / capacity if capacity > 0 else float("nan")
    values: dict[str, Value] = {
        "charge_mah": charge,
        "capacity_mah": capacity,
        "percent": pct,
        "voltage_mv": mv,
        "current_ma": ma,
        "temperature_c": deg,
        "charging_state": state_name,
    }
    text = (
        f"{charge}/{capacity} mAh ({pct:.0f} %), {mv / 1000:.2f} V, {ma} mA, {deg} °C, {state_name}"
    )
    if capacity <= 0:
        result(
            Check.BATTERY,
            Status.FAIL,
            f"{text}: no battery capacity reported",
            "reseat the battery; a robot that reports no capacity has no usable charge figure",
            **values,
        )
    elif state is None or state is ChargingState.CHARGING_FAULT:
        result(
            Check.BATTERY,
            Status.FAIL,
            f"{text}: charging fault",
            "take the robot off the dock, reseat the battery, check the dock's power supply",
            **values,
        )
    elif charge > 1.05 * capacity:
        result(
            Check.BATTERY,
            Status.WARN,
            f"{text}: charge above capacity",
            "the gauge is confused: let the robot charge fully on its dock once",
            **values,
        )
    elif pct < options.dock_below_pct:
        result(
            Check.BATTERY,
            Status.WARN,
            f"{text}: below the fleet's dock threshold of {options.dock_below_pct:g} %",
            "charge it on its dock before a mission",
            **values,
        )
    elif deg >= 50:
        result(
            Check.BATTERY,
            Status.WARN,
            f"{text}: hot",
            "let it cool before a mission; check for a stalled motor",
            **values,
        )
    else:
        result(Check.BATTERY, Status.PASS, text, **values)


def _ranged(frame: Frame) -> list[int]:
    """The frame's packets whose value has a documented range (enumerations may hold unknown
    values, OI note 4; the mode and charging checks read those)."""
    return [pid for pid in frame if PACKETS[pid].kind in ("scalar", "flags")]


CLIFFS = (
    (PacketId.CLIFF_LEFT, "cliff left"),
    (PacketId.CLIFF_FRONT_LEFT, "cliff front left"),
    (PacketId.CLIFF_FRONT_RIGHT, "cliff front right"),
    (PacketId.CLIFF_RIGHT, "cliff right"),
)


def judge_sensors(frames: list[Frame], result: Emit) -> None:
    """Every streamed value in its documented range (oi/packets.py); contacts at rest."""
    out_of_range: dict[int, tuple[int, int]] = {}  # pid -> (frames, an example value)
    for f in frames:
        for pid in _ranged(f):
            v = int(f[pid])
            row = PACKETS[pid]
            if not row.min <= v <= row.max:
                n, _ = out_of_range.get(pid, (0, v))
                out_of_range[pid] = (n + 1, v)
    flat = {m for pid in frames[0] for m in members(pid)} if frames else set()
    if out_of_range:
        worst = ", ".join(
            f"{PACKETS[pid].name} = {v} (range {PACKETS[pid].min}..{PACKETS[pid].max}) in "
            f"{n} frames"
            for pid, (n, v) in sorted(out_of_range.items())
        )
        result(
            Check.SENSORS,
            Status.FAIL,
            f"{len(out_of_range)} of {len(flat)} sensors out of their range: {worst}",
            "a sensor or the robot's main board is faulty, or the firmware is not a Create 2's",
            out_of_range=len(out_of_range),
        )
        return
    last = frames[-1]
    active = [name for pid, name in CLIFFS if last.get(pid, 0)]
    bumps = BumpsWheelDrops(last.get(PacketId.BUMPS_WHEEL_DROPS, 0))
    if bumps & BumpsWheelDrops.BUMP_LEFT:
        active.append("bump left")
    if bumps & BumpsWheelDrops.BUMP_RIGHT:
        active.append("bump right")
    if bumps & (BumpsWheelDrops.WHEEL_DROP_LEFT | BumpsWheelDrops.WHEEL_DROP_RIGHT):
        active.append("wheel drop")
    if last.get(PacketId.WHEEL_OVERCURRENTS, 0):
        active.append("motor overcurrent")
    if active:
        result(
            Check.SENSORS,
            Status.WARN,
            f"{len(flat)} sensors in range, but at rest the robot reports: {', '.join(active)}",
            "a cliff at rest is an edge, a lifted robot or a dirty cliff sensor (wipe the four "
            "under the bumper); a bump at rest is a stuck bumper; a wheel drop is a lifted "
            "robot; Safe mode will not drive with any of them",
            active=", ".join(active),
        )
        return
    result(
        Check.SENSORS,
        Status.PASS,
        f"{len(flat)} sensors in their documented range over {len(frames)} frames",
        sensors=len(flat),
    )


def judge_dock(frames: list[Frame], result: Emit) -> bool:
    """Whether the robot is on its powered dock; a robot away from it is reported, not failed."""
    last = frames[-1]
    sources = ChargingSources(last.get(PacketId.CHARGING_SOURCES, 0))
    beams = DockBeam(0)
    for f in frames:
        b = dock_beams(int(f.get(PacketId.IR_OMNI, 0)))
        if b is not None:
            beams |= b
    beam_text = "|".join(str(b.name).lower() for b in DockBeam if b in beams) if beams else "none"
    values: dict[str, Value] = {
        "home_base": bool(sources & ChargingSources.HOME_BASE),
        "internal_charger": bool(sources & ChargingSources.INTERNAL_CHARGER),
        "beams": beam_text,
    }
    if sources & ChargingSources.HOME_BASE:
        result(
            Check.DOCK, Status.PASS, f"on its dock (home base powered), beams {beam_text}", **values
        )
        return True
    if sources & ChargingSources.INTERNAL_CHARGER:
        result(
            Check.DOCK,
            Status.WARN,
            "on the wall charger, not the dock",
            "unplug it: the fleet undocks and docks by itself",
            **values,
        )
        return True
    if beams:
        result(Check.DOCK, Status.PASS, f"off its dock, dock beams seen: {beam_text}", **values)
        return False
    result(
        Check.DOCK,
        Status.WARN,
        "off its dock and no dock beam seen",
        "fine if it is away on purpose; else is the dock powered (its light on) and in view?",
        **values,
    )
    return False
