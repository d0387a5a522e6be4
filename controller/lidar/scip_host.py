"""Implements the host side of Hokuyo SCIP 2.0 as :class:`ScipClient` and its events.

Sans-I/O: request builders return bytes, :meth:`ScipClient.feed` turns reply bytes into
typed events; nothing here reads a port or a clock.  The wire format is
:mod:`controller.lidar.scip`; section numbers refer to ``docs/scip-notes.md``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controller.lidar.scip import (
    LF,
    MAX_STEP_FIELD,
    MAX_TAG,
    STATUS_DATA,
    STATUS_OK,
    TAG_RE,
    check_block,
    check_range,
    checksum,
    decode,
    decode_int,
    describe_status,
    info_line_ok,
)

# --------------------------------------------------------------------------- events (host side)


@dataclass(frozen=True)
class StatusReply:
    """A reply carrying only a status (BM, QT, RS, TM0/2, MD ack, any error)."""

    command: str
    status: str
    echo: str

    @property
    def ok(self) -> bool:
        return self.status in (STATUS_OK, STATUS_DATA)

    @property
    def meaning(self) -> str:
        return describe_status(self.command, self.status)


@dataclass(frozen=True)
class VersionInfo:
    """VV: VEND, PROD, FIRM, PROT, SERI."""

    fields: dict[str, str]
    echo: str = "VV"


@dataclass(frozen=True)
class Parameters:
    """PP: MODL, DMIN, DMAX, ARES, AMIN, AMAX, AFRT, SCAN (§7)."""

    fields: dict[str, str]
    echo: str = "PP"

    def _int(self, key: str) -> int:
        return int(self.fields[key])

    @property
    def model(self) -> str:
        return self.fields.get("MODL", "")

    @property
    def dmin_mm(self) -> int:
        return self._int("DMIN")

    @property
    def dmax_mm(self) -> int:
        return self._int("DMAX")

    @property
    def ares(self) -> int:
        return self._int("ARES")

    @property
    def amin(self) -> int:
        return self._int("AMIN")

    @property
    def amax(self) -> int:
        return self._int("AMAX")

    @property
    def afrt(self) -> int:
        return self._int("AFRT")

    @property
    def scan_rpm(self) -> int:
        return self._int("SCAN")

    def step_angle(self, step: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Radians, CCW, 0 ahead: ``(step − AFRT) · 2π / ARES`` (§7)."""
        return (np.asarray(step, dtype=np.float64) - self.afrt) * (2.0 * np.pi / self.ares)


@dataclass(frozen=True)
class StatusInfo:
    """II: MODL, LASR, SCSP, MESM, SBPS, TIME, STAT."""

    fields: dict[str, str]
    echo: str = "II"


@dataclass(frozen=True)
class TimeReply:
    """TM1: the sensor's 24-bit millisecond timer."""

    timestamp_ms: int
    echo: str = "TM1"


@dataclass(frozen=True)
class ScanReply:
    """One scan (GD/GS, or an MD/MS block).  ``ranges_mm`` holds raw values: < 20 are error codes."""

    command: str
    timestamp_ms: int
    first: int
    last: int
    cluster: int
    ranges_mm: npt.NDArray[np.int64]
    remaining: int | None = None  # MD/MS: scans still to come (0 also for "forever")
    status: str = STATUS_OK
    echo: str = ""

    def steps(self) -> npt.NDArray[np.int64]:
        """Centre step of each value: ``first + i·cluster`` (§7)."""
        return self.first + np.arange(self.ranges_mm.size, dtype=np.int64) * max(1, self.cluster)


@dataclass(frozen=True)
class ScanError:
    """A scan reply that failed its checks (checksum, length); counted, never raised."""

    command: str
    reason: str
    echo: str


@dataclass(frozen=True)
class ReplyError:
    """A non-scan reply that failed its checks (bad status sum, bad info line)."""

    command: str
    reason: str
    echo: str


@dataclass(frozen=True)
class Resync:
    """Bytes that belonged to no reply were skipped."""

    skipped: int


Event = (
    StatusReply
    | VersionInfo
    | Parameters
    | StatusInfo
    | TimeReply
    | ScanReply
    | ScanError
    | ReplyError
    | Resync
)


# --------------------------------------------------------------------------- host side


def _tag_suffix(tag: str | None) -> bytes:
    if tag is None:
        return b""
    t = tag.encode("ascii", errors="replace")
    if len(t) > MAX_TAG or not TAG_RE.fullmatch(t):
        raise ValueError(f"tag must be 0..16 chars of letters, digits, ' ._+@', got {tag!r}")
    return b";" + t


_SCAN_ECHO = re.compile(
    rb"(?P<cmd>MD|MS)(?P<first>\d{4})(?P<last>\d{4})(?P<cl>\d{2})(?P<iv>\d)(?P<n>\d{2})"
    rb"(?:;[A-Za-z0-9 ._+@]{0,16})?$"
    rb"|(?P<gcmd>GD|GS)(?P<gfirst>\d{4})(?P<glast>\d{4})(?P<gcl>\d{2})(?:;[A-Za-z0-9 ._+@]{0,16})?$"
)
_SIMPLE_ECHO = re.compile(
    rb"(?:VV|PP|II|BM|QT|RS|TM[0-9]|SCIP2\.0|SS\d{6}|CR\d{2}|HS\d)(?:;[A-Za-z0-9 ._+@]{0,16})?$"
)
_PRINTABLE = re.compile(rb"[\x20-\x7e]+")


class ScipClient:
    """Host side of SCIP 2.0: request builders return bytes to send; ``feed`` turns replies into events.

    Parsing needs no memory of what was sent: every reply's echo says what it answers.
    Damaged input never raises: checksum failures become :class:`ScanError`/:class:`ReplyError`,
    bytes that fit no reply are skipped up to the next empty line and reported as
    :class:`Resync`.  The receive buffer is bounded by ``max_buffer``.
    """

    def __init__(self, max_buffer: int = 16384) -> None:
        if max_buffer < 4096:
            raise ValueError(f"max_buffer must be >= 4096 (one full scan), got {max_buffer!r}")
        self.max_buffer = max_buffer
        self._buf = bytearray()
        self.replies = 0
        self.scans = 0
        self.checksum_errors = 0
        self.reply_errors = 0
        self.resyncs = 0
        self.skipped_bytes = 0

    # -- requests ---------------------------------------------------------------------------
    def scip2(self) -> bytes:
        """Switch a SCIP 1.1 sensor to SCIP 2.0 (a sensor already there answers 0E)."""
        return b"SCIP2.0\n"

    def request_version(self, tag: str | None = None) -> bytes:
        return b"VV" + _tag_suffix(tag) + LF

    def request_parameters(self, tag: str | None = None) -> bytes:
        return b"PP" + _tag_suffix(tag) + LF

    def request_status(self, tag: str | None = None) -> bytes:
        return b"II" + _tag_suffix(tag) + LF

    def laser_on(self, tag: str | None = None) -> bytes:
        return b"BM" + _tag_suffix(tag) + LF

    def quit(self, tag: str | None = None) -> bytes:
        """QT: laser off, stops any MD/MS stream."""
        return b"QT" + _tag_suffix(tag) + LF

    def reset(self, tag: str | None = None) -> bytes:
        """RS: laser off, defaults restored, timer reset."""
        return b"RS" + _tag_suffix(tag) + LF

    def time_mode(self, code: int, tag: str | None = None) -> bytes:
        """TM0 (adjust mode on), TM1 (read timer), TM2 (adjust mode off)."""
        check_range("code", code, 0, 2)
        return b"TM%d" % code + _tag_suffix(tag) + LF

    def start_md(
        self,
        first: int,
        last: int,
        cluster: int = 1,
        scan_interval: int = 0,
        count: int = 0,
        *,
        encoding: int = 3,
        tag: str | None = None,
    ) -> bytes:
        """MD (3-char) or MS (2-char): stream ``count`` scans (0 = until QT), skipping ``scan_interval``."""
        self._check_steps(first, last, cluster)
        check_range("scan_interval", scan_interval, 0, 9)
        check_range("count", count, 0, 99)
        cmd = self._scan_command(b"MD", b"MS", encoding)
        return (
            cmd
            + b"%04d%04d%02d%01d%02d" % (first, last, cluster, scan_interval, count)
            + _tag_suffix(tag)
            + LF
        )

    def get_scan_gd(
        self, first: int, last: int, cluster: int = 1, *, encoding: int = 3, tag: str | None = None
    ) -> bytes:
        """GD (3-char) or GS (2-char): the latest scan once; the laser must be on."""
        self._check_steps(first, last, cluster)
        cmd = self._scan_command(b"GD", b"GS", encoding)
        return cmd + b"%04d%04d%02d" % (first, last, cluster) + _tag_suffix(tag) + LF

    @staticmethod
    def _check_steps(first: int, last: int, cluster: int) -> None:
        check_range("first", first, 0, MAX_STEP_FIELD)
        check_range("last", last, first if isinstance(first, int) else 0, MAX_STEP_FIELD)
        check_range("cluster", cluster, 0, 99)

    @staticmethod
    def _scan_command(three: bytes, two: bytes, encoding: int) -> bytes:
        if encoding not in (2, 3):
            raise ValueError(f"encoding must be 2 or 3 characters, got {encoding!r}")
        return three if encoding == 3 else two

    # -- replies ----------------------------------------------------------------------------
    def feed(self, data: bytes) -> list[Event]:
        """Consume received bytes; return the events of every reply completed by them."""
        buf = self._buf
        buf += data
        events: list[Event] = []
        start = 0
        while True:
            end = buf.find(b"\n\n", start)
            if end < 0:
                break
            frame = bytes(buf[start:end])
            start = end + 2
            # A leading LF belongs to no reply: it is the tail of garbage or a stray terminator.
            stripped = frame.lstrip(b"\n")
            if len(stripped) != len(frame):
                self._skip(len(frame) - len(stripped), events)
            if stripped:
                self._frame(stripped, events)
        del buf[:start]
        if len(buf) > self.max_buffer:
            # No reply is this long: keep only what could still begin one.
            keep = 1 if buf.endswith(b"\n") else 0
            self._skip(len(buf) - keep, events)
            del buf[: len(buf) - keep]
        return events

    def _skip(self, n: int, events: list[Event]) -> None:
        self.resyncs += 1
        self.skipped_bytes += n
        events.append(Resync(n))

    def _frame(self, frame: bytes, events: list[Event]) -> None:
        lines = frame.split(b"\n")
        # Find the first line that is an echo followed by a well-formed status line; anything
        # before it is garbage (possibly glued to the front of the echo itself).
        skipped = 0
        for i in range(len(lines) - 1):
            echo = self._echo(lines[i])
            status = self._status(lines[i + 1])
            if echo is not None and status is not None:
                skipped += len(lines[i]) - len(echo)
                if skipped:
                    self._skip(skipped, events)
                body_at = skipped + len(echo) + len(lines[i + 1]) + 2
                # Lines after the status, each with its LF (the frame stops before the last).
                body = frame[body_at:] + LF if body_at <= len(frame) else b""
                self._reply(echo, status, body, events)
                return
            skipped += len(lines[i]) + 1
        self._skip(len(frame), events)

    @staticmethod
    def _echo(line: bytes) -> bytes | None:
        m = _SCAN_ECHO.search(line) or _SIMPLE_ECHO.search(line)
        if m is not None:
            return line[m.start() :]
        # An echo of a command the sensor did not know is still an echo (status 0D/0E).
        return line if _PRINTABLE.fullmatch(line) else None

    @staticmethod
    def _status(line: bytes) -> str | None:
        if len(line) == 3 and line[2] == checksum(line[:2]):
            return line[:2].decode("ascii")
        if len(line) == 1 and line.isdigit():  # SCIP 1.1 style (SCIP2.0 switch reply)
            return "0" + line.decode("ascii")
        return None

    def _reply(self, echo_b: bytes, status: str, body: bytes, events: list[Event]) -> None:
        self.replies += 1
        echo = echo_b.decode("ascii")
        command = "SCIP2.0" if echo.startswith("SCIP2.0") else echo[:2]
        if command in ("MD", "MS", "GD", "GS") and status == (
            STATUS_DATA if command[0] == "M" else STATUS_OK
        ):
            events.append(self._scan(command, echo_b, echo, status, body))
            return
        if command in ("VV", "PP", "II") and status == STATUS_OK:
            fields: dict[str, str] = {}
            for line in body.split(LF)[:-1]:
                if not info_line_ok(line):
                    self.reply_errors += 1
                    events.append(ReplyError(command, f"bad info line {line!r}", echo))
                    return
                key, _, value = line[:-2].decode("ascii", errors="replace").partition(":")
                fields[key] = value
            if command == "VV":
                events.append(VersionInfo(fields, echo))
            elif command == "PP":
                events.append(Parameters(fields, echo))
            else:
                events.append(StatusInfo(fields, echo))
            return
        if command == "TM" and echo[2:3] == "1" and status == STATUS_OK and body:
            payload = check_block(body)
            if payload is None or len(payload) != 4:
                self.reply_errors += 1
                events.append(ReplyError(command, "bad time line", echo))
                return
            events.append(TimeReply(decode_int(payload.tobytes()), echo))
            return
        if body:
            self.reply_errors += 1
            events.append(ReplyError(command, f"unexpected body after status {status}", echo))
            return
        events.append(StatusReply(command, status, echo))

    def _scan(
        self, command: str, echo_b: bytes, echo: str, status: str, body: bytes
    ) -> ScanReply | ScanError:
        m = _SCAN_ECHO.search(echo_b)
        if m is None:
            return self._scan_error(command, "echo is not a scan command", echo)
        if m["cmd"]:
            first, last, cluster = int(m["first"]), int(m["last"]), int(m["cl"])
            remaining: int | None = int(m["n"])
        else:
            first, last, cluster = int(m["gfirst"]), int(m["glast"]), int(m["gcl"])
            remaining = None
        if not body:
            return self._scan_error(command, "no timestamp line", echo)
        if body[5:6] != LF or body[4] != checksum(body[:4]):
            return self._scan_error(command, "timestamp line", echo)
        payload = check_block(body[6:])
        if payload is None:
            return self._scan_error(command, "checksum", echo)
        width = 3 if command[1] == "D" else 2
        expected = width * (-(-(last - first + 1) // max(1, cluster)))
        if len(payload) != expected:
            return self._scan_error(command, f"length {len(payload)} != {expected}", echo)
        try:
            stamp = decode_int(body[:4])
            ranges = decode(payload, width)
        except ValueError as e:
            return self._scan_error(command, str(e), echo)
        self.scans += 1
        return ScanReply(command, stamp, first, last, cluster, ranges, remaining, status, echo)

    def _scan_error(self, command: str, reason: str, echo: str) -> ScanError:
        self.checksum_errors += 1
        return ScanError(command, reason, echo)
