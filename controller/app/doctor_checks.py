"""Defines what every bring-up check shares -- statuses, check names, results, options -- and
opens a port, turning a failure into a line that says what to do.

Used by :mod:`controller.app.doctor_oi`, :mod:`controller.app.doctor_laser` and the run over a
fleet in :mod:`controller.app.doctor`.
"""

from __future__ import annotations

import asyncio
import errno
import math
import os
import socket
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import serial

from oi.link import Link, LinkError, open_link


class Status(StrEnum):
    """How a check came out; only FAIL makes the run fail."""

    PASS = "pass"
    WARN = "warn"
    FAIL = "fail"
    SKIP = "skip"  # not run: not asked for, not applicable, or an earlier check failed


class Check(StrEnum):
    """Every check, in the order they run."""

    OI_PORT = "oi-port"
    LATENCY = "latency"
    FIRMWARE = "firmware"
    STREAM = "stream"
    BATTERY = "battery"
    SENSORS = "sensors"
    DOCK = "dock"
    MODES = "modes"
    MOVE = "move"
    LASER_PORT = "laser-port"
    LASER_VV = "laser-vv"
    LASER_PP = "laser-pp"
    LASER_II = "laser-ii"
    LASER_STREAM = "laser-stream"


#: A measured value attached to a result (counts, milliseconds, names).
Value = int | float | str | bool | None


@dataclass(frozen=True)
class CheckResult:
    """One check of one robot: what was seen (``summary``) and, unless it passed, what to do."""

    robot: str
    check: Check
    status: Status
    summary: str
    fix: str = ""
    values: dict[str, Value] = field(default_factory=dict)

    def line(self, name_width: int = 0) -> str:
        tail = f" — {self.fix}" if self.fix and self.status is not Status.PASS else ""
        return (
            f"{self.robot:<{name_width}}  {self.status.value:<4}  {self.check.value:<12}  "
            f"{self.summary}{tail}"
        )

    def as_json(self) -> dict[str, object]:
        return {
            "robot": self.robot,
            "check": self.check.value,
            "status": self.status.value,
            "summary": self.summary,
            "fix": self.fix,
            "values": {k: _json_value(v) for k, v in self.values.items()},
        }


def _json_value(v: Value) -> Value:
    # NaN and infinity are not JSON: a value not measured is null.
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


#: Called with each result as soon as it is known (the CLI prints it at once).
Report = Callable[[CheckResult], None]
#: How a robot's checks record one result: ``emit(check, status, summary, fix="", **values)``.
Emit = Callable[..., None]


@dataclass(frozen=True)
class DoctorOptions:
    """What the run may do and how long it measures."""

    move: bool = False  # drive 2 cm and back, verifying the encoders
    reset: bool = False  # send Reset (7) to read the boot banner: reboots the robot
    measure_s: float = 1.5  # how long the OI stream and the laser stream are timed
    open_timeout_s: float = 3.0  # to open a port (a socket to an unreachable host hangs)
    reply_timeout_s: float = 1.0  # for the first stream frame, a mode change, a SCIP reply
    reset_wait_s: float = 8.0  # for the banner after Reset
    dock_below_pct: float = 20.0  # battery below this warns (the config's battery.dock_below_pct)
    sysfs: Path = Path("/sys/bus/usb-serial/devices")  # where FTDI latency timers live

    def __post_init__(self) -> None:
        checks = (
            ("measure_s", self.measure_s, 0.2, 60.0),
            ("open_timeout_s", self.open_timeout_s, 0.05, 60.0),
            ("reply_timeout_s", self.reply_timeout_s, 0.05, 60.0),
            ("reset_wait_s", self.reset_wait_s, 0.1, 60.0),
            ("dock_below_pct", self.dock_below_pct, 0.0, 100.0),
        )
        for name, value, lo, hi in checks:
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{name} must be in {lo}..{hi}, got {value!r}")


@dataclass(frozen=True)
class PortFailure:
    """Why a port did not open, and what to do about it."""

    summary: str
    fix: str


async def open_port(url: str, baud: int, timeout_s: float) -> Link | PortFailure:
    """Open ``url`` as :func:`oi.link.open_link` does (raw 8N1), or say why it did not open."""
    try:
        async with asyncio.timeout(timeout_s):
            return await open_link(url, baud)
    except TimeoutError:
        return PortFailure(f"{url}: no connection in {timeout_s:g} s", _hint(url, None))
    except (OSError, LinkError, ValueError, serial.SerialException) as exc:
        return PortFailure(f"{url}: {_reason(exc)}", _hint(url, exc))


def _reason(exc: BaseException) -> str:
    if isinstance(exc, ConnectionRefusedError):
        return "connection refused"
    if isinstance(exc, socket.gaierror):
        return f"cannot resolve the host ({exc.strerror})"
    code = _errno(exc)
    if code is not None:
        # pyserial's own text repeats the port and the errno twice over.
        return os.strerror(code)
    return str(exc) or type(exc).__name__


def _errno(exc: BaseException) -> int | None:
    code = getattr(exc, "errno", None)
    return code if isinstance(code, int) else None


def _hint(url: str, exc: BaseException | None) -> str:
    """What a person does next, by the kind of port and the kind of failure."""
    scheme = urllib.parse.urlparse(url).scheme if "://" in url else ""
    if scheme in ("socket", "rfc2217"):
        where = urllib.parse.urlparse(url)
        host, port = where.hostname, where.port
        if exc is None:
            return f"is {host} up and reachable from here (network, address, firewall)?"
        if isinstance(exc, socket.gaierror):
            return f"check the host name {host!r} in the config (or use its IP address)"
        if isinstance(exc, ConnectionRefusedError):
            return (
                f"is ser2net running on {host} with a raw bridge on port {port}, "
                "and the robot's computer powered?"
            )
        return f"check the bridge on {host}:{port} (ser2net's log) and the network"
    if scheme:
        return "check the URL in the config (pyserial's syntax, docs/deploy.md §3)"
    code = _errno(exc) if exc is not None else None
    if code == errno.EACCES:
        return "permission denied: add the user to group dialout (then log in again)"
    if code == errno.EBUSY:
        return "the port is busy: stop the service (or ModemManager) that holds it"
    if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
        return (
            "is the cable plugged in and the device powered, and the udev rule for its "
            "name installed (config/99-cleanfleet.rules)?"
        )
    return "is the cable plugged in and the device powered?"
