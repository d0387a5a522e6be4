"""The bring-up checks against virtual robots and laser peers on real TCP sockets, with faults:
nobody listening, garbage bytes, a stream at the wrong period, a silent laser; what is sent
without and with --move, and the safe stop after a cancel."""

from __future__ import annotations

import asyncio
import contextlib
import random
import socket
from collections.abc import AsyncIterator, Callable
from pathlib import Path

from controller.app.doctor import check_robot, exit_code
from controller.app.doctor_checks import Check, CheckResult, DoctorOptions, Status
from controller.app.doctor_readings import report_latency
from controller.runtime.clock import Clock, LoopClock, ScaledClock
from controller.runtime.config import RobotConfig
from controller.sim.endpoints import close_endpoint, serve_device, serve_tcp
from oi.commands import Opcode
from oi.link import memory_link_pair
from oi.virtual_create2 import VirtualCreate2

FAST = DoctorOptions(measure_s=0.4, reply_timeout_s=0.4, open_timeout_s=1.0)
DRIVES = (Opcode.DRIVE, Opcode.DRIVE_DIRECT, Opcode.DRIVE_PWM)


class RecordingCreate2(VirtualCreate2):
    """A virtual Create 2 that keeps every command it executed, as framed by the robot."""

    def __init__(self, **kw: object) -> None:
        self.executed: list[tuple[Opcode, bytes]] = []
        super().__init__(**kw)  # type: ignore[arg-type]

    def _execute(self, op: Opcode, a: bytes) -> None:
        self.executed.append((op, bytes(a)))
        super()._execute(op, a)


class NoisyCreate2(RecordingCreate2):
    """Every fifth output carries a few stray bytes, one of them a false frame header."""

    def __init__(self, **kw: object) -> None:
        super().__init__(**kw)
        self._noise = random.Random(7)
        self._n = 0

    def output(self) -> bytes:
        out = super().output()
        if out:
            self._n += 1
            if self._n % 5 == 0:
                out = bytes([19, 99, self._noise.randrange(256), 0xFF]) + out
        return out


class ChattyCreate2(RecordingCreate2):
    """Prints a charging status line between frames every fifth output, as docked robots do."""

    def __init__(self, **kw: object) -> None:
        super().__init__(**kw)
        self._n = 0

    def output(self) -> bytes:
        out = super().output()
        if out:
            self._n += 1
            if self._n % 5 == 0:
                out = b"bat:   min 3 sec 12 mV 16213 mA 1502 tenths-deg-C 250  \r\n" + out
        return out


@contextlib.asynccontextmanager
async def robot_on_tcp(device: VirtualCreate2, clock: Clock | None = None) -> AsyncIterator[str]:
    host_end, device_end = memory_link_pair()
    ep = await serve_tcp(host_end, "127.0.0.1", 0)
    pump = asyncio.create_task(serve_device(device, device_end, clock or LoopClock()))
    try:
        yield ep.url
    finally:
        pump.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await pump
        await close_endpoint(ep)


@contextlib.asynccontextmanager
async def tcp_peer(
    on_client: Callable[[asyncio.StreamReader, asyncio.StreamWriter], object],
) -> AsyncIterator[str]:
    async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        with contextlib.suppress(ConnectionError):
            await on_client(r, w)  # type: ignore[misc]
        w.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        yield f"socket://127.0.0.1:{port}"
    finally:
        server.close()


def robot(oi: str, laser: str | None = None) -> RobotConfig:
    return RobotConfig("r1", oi, laser, (0.0, 0.0, 0.0))


def by_check(results: list[CheckResult]) -> dict[Check, CheckResult]:
    return {r.check: r for r in results}


def closed_port() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"socket://127.0.0.1:{port}"


def moving(executed: list[tuple[Opcode, bytes]]) -> list[tuple[Opcode, bytes]]:
    """Drive commands asking for a non-zero speed (Drive's velocity is its first two bytes)."""
    return [
        (op, a) for op, a in executed if op in DRIVES and any(a[:2] if op is Opcode.DRIVE else a)
    ]


def test_a_healthy_robot_passes_and_is_sent_no_motion_without_move() -> None:
    device = RecordingCreate2(seed=1)

    async def main() -> list[CheckResult]:
        async with robot_on_tcp(device) as url:
            return await check_robot(robot(url), FAST)

    results = asyncio.run(main())
    got = by_check(results)
    for c in (Check.OI_PORT, Check.STREAM, Check.BATTERY, Check.SENSORS, Check.MODES):
        assert got[c].status is Status.PASS, got[c].line()
    assert got[Check.MOVE].status is Status.SKIP
    assert got[Check.LASER_PORT].status is Status.SKIP  # no laser configured
    assert got[Check.DOCK].status is Status.WARN  # open floor: reported, not failed
    assert 13.0 < float(got[Check.STREAM].values["period_ms"] or 0) < 17.0
    assert exit_code(results) == 0
    ops = [op for op, _ in device.executed]
    assert moving(device.executed) == []
    assert Opcode.RESET not in ops and Opcode.MOTORS not in ops and Opcode.PWM_MOTORS not in ops
    assert Opcode.SAFE in ops  # the mode check did go to Safe ...
    assert ops[-3:] == [Opcode.DRIVE, Opcode.START, Opcode.STOP]  # ... and left it safely
    assert device.executed[-3][1][:2] == b"\x00\x00"
    assert device.mode.name == "OFF"


def test_move_drives_both_ways_counts_and_stops_in_passive() -> None:
    device = RecordingCreate2(seed=2)

    async def main() -> list[CheckResult]:
        async with robot_on_tcp(device) as url:
            return await check_robot(robot(url), DoctorOptions(move=True, measure_s=0.3))

    got = by_check(asyncio.run(main()))
    assert got[Check.MOVE].status is Status.PASS, got[Check.MOVE].line()
    speeds = [int.from_bytes(a[:2], "big", signed=True) for _, a in moving(device.executed)]
    assert speeds == [50, -50]
    ops = [op for op, _ in device.executed]
    last_move = max(
        i for i, (op, a) in enumerate(device.executed) if (op, a) in moving(device.executed)
    )
    assert Opcode.DRIVE in ops[last_move + 1 :]
    assert ops[-3:] == [Opcode.DRIVE, Opcode.START, Opcode.STOP]
    assert device.actuators.left_mm_s == 0 and device.actuators.right_mm_s == 0


def test_a_cancel_mid_move_still_ends_with_drive_0_and_passive() -> None:
    device = RecordingCreate2(seed=3)

    async def main() -> None:
        async with robot_on_tcp(device) as url:
            task = asyncio.create_task(
                check_robot(robot(url), DoctorOptions(move=True, measure_s=0.2))
            )
            for _ in range(500):
                if moving(device.executed):
                    break
                await asyncio.sleep(0.01)
            assert moving(device.executed), "the move never started"
            task.cancel()  # what Ctrl-C does to asyncio.run's task
            with contextlib.suppress(asyncio.CancelledError):
                await task
            await asyncio.sleep(0.1)  # let the last bytes reach the robot

    asyncio.run(main())
    ops = [op for op, _ in device.executed]
    assert ops[-3:] == [Opcode.DRIVE, Opcode.START, Opcode.STOP]
    assert device.actuators.left_mm_s == 0 and device.actuators.right_mm_s == 0


def test_a_port_nobody_listens_on_fails_saying_what_to_check() -> None:
    results = asyncio.run(check_robot(robot(closed_port(), closed_port()), FAST))
    got = by_check(results)
    port = got[Check.OI_PORT]
    assert port.status is Status.FAIL
    assert "connection refused" in port.summary and "ser2net" in port.fix
    assert got[Check.STREAM].status is Status.SKIP
    assert got[Check.LASER_PORT].status is Status.FAIL
    assert exit_code(results) == 1


def test_a_missing_device_says_to_check_the_cable_and_udev(tmp_path: Path) -> None:
    got = by_check(asyncio.run(check_robot(robot(str(tmp_path / "cleanfleet-r1-oi")), FAST)))
    assert got[Check.OI_PORT].status is Status.FAIL
    assert "No such file or directory" in got[Check.OI_PORT].summary
    assert "cable plugged in" in got[Check.OI_PORT].fix and "udev" in got[Check.OI_PORT].fix


def test_garbage_without_frames_fails_the_stream() -> None:
    noise = random.Random(5)

    async def spew(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        while True:
            w.write(bytes(noise.randrange(256) for _ in range(60)))
            await w.drain()
            await asyncio.sleep(0.015)

    async def main() -> list[CheckResult]:
        async with tcp_peer(spew) as url:
            return await check_robot(robot(url), FAST)

    results = asyncio.run(main())
    stream = by_check(results)[Check.STREAM]
    assert stream.status is Status.FAIL
    assert "no valid frame" in stream.summary and "baud" in stream.fix
    assert exit_code(results) == 1


def test_stray_bytes_between_frames_are_counted_as_resyncs() -> None:
    async def main() -> list[CheckResult]:
        async with robot_on_tcp(NoisyCreate2(seed=4)) as url:
            return await check_robot(robot(url), FAST)

    stream = by_check(asyncio.run(main()))[Check.STREAM]
    assert stream.status is Status.WARN, stream.line()
    assert int(stream.values["resyncs"] or 0) >= 3
    assert int(stream.values["false_headers"] or 0) >= 3


def test_text_lines_between_frames_are_not_resyncs() -> None:
    async def main() -> list[CheckResult]:
        async with robot_on_tcp(ChattyCreate2(seed=9)) as url:
            return await check_robot(robot(url), FAST)

    stream = by_check(asyncio.run(main()))[Check.STREAM]
    assert stream.values["resyncs"] == 0 and stream.values["false_headers"] == 0, stream.line()
    assert stream.status in (Status.PASS, Status.WARN)  # WARN only for a loaded host's gaps
    assert "bunches" in stream.summary or stream.status is Status.PASS


def test_a_stream_at_twice_the_period_fails() -> None:
    async def main() -> list[CheckResult]:
        # The robot's own clock at half speed: its 15 ms ticks take 30 ms.
        async with robot_on_tcp(RecordingCreate2(seed=5), ScaledClock(0.5)) as url:
            return await check_robot(robot(url), FAST)

    stream = by_check(asyncio.run(main()))[Check.STREAM]
    assert stream.status is Status.FAIL, stream.line()
    assert 25.0 < float(stream.values["period_ms"] or 0) < 35.0


def test_a_laser_that_does_not_answer_fails() -> None:
    heard = bytearray()

    async def deaf(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        while data := await r.read(4096):
            heard.extend(data)

    async def main() -> list[CheckResult]:
        async with tcp_peer(deaf) as laser, robot_on_tcp(RecordingCreate2(seed=6)) as oi:
            return await check_robot(robot(oi, laser), FAST)

    results = asyncio.run(main())
    got = by_check(results)
    assert got[Check.LASER_PORT].status is Status.PASS
    assert got[Check.LASER_VV].status is Status.FAIL
    assert "powered" in got[Check.LASER_VV].fix
    assert got[Check.LASER_STREAM].status is Status.SKIP
    assert b"QT\n" in heard
    assert exit_code(results) == 1


def test_latency_timer_warns_above_1_ms(tmp_path: Path) -> None:
    sysfs = tmp_path / "sys"
    (sysfs / "ttyUSB7").mkdir(parents=True)
    timer = sysfs / "ttyUSB7" / "latency_timer"
    name = tmp_path / "cleanfleet-r1-oi"
    name.symlink_to("/dev/ttyUSB7")  # a udev name, as config/99-cleanfleet.rules makes
    options = DoctorOptions(sysfs=sysfs)
    out: list[CheckResult] = []
    for ms, status in (("16\n", Status.WARN), ("1\n", Status.PASS)):
        timer.write_text(ms)
        report_latency(robot(str(name)), options, out.append)
        assert out[-1].status is status, out[-1].line()
    assert "16 ms" in out[0].summary and "bunches" in out[0].fix
    report_latency(robot("socket://10.0.0.5:4001"), options, out.append)
    assert out[-1].status is Status.SKIP
    report_latency(robot(str(tmp_path / "ttyACM0")), options, out.append)
    assert out[-1].status is Status.SKIP


def test_6xx_firmware_reporting_mode_plus_one_is_recognised() -> None:
    async def main() -> list[CheckResult]:
        async with robot_on_tcp(RecordingCreate2(seed=8, mode_report_offset=1)) as url:
            return await check_robot(robot(url), DoctorOptions(move=True, measure_s=0.3))

    got = by_check(asyncio.run(main()))
    modes = got[Check.MODES]
    assert modes.status is Status.WARN and "OI note 4" in modes.summary, modes.line()
    assert "Safe → SAFE" in modes.summary
    assert got[Check.MOVE].status is Status.PASS, got[Check.MOVE].line()


def test_a_bridge_that_hangs_up_at_once_says_who_may_hold_it() -> None:
    async def hang_up(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        return None

    async def main() -> list[CheckResult]:
        async with tcp_peer(hang_up) as url:
            return await check_robot(robot(url), FAST)

    stream = by_check(asyncio.run(main()))[Check.STREAM]
    assert stream.status is Status.FAIL and "closed" in stream.summary
    assert "another client" in stream.fix
