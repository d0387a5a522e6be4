"""Hokuyo SCIP 2.0's wire format, shared by both ends (sans-I/O).

Constants, status texts, the check character, the 2/3/4-character codecs and the data-line
framing.  The host side is :mod:`controller.lidar.scip_host` (``ScipClient`` and its
events), the device side :mod:`controller.lidar.scip_device` (``ScipServer``).  Like h11 for
HTTP, they turn bytes into typed events and requests into bytes; they never read a port or a
clock.  ``docs/scip-notes.md`` is the source for every constant here; section
numbers below refer to it.

Framing (§2): each reply is ``echo LF status+sum LF [payload+sum LF]* LF``.  Scan payloads are
3-char (MD/GD) or 2-char (MS/GS) values cut into lines of at most 64 characters; values may
straddle lines, so the payload is concatenated before decoding (§5).  Encoding, decoding and
the per-line checksums are vectorised with numpy because a 32-robot simulator moves 320
full scans a second through both sides.
"""

from __future__ import annotations

import re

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
TAG_RE = re.compile(rb"[A-Za-z0-9 ._+@]{0,16}")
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


def status_line(status: str) -> bytes:
    s = status.encode("ascii")
    return s + bytes([checksum(s)]) + LF


def check_block(region: bytes) -> npt.NDArray[np.uint8] | None:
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


def info_line_ok(line: bytes) -> bool:
    """VV/PP/II lines ``KEY:value;S``: the sum excludes the ``;`` (§3), some firmware includes it."""
    if len(line) < 3 or line[-2:-1] != b";":
        return False
    return line[-1] in (checksum(line[:-2]), checksum(line[:-1]))


def info_line(key: str, value: str) -> bytes:
    body = f"{key}:{value}".encode("ascii")
    return body + b";" + bytes([checksum(body)]) + LF


def check_range(name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an int in {lo}..{hi}, got {value!r}")
