"""Tests oi.stream for framing, resynchronisation, text, chunking invariance, and bounded memory."""

from __future__ import annotations

import random
from collections.abc import Sequence

import pytest
from hypothesis import given
from hypothesis import strategies as st

from oi import packets as P
from oi.commands import stream_frame_size
from oi.packets import PACKETS, BumpsWheelDrops, OIMode
from oi.stream import Frame, ReplyReader, StreamParser, Text

GROUP_100 = [100]
SMALL = [7, 35]  # values 0..15 and 0..3: frame data never contains the header 19
MIXED = [7, 19, 35, 106, 43, 44]


def make_frame(ids: Sequence[int], values: dict[int, int]) -> bytes:
    """A stream frame carrying ``values`` (flattened members) for ``ids``, with its checksum."""
    body = bytearray()
    for pid in ids:
        body.append(pid)
        row = PACKETS[pid]
        if row.kind == "group":
            body += P.encode(pid, {m: values[m] for m in row.members})
        else:
            body += P.encode(pid, values[pid])
    frame = bytes([19, len(body)]) + body
    return frame + bytes([-sum(frame) & 0xFF])


def values_for(ids: Sequence[int]) -> st.SearchStrategy[dict[int, int]]:
    flat = {m: st.integers(PACKETS[m].min, PACKETS[m].max) for p in ids for m in P.members(p)}
    return st.fixed_dictionaries(flat)


def random_values(ids: Sequence[int], rng: random.Random) -> dict[int, int]:
    return {m: rng.randint(PACKETS[m].min, PACKETS[m].max) for p in ids for m in P.members(p)}


def frames_of(events: Sequence[Frame | Text]) -> list[dict[int, int]]:
    return [dict(e) for e in events if isinstance(e, Frame)]


def feed_chunks(parser: StreamParser, data: bytes, cuts: Sequence[int]) -> list[Frame | Text]:
    events: list[Frame | Text] = []
    start = 0
    for cut in sorted(set(cuts)):
        events += parser.feed(data[start:cut])
        start = cut
    events += parser.feed(data[start:])
    return events


# --- basic decoding ------------------------------------------------------------------------


def test_spec_example_frame() -> None:
    parser = StreamParser([29, 13])
    (frame,) = parser.feed(bytes([19, 5, 29, 2, 25, 13, 0, 163]))
    assert isinstance(frame, Frame)
    assert dict(frame) == {29: 537, 13: 0}
    assert parser.stats.frames == 1 and parser.stats.skipped_bytes == 0


def test_groups_are_flattened_typed_and_in_requested_order() -> None:
    rng = random.Random(3)
    ids = [35, 100]
    values = random_values(ids, rng)
    values[35] = 2
    values[7] = 3
    (frame,) = StreamParser(ids).feed(make_frame(ids, values))
    assert isinstance(frame, Frame)
    # 35 is requested twice (alone and in the group): one key, at its group position.
    assert list(frame) == list(range(7, 59))
    assert frame[43] == values[43]
    assert frame[35] is OIMode.SAFE
    assert frame[7] == BumpsWheelDrops.BUMP_RIGHT | BumpsWheelDrops.BUMP_LEFT
    assert isinstance(frame[7], BumpsWheelDrops)
    assert len(frame) == 52 and 58 in frame and 59 not in frame
    with pytest.raises(KeyError):
        frame[59]


def test_iteration_follows_requested_order() -> None:
    ids = [44, 7, 106]
    values = random_values(ids, random.Random(5))
    (frame,) = StreamParser(ids).feed(make_frame(ids, values))
    assert isinstance(frame, Frame)
    assert list(frame) == [44, 7, 46, 47, 48, 49, 50, 51]
    assert dict(frame) == values


def test_out_of_enum_mode_is_a_plain_int() -> None:
    frame = bytes([19, 2, 35, 4])
    (event,) = StreamParser([35]).feed(frame + bytes([-sum(frame) & 0xFF]))
    assert isinstance(event, Frame)
    assert type(event[35]) is int and event[35] == 4


def test_constructor_refuses_bad_lists() -> None:
    with pytest.raises(ValueError, match=r"packet_ids\[1\] must be one of"):
        StreamParser([7, 59])
    with pytest.raises(ValueError, match="got none"):
        StreamParser([])
    with pytest.raises(ValueError, match="n-bytes 324"):
        StreamParser([100, 100, 100, 100])
    with pytest.raises(ValueError, match="min_text"):
        StreamParser([7], min_text=0)


# --- text ----------------------------------------------------------------------------------


def test_text_lines_between_frames() -> None:
    rng = random.Random(11)
    f1, f2 = (make_frame(MIXED, random_values(MIXED, rng)) for _ in range(2))
    banner = (
        b"bl-start\r\nSTR730\r\n2012-03-22-1549-L   \r\n"
        b"r3-robot/tags/release-stm32-3.7.7:6913 CLEAN\r\n\r\n"
    )
    charging = b"bat:   min 0  sec 12  mV 16211  mA -16  tenths-deg-C 280  mAH 0  state 1\r\n"
    parser = StreamParser(MIXED)
    events = parser.feed(banner + f1 + charging + f2)
    kinds = [type(e).__name__ for e in events]
    assert kinds == ["Text", "Text", "Text", "Text", "Frame", "Text", "Frame"]
    texts = [e.line for e in events if isinstance(e, Text)]
    assert texts[3] == "r3-robot/tags/release-stm32-3.7.7:6913 CLEAN"
    assert texts[2] == "2012-03-22-1549-L"
    assert texts[4].startswith("bat:   min 0  sec 12  mV 16211")
    assert parser.stats.text_lines == 5
    assert parser.stats.skipped_bytes == len(banner) + len(charging)


def test_binary_before_text_spoils_only_that_line() -> None:
    parser = StreamParser(SMALL)
    events = parser.feed(b"\xfdRoomba by iRobot!\nstm32\n\x00\x01ab\x13cd\n2018-07-19-1005-L\n")
    assert [e.line for e in events if isinstance(e, Text)] == ["stm32", "2018-07-19-1005-L"]


def test_overlong_text_is_dropped() -> None:
    parser = StreamParser(SMALL, max_text=16)
    events = parser.feed(b"x" * 40 + b"\nshort line\n")
    assert events == [Text("short line")]
    assert parser.stats.text_dropped == 1


# --- robustness properties -----------------------------------------------------------------


def stream_with_noise(
    ids: Sequence[int],
) -> st.SearchStrategy[bytes]:
    piece = st.one_of(
        values_for(ids).map(lambda v: make_frame(ids, v)),
        values_for(ids).map(lambda v: make_frame(ids, v)[: len(make_frame(ids, v)) // 2]),
        st.binary(max_size=30),
        st.sampled_from([b"\x13", b"\x13\x13", b"bat: min 0 sec 1\r\n", b"\r\n", b"\x13\x04"]),
    )
    return st.lists(piece, max_size=12).map(b"".join)


@given(
    st.sampled_from([SMALL, MIXED, GROUP_100]).flatmap(
        lambda ids: st.tuples(
            st.just(ids),
            stream_with_noise(ids),
            st.lists(st.integers(0, 1200), max_size=20),
        )
    )
)
def test_events_do_not_depend_on_chunking(case: tuple[list[int], bytes, list[int]]) -> None:
    ids, data, cuts = case
    whole = StreamParser(ids)
    expected = whole.feed(data)
    for chunks in (cuts, list(range(len(data)))):  # arbitrary cuts, then byte by byte
        parser = StreamParser(ids)
        got = feed_chunks(parser, data, [c for c in chunks if c <= len(data)])
        assert got == expected
        assert parser.stats == whole.stats


@given(
    st.sampled_from([SMALL, MIXED, GROUP_100]).flatmap(
        lambda ids: st.tuples(
            st.just(ids),
            stream_with_noise(ids),
            st.lists(values_for(ids), min_size=3, max_size=3),
        )
    )
)
def test_recovers_after_any_garbage(case: tuple[list[int], bytes, list[dict[int, int]]]) -> None:
    ids, garbage, values = case
    parser = StreamParser(ids)
    events = parser.feed(garbage + b"".join(make_frame(ids, v) for v in values))
    frames = frames_of(events)
    # A false frame can only overlap the first intact frame (and that needs an 8-bit checksum
    # collision); the frames after it are always recovered.
    assert frames[-2:] == values[1:]
    if ids == SMALL:
        assert parser.pending == 0


def test_recovers_from_false_header_with_large_n_bytes() -> None:
    # A 19 followed by an n-bytes far beyond the real frame must not stall the parser.
    rng = random.Random(2)
    good = make_frame(MIXED, random_values(MIXED, rng))
    parser = StreamParser(MIXED)
    events = parser.feed(bytes([19, 250, 7, 0, 0]) + good)
    assert frames_of(events) == [dict(StreamParser(MIXED).feed(good)[0])]
    assert parser.stats.false_headers == 1


@given(st.lists(st.binary(max_size=400), max_size=30), st.sampled_from([SMALL, GROUP_100]))
def test_never_raises_and_memory_stays_bounded(chunks: list[bytes], ids: list[int]) -> None:
    parser = StreamParser(ids, max_text=64)
    frame_bytes = 0
    for chunk in chunks:
        for event in parser.feed(chunk):
            if isinstance(event, Frame):
                frame_bytes += parser.frame_size
            else:
                assert 4 <= len(event.line) <= 64
        assert parser.pending < parser.frame_size
        assert len(parser._line) <= 64
    s = parser.stats
    assert s.bytes_in == sum(map(len, chunks))
    assert s.bytes_in == frame_bytes + s.skipped_bytes + parser.pending


def test_random_noise_megabyte_bounded() -> None:
    rng = random.Random(99)
    parser = StreamParser(GROUP_100)
    for _ in range(64):
        parser.feed(rng.randbytes(16384))
        assert parser.pending < parser.frame_size
    assert parser.stats.bytes_in == 64 * 16384


def _single_corruptions(ids: Sequence[int], rng: random.Random) -> tuple[int, int, int]:
    """Every single-byte change of one frame, followed by an intact frame: (trials, false
    frames accepted, intact frames lost)."""
    frame = make_frame(ids, random_values(ids, rng))
    after = make_frame(ids, random_values(ids, rng))
    expected_after = frames_of(StreamParser(ids).feed(after))
    trials = false = lost = 0
    for pos in range(len(frame)):
        for value in range(256):
            if value == frame[pos]:
                continue
            bad = bytearray(frame)
            bad[pos] = value
            frames = frames_of(StreamParser(ids).feed(bytes(bad) + after))
            trials += 1
            false += sum(1 for f in frames if f != expected_after[0])
            lost += expected_after[0] not in frames
    return trials, false, lost


@pytest.mark.parametrize("ids", [SMALL, MIXED, GROUP_100])
def test_a_single_corrupted_byte_is_never_accepted(ids: list[int]) -> None:
    # One changed byte shifts the byte sum by a non-zero amount mod 256, so the corrupted frame
    # itself can never pass; a false frame starting inside it would need a header, n-bytes,
    # ids and a checksum collision. Exhaustive over positions and values, measured.
    trials, false, lost = _single_corruptions(ids, random.Random(len(ids)))
    assert trials == 255 * stream_frame_size(ids)
    assert false == 0
    assert lost == 0


# --- unframed replies ----------------------------------------------------------------------


@given(values_for([100]), st.lists(st.integers(0, 80), max_size=6))
def test_reply_reader_sensors_100(values: dict[int, int], cuts: list[int]) -> None:
    reader = ReplyReader([100])
    raw = P.encode(100, values)
    replies: list[dict[int, int]] = []
    start = 0
    for cut in sorted(set(cuts)):
        replies += reader.feed(raw[start:cut])
        start = cut
    replies += reader.feed(raw[start:])
    assert replies == [values]
    assert reader.pending == 0 and reader.stats.replies == 1


def test_reply_reader_query_list_and_range_check() -> None:
    reader = ReplyReader([7, 35, 46])
    assert reader.expected == 4
    (reply,) = reader.feed(bytes([1, 3, 0x0F, 0xFF]))
    assert reply == {7: 1, 35: 3, 46: 4095}
    assert reply[35] is OIMode.FULL
    # 22802 is far outside 0..4095: a misaligned reply (OI note 8) is dropped with what follows.
    assert reader.feed(bytes([1, 3]) + (22802).to_bytes(2, "big") + b"\x01\x02") == []
    assert reader.stats.range_errors == 1 and reader.pending == 0
    assert reader.feed(bytes([0, 4, 0, 1])) == [{7: 0, 35: 4, 46: 1}]  # mode 4 is allowed
    reader.feed(b"\x01")
    reader.reset()
    assert reader.pending == 0
    unchecked = ReplyReader([46], check_ranges=False)
    assert unchecked.feed((22802).to_bytes(2, "big")) == [{46: 22802}]


def test_check_ranges_rejects_out_of_range_frames_with_good_checksums() -> None:
    ids = [35, 46]
    body = bytes([35, 4, 46]) + (22802).to_bytes(2, "big")  # mode 4 is fine, 22802 is not
    head = bytes([19, len(body)]) + body
    frame = head + bytes([-sum(head) & 0xFF])
    good = make_frame(ids, {35: 1, 46: 4095})
    strict = StreamParser(ids, check_ranges=True)
    assert frames_of(strict.feed(frame + good)) == [{35: 1, 46: 4095}]
    assert strict.stats.range_errors == 1
    lenient = StreamParser(ids)
    assert frames_of(lenient.feed(frame + good)) == [{35: 4, 46: 22802}, {35: 1, 46: 4095}]
