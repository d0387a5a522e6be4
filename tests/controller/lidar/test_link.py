"""Tests the async laser link end to end, LaserClient ⇄ in-memory link ⇄ serve_urg(VirtualURG04LX),
in virtual time."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from typing import TypeVar

import numpy as np
import numpy.typing as npt
import pytest

from controller.lidar.link import LaserClient, LaserError, serve_urg
from controller.lidar.scan import Scan
from controller.lidar.urg import AFRT, AMIN, CODE_FAR, VirtualURG04LX
from controller.runtime.clock import LoopClock, ScaledClock, run_virtual
from oi.link import MemoryLink, memory_link_pair

T = TypeVar("T")


def square_room(angles: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """A 4 m square room around the sensor, in mm."""
    return 2000.0 / np.maximum(np.abs(np.cos(angles)), np.abs(np.sin(angles)))


def half_open_room(angles: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The square room with its left side open: no return there."""
    r = square_room(angles)
    r[angles > 1.0] = np.inf
    return r


async def with_urg(
    body: Callable[[LaserClient, VirtualURG04LX, MemoryLink], Awaitable[T]],
    urg: VirtualURG04LX | None = None,
    *,
    clock: LoopClock | ScaledClock | None = None,
    host_link: Callable[[MemoryLink], MemoryLink] | None = None,
    scan_interval: int = 0,
) -> T:
    """Serve a virtual URG on one end of a memory pair, run ``body`` with a client on the other."""
    clock = clock or LoopClock()
    host, dev = memory_link_pair()
    urg = urg or VirtualURG04LX(square_room)
    server = asyncio.create_task(serve_urg(urg, dev, clock))
    client = LaserClient(host_link(host) if host_link else host, clock, scan_interval=scan_interval)
    try:
        return await body(client, urg, dev)
    finally:
        host.close()
        await asyncio.wait_for(server, 5)


async def take(client: LaserClient, n: int) -> list[Scan]:
    out: list[Scan] = []
    async for scan in client.scans():
        out.append(scan)
        if len(out) == n:
            break
    return out


def check_geometry(
    scan: Scan, fn: Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]]
) -> None:
    true = fn(scan.angles) / 1000.0
    hit = np.isfinite(true)
    assert np.all(np.isnan(scan.ranges[~hit]))
    assert np.all(np.abs(scan.ranges[hit] - true[hit]) <= 0.01 * true[hit] + 0.0005)


def test_end_to_end_ten_scans_per_second_in_virtual_time() -> None:
    async def body(client: LaserClient, urg: VirtualURG04LX, _: MemoryLink) -> None:
        clock = LoopClock()
        await client.start()
        assert client.version is not None and client.version.fields["PROT"] == "SCIP 2.0"
        assert client.parameters is not None and client.parameters.amax == 725
        t0 = clock.now()
        got: list[Scan] = []
        stamps: list[int] = []
        async for scan in client.scans():
            got.append(scan)
            stamps.append(client.device_ms)
            if len(got) == 50:
                break
        elapsed = clock.now() - t0
        assert elapsed == pytest.approx(5.0, abs=0.1)  # 50 scans take 5 s: 10 Hz
        assert np.allclose(np.diff([s.t for s in got]), 0.1)
        assert np.diff([s.t for s in got]).min() > 0.099
        for s in got:
            assert s.angles.size == 682 and s.angles[AFRT - AMIN] == 0.0
            assert s.max_range == 5.6 and s.min_range == 0.02
            check_geometry(s, half_open_room)
        assert np.isnan(got[0].ranges[-1]) and np.isfinite(got[0].ranges[0])
        assert client.scans_received == 50 and np.all(np.diff(stamps) == 100)
        assert (client.checksum_errors, client.resyncs, client.dropped) == (0, 0, 0)
        await client.stop()
        assert not urg.server.laser_on
        assert [s async for s in client.scans()] == []  # stop ends the iterator

    run_virtual(lambda: with_urg(body, VirtualURG04LX(half_open_room)))


def test_a_scan_interval_streams_every_other_revolution_and_ray_casts_only_those() -> None:
    async def body(client: LaserClient, urg: VirtualURG04LX, _: MemoryLink) -> None:
        await client.start()
        got = await take(client, 20)
        assert np.allclose(np.diff([s.t for s in got]), 0.2)  # 5 Hz
        for s in got:
            check_geometry(s, square_room)
        # The revolutions the stream skips are never measured (one may be in progress).
        assert urg.revolutions_taken <= urg.scans_measured + 1
        assert client.dropped == 0
        await client.stop()

    run_virtual(lambda: with_urg(body, scan_interval=1))


def test_error_codes_become_nan() -> None:
    async def body(client: LaserClient, _: VirtualURG04LX, __: MemoryLink) -> None:
        await client.start()
        (scan,) = await take(client, 1)
        left = scan.angles > 1.0
        assert left.any() and np.all(np.isnan(scan.ranges[left]))
        assert np.all(scan.valid[~left])
        await client.stop()

    urg = VirtualURG04LX(half_open_room)
    assert urg.measure()[725] == CODE_FAR
    run_virtual(lambda: with_urg(body, urg))


def test_start_stops_a_stream_left_running_by_an_earlier_session() -> None:
    async def body(client: LaserClient, urg: VirtualURG04LX, dev: MemoryLink) -> None:
        # An earlier host started a forever stream and vanished; scans pile up for 1 s.
        urg.receive(b"MD0000076801000\n")
        await asyncio.sleep(1.0)
        await client.start()
        got = await take(client, 5)
        assert all(s.angles.size == 682 for s in got)
        # The pending scans were read past (the QT reply came after them), not taken as scans.
        assert client.scans_received == 5
        await client.stop()

    run_virtual(lambda: with_urg(body))


def test_start_recovers_a_sensor_left_in_time_adjust_mode() -> None:
    async def body(client: LaserClient, urg: VirtualURG04LX, _: MemoryLink) -> None:
        urg.receive(b"TM0\n")
        urg.output()
        await client.start()
        assert not urg.server.time_adjust
        assert len(await take(client, 2)) == 2
        await client.stop()

    run_virtual(lambda: with_urg(body))


class CorruptingLink:
    """A host link that damages a fraction of what it reads (deterministic)."""

    def __init__(self, inner: MemoryLink, seed: int, p: float) -> None:
        self.inner = inner
        self.rng = np.random.default_rng(seed)
        self.p = p
        self.armed = False
        self.damaged = 0

    async def read(self, max_bytes: int = 4096) -> bytes:
        data = bytearray(await self.inner.read(max_bytes))
        if self.armed:
            for i in range(len(data)):
                if self.rng.random() < self.p:
                    data[i] = int(self.rng.integers(0, 256))
                    self.damaged += 1
        return bytes(data)

    async def write(self, data: bytes) -> None:
        await self.inner.write(data)

    def close(self) -> None:
        self.inner.close()


def test_damaged_bytes_are_counted_and_never_become_scans() -> None:
    links: list[CorruptingLink] = []

    def wrap(host: MemoryLink) -> MemoryLink:
        links.append(CorruptingLink(host, seed=11, p=2e-4))
        return links[0]  # type: ignore[return-value]

    async def body(client: LaserClient, _: VirtualURG04LX, __: MemoryLink) -> None:
        await client.start()
        links[0].armed = True
        got = await take(client, 100)
        for s in got:
            check_geometry(s, square_room)
        assert links[0].damaged > 0
        assert client.checksum_errors + client.resyncs > 0
        links[0].armed = False
        await client.stop()

    run_virtual(lambda: with_urg(body, host_link=wrap))


def test_a_stalled_stream_raises_timeout() -> None:
    async def body(client: LaserClient, urg: VirtualURG04LX, _: MemoryLink) -> None:
        await client.start()
        await take(client, 3)
        urg.receive(b"QT\n")  # the sensor stops on its own (as after a power glitch)
        t0 = LoopClock().now()
        with pytest.raises(TimeoutError, match="no laser scan"):
            await take(client, 100)
        assert LoopClock().now() - t0 <= client.scan_timeout + 0.2

    run_virtual(lambda: with_urg(body))


def test_end_of_stream_ends_the_iterator() -> None:
    async def body(client: LaserClient, _: VirtualURG04LX, dev: MemoryLink) -> None:
        await client.start()
        await take(client, 2)
        dev.close()
        rest = [s async for s in client.scans()]
        assert len(rest) <= 4  # whatever was queued, then the end

    run_virtual(lambda: with_urg(body))


def test_no_sensor_is_a_laser_error() -> None:
    async def main() -> None:
        host, _dev = memory_link_pair()
        client = LaserClient(host, LoopClock(), timeout=0.5)
        with pytest.raises(LaserError, match="QT"):
            await client.start()
        await client.stop()

    run_virtual(main)


def test_device_time_is_unwrapped_across_the_24_bit_wrap() -> None:
    urg = VirtualURG04LX(square_room)
    urg.step(((1 << 24) - 1000) / 1000)

    async def body(client: LaserClient, _: VirtualURG04LX, __: MemoryLink) -> None:
        await client.start(reset=False)
        stamps = []
        async for _scan in client.scans():
            stamps.append(client.device_ms)
            if len(stamps) == 20:
                break
        assert np.all(np.diff(stamps) == 100)
        assert stamps[-1] > 1 << 24
        await client.stop()

    run_virtual(lambda: with_urg(body, urg))


def test_scans_carry_the_laser_clock_of_their_front_beam() -> None:
    urg = VirtualURG04LX(square_room)
    urg.step(((1 << 24) - 450) / 1000)  # across the 24-bit wrap, too

    async def body(client: LaserClient, _: VirtualURG04LX, __: MemoryLink) -> None:
        await client.start(reset=False)
        got: list[tuple[Scan, int]] = []
        async for scan in client.scans():
            got.append((scan, client.device_ms))
            if len(got) == 10:
                break
        await client.stop()
        dev = np.array([s.device_t for s, _ in got], dtype=np.float64)
        stamps = np.array([ms for _, ms in got], dtype=np.float64)
        # The front beam (step AFRT) passes AFRT steps of a 100 ms, 1024-step turn after the
        # step-0 stamp; one scan a turn; no jump at the wrap.
        assert np.allclose(dev - stamps / 1000.0, AFRT * 0.1 / 1024)
        assert np.allclose(np.diff(dev), 0.1) and dev[-1] > (1 << 24) / 1000
        # In virtual time nothing lags: the controller's stamp is the laser's plus one offset.
        host = np.array([s.t for s, _ in got])
        assert np.ptp(host - dev) < 1e-6

    run_virtual(lambda: with_urg(body, urg))


def test_scaled_clock_runs_the_laser_faster() -> None:
    async def body(client: LaserClient, _: VirtualURG04LX, __: MemoryLink) -> None:
        loop = asyncio.get_running_loop()
        await client.start()
        l0 = loop.time()
        got = await take(client, 20)
        assert loop.time() - l0 == pytest.approx(2.0 / 8, abs=0.02)
        assert np.allclose(np.diff([s.t for s in got]), 0.1)
        await client.stop()

    run_virtual(lambda: with_urg(body, clock=ScaledClock(8.0)))


def test_client_rejects_out_of_range_options() -> None:
    host, _ = memory_link_pair()
    for kwargs, name in (
        ({"timeout": 0.0}, "timeout"),
        ({"scan_timeout": math.inf}, "scan_timeout"),
        ({"queue_size": 0}, "queue_size"),
        ({"cluster": 100}, "cluster"),
        ({"scan_interval": 10}, "scan_interval"),
        ({"scan_interval": 9, "scan_timeout": 1.0}, "scan_timeout"),
    ):
        with pytest.raises(ValueError, match=name):
            LaserClient(host, LoopClock(), **kwargs)


def test_over_a_real_tcp_socket_like_ser2net() -> None:
    """The real I/O path: the device behind a TCP listener, the host on ``socket://``."""
    from oi.link import StreamLink, open_link

    async def main() -> list[Scan]:
        clock = LoopClock()

        async def on_connect(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            link = StreamLink("tcp://device", r, w, overflow="drop")
            await serve_urg(VirtualURG04LX(square_room, seed=9), link, clock)
            link.close()

        server = await asyncio.start_server(on_connect, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        host = await open_link(f"socket://127.0.0.1:{port}")
        client = LaserClient(host, clock)
        try:
            await client.start()
            got = await take(client, 3)
            await client.stop()
        finally:
            await host.aclose()
            server.close()
            await server.wait_closed()
        return got

    got = asyncio.run(main())
    assert len(got) == 3
    for s in got:
        check_geometry(s, square_room)
