"""Tests the sans-I/O SCIP 2.0 layer's codecs, checksums, the byte examples of docs/scip-notes.md
§9, and parser robustness."""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.lidar.scip import checksum, data_lines, decode, decode_int, encode, encode_int
from controller.lidar.scip_device import DeviceIdentity, ScipServer, cluster_min
from controller.lidar.scip_host import (
    Event,
    Parameters,
    ReplyError,
    Resync,
    ScanError,
    ScanReply,
    ScipClient,
    StatusInfo,
    StatusReply,
    TimeReply,
    VersionInfo,
)
from controller.lidar.urg import urg04lx_identity

# --- the byte examples of docs/scip-notes.md §9, kept here so CI needs no shared dir;
# test_examples_are_the_references_own checks they are copied faithfully.
E1_VV_UG01 = (
    b"VV\n00P\n"
    b"VEND:Hokuyo Automatic Co.,Ltd.;[\n"
    b"PROD:SOKUIKI Sensor URG-04LX-UG01(Simple-URG);[\n"
    b"FIRM:3.4.03(17/Dec./2012);T\n"
    b"PROT:SCIP 2.0;N\n"
    b"SERI:H1510998;V\n\n"
)
E1_CLASSIC_LINES = [
    b"PROD:SOKUIKI Sensor URG-04LX;[",
    b"FIRM:3.1.00(18/Jan./2007);`",
    b"SERI:H0614967;V",
]
E2_PP = (
    b"PP\n00P\n"
    b"MODL:URG-04LX(Hokuyo Automatic Co.,Ltd.);N\n"
    b"DMIN:20;4\n"
    b"DMAX:5600;_\n"
    b"ARES:1024;\\\n"
    b"AMIN:44;7\n"
    b"AMAX:725;o\n"
    b"AFRT:384;6\n"
    b"SCAN:600;e\n\n"
)
E3_II = (
    b"II\n00P\n"
    b"MODL:URG-04LX(Hokuyo Automatic Co.,Ltd.);N\n"
    b"LASR:OFF;7\n"
    b"SCSP:Initial(600[rpm])<-Default setting by user;A\n"
    b"MESM:IDLE;:\n"
    b"SBPS:19200[bps]<-Default setting by user;A\n"
    b"TIME:081615;N\n"
    b"STAT:Sensor works well.;8\n\n"
)
E4 = [
    (b"BM\n00P\n\n", "BM", "00"),
    (b"BM\n02R\n\n", "BM", "02"),
    (b"QT\n00P\n\n", "QT", "00"),
    (b"RS\n00P\n\n", "RS", "00"),
    (b"SCIP2.0\n0\n\n", "SCIP2.0", "00"),
    (b"SCIP2.0\n0Ee\n\n", "SCIP2.0", "0E"),
]
E4_SUMS = {
    "00": "P",
    "99": "b",
    "02": "R",
    "0E": "e",
    "01": "Q",
    "04": "T",
    "0D": "d",
    "0F": "f",
    "10": "Q",
    "0M": "m",
}
E5_LINE1 = b"00600600611N0060070060060070060060060060060070060060070fa0dG0fa0S"
E5_LINE2 = b"fa0fa0dG0@U0@G0@B0@B0@:0@70@40@10?`0?Y0?Y0?U0?E0>k0>k0>k0>m0>m0?F"
E5_LAST = b"00000000000000000000000000000000000006000006006006000000000000h"
E6_MD = b"MD0384038601001\n00P\n\nMD0384038601000\n99b\n0N90W\n0?X0CB1DhI\n\n"
E7_LINE = b"CBooS"
E8_TM = b"TM0\n00P\n\nTM1\n00P\n00?Xg\n\nTM2\n00P\n\n"
E9_GD_OFF = b"GD0044072501\n10Q\n\n"
E9_MD_BAD = b"MD0725004401000\n05U\n\n"


def feed_all(data: bytes) -> list[Event]:
    return ScipClient().feed(data)


# --------------------------------------------------------------------------- codecs


def test_spec_encoding_examples() -> None:
    assert encode([1234], 2) == b"CB"
    assert encode([5432], 3) == b"1Dh"
    assert encode([16_000_000], 4) == b"m2@0"
    assert decode(b"CB", 2).tolist() == [1234]
    assert decode_int(b"1Dh") == 5432
    assert decode_int(b"m2@0") == 16_000_000


@pytest.mark.parametrize("width", [2, 3, 4])
@given(data=st.data())
def test_encoding_round_trips_over_full_range(width: int, data: st.DataObject) -> None:
    top = 64**width - 1
    values = data.draw(
        st.lists(st.integers(0, top) | st.sampled_from([0, 1, top - 1, top]), max_size=800)
    )
    chars = encode(values, width)
    assert len(chars) == width * len(values)
    assert all(0x30 <= c <= 0x6F for c in chars)
    assert decode(chars, width).tolist() == values


@given(st.integers(0, 64**3 - 1))
def test_int_helpers_agree_with_array_codec(v: int) -> None:
    assert encode_int(v, 3) == encode([v], 3)
    assert decode_int(encode_int(v, 3)) == v


@pytest.mark.parametrize(("values", "width"), [([4096], 2), ([-1], 3), ([64**3], 3), ([0], 5)])
def test_encode_rejects_out_of_range(values: list[int], width: int) -> None:
    with pytest.raises(ValueError, match=r"values|width"):
        encode(values, width)


def test_decode_rejects_bad_chars_and_lengths() -> None:
    with pytest.raises(ValueError, match="0x30"):
        decode(b"0p0", 3)
    with pytest.raises(ValueError, match="multiple"):
        decode(b"0000", 3)


# --------------------------------------------------------------------------- checksums


@pytest.mark.parametrize(("status", "char"), sorted(E4_SUMS.items()))
def test_status_sums_of_the_reference(status: str, char: str) -> None:
    assert chr(checksum(status.encode())) == char


def test_worked_checksums_of_the_reference() -> None:
    assert sum(b"DMIN:20") == 0x1C4 and chr(checksum(b"DMIN:20")) == "4"
    assert sum(b"VEND:Hokuyo Automatic Co.,Ltd.") == 0xA2B
    assert chr(checksum(b"VEND:Hokuyo Automatic Co.,Ltd.")) == "["
    assert chr(checksum(b"ZR3h")) == "7" and decode_int(b"ZR3h") == 11_149_560
    assert chr(checksum(b"0?X0CB1Dh")) == "I"


@pytest.mark.parametrize("line", [E5_LINE1, E5_LINE2, E5_LAST, E7_LINE])
def test_captured_data_line_sums(line: bytes) -> None:
    assert line[-1] == checksum(line[:-1])


@given(st.binary(min_size=1, max_size=200).map(lambda b: bytes(0x30 + x % 64 for x in b)))
def test_data_lines_cut_at_64_with_valid_sums(payload: bytes) -> None:
    lines = data_lines(payload).split(b"\n")
    assert lines[-1] == b""
    lines = lines[:-1]
    assert all(len(x) == 65 for x in lines[:-1]) and 2 <= len(lines[-1]) <= 65
    assert all(x[-1] == checksum(x[:-1]) for x in lines)
    assert b"".join(x[:-1] for x in lines) == payload


# --------------------------------------------------------------------------- reference examples


def test_e1_version_ug01_and_classic_lines() -> None:
    (ev,) = feed_all(E1_VV_UG01)
    assert isinstance(ev, VersionInfo)
    assert ev.fields == {
        "VEND": "Hokuyo Automatic Co.,Ltd.",
        "PROD": "SOKUIKI Sensor URG-04LX-UG01(Simple-URG)",
        "FIRM": "3.4.03(17/Dec./2012)",
        "PROT": "SCIP 2.0",
        "SERI": "H1510998",
    }
    for line in E1_CLASSIC_LINES:
        assert line[-1] == checksum(line[:-2])


def test_e2_parameters_decode_to_the_urg04lx_geometry() -> None:
    (ev,) = feed_all(E2_PP)
    assert isinstance(ev, Parameters)
    assert ev.model == "URG-04LX(Hokuyo Automatic Co.,Ltd.)"
    assert (ev.dmin_mm, ev.dmax_mm, ev.ares, ev.amin, ev.amax, ev.afrt, ev.scan_rpm) == (
        20,
        5600,
        1024,
        44,
        725,
        384,
        600,
    )
    assert np.degrees(ev.step_angle(44)) == pytest.approx(-119.53125)
    assert np.degrees(ev.step_angle(725)) == pytest.approx(119.8828125)
    assert ev.step_angle(384) == 0.0


def test_e3_status_info() -> None:
    (ev,) = feed_all(E3_II)
    assert isinstance(ev, StatusInfo)
    assert ev.fields["LASR"] == "OFF" and ev.fields["MESM"] == "IDLE"
    assert ev.fields["STAT"] == "Sensor works well."
    assert ev.fields["TIME"] == "081615"


@pytest.mark.parametrize(("raw", "command", "status"), E4)
def test_e4_status_replies(raw: bytes, command: str, status: str) -> None:
    (ev,) = feed_all(raw)
    assert isinstance(ev, StatusReply)
    assert (ev.command, ev.status) == (command, status)


def test_e5_captured_gd_lines_straddle_and_decode() -> None:
    # The reference quotes only the first, second and last data lines of the capture: check
    # what it documents of them: values 6, 6, 6, 4190, 6 and a value split across lines.
    p1, p2 = E5_LINE1[:-1], E5_LINE2[:-1]
    assert len(p1) == 64 and len(E5_LAST) - 1 == 62 and 31 * 64 + 62 == 682 * 3
    head = decode(p1[:15], 3).tolist()
    assert head == [6, 6, 6, 4190, 6]
    assert p1.endswith(b"0fa0") and p2.startswith(b"fa0")
    joined = decode((p1 + p2)[:126], 3)
    assert joined[21].item() == decode_int(b"0fa")
    assert (decode(E5_LAST[:-1][2:], 3) < 20).all()  # the tail is error codes


def test_e5_structure_parses_as_a_gd_reply() -> None:
    # Rebuild a reply with E5's framing: 682 values whose first 21 are the captured ones.
    captured = decode(E5_LINE1[:-1][:63], 3)
    values = np.concatenate([captured, np.full(682 - captured.size, 1000, dtype=np.int64)])
    payload = encode(values, 3)
    raw = b"GD0044072501\n00P\nZR3h7\n" + data_lines(payload) + b"\n"
    assert raw.count(b"\n") == 3 + 32 + 1 - 1 + 1
    assert data_lines(payload).split(b"\n")[0] == E5_LINE1[:63] + data_lines(payload)[63:65]
    (ev,) = feed_all(raw)
    assert isinstance(ev, ScanReply)
    assert (ev.command, ev.first, ev.last, ev.cluster, ev.timestamp_ms) == (
        "GD",
        44,
        725,
        1,
        11_149_560,
    )
    assert ev.ranges_mm.tolist() == values.tolist()


def test_e6_md_two_phase_reply() -> None:
    ack, scan = feed_all(E6_MD)
    assert isinstance(ack, StatusReply) and (ack.command, ack.status) == ("MD", "00")
    assert ack.echo == "MD0384038601001"
    assert isinstance(scan, ScanReply)
    assert scan.timestamp_ms == 123_456 and scan.remaining == 0 and scan.status == "99"
    assert scan.ranges_mm.tolist() == [1000, 1234, 5432]
    assert scan.steps().tolist() == [384, 385, 386]


def test_e7_two_char_data() -> None:
    assert data_lines(encode([1234, 4095], 2)) == E7_LINE + b"\n"
    raw = b"GS0384038501\n00P\n0N90W\n" + E7_LINE + b"\n\n"
    (ev,) = feed_all(raw)
    assert isinstance(ev, ScanReply) and ev.ranges_mm.tolist() == [1234, 4095]


def test_e8_time_mode() -> None:
    a, t, b = feed_all(E8_TM)
    assert isinstance(a, StatusReply) and a.echo == "TM0" and a.status == "00"
    assert isinstance(t, TimeReply) and t.timestamp_ms == 1000
    assert isinstance(b, StatusReply) and b.echo == "TM2"


def test_e9_error_replies_parse_and_are_what_the_server_sends() -> None:
    (gd,) = feed_all(E9_GD_OFF)
    assert isinstance(gd, StatusReply) and gd.status == "10" and gd.meaning == "laser is off"
    (md,) = feed_all(E9_MD_BAD)
    assert isinstance(md, StatusReply) and md.status == "05"
    server = ScipServer(urg04lx_identity())
    server.receive(b"GD0044072501\nMD0725004401000\n")
    assert server.output() == E9_GD_OFF + E9_MD_BAD


def test_server_speaks_the_captured_classic_strings() -> None:
    server = ScipServer(urg04lx_identity())
    server.receive(b"PP\nVV\n")
    out = server.output()
    assert out.startswith(E2_PP)
    for line in E1_CLASSIC_LINES:
        assert line + b"\n" in out
    server.receive(b"II\n")
    ii = server.output()
    # Identical to the capture except the firmware's TIME text.
    assert re.sub(rb"TIME:[^\n]*\n", b"", ii) == re.sub(rb"TIME:[^\n]*\n", b"", E3_II)


def test_examples_are_the_references_own(shared_dir: Path) -> None:
    # The reference writes LF as "␊", at the end of code lines and inline.
    text = (shared_dir / "reference" / "scip2.md").read_text()
    text = text.replace("␊\n", "\n").replace("␊", "\n").replace("\\`", "`")
    flat = re.sub(r"[ \t]+", "", text)

    def present(raw: bytes) -> bool:
        return re.sub(r"[ \t]+", "", raw.decode()) in flat

    for raw in (E1_VV_UG01, E2_PP, E3_II):
        assert present(raw.rstrip(b"\n")), raw
    for raw, _, _ in E4:
        assert present(raw), raw
    for line in (E5_LINE1, E5_LINE2, E5_LAST, *E1_CLASSIC_LINES):
        assert line.decode() in text
    for raw in (E8_TM, E9_GD_OFF, E9_MD_BAD):
        for reply in raw.split(b"\n\n")[:-1]:
            assert present(reply + b"\n\n"), reply
    assert "0?X0CB1DhI" in text and "0N90W" in text and "CBooS" in text


# --------------------------------------------------------------------------- server → client


def _server() -> ScipServer:
    return ScipServer(urg04lx_identity(), max_step=768)


scan_requests = st.tuples(
    st.integers(0, 768),
    st.integers(0, 768),
    st.integers(0, 99),
    st.sampled_from([2, 3]),
    st.booleans(),
).map(lambda t: (min(t[0], t[1]), max(t[0], t[1]), t[2], t[3], t[4]))


@given(
    req=scan_requests,
    seed=st.integers(0, 2**32 - 1),
    top=st.sampled_from([19, 4095, 5600, 64**3 - 1]),
    stamp=st.integers(0, (1 << 24) - 1),
)
def test_whole_scan_replies_round_trip(
    req: tuple[int, int, int, int, bool], seed: int, top: int, stamp: int
) -> None:
    first, last, cluster, width, multi = req
    ranges = np.random.default_rng(seed).integers(0, top + 1, 769)
    client, server = ScipClient(), _server()
    server.receive(b"BM\n")
    if multi:
        server.receive(client.start_md(first, last, cluster, 0, 1, encoding=width, tag="r1"))
    else:
        server.receive(client.get_scan_gd(first, last, cluster, encoding=width))
    raw = np.array(ranges, dtype=np.int64)
    server.on_scan(stamp, raw)
    events = [e for e in client.feed(server.output()) if isinstance(e, ScanReply | ScanError)]
    assert len(events) == 1
    ev = events[0]
    assert isinstance(ev, ScanReply)
    want = raw[first : last + 1]
    if cluster > 1:
        want = cluster_min(want, cluster)
    if width == 2:
        want = np.where(want > 4095, 0, want)
    assert (ev.first, ev.last, ev.cluster, ev.timestamp_ms) == (first, last, cluster, stamp)
    assert ev.ranges_mm.tolist() == want.tolist()
    assert ev.remaining == (0 if multi else None)
    if multi:
        assert ev.echo.endswith(";r1")
    assert client.checksum_errors == 0 and client.resyncs == 0


def test_cluster_min_ignores_error_codes() -> None:
    v = np.array([500, 7, 300, 6, 6, 6, 1000, 2000], dtype=np.int64)
    assert cluster_min(v, 3).tolist() == [300, 6, 1000]


def _stream_bytes(seed: int, n_scans: int = 4) -> bytes:
    rng = np.random.default_rng(seed)
    client, server = ScipClient(), _server()
    server.receive(client.request_version() + client.request_parameters() + client.laser_on())
    server.receive(client.start_md(44, 725, 1, 0, 0) + client.request_status())
    for k in range(n_scans):
        server.on_scan(100 * k, rng.integers(0, 5601, 769))
    server.receive(client.quit() + client.laser_on() + client.get_scan_gd(0, 768, 2, encoding=2))
    server.on_scan(100 * n_scans, rng.integers(0, 5601, 769))
    server.receive(b"XY\nTM0\nTM1\nTM2\n")
    return server.output()


STREAM = _stream_bytes(7)
CLEAN = feed_all(STREAM)


def _same(a: Sequence[Event], b: Sequence[Event]) -> bool:
    def key(e: Event) -> object:
        if isinstance(e, ScanReply):
            return (e.echo, e.timestamp_ms, e.ranges_mm.tolist())
        return e

    return [key(e) for e in a] == [key(e) for e in b]


def test_clean_stream_has_every_reply() -> None:
    kinds = [type(e).__name__ for e in CLEAN]
    assert kinds == [
        "VersionInfo",
        "Parameters",
        "StatusReply",  # BM
        "StatusReply",  # MD ack
        "StatusInfo",
        "ScanReply",
        "ScanReply",
        "ScanReply",
        "ScanReply",
        "StatusReply",  # QT
        "StatusReply",  # BM
        "ScanReply",  # GS
        "StatusReply",  # XY: undefined command
        "StatusReply",
        "TimeReply",
        "StatusReply",
    ]
    assert isinstance(CLEAN[12], StatusReply) and CLEAN[12].status == "0E"


@given(st.lists(st.integers(0, len(STREAM)), max_size=40))
def test_parser_is_invariant_under_chunking(cuts: list[int]) -> None:
    client = ScipClient()
    events: list[Event] = []
    bounds = [0, *sorted(cuts), len(STREAM)]
    for a, b in itertools.pairwise(bounds):
        events += client.feed(STREAM[a:b])
    assert _same(events, CLEAN)


@given(garbage=st.binary(max_size=300), cut=st.integers(0, 2000))
def test_parser_recovers_after_garbage(garbage: bytes, cut: int) -> None:
    client = ScipClient()
    events = client.feed(garbage + STREAM[:cut])
    events += client.feed(STREAM[cut:])
    real = [e for e in events if not isinstance(e, Resync | ReplyError | ScanError)]
    # The reply glued to the garbage may be lost; every later one decodes exactly.
    assert _same(real[-(len(CLEAN) - 1) :], CLEAN[1:])


@given(pos=st.integers(0, len(STREAM) - 1), delta=st.integers(1, 63))
def test_any_changed_data_char_is_caught(pos: int, delta: int) -> None:
    c = STREAM[pos]
    if c == 0x0A:
        return
    if 0x30 <= c <= 0x6F:
        bad = 0x30 + (c - 0x30 + delta) % 64
    else:
        bad = 0x30 + delta
    damaged = STREAM[:pos] + bytes([bad]) + STREAM[pos + 1 :]
    client = ScipClient()
    events = client.feed(damaged)
    assert not _same(events, CLEAN) or bad == c
    # Scans that survived are bit-exact copies of clean ones: damage never decodes silently.
    good = {(e.echo, e.timestamp_ms, tuple(e.ranges_mm)) for e in CLEAN if isinstance(e, ScanReply)}
    for e in events:
        if isinstance(e, ScanReply):
            assert (e.echo, e.timestamp_ms, tuple(e.ranges_mm)) in good


def test_buffer_is_bounded_without_terminators() -> None:
    client = ScipClient(max_buffer=4096)
    for _ in range(10):
        client.feed(b"x" * 1000)
    assert len(client._buf) <= 4096 and client.skipped_bytes >= 6000
    assert _same(client.feed(b"\n\n" + STREAM)[-len(CLEAN) :], CLEAN)


# --------------------------------------------------------------------------- argument checks


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"first": -1, "last": 10}, "first"),
        ({"first": 10, "last": 5}, "last"),
        ({"first": 0, "last": 10000}, "last"),
        ({"first": 0, "last": 10, "cluster": 100}, "cluster"),
        ({"first": 0, "last": 10, "scan_interval": 10}, "scan_interval"),
        ({"first": 0, "last": 10, "count": 100}, "count"),
        ({"first": 0, "last": 10, "encoding": 4}, "encoding"),
        ({"first": 0, "last": 10, "tag": "x" * 17}, "tag"),
        ({"first": 0, "last": 10, "tag": "a;b"}, "tag"),
    ],
)
def test_client_rejects_out_of_range_arguments(kwargs: dict[str, object], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        ScipClient().start_md(**kwargs)  # type: ignore[arg-type]


def test_request_formats() -> None:
    c = ScipClient()
    assert c.start_md(44, 725, 1, 0, 0) == b"MD0044072501000\n"
    assert c.start_md(0, 768, 3, 2, 5, encoding=2, tag="a.b") == b"MS0000076803205;a.b\n"
    assert c.get_scan_gd(44, 725) == b"GD0044072501\n"
    assert c.time_mode(1) == b"TM1\n"
    assert (c.request_version(), c.laser_on(), c.quit(), c.reset()) == (
        b"VV\n",
        b"BM\n",
        b"QT\n",
        b"RS\n",
    )
    with pytest.raises(ValueError, match="code"):
        c.time_mode(3)


@pytest.mark.parametrize(
    ("line", "status"),
    [
        (b"MD0044072501000x\n", "0C"),
        (b"MDx044072501000\n", "01"),
        (b"MD00440x2501000\n", "02"),
        (b"MD004407250x000\n", "03"),
        (b"MD0044076901000\n", "04"),
        (b"MD0044072501x00\n", "06"),
        (b"MD004407250100x\n", "07"),
        (b"ZZ\n", "0E"),
        (b"VV;" + b"a" * 17 + b"\n", "0G"),
        (b"VV;a#b\n", "0H"),
        (b"BMx\n", "0C"),
        (b"TM9\n", "01"),
        (b"TM2\n", "03"),
        (b"TM1\n", "04"),
    ],
)
def test_server_status_codes(line: bytes, status: str) -> None:
    server = _server()
    server.receive(line)
    (ev,) = feed_all(server.output())
    assert isinstance(ev, StatusReply) and ev.status == status
    assert ev.echo == line.rstrip(b"\n").decode()


def test_server_accepts_cr_and_crlf_and_refuses_in_time_adjust() -> None:
    server = _server()
    server.receive(b"BM\r\nTM0\rVV\nTM2\n")
    evs = feed_all(server.output())
    assert [(e.echo, e.status) for e in evs if isinstance(e, StatusReply)] == [
        ("BM", "00"),
        ("TM0", "00"),
        ("VV", "0E"),
        ("TM2", "00"),
    ]
    assert not server.laser_on  # TM0 switches the laser off


def test_bad_info_line_is_a_reply_error() -> None:
    client = ScipClient()
    (ev,) = client.feed(E2_PP.replace(b"DMIN:20;4", b"DMIN:21;4"))
    assert isinstance(ev, ReplyError) and client.reply_errors == 1


def test_identity_is_a_device_identity() -> None:
    assert isinstance(urg04lx_identity("H1"), DeviceIdentity)
    assert urg04lx_identity("H1").version["SERI"] == "H1"


HOST_LINES = (
    b"VV\r\nPP\rII;tag.1\nBM\nGD0044072501\nMD0044072501000;x\nZZ9\n"
    b"TM0\nTM1\nTM2\nQT\nRS\nMS0000076801105\nSCIP2.0\n"
)


@given(st.lists(st.integers(0, len(HOST_LINES)), max_size=20))
def test_server_is_invariant_under_chunking(cuts: list[int]) -> None:
    def serve(chunks: list[bytes]) -> tuple[bytes, list[bytes]]:
        server = _server()
        echoes = [r.echo for c in chunks for r in server.receive(c)]
        return server.output(), echoes

    whole = serve([HOST_LINES])
    bounds = [0, *sorted(cuts), len(HOST_LINES)]
    assert serve([HOST_LINES[a:b] for a, b in itertools.pairwise(bounds)]) == whole
    assert len(whole[1]) == 14 and whole[1][2] == b"II;tag.1"
