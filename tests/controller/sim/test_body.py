"""Tests the simulated Create 2 body's odometry, collisions, cliffs, docking and charging."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.sim.body import SimBody
from controller.sim.dock import Dock
from controller.sim.world import World
from controller.sim.worldfile import build_world
from oi import commands as C
from oi.packets import ChargingState, OIMode
from oi.virtual_create2 import VirtualCreate2

COUNTS_PER_M = 1000 * 508.8 / (math.pi * 72)
DT = 0.015


def room(w: float = 4.0, h: float = 3.0, **items: object) -> World:
    """A free w x h floor at 5 cm (the border wall comes from the world's padding)."""
    inner = np.zeros((round(h / 0.05), round(w / 0.05)), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0), **items)  # type: ignore[arg-type]
    return world


def robot(
    world: World, pose: tuple[float, float, float], seed: int = 0
) -> tuple[SimBody, VirtualCreate2]:
    docks = [Dock(d) for d in world.docks]
    body = SimBody(world, pose, seed=seed, docks=docks)
    return body, VirtualCreate2(body, seed=seed)


def run(dev: VirtualCreate2, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        dev.step(DT)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_metre_straight_gives_the_spec_encoder_counts(seed: int) -> None:
    world = room(4.0, 2.0)
    body, dev = robot(world, (0.5, 1.0, 0.0), seed)
    dev.receive(C.start() + C.full() + C.drive_direct(200, 200))
    start_counts = dev.encoder_counts
    while body.x < 1.5:
        dev.step(DT)
    dev.receive(C.drive_direct(0, 0))
    dev.step(DT)
    travelled = math.hypot(body.x - 0.5, body.y - 1.0)
    left, right = (c - s for c, s in zip(dev.encoder_counts, start_counts, strict=True))
    for counts in (left, right):
        assert counts == pytest.approx(COUNTS_PER_M * travelled, rel=0.01)
        assert counts == pytest.approx(COUNTS_PER_M, rel=0.01)


def test_a_cliff_drops_safe_mode_to_passive_and_stops_the_robot() -> None:
    world = room(4.0, 2.0, cliffs=[[2.5, 0.0, 4.0, 2.0]])
    body, dev = robot(world, (1.0, 1.0, 0.0))
    dev.receive(C.start() + C.safe() + C.drive_direct(300, 300))
    run(dev, 8.0)
    assert dev.mode == OIMode.PASSIVE
    assert body.sense().left_mm_s == 0 and body.sense().right_mm_s == 0
    assert body.sense().cliff_front_left or body.sense().cliff_front_right
    assert not body.fallen
    assert 2.5 - 0.2 < body.x < 2.5  # stopped at the edge, not over it


def test_a_bump_presses_the_bumper_without_changing_the_mode() -> None:
    world = room(3.0, 2.0)
    body, dev = robot(world, (1.0, 1.0, 0.0))
    dev.receive(C.start() + C.safe() + C.drive_direct(200, 200))
    run(dev, 12.0)
    s = body.sense()
    assert s.bump_left and s.bump_right
    assert dev.mode == OIMode.SAFE
    # Against the wall but never through it; the wheels slip and still count.
    assert body.x == pytest.approx(3.0 - 0.17, abs=0.005)
    assert not s.stasis
    assert s.wheel_overcurrent_left and s.wheel_overcurrent_right


def test_light_bumpers_see_a_wall_coming() -> None:
    world = room(3.0, 2.0)
    far_body, _ = robot(world, (1.0, 1.0, 0.0))
    near_body, _ = robot(world, (3.0 - 0.21, 1.0, 0.0))
    far_body.step(0.0, _idle())
    near_body.step(0.0, _idle())
    far = far_body.sense().light_bumper_signals
    near = near_body.sense().light_bumper_signals
    assert max(far) == 0
    assert near[2] > 500 and near[3] > 500
    assert near[2] > near[0]  # the centre sensors face the wall


def _idle() -> object:
    from oi.body import Actuators

    return Actuators()


def dock_world() -> World:
    return room(5.0, 5.0, docks=[{"name": "d", "pose": [2.5, 0.4, -math.pi / 2]}])


@pytest.mark.parametrize(
    "pose",
    [(2.5, 2.0, 0.0), (1.8, 1.6, math.pi / 2), (3.3, 1.4, -2.5), (2.9, 2.4, 1.0), (1.2, 0.9, 0.0)],
)
def test_seek_dock_from_within_beam_range_docks(pose: tuple[float, float, float]) -> None:
    world = dock_world()
    body, dev = robot(world, pose)
    dock = Dock(world.docks[0])
    assert dock.beams_at(pose[0], pose[1], pose[2]).code != 0  # starts inside a beam
    dev.receive(C.start() + C.seek_dock())
    for _ in range(round(180 / DT)):
        dev.step(DT)
        if body.sense().on_home_base:
            break
    assert body.sense().on_home_base
    run(dev, 5.0)  # the behaviour ends on the contacts and the device charges
    assert dev.mode == OIMode.PASSIVE
    assert dev.charging_state in (ChargingState.FULL_CHARGING, ChargingState.TRICKLE_CHARGING)
    assert abs(body.x - 2.5) < 0.03 and abs(body.y - 0.4) < 0.03


def test_charging_only_in_passive() -> None:
    world = dock_world()
    body, dev = robot(world, (2.5, 0.4, -math.pi / 2))
    dev.receive(C.start())
    run(dev, 5.0)
    assert body.sense().on_home_base
    assert dev.charging_state == ChargingState.FULL_CHARGING
    before = dev.battery_charge_mah
    run(dev, 30.0)
    assert dev.battery_charge_mah > before
    dev.receive(C.full())
    run(dev, 5.0)
    assert dev.mode == OIMode.FULL
    assert not dev.charging
    before = dev.battery_charge_mah
    run(dev, 30.0)
    assert dev.battery_charge_mah < before
    dev.receive(C.start())
    run(dev, 5.0)
    before = dev.battery_charge_mah
    run(dev, 30.0)
    assert dev.mode == OIMode.PASSIVE
    assert dev.battery_charge_mah > before


def test_robots_collide_with_each_other() -> None:
    world = room(4.0, 2.0)
    fleet: list[SimBody] = []
    a = SimBody(world, (1.0, 1.0, 0.0), seed=1, fleet=fleet)
    b = SimBody(world, (2.0, 1.0, math.pi), seed=2, fleet=fleet)
    da, db = VirtualCreate2(a, seed=1), VirtualCreate2(b, seed=2)
    for d in (da, db):
        d.receive(C.start() + C.full() + C.drive_direct(150, 150))
    for _ in range(round(6 / DT)):
        da.step(DT)
        db.step(DT)
    assert math.hypot(a.x - b.x, a.y - b.y) >= 2 * 0.17 - 1e-9
    assert a.sense().bump_left and b.sense().bump_left


def test_out_of_range_arguments_raise() -> None:
    world = room()
    with pytest.raises(ValueError, match="slip_noise"):
        SimBody(world, (1.0, 1.0, 0.0), slip_noise=-1.0)
    body = SimBody(world, (1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="dt"):
        body.step(-0.1, _idle())  # type: ignore[arg-type]


def test_dock_ir_characters_and_walls_block_them() -> None:
    world = dock_world()
    body, _ = robot(world, (2.5, 1.5, -math.pi / 2))  # on the axis, facing the dock
    body.step(0.1, _idle())  # type: ignore[arg-type]
    s = body.sense()
    assert s.ir_omni == 160 | 8 | 4  # red and green buoys, outside the force field
    assert s.ir_left == s.ir_right == s.ir_omni
    # Facing the dock (heading -y), the robot's left is +x: the green buoy's side.
    left_side, _ = robot(world, (3.5, 1.5, -math.pi / 2))
    left_side.step(0.1, _idle())  # type: ignore[arg-type]
    assert left_side.sense().ir_omni == 160 | 4  # green only
    near, _ = robot(world, (2.5, 0.7, -math.pi / 2))
    near.step(0.1, _idle())  # type: ignore[arg-type]
    assert near.sense().ir_omni == 160 | 8 | 4 | 1  # and the force field
    walled = room(
        5.0, 5.0, docks=[{"pose": [2.5, 0.4, -math.pi / 2]}], walls=[[1.5, 1.1, 3.5, 1.1]]
    )
    hidden, _ = robot(walled, (2.5, 1.6, -math.pi / 2))
    hidden.step(0.1, _idle())  # type: ignore[arg-type]
    assert hidden.sense().ir_omni == 0


def test_full_mode_drives_over_the_edge_and_the_wheels_drop() -> None:
    world = room(4.0, 2.0, cliffs=[[2.5, 0.0, 4.0, 2.0]])
    body, dev = robot(world, (1.0, 1.0, 0.0))
    dev.receive(C.start() + C.full() + C.drive_direct(300, 300))
    run(dev, 8.0)
    s = body.sense()
    assert dev.mode == OIMode.FULL  # Full has no cliff safety
    assert body.fallen and s.wheel_drop_left and s.wheel_drop_right
    x = body.x
    run(dev, 1.0)
    assert body.x == x  # stuck in the drop


def test_clean_ends_by_seeking_the_dock() -> None:
    world = room(
        3.5, 3.5, obstacles=[[1.0, 2.0, 1.5, 2.5]], docks=[{"pose": [1.75, 0.4, -math.pi / 2]}]
    )
    docks = [Dock(d) for d in world.docks]
    body = SimBody(world, (1.75, 0.4, -math.pi / 2), seed=2, docks=docks, clean_duration_s=60)
    dev = VirtualCreate2(body, seed=2)
    dev.receive(C.start() + C.full() + C.drive_direct(-200, -200))
    run(dev, 1.5)  # off the dock
    assert not body.sense().on_home_base
    dev.receive(C.clean())
    run(dev, 60.0)
    assert not body.sense().on_home_base and body.odometer_m > 5.0
    for _ in range(round(600 / DT)):
        dev.step(DT)
        if body.sense().on_home_base:
            break
    run(dev, 5.0)  # the charger's handshake
    assert body.sense().on_home_base
    assert dev.behaviour == 0 and dev.mode == OIMode.PASSIVE and dev.charging


def test_spot_spirals_out_and_back_then_stops() -> None:
    world = room(4.0, 4.0)
    body, dev = robot(world, (2.0, 2.0, 0.0), seed=2)
    dev.receive(C.start() + C.spot())
    run(dev, 20.0)
    assert dev.behaviour != 0
    assert 0.2 < math.hypot(body.x - 2.0, body.y - 2.0) < 0.7
    run(dev, 60.0)
    assert dev.behaviour == 0 and dev.mode == OIMode.PASSIVE
    assert math.hypot(body.x - 2.0, body.y - 2.0) < 0.3  # back where it started


@given(
    st.lists(
        st.tuples(st.integers(-500, 500), st.integers(-500, 500), st.integers(1, 60)),
        min_size=1,
        max_size=12,
    ),
    st.integers(0, 1000),
)
def test_robots_never_enter_walls_or_each_other(
    commands: list[tuple[int, int, int]], seed: int
) -> None:
    world = OBSTACLE_ROOM
    fleet: list[SimBody] = []
    a = SimBody(world, (0.6, 0.6, 0.0), seed=seed, fleet=fleet)
    b = SimBody(world, (1.4, 0.6, 2.0), seed=seed + 1, fleet=fleet)
    devices = [VirtualCreate2(a, seed=seed), VirtualCreate2(b, seed=seed + 1)]
    for d in devices:
        d.receive(C.start() + C.full())
    for left, right, ticks in commands:
        devices[0].receive(C.drive_direct(right, left))
        devices[1].receive(C.drive_direct(left, right))
        for _ in range(ticks):
            for d in devices:
                d.step(DT)
            for body in (a, b):
                assert world.clearance(body.x, body.y)[0] >= 0.17 - 1e-6
            assert math.hypot(a.x - b.x, a.y - b.y) >= 2 * 0.17 - 1e-6


OBSTACLE_ROOM = room(2.0, 1.5, obstacles=[[0.9, 0.9, 1.1, 1.1]], walls=[[0.0, 1.2, 0.6, 1.5]])


def test_odometry_drifts_a_little_and_differently_per_seed() -> None:
    headings = []
    for seed in (1, 2, 3):
        world = room(4.0, 2.0)
        body, dev = robot(world, (0.5, 1.0, 0.0), seed)
        dev.receive(C.start() + C.full() + C.drive_direct(250, 250))
        run(dev, 8.0)  # 2 m
        headings.append(body.theta)
        # The wheels turned the same; the floor did not quite follow.
        assert body.sense().left_mm == body.sense().right_mm
        assert abs(body.theta) < math.radians(10.0)  # ~2 deg per 2 m from the wheel bias (1 sigma)
    assert len(set(headings)) == 3 and any(h != 0.0 for h in headings)
