"""The doctor's judgments of stream frames: sensor ranges (a property over the packet table),
contacts at rest, battery rules, the dock."""

from __future__ import annotations

from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from controller.app.doctor_checks import Check, CheckResult, DoctorOptions, Status, Value
from controller.app.doctor_readings import judge_battery, judge_dock, judge_sensors
from oi import packets
from oi.packets import PACKETS, PacketId, members
from oi.stream import Frame, StreamParser

GROUP = PacketId.GROUP_100
MEMBERS = members(GROUP)
NORMAL = {
    **dict.fromkeys(MEMBERS, 0),
    PacketId.OI_MODE: 1,
    PacketId.VOLTAGE: 15800,
    PacketId.CURRENT: -160,
    PacketId.TEMPERATURE: 25,
    PacketId.BATTERY_CHARGE: 1900,
    PacketId.BATTERY_CAPACITY: 2068,
}


def frame(**over: int) -> Frame:
    """A group-100 stream frame holding NORMAL with ``over`` (by packet name), as parsed."""
    values = dict(NORMAL)
    for name, v in over.items():
        values[PacketId[name.upper()]] = v
    data = bytes([GROUP]) + packets.encode(GROUP, values, strict=False)
    body = bytes([19, len(data)]) + data
    raw = body + bytes([-sum(body) & 0xFF])
    (f,) = StreamParser([GROUP]).feed(raw)
    assert isinstance(f, Frame)
    return f


class Results(list[CheckResult]):
    def __call__(
        self, check: Check, status: Status, summary: str, fix: str = "", **values: Value
    ) -> None:
        self.append(CheckResult("r1", check, status, summary, fix, dict(values)))


RANGED = [m for m in MEMBERS if PACKETS[m].kind in ("scalar", "flags")]


def _wire(pid: int) -> tuple[int, int]:
    row = PACKETS[pid]
    bits = 8 * row.size
    return (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if row.signed else (0, (1 << bits) - 1)


@st.composite
def out_of_range(draw: Any) -> tuple[int, int]:
    pid = draw(st.sampled_from([m for m in RANGED if (PACKETS[m].min, PACKETS[m].max) != _wire(m)]))
    lo, hi = _wire(pid)
    row = PACKETS[pid]
    below = st.integers(lo, row.min - 1) if row.min > lo else st.nothing()
    above = st.integers(row.max + 1, hi) if row.max < hi else st.nothing()
    return pid, draw(below | above)


@settings(max_examples=60, deadline=None)
@given(out_of_range())
def test_any_value_outside_its_documented_range_fails_naming_the_sensor(
    bad: tuple[int, int],
) -> None:
    pid, value = bad
    got = Results()
    judge_sensors([frame(), frame(**{PACKETS[pid].name: value})], got)
    (r,) = got
    assert r.status is Status.FAIL
    assert f"{PACKETS[pid].name} = {value}" in r.summary and "in 1 frames" in r.summary


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_values_inside_their_ranges_never_fail(data: st.DataObject) -> None:
    over = {}
    for pid in data.draw(st.lists(st.sampled_from(RANGED), max_size=8, unique=True)):
        row = PACKETS[pid]
        over[row.name] = data.draw(st.integers(row.min, row.max))
    got = Results()
    judge_sensors([frame(**over)], got)
    assert got[0].status in (Status.PASS, Status.WARN)


def test_a_cliff_or_bump_at_rest_warns() -> None:
    got = Results()
    judge_sensors([frame(cliff_front_left=1, bumps_wheel_drops=0x02)], got)
    assert got[0].status is Status.WARN
    assert "cliff front left" in got[0].summary and "bump left" in got[0].summary
    judge_sensors([frame()], got)
    assert got[1].status is Status.PASS and "52 sensors" in got[1].summary


def test_battery_rules() -> None:
    opts = DoctorOptions(dock_below_pct=20.0)
    cases = [
        ({}, Status.PASS, "1900/2068 mAh (92 %)"),
        ({"battery_capacity": 0}, Status.FAIL, "no battery capacity"),
        ({"charging_state": 5}, Status.FAIL, "charging fault"),
        ({"battery_charge": 300}, Status.WARN, "below the fleet's dock threshold of 20 %"),
        ({"battery_charge": 2500}, Status.WARN, "charge above capacity"),
        ({"temperature": 55}, Status.WARN, "hot"),
    ]
    for over, status, text in cases:
        got = Results()
        judge_battery(frame(**over), opts, got)
        assert got[0].status is status and text in got[0].summary, (over, got[0].line())


def test_dock_on_it_in_view_of_it_and_away() -> None:
    got = Results()
    assert judge_dock([frame(charging_sources=2)], got) is True
    assert got[-1].status is Status.PASS and "on its dock" in got[-1].summary
    # Roomba 600 dock codes: 0xA0 | red 8 | green 4 | force field 1, seen in turn.
    assert judge_dock([frame(ir_omni=168), frame(ir_omni=164), frame()], got) is False
    assert got[-1].status is Status.PASS and "green_buoy|red_buoy" in got[-1].summary
    assert judge_dock([frame()], got) is False
    assert got[-1].status is Status.WARN and got[-1].check is Check.DOCK
    assert judge_dock([frame(charging_sources=1)], got) is True
    assert got[-1].status is Status.WARN and "wall charger" in got[-1].summary
