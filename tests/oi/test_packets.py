"""Tests oi.packets: the table against the reference, typed decoding, encode/decode round trips."""

from __future__ import annotations

import enum
import json
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from oi import packets as P
from oi.packets import (
    PACKETS,
    BumpsWheelDrops,
    ChargingState,
    DockBeam,
    IRCharacter,
    OIMode,
    PacketId,
    WheelOvercurrents,
)

SINGLE_IDS = [pid for pid, row in PACKETS.items() if row.kind != "group"]
GROUP_IDS = [pid for pid, row in PACKETS.items() if row.kind == "group"]


def _reference(shared_dir: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((shared_dir / "reference" / "oi_reference.json").read_text())
    return data


def test_table_covers_every_packet_and_group() -> None:
    assert list(range(7, 59)) == SINGLE_IDS
    assert GROUP_IDS == [0, 1, 2, 3, 4, 5, 6, 100, 101, 106, 107]


def test_packet_id_names_follow_the_table() -> None:
    for pid, row in PACKETS.items():
        assert PacketId[row.name.upper()] == pid
    assert len(PacketId) == len(PACKETS)


def test_table_matches_reference(shared_dir: Path) -> None:
    ref = _reference(shared_dir)
    for entry in ref["packets"]:
        row = PACKETS[entry["id"]]
        assert row.size == entry["bytes"], entry["id"]
        if entry.get("is_group"):
            assert row.kind == "group"
            assert list(row.members) == entry["members"]
        else:
            assert row.signed == entry["signed"], entry["id"]
    for group in ref["groups"]:
        offset = 0
        for member in group["member_offsets"]:
            assert member["offset"] == offset
            assert PACKETS[member["id"]].size == member["bytes"]
            offset += member["bytes"]


@pytest.mark.parametrize(
    ("flag", "key"),
    [
        (P.BumpsWheelDrops, "bumps_wheeldrops_packet7"),
        (P.WheelOvercurrents, "wheel_overcurrents_packet14"),
        (P.Buttons, "buttons_packet18_and_opcode165"),
        (P.ChargingSources, "charging_sources_packet34"),
        (P.LightBumper, "light_bumper_packet45"),
        (P.Stasis, "stasis_packet58"),
    ],
)
def test_bitfields_match_reference(shared_dir: Path, flag: type[enum.IntFlag], key: str) -> None:
    masks = {b["mask"] for b in _reference(shared_dir)["bitfields"][key] if b["name"] != "Reserved"}
    assert {int(m) for m in flag} == masks


def test_enumerations_match_reference(shared_dir: Path) -> None:
    ref = _reference(shared_dir)
    assert {int(m) for m in ChargingState} == {c["code"] for c in ref["charging_state"]}
    assert {int(m) for m in OIMode} == {int(k) for k in ref["modes"]["packet_35_values"]}
    ir = ref["ir_characters"]
    values = {
        e["value"]
        for family in (
            "ir_remote",
            "scheduling_remote",
            "roomba_discovery_drive_on_charger",
            "roomba_600_drive_on_charger",
            "roomba_600_virtual_wall",
        )
        for e in ir[family]
    }
    assert {int(m) for m in IRCharacter} == values | {0}


def test_overcurrent_bits_follow_spec_not_pycreate2() -> None:
    assert P.decode(14, b"\x04") == WheelOvercurrents.MAIN_BRUSH
    assert P.decode(14, b"\x18") == WheelOvercurrents.RIGHT_WHEEL | WheelOvercurrents.LEFT_WHEEL


def test_spec_examples_and_signedness() -> None:
    assert P.decode(29, bytes([2, 25])) == 537  # the stream example's bytes (p.22)
    assert P.decode(43, b"\xff\xfe") == -2  # encoders are signed (OI note 9)
    assert P.decode(15, b"\xc8") == 200  # dirt detect is unsigned (OI note 25)
    assert P.decode(24, b"\xf6") == -10
    assert P.encode(19, -1) == b"\xff\xff"
    assert P.size(32) == 1 and P.size(33) == 2  # membership table, not pycreate2's 3/3


def test_typed_values() -> None:
    mode = P.decode(35, b"\x02")
    assert mode is OIMode.SAFE
    bumps = P.decode(7, b"\x05")
    assert isinstance(bumps, BumpsWheelDrops)
    assert bumps == BumpsWheelDrops.BUMP_RIGHT | BumpsWheelDrops.WHEEL_DROP_RIGHT
    assert P.decode(17, bytes([172])) is IRCharacter.RED_BUOY_GREEN_BUOY
    assert P.decode(21, b"\x05") is ChargingState.CHARGING_FAULT


def test_out_of_enum_values_decode_to_plain_int() -> None:
    mode = P.decode(35, b"\x04")  # mode + 1 firmware bug (OI note 4)
    assert type(mode) is int and mode == 4
    state = P.decode(21, b"\x06")  # the membership table's 0-6
    assert type(state) is int and state == 6
    ir = P.decode(52, bytes([163]))  # not defined by the spec
    assert type(ir) is int and ir == 163


def test_group_decodes_to_members_in_wire_order() -> None:
    raw = bytes(range(P.size(101)))
    decoded = P.decode(101, raw)
    assert isinstance(decoded, dict)
    assert list(decoded) == list(range(43, 59))
    assert decoded[43] == 0x0001 and decoded[44] == 0x0203 and decoded[45] == 4


def test_decode_rejects_wrong_length_and_unknown_ids() -> None:
    with pytest.raises(ValueError, match="must be 2 bytes, got 3"):
        P.decode(19, b"\x00\x00\x00")
    with pytest.raises(ValueError, match="must be 80 bytes"):
        P.decode(100, b"")
    for bad in (59, 99, 102, 105, 108, -1, 255):
        with pytest.raises(ValueError, match="packet_id must be one of"):
            P.decode(bad, b"\x00")
        with pytest.raises(ValueError, match="packet_id must be one of"):
            P.encode(bad, 0)


def test_encode_rejects_out_of_range() -> None:
    with pytest.raises(ValueError, match=r"must be in 0\.\.4095, got 4096"):
        P.encode(46, 4096)
    with pytest.raises(ValueError, match=r"must be in -500\.\.500"):
        P.encode(39, -501)
    with pytest.raises(ValueError, match=r"0\.\.3, got 4"):
        P.encode(35, 4)
    assert P.encode(35, 4, strict=False) == b"\x04"  # a device emulating the firmware bug
    with pytest.raises(ValueError, match=r"0\.\.255, got 256"):
        P.encode(35, 256, strict=False)
    with pytest.raises(ValueError, match="must be an int"):
        P.encode(22, 1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="missing"):
        P.encode(106, {46: 0})
    with pytest.raises(ValueError, match="unexpected"):
        P.encode(107, {54: 0, 55: 0, 56: 0, 57: 0, 58: 0, 7: 0})
    with pytest.raises(ValueError, match="mapping"):
        P.encode(107, 3)


def test_dock_beams_both_families() -> None:
    assert P.dock_beams(161) == DockBeam.FORCE_FIELD
    assert P.dock_beams(172) == DockBeam.RED_BUOY | DockBeam.GREEN_BUOY
    assert P.dock_beams(173) == DockBeam.RED_BUOY | DockBeam.GREEN_BUOY | DockBeam.FORCE_FIELD
    assert P.dock_beams(242) == DockBeam.FORCE_FIELD
    assert P.dock_beams(250) == DockBeam.RED_BUOY | DockBeam.FORCE_FIELD
    assert P.dock_beams(160) == DockBeam(0)
    for not_dock in (0, 129, 162, 163, 167, 241, 255):
        assert P.dock_beams(not_dock) is None


def _value(pid: int) -> st.SearchStrategy[int]:
    row = PACKETS[pid]
    return st.integers(row.min, row.max)


@given(st.sampled_from(SINGLE_IDS).flatmap(lambda pid: st.tuples(st.just(pid), _value(pid))))
def test_single_round_trip_over_full_range(case: tuple[int, int]) -> None:
    pid, value = case
    raw = P.encode(pid, value)
    assert len(raw) == P.size(pid)
    decoded = P.decode(pid, raw)
    assert decoded == value
    row = PACKETS[pid]
    if row.value_type is not None and value in {int(m) for m in row.value_type}:
        assert isinstance(decoded, row.value_type)
    assert P.encode(pid, decoded) == raw


@pytest.mark.parametrize("pid", SINGLE_IDS)
def test_range_edges_round_trip(pid: int) -> None:
    row = PACKETS[pid]
    for value in (row.min, row.max):
        assert P.decode(pid, P.encode(pid, value)) == value
    with pytest.raises(ValueError, match=f"packet {pid} "):
        P.encode(pid, row.max + 1)
    with pytest.raises(ValueError, match=f"packet {pid} "):
        P.encode(pid, row.min - 1)


@given(
    st.sampled_from(GROUP_IDS).flatmap(
        lambda gid: st.tuples(
            st.just(gid), st.fixed_dictionaries({m: _value(m) for m in PACKETS[gid].members})
        )
    )
)
def test_group_round_trip(case: tuple[int, dict[int, int]]) -> None:
    gid, values = case
    raw = P.encode(gid, values)
    assert len(raw) == P.size(gid)
    assert P.decode(gid, raw) == values


@given(
    st.sampled_from(sorted(PACKETS)).flatmap(
        lambda pid: st.tuples(st.just(pid), st.binary(min_size=P.size(pid), max_size=P.size(pid)))
    )
)
def test_any_bytes_of_the_right_length_decode_and_reencode(case: tuple[int, bytes]) -> None:
    pid, raw = case
    decoded = P.decode(pid, raw)
    assert P.encode(pid, decoded, strict=False) == raw
