"""The virtual Create 2 meets the spec for modes, replies, streams, sleep, encoders, battery."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from oi import commands as c
from oi import packets
from oi.body import Behaviour, OpenFloorBody
from oi.command_interpreter import BOOT_BANNER
from oi.odometry import encoder_delta, parse_firmware
from oi.packets import ChargingState, OIMode, PacketId
from oi.stream import Frame, ReplyReader, StreamParser, Text
from oi.virtual_create2 import COUNTS_PER_MM, VirtualCreate2


def frames_of(parser: StreamParser, data: bytes) -> list[Frame]:
    return [e for e in parser.feed(data) if isinstance(e, Frame)]


def query(dev: VirtualCreate2, *ids: int) -> dict[int, int]:
    dev.output()
    dev.receive(c.query_list(ids))
    replies = ReplyReader(list(ids)).feed(dev.output())
    assert len(replies) == 1
    return replies[0]


def started(mode: bytes = b"", body: OpenFloorBody | None = None) -> VirtualCreate2:
    dev = VirtualCreate2(body)
    dev.receive(c.start() + mode)
    return dev


# --- framing and replies -------------------------------------------------------------------------


def test_off_listens_only_for_start() -> None:
    dev = VirtualCreate2()
    dev.receive(c.sensors(35) + c.safe() + c.stream([35]))
    dev.step(1.0)
    assert dev.mode == OIMode.OFF and dev.output() == b""
    dev.receive(c.start() + c.sensors(35))
    assert dev.mode == OIMode.PASSIVE
    assert dev.output() == bytes([OIMode.PASSIVE])


def test_sensor_replies_have_the_table_sizes() -> None:
    dev = started()
    for pid in packets.PACKETS:
        dev.receive(c.sensors(pid))
        assert len(dev.output()) == packets.size(pid), pid
    got = query(dev, PacketId.OI_MODE, PacketId.BATTERY_CAPACITY, PacketId.GROUP_101)
    assert got[35] == OIMode.PASSIVE and got[26] == 2068 and 43 in got


@given(
    ids=st.lists(st.sampled_from(sorted(packets.PACKETS)), max_size=12),
    framed=st.booleans(),
    drive_s=st.floats(0.0, 3.0),
)
def test_compiled_layouts_encode_as_the_packet_table(
    ids: list[int], framed: bool, drive_s: float
) -> None:
    # The fast path (one struct per packet list) against packets.encode, packet by packet.
    from oi.sensor_report import _layout

    dev = started(c.full() + c.drive(-300, 400))
    dev.step(drive_s)
    snap = dev._snapshot()
    lay = _layout(tuple(ids), framed)
    assert lay.struct.pack(*lay.values(snap)) == dev._encode_checked(tuple(ids), snap, framed)
    assert lay.reads_motion == any(m in (19, 20) for pid in ids for m in packets.members(pid))


def test_stream_frame_checksum_and_contents() -> None:
    dev = started(c.full() + c.drive_direct(100, 100))
    ids = [PacketId.GROUP_100, PacketId.OI_MODE, PacketId.DISTANCE]
    dev.receive(c.stream(ids))
    dev.step(0.3)
    frames = frames_of(StreamParser(ids), dev.output())
    assert len(frames) == 20
    assert all(f[35] == OIMode.FULL and f[7] == 0 for f in frames)
    # 1.5 mm per 15 ms frame: each frame reads Distance, so the half millimetre is lost.
    assert [f[19] for f in frames] == [1] * 20


def test_a_value_out_of_its_range_raises_naming_the_packet() -> None:
    body = OpenFloorBody()
    dev = started(body=body)
    body.sense().cliff_signals = (5000, 0, 0, 0)  # documented 0..4095, fits the wire's 16 bits
    with pytest.raises(ValueError, match=r"packet 28 \(cliff_left_signal\) must be in 0..4095"):
        dev.receive(c.sensors(28))
    body.sense().cliff_signals = (0, 0, 0, 0)
    body.sense().dirt_detect = 300  # beyond the wire's one byte
    with pytest.raises(ValueError, match=r"packet 15 \(dirt_detect\) must be in 0..255"):
        dev.receive(c.query_list([7, 15]))


@given(st.data())
def test_commands_split_anywhere_act_the_same(data: st.DataObject) -> None:
    script = (
        c.start()
        + c.song(0, [(60, 16), (64, 16)])
        + c.safe()
        + c.drive_direct(150, 100)
        + c.query_list([35, 41, 42])
        + c.stream([7, 35, 43, 44])
        + c.leds(0, 128, 255)
    )
    cuts = sorted(data.draw(st.lists(st.integers(0, len(script)), max_size=12)))
    dev = VirtualCreate2()
    prev = 0
    for cut in [*cuts, len(script)]:
        dev.receive(script[prev:cut])
        prev = cut
    assert dev.mode == OIMode.SAFE
    assert dev.stream_ids == (7, 35, 43, 44)
    assert (dev.actuators.left_mm_s, dev.actuators.right_mm_s) == (100.0, 150.0)
    assert dev.output() == bytes([OIMode.SAFE]) + (150).to_bytes(2, "big") + (100).to_bytes(
        2, "big"
    )
    assert dev.leds == (0, 128, 255) and dev.rejected_commands == 0


def test_partial_command_swallows_the_next_bytes() -> None:
    # Gotcha 19: a Drive Direct missing its last byte eats the following Start as data.
    dev = started(c.safe())
    dev.receive(c.drive_direct(100, 100)[:4])
    dev.receive(c.start())
    assert dev.mode == OIMode.SAFE
    assert (dev.actuators.right_mm_s, dev.actuators.left_mm_s) == (100.0, 128.0)
    dev.receive(c.start())
    assert dev.mode == OIMode.PASSIVE


def test_out_of_range_arguments_are_ignored_and_counted() -> None:
    dev = started(c.full())
    raw_drive = bytes([c.Opcode.DRIVE]) + (600).to_bytes(2, "big") + (0x8000).to_bytes(2, "big")
    dev.receive(raw_drive + bytes([c.Opcode.SENSORS, 99]) + bytes([147]))
    assert dev.rejected_commands == 3
    assert dev.actuators.left_mm_s == 0.0 and dev.output() == b""


def test_reset_prints_the_banner_and_goes_off() -> None:
    dev = started(c.full() + c.stream([35]))
    dev.step(0.1)
    dev.output()
    dev.receive(c.reset())
    out = dev.output()
    assert out == BOOT_BANNER and dev.mode == OIMode.OFF and dev.stream_ids == ()
    version = parse_firmware(out.decode("ascii", "replace"))
    assert version is not None and (version.major, version.minor, version.patch) == (3, 7, 7)
    lines = [e.line for e in StreamParser([35]).feed(out) if isinstance(e, Text)]
    assert "r3-robot/tags/release-stm32-3.7.7:6913 CLEAN" in lines
    assert dev.encoder_counts == (0, 0)


# --- streams ---------------------------------------------------------------------------------


@given(chunks=st.lists(st.floats(0.0001, 0.2), min_size=1, max_size=30), phase=st.floats(0, 0.015))
def test_stream_frame_every_15ms_exactly(chunks: list[float], phase: float) -> None:
    dev = started()
    dev.step(phase)
    dev.receive(c.stream([PacketId.GROUP_100, PacketId.OI_MODE]))
    parser = StreamParser([PacketId.GROUP_100, PacketId.OI_MODE])
    total_ns, frames = 0, 0
    for dt in chunks:
        before = dev.time
        dev.step(dt)
        total_ns = round((dev.time - before) * 1e9) + total_ns
        frames += len(frames_of(parser, dev.output()))
    # Ticks fall on the device's own 15 ms grid: count the grid points crossed.
    start_ns = round(phase * 1e9)
    end_ns = start_ns + total_ns
    assert frames == end_ns // 15_000_000 - start_ns // 15_000_000
    assert parser.stats.checksum_errors == 0 and parser.stats.skipped_bytes == 0


def test_stream_frames_are_15ms_apart_and_pause_resume() -> None:
    dev = started()
    dev.receive(c.stream([35]))
    times = []
    for _ in range(100):
        dev.step(0.001)
        if dev.output():
            times.append(round(dev.time * 1000))
    assert times == [15, 30, 45, 60, 75, 90]
    dev.receive(c.pause_resume_stream(False))
    dev.step(0.5)
    assert dev.output() == b""
    dev.receive(c.pause_resume_stream(True))
    dev.step(0.15)
    assert len(frames_of(StreamParser([35]), dev.output())) == 10
    dev.receive(c.stop())
    dev.step(0.15)
    assert dev.output() == b""


def test_distance_and_angle_reset_on_read_and_lose_fractions() -> None:
    # Turning at 20°/s, every 15 ms frame reads 0° (OI note 11); the encoders still see it.
    dev = started(c.full())
    v = round(math.radians(20.0) * 235.0 / 2)
    dev.receive(c.drive_direct(v, -v) + c.stream([19, 20, 43, 44]))
    frames = frames_of(StreamParser([19, 20, 43, 44]), (dev.step(1.0), dev.output())[1])
    assert len(frames) == 66 and all(f[20] == 0 for f in frames)
    assert frames[-1][44] - frames[0][44] > 50


# --- encoders --------------------------------------------------------------------------------


def test_encoders_follow_wheel_travel_and_wrap() -> None:
    dev = started(c.full())
    dev.receive(c.drive_direct(500, 500) + c.stream([43, 44]))
    parser = StreamParser([43, 44])
    prev: tuple[int, int] | None = None
    total = [0, 0]
    for _ in range(80):  # 40 s at 0.5 m/s = 20 m: past the 14.5 m rollover
        dev.step(0.5)
        for f in frames_of(parser, dev.output()):
            if prev is not None:
                total[0] += encoder_delta(prev[0], f[43])
                total[1] += encoder_delta(prev[1], f[44])
            prev = (f[43], f[44])
    expected = 20_000 * COUNTS_PER_MM
    assert total[0] == pytest.approx(expected, abs=120) and total[0] == total[1]


def test_backward_drive_counts_down() -> None:
    dev = started(c.full())
    dev.receive(c.drive(-200, c.RADIUS_STRAIGHT))
    dev.step(1.0)
    left, right = dev.encoder_counts
    assert left == right == math.floor(-200 * COUNTS_PER_MM)


# --- safety, behaviours, sleep -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("drive", "trips"),
    [
        (c.drive(200, c.RADIUS_STRAIGHT), True),
        (c.drive(-200, c.RADIUS_STRAIGHT), False),
        (c.drive(-200, 100), True),  # backing up on a turn tighter than the robot
        (c.drive(-200, 1000), False),
        (c.drive_direct(0, 0), False),
    ],
)
def test_safe_cliff_rule(drive: bytes, trips: bool) -> None:
    body = OpenFloorBody()
    dev = started(c.safe() + drive, body)
    body.cliff = True
    dev.step(0.03)
    assert dev.mode == (OIMode.PASSIVE if trips else OIMode.SAFE)
    if trips:
        assert dev.actuators.left_mm_s == dev.actuators.right_mm_s == 0.0
    dev2 = started(c.full() + drive, body)
    dev2.step(0.03)
    assert dev2.mode == OIMode.FULL


def test_built_in_behaviours() -> None:
    dev = started()
    dev.receive(c.clean())
    assert dev.mode == OIMode.PASSIVE and dev.behaviour == Behaviour.CLEAN
    dev.receive(c.clean())  # a second Clean pauses (OI note 27)
    assert dev.behaviour == Behaviour.NONE
    dev.receive(c.seek_dock())
    assert dev.behaviour == Behaviour.SEEK_DOCK
    dev.receive(c.safe())
    assert dev.behaviour == Behaviour.NONE and dev.mode == OIMode.SAFE
    dev.receive(c.max_clean())
    assert dev.behaviour == Behaviour.MAX and dev.actuators.vacuum == 127


def test_sleep_after_five_minutes_idle_in_passive() -> None:
    dev = started(c.stream([35]))
    dev.step(299.0)
    dev.output()
    dev.receive(c.sensors(35))  # activity: the timer restarts
    assert dev.output() == b"\x01"
    dev.step(299.9)
    assert not dev.asleep
    dev.step(0.2)
    assert dev.asleep
    dev.output()
    dev.step(1.0)
    dev.receive(c.start() + c.sensors(35))
    assert dev.output() == b""  # asleep: silent and deaf
    dev.pulse_brc()
    assert not dev.asleep and dev.mode == OIMode.OFF
    dev.receive(c.start() + c.sensors(35))
    assert dev.output() == b"\x01"


def test_safe_and_full_never_sleep() -> None:
    for mode in (c.safe(), c.full()):
        dev = started(mode)
        dev.step(900.0)
        assert not dev.asleep


# --- battery ---------------------------------------------------------------------------------


def test_cleaning_lasts_one_and_a_half_to_two_hours() -> None:
    dev = started(c.clean())
    dev.step(60.0)
    current = query(dev, PacketId.CURRENT)[23]
    hours = dev.battery_capacity_mah / -current
    assert 1.5 <= hours <= 2.0
    assert dev.battery_charge_mah < 1902.0


def test_charging_on_dock_only_in_passive() -> None:
    body = OpenFloorBody()
    body.on_home_base = True
    # A small pack so that the hour-long charge stays quick to simulate.
    dev = VirtualCreate2(body, battery_capacity_mah=600.0, battery_charge_mah=300.0)
    dev.receive(c.start())
    seen = []
    for _ in range(40):
        dev.step(0.1)
        seen.append(dev.charging_state)
    assert seen[0] == ChargingState.WAITING and seen[-1] == ChargingState.FULL_CHARGING
    assert query(dev, PacketId.CHARGING_SOURCES)[34] == packets.ChargingSources.HOME_BASE
    assert query(dev, PacketId.CURRENT)[23] > 1000
    dev.receive(c.safe())  # the powered charger is a Safe-mode safety condition
    dev.step(0.02)
    assert dev.mode == OIMode.PASSIVE
    dev.receive(c.full())
    dev.step(5.0)
    assert dev.charging_state == ChargingState.NOT_CHARGING and dev.battery_current_ma < 0
    dev.receive(c.start())
    dev.step(900.0)
    assert dev.charging_state == ChargingState.TRICKLE_CHARGING
    assert dev.battery_charge_mah >= 0.98 * dev.battery_capacity_mah


def test_mode_report_workaround_emulation() -> None:
    dev = VirtualCreate2(mode_report_offset=1)
    dev.receive(c.start() + c.full() + c.sensors(35))
    assert dev.output() == b"\x04"  # what some 6xx firmware sends (OI note 4)


# --- the spec's mode table as a state machine ----------------------------------------------------


class ModeMachine(RuleBasedStateMachine):
    """Random command and event sequences never leave the spec's mode table."""

    def __init__(self) -> None:
        super().__init__()
        self.body = OpenFloorBody()
        self.dev = VirtualCreate2(self.body, seed=1)
        self.expected = OIMode.OFF
        self.moving_forward = False
        self.was_off = True

    def _send(self, data: bytes) -> None:
        self.was_off = self.dev.mode == OIMode.OFF
        self.dev.output()
        self.dev.receive(data)

    @rule()
    def start(self) -> None:
        self._send(c.start() + c.stream([35, 21]))
        self.expected = OIMode.PASSIVE
        self.moving_forward = False

    @rule(cmd=st.sampled_from([c.safe(), c.control(), c.full()]))
    def control(self, cmd: bytes) -> None:
        self._send(cmd)
        if self.expected != OIMode.OFF:
            self.expected = OIMode.FULL if cmd == c.full() else OIMode.SAFE
        self.moving_forward = False

    @rule(cmd=st.sampled_from([c.clean(), c.spot(), c.seek_dock(), c.power()]))
    def passive_commands(self, cmd: bytes) -> None:
        self._send(cmd)
        if self.expected != OIMode.OFF:
            self.expected = OIMode.PASSIVE
        self.moving_forward = False

    @rule()
    def stop(self) -> None:
        self._send(c.stop())
        self.expected = OIMode.OFF
        self.moving_forward = False

    @rule()
    def reset(self) -> None:
        self._send(b"")
        self.dev.receive(c.reset())
        assert self.dev.output() == BOOT_BANNER
        self.expected = OIMode.OFF
        self.moving_forward = False
        self.was_off = True

    @rule(right=st.integers(-500, 500), left=st.integers(-500, 500))
    def drive(self, right: int, left: int) -> None:
        self._send(c.drive_direct(right, left))
        if self.expected in (OIMode.SAFE, OIMode.FULL):
            self.moving_forward = right + left > 0
            assert (self.dev.actuators.right_mm_s, self.dev.actuators.left_mm_s) == (right, left)
        else:
            # Passive and Off ignore actuator commands.
            assert self.dev.actuators.left_mm_s == self.dev.actuators.right_mm_s == 0.0
            assert self.dev.behaviour != Behaviour.NONE or self.dev.actuators.vacuum == 0

    @rule(cliff=st.booleans(), drop=st.booleans(), dock=st.booleans())
    def world(self, cliff: bool, drop: bool, dock: bool) -> None:
        self.body.cliff, self.body.wheel_drop, self.body.on_home_base = cliff, drop, dock

    @rule(dt=st.floats(0.0, 1.0))
    def step(self, dt: float) -> None:
        self._send(b"")
        self.dev.step(dt)
        if round(dt * 1e9) > 0 and self.expected == OIMode.SAFE:
            b = self.body
            if b.wheel_drop or b.on_home_base or (b.cliff and self.moving_forward):
                self.expected = OIMode.PASSIVE
                self.moving_forward = False

    @invariant()
    def mode_matches_table(self) -> None:
        assert self.dev.mode in tuple(OIMode)
        assert self.dev.mode == self.expected

    @invariant()
    def no_charging_in_safe_or_full(self) -> None:
        if self.dev.mode in (OIMode.SAFE, OIMode.FULL):
            assert not self.dev.charging
            assert self.dev.charging_state == ChargingState.NOT_CHARGING

    @invariant()
    def off_is_silent(self) -> None:
        if self.was_off and self.dev.mode == OIMode.OFF:
            assert self.dev.output() == b""

    @precondition(lambda self: self.dev.mode != OIMode.OFF)
    @invariant()
    def stream_reports_the_mode(self) -> None:
        out = self.dev.output()
        frames = frames_of(StreamParser([35, 21]), out)
        for f in frames:
            assert f[35] in tuple(OIMode)


ModeMachine.TestCase.settings = settings(max_examples=60, stateful_step_count=30, deadline=None)
TestModeMachine = ModeMachine.TestCase
