"""Laser protocol room: Hokuyo SCIP 2.0, sans-I/O, host side (ScipClient) and device side (ScipServer).

Like h11 for HTTP: these objects turn bytes into typed events and requests into bytes; they
never read a port or a clock.  ``../shared/reference/scip2.md`` is the source for every
constant here; section numbers below refer to it.

Framing (§2): each reply is ``echo LF status+sum LF [payload+sum LF]* LF``.  Scan payloads are
3-char (MD/GD) or 2-char (MS/GS) values cut into lines of at most 64 characters; values may
straddle lines, so the payload is concatenated before decoding (§5).  Encoding, decoding and
the per-line checksums are vectorised with numpy because a 32-robot simulator moves 320
full scans a second through both sides.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

LF = b"\n"
BLOCK = 64  # payload characters per data line (§5)
STATUS_OK = "00"
STATUS_DATA = "99"  # MD/MS: a scan follows
TIMER_BITS = 24
TIMER_MASK = (1 << TIMER_BITS) - 1
MAX_TAG = 16  # the optional ";string" after a command (§2)
MAX_STEP_FIELD = 9999  # four decimal digits
_TAG_RE = re.compile(rb"[A-Za-z0-9 ._+@]{0,16}")
_WIDTHS = (1, 2, 3, 4)

# Status codes (§6) that a host may want to name.
GENERIC_STATUS = {
    "0A": "unable to create transmission data or reply",
    "0B": "buffer shortage or command repeated",
    "0C": "parameter error (insufficient parameters 1)",
    "0D": "undefined command 1",
    "0E": "undefined command 2",
    "0F": "parameter error (insufficient parameters 2)",
    "0G": "string longer than 16 characters",
    "0H": "string has invalid characters",
    "0I": "firmware-update mode",
    "0L": "abnormal state",
    "0M": "unstable",
}
SCAN_STATUS = {
    "00": "ok",
    "01": "start step non-numeric",
    "02": "end step non-numeric",
    "03": "cluster count non-numeric",
    "04": "end step out of range",
    "05": "end step smaller than start step",
    "06": "scan interval non-numeric",
    "07": "number of scans non-numeric",
    "10": "laser is off",
    "98": "resumed after confirming normal laser operation",
    "99": "data follows",
}


def describe_status(command: str, status: str) -> str:
    """Human-readable meaning of a status code for a command (§6)."""
    if status in GENERIC_STATUS:
        return GENERIC_STATUS[status]
    if command in ("MD", "MS", "GD", "GS"):
        if status in SCAN_STATUS:
            return SCAN_STATUS[status]
        if status.isdigit() and 21 <= int(status) <= 49:
            return "processing stopped to verify an error"
        if status.isdigit() and 50 <= int(status) <= 97:
            return "hardware trouble (laser, motor)"
    if command == "BM":
        return {"00": "ok", "01": "laser malfunction", "02": "laser already on"}.get(status, "?")
    return "ok" if status == STATUS_OK else "unknown status"


# --------------------------------------------------------------------------- checksums, codecs


def checksum(data: bytes) -> int:
    """The SCIP check character for ``data`` (§3): ``(sum & 0x3F) + 0x30``."""
    return (sum(data) & 0x3F) + 0x30


def encode(values: npt.ArrayLike, width: int) -> bytes:
    """Encode non-negative integers in ``width`` 6-bit characters each (§4)."""
    if width not in _WIDTHS:
        raise ValueError(f"width must be 1..4, got {width!r}")
    v = np.asarray(values, dtype=np.int64).reshape(-1)
    top = (1 << (6 * width)) - 1
    if v.size and (int(v.min()) < 0 or int(v.max()) > top):
        raise ValueError(f"values must be in 0..{top} for width {width}")
    out = np.empty((v.size, width), dtype=np.uint8)
    for k in range(width):
        out[:, k] = (v >> (6 * (width - 1 - k))) & 0x3F
    out += 0x30
    return out.tobytes()


def decode(chars: bytes | npt.NDArray[np.uint8], width: int) -> npt.NDArray[np.int64]:
    """Decode a run of ``width``-char values (§4); characters must be in ``0x30..0x6F``."""
    if width not in _WIDTHS:
        raise ValueError(f"width must be 1..4, got {width!r}")
    a = np.frombuffer(chars, dtype=np.uint8) if isinstance(chars, bytes | bytearray) else chars
    if a.size % width:
        raise ValueError(f"chars length {a.size} is not a multiple of width {width}")
    d = a - np.uint8(0x30)  # wraps below 0x30, so one test catches both ends
    if d.size and int(d.max()) > 63:
        raise ValueError("chars must be in 0x30..0x6F")
    d = d.reshape(-1, width)
    v = d[:, 0].astype(np.int64)
    for k in range(1, width):
        v <<= 6
        v |= d[:, k]
    return v


def encode_int(value: int, width: int) -> bytes:
    """One value as ``width`` characters (timestamps use width 4)."""
    return encode([value], width)


def decode_int(chars: bytes) -> int:
    """One value from its characters (a time stamp, a TM1 reply): plain Python is faster here."""
    if not chars:
        raise ValueError("chars must not be empty")
    v = 0
    for c in chars:
        d = c - 0x30
        if not 0 <= d <= 63:
            raise ValueError("chars must be in 0x30..0x6F")
        v = (v << 6) | d
    return v


def data_lines(payload: bytes) -> bytes:
    """Cut a payload into ≤64-char lines, each with its check character and LF (§5)."""
    if not payload:
        return b""
    a = np.frombuffer(payload, dtype=np.uint8)
    n = a.size
    full, rest = divmod(n, BLOCK)
    out = np.empty(full * (BLOCK + 2) + (rest + 2 if rest else 0), dtype=np.uint8)
    if full:
        rows = a[: full * BLOCK].reshape(full, BLOCK)
        grid = out[: full * (BLOCK + 2)].reshape(full, BLOCK + 2)
        grid[:, :BLOCK] = rows
        grid[:, BLOCK] = (rows.sum(axis=1, dtype=np.int64) & 0x3F) + 0x30
        grid[:, BLOCK + 1] = 0x0A
    if rest:
        tail = a[full * BLOCK :]
        out[-rest - 2 : -2] = tail
        out[-2] = (int(tail.sum(dtype=np.int64)) & 0x3F) + 0x30
        out[-1] = 0x0A
    return out.tobytes()


def _status_line(status: str) -> bytes:
    s = status.encode("ascii")
    return s + bytes([checksum(s)]) + LF


def _check_block(region: bytes) -> npt.NDArray[np.uint8] | None:
    """Payload of LF-terminated checksummed lines, or None if any line is short or mis-summed.

    Works on the raw bytes in one pass of numpy (no per-line Python), since a full scan is
    32 lines and the simulator decodes hundreds of scans a second.
    """
    a = np.frombuffer(region, dtype=np.uint8)
    if not a.size:
        return a
    fast = _check_full_blocks(a)
    if fast is not None:
        return fast
    ends = np.flatnonzero(a == 0x0A)
    if ends.size == 0 or ends[-1] != a.size - 1:
        return None
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    if int((ends - starts).min()) < 2:
        return None
    cs = np.zeros(a.size + 1, dtype=np.int64)
    np.cumsum(a, out=cs[1:])
    sums = cs[ends - 1] - cs[starts]
    if not np.array_equal((sums & 0x3F) + 0x30, a[ends - 1]):
        return None
    keep = np.ones(a.size, dtype=bool)
    keep[ends] = False
    keep[ends - 1] = False
    return a[keep]


def _check_full_blocks(a: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8] | None:
    """The usual layout, checked with strided views: full 64-char lines, then a shorter one."""
    row = BLOCK + 2
    full, rest = divmod(a.size, row)
    if full == 0 or rest == 1 or a[-1] != 0x0A:
        return None
    grid = a[: full * row].reshape(full, row)
    if not (grid[:, -1] == 0x0A).all():
        return None
    data = grid[:, :BLOCK]
    sums = (data.sum(axis=1, dtype=np.int64) & 0x3F) + 0x30
    if not np.array_equal(sums, grid[:, BLOCK]):
        return None
    if not rest:
        return data.reshape(-1)
    tail = a[full * row : -2]
    if (int(tail.sum(dtype=np.int64)) & 0x3F) + 0x30 != a[-2] or (tail == 0x0A).any():
        return None
    return np.concatenate((data.reshape(-1), tail))


def _info_line_ok(line: bytes) -> bool:
    """VV/PP/II lines ``KEY:value;S``: the sum excludes the ``;`` (§3), some firmware includes it."""
    if len(line) < 3 or line[-2:-1] != b";":
        return False
    return line[-1] in (checksum(line[:-2]), checksum(line[:-1]))


def info_line(key: str, value: str) -> bytes:
    body = f"{key}:{value}".encode("ascii")
    return body + b";" + bytes([checksum(body)]) + LF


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
    if len(t) > MAX_TAG or not _TAG_RE.fullmatch(t):
        raise ValueError(f"tag must be 0..16 chars of letters, digits, ' ._+@', got {tag!r}")
    return b";" + t


def _check_range(name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an int in {lo}..{hi}, got {value!r}")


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
        _check_range("code", code, 0, 2)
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
        _check_range("scan_interval", scan_interval, 0, 9)
        _check_range("count", count, 0, 99)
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
        _check_range("first", first, 0, MAX_STEP_FIELD)
        _check_range("last", last, first if isinstance(first, int) else 0, MAX_STEP_FIELD)
        _check_range("cluster", cluster, 0, 99)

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
                if not _info_line_ok(line):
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
            payload = _check_block(body)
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
        payload = _check_block(body[6:])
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


# --------------------------------------------------------------------------- device side


@dataclass(frozen=True)
class Request:
    """One host command line as the device parsed it."""

    echo: bytes  # the line as received, without terminator
    command: bytes  # two letters, or b"SCIP2.0"
    params: bytes
    tag: bytes | None


@dataclass
class _Stream:
    echo_head: bytes  # e.g. b"MD0044072501" + interval digit
    tag: bytes
    first: int
    last: int
    cluster: int
    interval: int
    remaining: int | None  # None = forever
    width: int
    since_ms: int = 0  # uptime when requested: only revolutions starting later count
    skip: int = 0


@dataclass
class DeviceIdentity:
    """What a sensor says about itself in VV, PP and II (static fields)."""

    version: dict[str, str]
    parameters: dict[str, str]
    state: dict[str, str] = field(default_factory=dict)  # II fields other than LASR/MESM/TIME


class ScipServer:
    """Device side of SCIP 2.0: parses host command lines incrementally, queues replies.

    The owner (a virtual sensor) keeps ``uptime_ms`` current and calls :meth:`on_scan` with
    the ranges of every completed revolution while :attr:`wants_scan` is true; the server
    decides which streams and pending GD/GS requests the scan answers.  Time-adjust mode,
    laser state and the timer origin (reset by RS) are protocol state and live here.
    """

    MAX_LINE = 64  # longest host line we accept before calling it garbage

    def __init__(self, identity: DeviceIdentity, *, max_step: int = 768) -> None:
        _check_range("max_step", max_step, 0, MAX_STEP_FIELD)
        self.identity = identity
        self.max_step = max_step
        self.uptime_ms = 0
        self._timer_origin_ms = 0
        self.laser_on = False
        self.time_adjust = False
        self._stream: _Stream | None = None
        self._pending_gets: list[_Stream] = []
        self._in = bytearray()
        self._out = bytearray()
        self.commands = 0

    # -- state the owner reads ----------------------------------------------------------------
    @property
    def timer_ms(self) -> int:
        return (self.uptime_ms - self._timer_origin_ms) & TIMER_MASK

    @property
    def timer_origin_ms(self) -> int:
        """The uptime at the last reset (RS): the time stamps count from here."""
        return self._timer_origin_ms

    @property
    def streaming(self) -> bool:
        return self._stream is not None

    @property
    def has_consumers(self) -> bool:
        """Is any stream or GD/GS request waiting for revolutions?"""
        return self.laser_on and (self._stream is not None or bool(self._pending_gets))

    def wants_scan(self, start_ms: int) -> bool:
        """Would a revolution whose step 0 passed at uptime ``start_ms`` be sent to anyone?

        A stream that skips scans (MD's scan interval) does not want the revolutions it skips,
        so a simulated sensor need not measure them: it calls :meth:`pass_scan` instead of
        :meth:`on_scan` for those."""
        if not self.laser_on:
            return False
        s = self._stream
        return bool(self._pending_gets) or (s is not None and start_ms >= s.since_ms and not s.skip)

    def pass_scan(self, start_ms: int) -> None:
        """A revolution went by unmeasured (:meth:`wants_scan` said no): a stream skipping
        scans counts it as one of those it skips, as :meth:`on_scan` would have."""
        s = self._stream
        if self.laser_on and s is not None and start_ms >= s.since_ms and s.skip:
            s.skip -= 1

    def output(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    # -- host → device ------------------------------------------------------------------------
    def receive(self, data: bytes) -> list[Request]:
        """Consume host bytes; handle every complete command line (LF, CR or CRLF terminated)."""
        self._in += data
        handled: list[Request] = []
        while True:
            cut = min(
                (i for i in (self._in.find(b"\n"), self._in.find(b"\r")) if i >= 0), default=-1
            )
            if cut < 0:
                if len(self._in) > self.MAX_LINE:
                    self._in.clear()
                break
            line = bytes(self._in[:cut])
            nxt = cut + 1
            if self._in[cut : cut + 2] == b"\r\n":
                nxt += 1
            del self._in[:nxt]
            if not line:
                continue  # the LF of a CR LF, or an empty line: no command
            req = self._parse(line)
            self.commands += 1
            self._handle(req)
            handled.append(req)
        return handled

    @staticmethod
    def _parse(line: bytes) -> Request:
        body, sep, tag = line.partition(b";")
        if body.startswith(b"SCIP2.0"):
            return Request(line, b"SCIP2.0", body[7:], tag if sep else None)
        return Request(line, body[:2], body[2:], tag if sep else None)

    def _reply(self, echo: bytes, status: str, body: bytes = b"") -> None:
        self._out += echo + LF + _status_line(status) + body + LF

    def _handle(self, req: Request) -> None:
        cmd, p = req.command, req.params
        if req.tag is not None:
            if len(req.tag) > MAX_TAG:
                return self._reply(req.echo, "0G")
            if not _TAG_RE.fullmatch(req.tag):
                return self._reply(req.echo, "0H")
        if self.time_adjust and cmd != b"TM":
            # In time-adjust mode every other command is refused (§5, TM); URGLIB reads a 0E
            # answer to QT as "the sensor is in time-adjust mode" (§10), so that is the code.
            return self._reply(req.echo, "0E")
        if cmd == b"VV" and not p:
            return self._info(req.echo, self.identity.version)
        if cmd == b"PP" and not p:
            return self._info(req.echo, self.identity.parameters)
        if cmd == b"II" and not p:
            return self._info(req.echo, self._state_fields())
        if cmd == b"BM" and not p:
            if self.laser_on:
                return self._reply(req.echo, "02")
            self.laser_on = True
            return self._reply(req.echo, STATUS_OK)
        if cmd == b"QT" and not p:
            self._stop()
            return self._reply(req.echo, STATUS_OK)
        if cmd == b"RS" and not p:
            self._stop()
            self._timer_origin_ms = self.uptime_ms
            return self._reply(req.echo, STATUS_OK)
        if cmd == b"TM":
            return self._time(req)
        if cmd in (b"MD", b"MS", b"GD", b"GS"):
            return self._scan_request(req)
        if cmd == b"SCIP2.0" and not p:
            return self._reply(req.echo, "0E")  # already speaking SCIP 2.0 (CAP1)
        if cmd in (b"VV", b"PP", b"II", b"BM", b"QT", b"RS", b"SCIP2.0"):
            return self._reply(req.echo, "0C")
        return self._reply(req.echo, "0E")

    def _stop(self) -> None:
        self.laser_on = False
        self._stream = None
        self._pending_gets.clear()

    def _info(self, echo: bytes, fields: Mapping[str, str]) -> None:
        body = b"".join(info_line(k, v) for k, v in fields.items())
        self._reply(echo, STATUS_OK, body)

    def _state_fields(self) -> dict[str, str]:
        st = dict(self.identity.state)
        fields = {"MODL": st.pop("MODL", self.identity.parameters.get("MODL", ""))}
        fields["LASR"] = "ON" if self.laser_on else "OFF"
        fields["SCSP"] = st.pop("SCSP", "Initial(600[rpm])<-Default setting by user")
        fields["MESM"] = (
            "Time adjust"
            if self.time_adjust
            else ("Measuring by Normal Mode" if self.laser_on else "IDLE")
        )
        fields["SBPS"] = st.pop("SBPS", "19200[bps]<-Default setting by user")
        fields["TIME"] = f"{self.timer_ms:06X}"
        fields["STAT"] = st.pop("STAT", "Sensor works well.")
        fields.update(st)
        return fields

    def _time(self, req: Request) -> None:
        code = req.params
        if code == b"0":
            if self.time_adjust:
                return self._reply(req.echo, "02")
            self._stop()
            self.time_adjust = True
            return self._reply(req.echo, STATUS_OK)
        if code == b"1":
            if not self.time_adjust:
                return self._reply(req.echo, "04")
            return self._reply(req.echo, STATUS_OK, data_lines(encode_int(self.timer_ms, 4)))
        if code == b"2":
            if not self.time_adjust:
                return self._reply(req.echo, "03")
            self.time_adjust = False
            return self._reply(req.echo, STATUS_OK)
        return self._reply(req.echo, "01")

    def _scan_request(self, req: Request) -> None:
        p, multi = req.params, req.command[0:1] == b"M"
        if len(p) != (13 if multi else 10):
            return self._reply(req.echo, "0C")
        if not p[0:4].isdigit():
            return self._reply(req.echo, "01")
        if not p[4:8].isdigit():
            return self._reply(req.echo, "02")
        if not p[8:10].isdigit():
            return self._reply(req.echo, "03")
        first, last, cluster = int(p[0:4]), int(p[4:8]), int(p[8:10])
        if last > self.max_step:
            return self._reply(req.echo, "04")
        if last < first:
            return self._reply(req.echo, "05")
        width = 3 if req.command[1:2] == b"D" else 2
        tag = b";" + req.tag if req.tag is not None else b""
        if not multi:
            if not self.laser_on:
                return self._reply(req.echo, "10")
            head = req.command + p
            self._pending_gets.append(_Stream(head, tag, first, last, cluster, 0, 1, width))
            return None
        if not p[10:11].isdigit():
            return self._reply(req.echo, "06")
        if not p[11:13].isdigit():
            return self._reply(req.echo, "07")
        interval, count = int(p[10:11]), int(p[11:13])
        # The laser switches on by itself and data comes from scans after the command (§8.1).
        self.laser_on = True
        head = req.command + p[:11]
        self._stream = _Stream(
            head, tag, first, last, cluster, interval, count or None, width, self.uptime_ms
        )
        self._reply(req.echo, STATUS_OK)
        return None

    # -- device → host: scans ---------------------------------------------------------------
    def on_scan(self, start_ms: int, ranges_mm: npt.NDArray[np.int64]) -> None:
        """A revolution completed; its step 0 passed at uptime ``start_ms``.

        ``ranges_mm[s]`` is the raw value of step ``s`` (0..max_step).  The time stamp sent
        is the timer at step 0 (§8).  GD/GS take the first revolution completed after them,
        MD/MS only revolutions that began after the command (§8.1).
        """
        if ranges_mm.shape != (self.max_step + 1,):
            raise ValueError(f"ranges_mm must have shape ({self.max_step + 1},)")
        if not self.laser_on:
            return
        stamp = encode_int((start_ms - self._timer_origin_ms) & TIMER_MASK, 4)
        for g in self._pending_gets:
            self._out += g.echo_head + g.tag + LF + _status_line(STATUS_OK)
            self._out += data_lines(stamp) + self._payload(g, ranges_mm) + LF
        self._pending_gets.clear()
        s = self._stream
        if s is None or start_ms < s.since_ms:
            return
        if s.skip:
            s.skip -= 1
            return
        s.skip = s.interval
        left = 0
        if s.remaining is not None:
            s.remaining -= 1
            left = s.remaining
        self._out += s.echo_head + b"%02d" % left + s.tag + LF + _status_line(STATUS_DATA)
        self._out += data_lines(stamp) + self._payload(s, ranges_mm) + LF
        if s.remaining == 0:
            # After the requested number of scans the laser goes off by itself (§8.1).
            self._stream = None
            self.laser_on = False

    @staticmethod
    def _payload(s: _Stream, ranges_mm: npt.NDArray[np.int64]) -> bytes:
        v = ranges_mm[s.first : s.last + 1]
        c = max(1, s.cluster)
        if c > 1:
            v = cluster_min(v, c)
        if s.width == 2:
            # 12 bits cannot hold the URG-04LX's 5.6 m: report such values as "no return" (0).
            v = np.where(v > 4095, 0, v)
        return data_lines(encode(v, s.width))


def cluster_min(
    values: npt.NDArray[np.int64], cluster: int, invalid_below: int = 20
) -> npt.NDArray[np.int64]:
    """Merge groups of ``cluster`` steps into the minimum valid value (§5); all-invalid → first code."""
    if cluster < 1:
        raise ValueError(f"cluster must be >= 1, got {cluster!r}")
    n = values.size
    groups = -(-n // cluster)
    pad = np.full(groups * cluster, np.iinfo(np.int64).max, dtype=np.int64)
    pad[:n] = values
    g = pad.reshape(groups, cluster)
    valid = np.where(g >= invalid_below, g, np.iinfo(np.int64).max)
    best = valid.min(axis=1)
    return np.where(best == np.iinfo(np.int64).max, g[:, 0], best)
