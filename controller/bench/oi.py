"""Measures OI stream decoding speed on group-100 frames with corrupted bytes, against a
per-byte parser.

Builds a long Stream (148) of ID-100 frames (84 bytes each, every value drawn uniformly from
its documented range), corrupts a fraction of the bytes, then times ``oi.stream.StreamParser``
on the clean and on the corrupted stream, fed in serial-sized chunks, with and without reading
the typed fields a robot agent uses. The same-run baseline is a libcreate-style per-byte state
machine in Python that decodes accepted frames with ``oi.packets.decode``.

``line_rate_ratio`` is decoded bytes per second over the 11 520 B/s a 115 200-baud line
carries: how many robots' streams one core could parse.
"""

from __future__ import annotations

import argparse
import random
import time
from collections.abc import Callable, Sequence
from typing import Any

from oi import packets
from oi.stream import Frame, StreamParser

LINE_BYTES_PER_S = 115200 // 10
GROUP = 100
# What a robot agent reads each period: safety, battery, odometry, dirt, docking.
AGENT_FIELDS = (7, 9, 10, 11, 12, 14, 15, 17, 21, 22, 25, 26, 34, 35, 43, 44, 45)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=50_000, help="frames in the stream")
    parser.add_argument(
        "--corrupt", type=float, default=0.01, help="fraction of bytes corrupted (0..0.5)"
    )
    parser.add_argument("--chunk", type=int, default=4096, help="bytes per feed() call")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs; the best is kept")
    parser.add_argument(
        "--baseline-frames", type=int, default=10_000, help="frames given to the slow baseline"
    )
    parser.add_argument("--seed", type=int, default=1)


def _frame(values: dict[int, int]) -> bytes:
    body = bytes([GROUP]) + packets.encode(GROUP, values)
    head = bytes([19, len(body)]) + body
    return head + bytes([-sum(head) & 0xFF])


def _make_stream(n: int, rng: random.Random) -> tuple[list[bytes], list[dict[int, int]]]:
    frames: list[bytes] = []
    values: list[dict[int, int]] = []
    for _ in range(n):
        v = {
            m: rng.randint(packets.PACKETS[m].min, packets.PACKETS[m].max)
            for m in packets.members(GROUP)
        }
        frames.append(_frame(v))
        values.append(v)
    return frames, values


def _corrupt(data: bytes, fraction: float, rng: random.Random) -> tuple[bytes, set[int]]:
    out = bytearray(data)
    positions = rng.sample(range(len(out)), round(len(out) * fraction))
    for pos in positions:
        out[pos] ^= rng.randint(1, 255)  # always a different byte
    return bytes(out), set(positions)


def _timed(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    best = float("inf")
    result: Any = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def _parse(
    data: bytes, chunk: int, read_fields: bool, check_ranges: bool = False
) -> tuple[StreamParser, list[Frame]]:
    parser = StreamParser([GROUP], check_ranges=check_ranges)
    frames: list[Frame] = []
    sink = 0
    for start in range(0, len(data), chunk):
        for event in parser.feed(data[start : start + chunk]):
            if isinstance(event, Frame):
                frames.append(event)
                if read_fields:
                    for pid in AGENT_FIELDS:
                        sink += event[pid]  # int arithmetic; ^ on IntFlag builds members
    return parser, frames


class NaiveParser:
    """The baseline: libcreate's per-byte state machine (serial_stream.cpp) in Python.

    HEADER -> NBYTES (must match) -> ID (must match) -> data -> CHECKSUM; on any failure it
    goes back to looking for a header at the next byte, without rescanning the bytes it has
    consumed, then decodes an accepted frame packet by packet.
    """

    def __init__(self, packet_ids: Sequence[int]) -> None:
        self.ids = list(packet_ids)
        self.n_bytes = sum(1 + packets.size(p) for p in self.ids)
        self.frames = 0
        self.checksum_errors = 0
        self._state = 0
        self._body = bytearray()
        self._sum = 0

    def feed(self, data: bytes) -> list[dict[int, int]]:
        out: list[dict[int, int]] = []
        for byte in data:
            if self._state == 0:
                if byte == 19:
                    self._state, self._sum = 1, byte
            elif self._state == 1:
                if byte == self.n_bytes:
                    self._state, self._sum = 2, self._sum + byte
                    self._body.clear()
                else:
                    self._state = 0
            elif self._state == 2:
                self._body.append(byte)
                self._sum += byte
                if len(self._body) == self.n_bytes:
                    self._state = 3
            else:
                self._state = 0
                if (self._sum + byte) & 0xFF:
                    self.checksum_errors += 1
                    continue
                decoded = self._decode(bytes(self._body))
                if decoded is not None:
                    out.append(decoded)
                    self.frames += 1
        return out

    def _decode(self, body: bytes) -> dict[int, int] | None:
        values: dict[int, int] = {}
        pos = 0
        for pid in self.ids:
            if body[pos] != pid:
                return None
            size = packets.size(pid)
            decoded = packets.decode(pid, body[pos + 1 : pos + 1 + size])
            if isinstance(decoded, dict):
                values.update(decoded)
            else:
                values[pid] = decoded
            pos += 1 + size
        return values


def _naive(data: bytes, chunk: int) -> NaiveParser:
    parser = NaiveParser([GROUP])
    for start in range(0, len(data), chunk):
        parser.feed(data[start : start + chunk])
    return parser


def _match(decoded: list[Frame], expected: list[dict[int, int]]) -> int:
    """How many decoded frames equal an intact frame, in order (two-pointer walk)."""
    keyed = [tuple(sorted(v.items())) for v in expected]
    matched = j = 0
    for frame in decoded:
        key = tuple(sorted(frame.items()))
        k = j
        while k < len(keyed) and keyed[k] != key:
            k += 1
        if k < len(keyed):
            matched += 1
            j = k + 1
    return matched


def _rates(nbytes: int, frames: int, seconds: float) -> dict[str, float]:
    return {
        "seconds": round(seconds, 4),
        "bytes_per_s": round(nbytes / seconds),
        "frames_per_s": round(frames / seconds),
        "line_rate_ratio": round(nbytes / seconds / LINE_BYTES_PER_S, 1),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    if not 0.0 <= args.corrupt <= 0.5:
        raise ValueError(f"--corrupt must be in 0..0.5, got {args.corrupt}")
    if args.frames < 1 or args.chunk < 1 or args.repeat < 1 or args.baseline_frames < 1:
        raise ValueError("--frames, --chunk, --repeat and --baseline-frames must be >= 1")
    rng = random.Random(args.seed)
    frames, values = _make_stream(args.frames, rng)
    clean = b"".join(frames)
    dirty, hit = _corrupt(clean, args.corrupt, rng)
    size = len(frames[0])
    intact = [
        k for k in range(args.frames) if not any(p in hit for p in range(k * size, (k + 1) * size))
    ]

    t_clean, (_, clean_frames) = _timed(lambda: _parse(clean, args.chunk, False), args.repeat)
    t_dirty, (parser, dirty_frames) = _timed(lambda: _parse(dirty, args.chunk, False), args.repeat)
    t_read, _ = _timed(lambda: _parse(dirty, args.chunk, True), args.repeat)
    t_ranges, (ranged, ranged_frames) = _timed(
        lambda: _parse(dirty, args.chunk, False, True), args.repeat
    )
    expected = [values[k] for k in intact]
    matched = _match(dirty_frames, expected)
    ranged_matched = _match(ranged_frames, expected)
    corrupted_frames = args.frames - len(intact)

    nb = min(args.baseline_frames, args.frames)
    base_clean = clean[: nb * size]
    base_dirty = dirty[: nb * size]
    base_intact = sum(1 for k in intact if k < nb)
    t_base_clean, _ = _timed(lambda: _naive(base_clean, args.chunk), 1)
    t_base_dirty, naive = _timed(lambda: _naive(base_dirty, args.chunk), 1)
    ours_on_base = _parse(base_dirty, args.chunk, False)[1]

    stats = parser.stats
    dirty_rates = _rates(len(dirty), len(dirty_frames), t_dirty)
    base_rates = _rates(len(base_dirty), naive.frames, t_base_dirty)
    return {
        "benchmark": "oi",
        "frames_total": args.frames,
        "frame_bytes": size,
        "corrupt_fraction": args.corrupt,
        "chunk_bytes": args.chunk,
        # Headline: corrupted stream, parse only (fields typed lazily on access).
        **dirty_rates,
        "frames_expected": len(intact),
        "frames_decoded": len(dirty_frames),
        "frames_matched": matched,
        "frames_missed": len(intact) - matched,
        "false_frames_accepted": len(dirty_frames) - matched,
        "false_accept_rate_per_corrupted_frame": round(
            (len(dirty_frames) - matched) / max(1, corrupted_frames), 5
        ),
        "checksum_errors": stats.checksum_errors,
        "false_headers": stats.false_headers,
        "skipped_bytes": stats.skipped_bytes,
        "text_lines_from_noise": stats.text_lines,
        "clean": {**_rates(len(clean), len(clean_frames), t_clean), "frames": len(clean_frames)},
        "corrupt_reading_agent_fields": {
            **_rates(len(dirty), len(dirty_frames), t_read),
            "fields_per_frame": len(AGENT_FIELDS),
        },
        "corrupt_check_ranges": {
            **_rates(len(dirty), len(ranged_frames), t_ranges),
            "frames_matched": ranged_matched,
            "false_frames_accepted": len(ranged_frames) - ranged_matched,
            "range_errors": ranged.stats.range_errors,
        },
        "baseline_naive_per_byte": {
            "frames_total": nb,
            "clean": _rates(len(base_clean), nb, t_base_clean),
            "corrupt": {
                **base_rates,
                "frames_expected": base_intact,
                "frames_decoded": naive.frames,
                "ours_frames_decoded": len(ours_on_base),
            },
        },
        "speedup_vs_baseline": round(dirty_rates["bytes_per_s"] / base_rates["bytes_per_s"], 1),
    }
