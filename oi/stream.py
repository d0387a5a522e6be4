"""Sans-I/O parsers for what the Create 2 sends back — stream frames, text, bare replies.

:class:`StreamParser` turns the bytes of a Stream (148) into :class:`Frame` and :class:`Text`
events; :class:`ReplyReader` turns the unframed replies to Sensors (142) / Query List (149)
into dicts. Neither reads a port or a clock: the link feeds bytes and handles timeouts.

How text and binary share the wire
----------------------------------
The robot prints ASCII lines (boot banner after Reset or power-on, charging status on the
dock, OI note 17) on the same line as the binary stream. A frame always starts with the header
19, which is not a printable character, so the parser works like this:

* every byte the frame search gives up on (no header there, or a header that fails a check)
  is a *skipped* byte; skipped bytes run through a line assembler;
* the line assembler keeps printable ASCII (0x20–0x7E and tab). A line counts only if it
  starts at a boundary — the start of input, a CR/LF, or the end of an accepted frame — and
  holds no other byte: a non-printable byte throws the line away (binary noise; also the
  garbage byte that can precede the first banner line after a soft reset, which costs that
  one line). CR or LF ends a line; one with at least ``min_text`` characters (after
  stripping blanks) becomes a ``Text``;
* a line longer than ``max_text`` is dropped (the robot's lines are well under 100 chars;
  longer printable runs are noise), counted in ``stats.text_dropped``.

So a text line never hides a frame (the header cannot occur inside text), and binary bytes
rarely pass as text: they would need a CR/LF, ``min_text`` printable bytes, and a CR/LF.

Frame acceptance (OI note 7): header 19, n-bytes equal to the configured list's, every packet
id in requested order, and the sum of all frame bytes ≡ 0 (mod 256). The 8-bit sum always
catches one changed byte but passes about 1/256 of frames with several, so ``check_ranges``
can also demand every scalar lie in its documented range (enumerations are exempt: unknown
values such as OI mode 4 are real). Any failure advances
one byte and rescans. Checks run in that order and a check runs as soon as its bytes are in,
so the events are the same however the input is chunked. Between feeds the parser keeps at
most one frame minus a byte plus ``max_text`` bytes. It never raises on any input.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from oi.packets import PACKETS, TYPED_TABLES, members, struct_format

STREAM_HEADER = 19  # the first byte of every stream frame

__all__ = [
    "STREAM_HEADER",
    "Frame",
    "ReplyReader",
    "ReplyStats",
    "StreamParser",
    "StreamStats",
    "Text",
]


@dataclass(frozen=True, slots=True)
class Text:
    """One ASCII line the robot printed (without its line ending and surrounding blanks)."""

    line: str


class Frame(Mapping[int, int]):
    """One accepted stream frame: packet id -> decoded value, groups flattened into members.

    Iteration follows the requested order (a group's members in wire order). Immutable.
    Bitfields and enumerations are typed on access (one table index), so a frame whose
    fields are never read costs only its struct unpack.
    """

    __slots__ = ("_index", "_tables", "_values")

    def __init__(
        self,
        values: Sequence[int],
        index: Mapping[int, int],
        tables: Sequence[tuple[int, ...] | None],
    ) -> None:
        self._values = values
        self._index = index
        self._tables = tables

    def __getitem__(self, packet_id: int) -> int:
        pos = self._index[packet_id]
        table = self._tables[pos]
        value = self._values[pos]
        return value if table is None else table[value]

    def __contains__(self, packet_id: object) -> bool:
        return packet_id in self._index

    def __iter__(self) -> Iterator[int]:
        return iter(self._index)

    def __len__(self) -> int:
        return len(self._index)

    def __repr__(self) -> str:
        return f"Frame({dict(self.items())!r})"


@dataclass(slots=True)
class StreamStats:
    """Counters of a StreamParser; bytes_in = frame bytes + skipped_bytes + pending bytes."""

    bytes_in: int = 0
    frames: int = 0
    checksum_errors: int = 0  # header, n-bytes and ids right, checksum wrong
    false_headers: int = 0  # a 19 whose n-bytes or ids did not match
    range_errors: int = 0  # checksum right but a scalar out of range (with check_ranges)
    skipped_bytes: int = 0  # bytes not in an accepted frame (text included)
    text_lines: int = 0
    text_dropped: int = 0  # printable runs longer than max_text


class _Layout:
    """Everything derived once from a packet list: sizes, structs, id and type tables."""

    def __init__(self, packet_ids: Sequence[int]) -> None:
        ids = list(packet_ids)
        if not ids:
            raise ValueError("packet_ids must name 1..255 packets, got none")
        if len(ids) > 255:
            raise ValueError(f"packet_ids must name 1..255 packets, got {len(ids)}")
        for k, pid in enumerate(ids):
            if not isinstance(pid, int) or pid not in PACKETS:
                raise ValueError(
                    f"packet_ids[{k}] must be one of 0-6, 7-58, 100, 101, 106, 107, got {pid!r}"
                )
        self.ids = tuple(ids)
        self.flat: tuple[int, ...] = tuple(m for pid in ids for m in members(pid))
        # Later occurrences win when a list repeats a packet (e.g. [7, 100]).
        self.index: dict[int, int] = {}
        for pos, m in enumerate(self.flat):
            self.index.pop(m, None)
            self.index[m] = pos
        self.conversions: tuple[tuple[int, tuple[int, ...]], ...] = tuple(
            (pos, TYPED_TABLES[m]) for pos, m in enumerate(self.flat) if m in TYPED_TABLES
        )
        self.tables: tuple[tuple[int, ...] | None, ...] = tuple(
            TYPED_TABLES.get(m) for m in self.flat
        )
        self.data_size = sum(PACKETS[pid].size for pid in ids)
        # (position, lo, hi) of every scalar whose documented range is narrower than its wire
        # type. Enumerations may legitimately hold unknown values (OI note 4): not checked.
        ranges = []
        for pos, m in enumerate(self.flat):
            row = PACKETS[m]
            bits = 8 * row.size
            full = (
                (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if row.signed else (0, (1 << bits) - 1)
            )
            if row.kind == "scalar" and (row.min, row.max) != full:
                ranges.append((pos, row.min, row.max))
        self.ranges: tuple[tuple[int, int, int], ...] = tuple(ranges)


class StreamParser:
    """Incremental, resynchronising parser of a Create 2 stream for a fixed packet list."""

    def __init__(
        self,
        packet_ids: Sequence[int],
        *,
        min_text: int = 4,
        max_text: int = 256,
        check_ranges: bool = False,
    ) -> None:
        if not 1 <= min_text <= max_text:
            raise ValueError(f"min_text must be in 1..max_text ({max_text}), got {min_text}")
        layout = _Layout(packet_ids)
        self.packet_ids = layout.ids
        self.n_bytes = len(layout.ids) + layout.data_size
        if self.n_bytes > 255:
            raise ValueError(
                f"packet_ids make n-bytes {self.n_bytes}; a stream frame carries 0..255"
            )
        self.frame_size = self.n_bytes + 3
        self.stats = StreamStats()
        self.min_text = min_text
        self.max_text = max_text
        self._index = layout.index
        self._tables = layout.tables
        self._ranges = layout.ranges if check_ranges else ()
        data_fmt = "".join("x" + struct_format(pid) for pid in layout.ids)
        self._data = struct.Struct(">xx" + data_fmt + "x")
        self._id_fmt = struct.Struct(
            ">xx" + "".join("B" + "x" * PACKETS[pid].size for pid in layout.ids) + "x"
        )
        self._ids = layout.ids
        # (offset in frame, expected id), for checking a frame whose tail has not arrived yet.
        offsets: list[tuple[int, int]] = []
        off = 2
        for pid in layout.ids:
            offsets.append((off, pid))
            off += 1 + PACKETS[pid].size
        self._id_offsets = tuple(offsets)
        self._buf = bytearray()
        self._line = bytearray()
        # Whether the line being assembled began at a line boundary (start of input, CR/LF, or
        # the end of an accepted frame) and has held only printable bytes since.
        self._line_valid = True

    @property
    def pending(self) -> int:
        """Bytes held for a frame that has not completed yet."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget partial input (e.g. after a link timeout); counters are kept."""
        self.stats.skipped_bytes += len(self._buf)
        self._buf.clear()
        self._line.clear()
        self._line_valid = True

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame | Text]:
        """Consume bytes; return the frames and text lines they complete, in wire order."""
        out: list[Frame | Text] = []
        stats = self.stats
        stats.bytes_in += len(data)
        buf = self._buf
        buf += data
        n = len(buf)
        size = self.frame_size
        if n < size and not self._buf_has_header(buf):
            # Common small-feed case with nothing to frame: only text or noise.
            self._skip(buf, 0, n, out)
            buf.clear()
            return out
        # Running byte sums mod 256 (uint8 wraps), with a leading 0: a frame at i..end-1 has a
        # good checksum iff sums[end] == sums[i]. One vectorised pass per feed instead of a
        # sum per candidate -- worth it for a long buffer; a feed of a frame or two (what a
        # live link delivers every 15 ms) sums its candidates directly, at a fifth of the cost.
        sums = _running_sums(buf) if n > _DIRECT_SUM_FRAMES * size else None
        nb = self.n_bytes
        ids = self._ids
        single_id = ids[0] if len(ids) == 1 else -1
        id_fmt = self._id_fmt.unpack_from
        unpack = self._data.unpack_from
        index = self._index
        tables = self._tables
        ranges = self._ranges
        find = buf.find
        i = 0
        frames = 0
        while True:
            j = find(STREAM_HEADER, i)
            if j < 0:
                if i < n:
                    self._skip(buf, i, n, out)
                i = n
                break
            if j > i:
                self._skip(buf, i, j, out)
                i = j
            end = i + size
            if end > n:
                if self._partial_ok(buf, i, n):
                    break  # wait for the rest of this candidate
                stats.false_headers += 1
                self._skip_header(i)
                i += 1
                continue
            if buf[i + 1] != nb or (
                buf[i + 2] != single_id if single_id >= 0 else id_fmt(buf, i) != ids
            ):
                stats.false_headers += 1
                self._skip_header(i)
                i += 1
                continue
            if (sums[end] != sums[i]) if sums is not None else (sum(buf[i:end]) & 0xFF):
                stats.checksum_errors += 1
                self._skip_header(i)
                i += 1
                continue
            values = unpack(buf, i)
            if ranges and any(not lo <= values[pos] <= hi for pos, lo, hi in ranges):
                stats.range_errors += 1
                self._skip_header(i)
                i += 1
                continue
            out.append(Frame(values, index, tables))
            frames += 1
            i = end
            if self._line or not self._line_valid:
                self._line.clear()  # an unterminated line before a frame is not text
                self._line_valid = True
        stats.frames += frames
        del buf[:i]
        return out

    @staticmethod
    def _buf_has_header(buf: bytearray) -> bool:
        return STREAM_HEADER in buf

    def _partial_ok(self, buf: bytearray, i: int, n: int) -> bool:
        """Whether the bytes of an incomplete candidate so far pass the n-bytes and id checks."""
        if i + 1 < n and buf[i + 1] != self.n_bytes:
            return False
        for off, pid in self._id_offsets:
            if i + off >= n:
                break
            if buf[i + off] != pid:
                return False
        return True

    # --- text --------------------------------------------------------------------------------

    def _skip_header(self, i: int) -> None:
        """Skip a single rejected header byte; 19 is not printable, so it breaks any line."""
        self.stats.skipped_bytes += 1
        self._line.clear()
        self._line_valid = False

    def _skip(self, buf: bytearray, start: int, end: int, out: list[Frame | Text]) -> None:
        """Skip ``buf[start:end]``, passing its text lines to ``out``."""
        self.stats.skipped_bytes += end - start
        segment = bytes(buf[start:end])
        line = self._line
        if b"\n" not in segment and b"\r" not in segment:
            parts = [segment]  # the common case for binary noise: no regex
        else:
            parts = _EOL.split(segment)
        last = len(parts) - 1
        for k, part in enumerate(parts):
            # rstrip leaves everything up to the last non-printable byte: empty iff all printable.
            if part.rstrip(_PRINTABLE):
                line.clear()
                self._line_valid = False
            elif self._line_valid:
                line += part
                if len(line) > self.max_text:
                    line.clear()
                    self._line_valid = False
                    self.stats.text_dropped += 1
            if k < last:  # a line ending follows this part
                if self._line_valid:
                    text = line.decode("ascii").strip()
                    if len(text) >= self.min_text:
                        out.append(Text(text))
                        self.stats.text_lines += 1
                line.clear()
                self._line_valid = True


# Buffers up to this many frames long check each candidate's checksum with a direct sum.
_DIRECT_SUM_FRAMES = 4


def _running_sums(buf: bytearray) -> bytes:
    """Prefix sums mod 256 of ``buf`` with a leading zero, as bytes for fast indexing."""
    acc = np.cumsum(np.frombuffer(buf, dtype=np.uint8), dtype=np.uint8)
    return b"\x00" + acc.tobytes()


_EOL = re.compile(rb"[\r\n]")
# Bytes a text line may hold.
_PRINTABLE = bytes(range(0x20, 0x7F)) + b"\t"


@dataclass(slots=True)
class ReplyStats:
    """Counters of a ReplyReader."""

    bytes_in: int = 0
    replies: int = 0
    range_errors: int = 0  # replies dropped because a value was outside its documented range
    discarded_bytes: int = 0


class ReplyReader:
    """Decoder of the bare replies to Sensors (142) and Query List (149) for one packet list.

    Replies carry no header or checksum (OI note 8), so the reader can only count bytes: a reply
    is complete after exactly the expected length. With ``check_ranges`` a reply holding a
    scalar outside its documented range (e.g. a light bump of 22802) is taken as misaligned:
    it and everything buffered after it are discarded. The link should also call
    :meth:`reset` before each request and on a reply timeout (flush, as libcreate does).
    """

    def __init__(self, packet_ids: Sequence[int], *, check_ranges: bool = True) -> None:
        layout = _Layout(packet_ids)
        self.packet_ids = layout.ids
        self.expected = layout.data_size
        self.stats = ReplyStats()
        self._struct = struct.Struct(">" + "".join(struct_format(pid) for pid in layout.ids))
        self._flat = layout.flat
        self._conversions = layout.conversions
        self._ranges = layout.ranges if check_ranges else ()
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes of a reply that has not completed yet."""
        return len(self._buf)

    def reset(self) -> None:
        """Drop a partial reply (before a new request, or when one timed out)."""
        self.stats.discarded_bytes += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[dict[int, int]]:
        """Consume bytes; return each completed reply as ``{packet_id: value}`` (flattened)."""
        self.stats.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[dict[int, int]] = []
        size = self.expected
        i = 0
        while len(buf) - i >= size:
            values = list(self._struct.unpack_from(buf, i))
            i += size
            if any(not lo <= values[pos] <= hi for pos, lo, hi in self._ranges):
                self.stats.range_errors += 1
                self.stats.discarded_bytes += len(buf)  # this reply and all after it
                buf.clear()
                return out
            for pos, table in self._conversions:
                values[pos] = table[values[pos]]
            out.append(dict(zip(self._flat, values, strict=True)))
            self.stats.replies += 1
        del buf[:i]
        return out
