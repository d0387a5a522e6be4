"""Tests the simulated world's files and maps, the in-process world, and built-in Clean coverage."""

from __future__ import annotations

import asyncio
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from controller.lidar.scip_host import ScanReply, ScipClient
from controller.runtime.clock import LoopClock, run_virtual
from controller.sim.body import SimBody
from controller.sim.inprocess import SimWorld
from controller.sim.worldfile import build_world, load_floor_map, load_world
from oi import commands as C
from oi.packets import OIMode
from oi.stream import Frame, StreamParser
from oi.virtual_create2 import VirtualCreate2


def test_factory_world_loads() -> None:
    world, settings = load_world()
    xmin, ymin, xmax, ymax = world.bounds
    assert xmax - xmin == pytest.approx(10.0) and ymax - ymin == pytest.approx(8.0)
    assert len(world.docks) == 3
    assert world.cliff.any()
    assert settings.cycle_s == 3600
    for d in world.docks:
        assert world.clearance(d.x, d.y)[0] >= 0.17
    # Machines are solid, aisles free.
    assert not world.is_free(2.2, 5.7) and world.is_free(3.7, 4.2)


def test_ros_map_semantics(tmp_path: Path) -> None:
    # 3 x 2 image, rows from the top: occupied, unknown, free / free, free, occupied.
    (tmp_path / "m.pgm").write_bytes(b"P5\n# c\n3 2\n255\n" + bytes([0, 205, 254, 254, 254, 0]))
    (tmp_path / "m.yaml").write_text(
        "image: m.pgm\nresolution: 0.1\norigin: [1.0, 2.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    m = load_floor_map(tmp_path / "m.yaml")
    assert m.resolution == 0.1 and m.origin == (1.0, 2.0)
    # Row 0 is the bottom of the image; unknown counts as solid for a floor.
    assert m.occupied.tolist() == [[False, False, True], [True, True, False]]


def test_movingai_map_loads(shared_dir: Path) -> None:
    m = load_floor_map(shared_dir / "data/maps/movingai_format/floor_small.map", 0.4)
    assert m.occupied.shape == (20, 10)
    assert int((~m.occupied).sum()) == 184  # free cells as the data README counts them


def test_floor_maps_reject_what_they_cannot_read(tmp_path: Path) -> None:
    (tmp_path / "m.map").write_text("type octile\nheight 1\nwidth 2\nmap\n.@\n")
    assert load_floor_map(tmp_path / "m.map", 0.5).occupied.tolist() == [[False, True]]
    with pytest.raises(ValueError, match="map_cell_m"):
        load_floor_map(tmp_path / "m.map", 0.0)
    (tmp_path / "bad.map").write_text("type octile\nheight 2\nwidth 2\nmap\n..\n")
    with pytest.raises(ValueError, match="height 2"):
        load_floor_map(tmp_path / "bad.map")
    with pytest.raises(ValueError, match=r"ROS \.yaml or a MovingAI \.map"):
        load_floor_map(tmp_path / "m.png")


def test_world_file_rejects_bad_input(tmp_path: Path) -> None:
    inner = np.zeros((20, 20), dtype=bool)
    with pytest.raises(ValueError, match="cliffs"):
        build_world(inner, 0.05, (0.0, 0.0), cliffs=[[1.0, 1.0, 0.5, 0.5]])
    with pytest.raises(ValueError, match="inside an obstacle"):
        build_world(
            inner,
            0.05,
            (0.0, 0.0),
            obstacles=[[0.0, 0.0, 1.0, 1.0]],
            docks=[{"pose": [0.5, 0.5, 0.0]}],
        )
    with pytest.raises(ValueError, match="n_robots"):
        SimWorld(build_world(inner, 0.05, (0.0, 0.0))[0], 0)


def test_builtin_clean_covers_most_of_a_room() -> None:
    world, _ = build_world(
        np.zeros((50, 50), dtype=bool), 0.05, (0.0, 0.0), obstacles=[[1.0, 1.0, 1.4, 1.4]]
    )
    floor = world.free_area_mask()
    world.dirt.amount[floor] = 1.0
    body = SimBody(world, (0.5, 0.5, 0.3), seed=4, clean_duration_s=1e6)
    dev = VirtualCreate2(body, seed=4)
    dev.receive(C.start() + C.clean())
    for _ in range(round(480 / 0.015)):
        dev.step(0.015)
    covered = float((world.dirt.amount[floor] < 0.5).mean())
    assert covered > 0.85
    assert dev.mode == OIMode.PASSIVE and not body.fallen


STREAM = [7, 43, 44, 35, 15, 21, 34]


async def _session(seed: int) -> tuple[str, str, dict[str, object]]:
    world, dirt = load_world()
    sim = SimWorld(world, 3, seed=seed, dirt=dirt)
    clock = LoopClock()
    r1, r2 = sim.robots[0], sim.robots[1]
    oi_bytes, laser_bytes = bytearray(), bytearray()

    async def collect(link: object, sink: bytearray) -> None:
        while data := await link.read():  # type: ignore[attr-defined]
            sink.extend(data)

    runner = asyncio.create_task(sim.run(clock, duration=20.0))
    tasks = [
        asyncio.create_task(collect(r1.oi, oi_bytes)),
        asyncio.create_task(collect(r1.laser, laser_bytes)),
    ]
    await r1.oi.write(C.start() + C.full() + C.stream(STREAM) + C.drive_direct(-150, -150))
    await r1.laser.write(ScipClient().start_md(44, 725))
    await r2.oi.write(C.start() + C.clean())
    await clock.sleep(3.0)
    await r1.oi.write(C.drive_direct(120, 200))
    await runner
    for t in tasks:
        t.cancel()
    truth = sim.truth()
    sim.close()
    return (
        hashlib.sha256(oi_bytes).hexdigest(),
        hashlib.sha256(laser_bytes).hexdigest(),
        {
            "truth": truth,
            "oi": bytes(oi_bytes),
            "laser": bytes(laser_bytes),
        },
    )


def test_in_process_world_serves_bytes_and_is_deterministic() -> None:
    a = run_virtual(_session(11))
    b = run_virtual(_session(11))
    c = run_virtual(_session(12))
    assert a[0] == b[0] and a[1] == b[1]
    assert a[2]["truth"] == b[2]["truth"]
    assert a[2]["truth"] != c[2]["truth"]
    # The controller's view: OI frames and SCIP scans, ~15 ms and 100 ms apart.
    frames = [e for e in StreamParser(STREAM).feed(a[2]["oi"]) if isinstance(e, Frame)]  # type: ignore[arg-type]
    assert len(frames) == pytest.approx(20.0 / 0.015, rel=0.02)
    scans = [e for e in ScipClient().feed(a[2]["laser"]) if isinstance(e, ScanReply)]  # type: ignore[arg-type]
    assert len(scans) == pytest.approx(200, abs=3)
    truth = a[2]["truth"]
    r1, r2 = truth["robots"][0], truth["robots"][1]  # type: ignore[index]
    assert math.hypot(r1["pose"][0] - 3.5, r1["pose"][1] - 0.36) > 0.5  # r1 drove off its dock
    assert r2["odometer_m"] > 2.0  # r2 is cleaning
    dirt = truth["dirt"]  # type: ignore[index]
    assert dirt["deposited"] == pytest.approx(dirt["picked"] + dirt["remaining"])
    assert dirt["picked"] > 0


def test_a_movingai_world_runs(shared_dir: Path) -> None:
    from controller.sim.worldfile import world_from_dict

    path = shared_dir / "data/maps/movingai_format/floor_medium.map"
    world, dirt = world_from_dict({"map": str(path), "map_cell_m": 0.4}, Path("/"))
    xmin, ymin, xmax, ymax = world.bounds
    assert (xmax - xmin, ymax - ymin) == pytest.approx((16.0, 16.0))
    sim = SimWorld(world, 2, seed=1, dirt=dirt)
    for dev in sim.devices:
        dev.receive(C.start() + C.clean())
    for _ in range(400):
        sim.step()
    for body in sim.bodies:
        assert world.clearance(body.x, body.y)[0] >= 0.17 - 1e-6
        assert body.odometer_m > 0.5


def test_a_full_charge_lasts_one_and_a_half_to_two_hours_of_cleaning() -> None:
    world, dirt = load_world()
    sim = SimWorld(world, 1, seed=1, dirt=dirt)
    dev = sim.devices[0]
    dev.receive(C.start() + C.full() + C.drive_direct(-200, -200))
    for _ in range(100):
        sim.step()
    dev.receive(C.max_clean())
    before = dev.battery_charge_mah
    for _ in range(4000):  # one minute of Max cleaning
        sim.step()
    per_hour = (before - dev.battery_charge_mah) * 60
    assert 1.5 <= dev.battery_capacity_mah / per_hour <= 2.0
