"""Tests the wall follower: its sensor model, its law on a unicycle along modelled walls, and
the cell-path follower driving a wall stretch on the simulated robot's own sensors."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.motion.cells import CellCenters, steps_from
from controller.motion.follower import CellPathFollower, Phase
from controller.motion.pursuit import MotionLimits, Twist, WheelSpeeds
from controller.motion.wallfollow import (
    ProximityModel,
    WallFollower,
    WallReading,
    heading_of,
    stretch_ends,
    wall_on_right,
)
from controller.sim.body import SimBody
from controller.sim.worldfile import build_world
from oi import commands as C
from oi.odometry import Pose2D
from oi.packets import PacketId
from oi.virtual_create2 import VirtualCreate2
from planner.grid import Grid

MODEL = ProximityModel()
LAW = WallFollower()
R = MODEL.body_radius_m
DT = 0.05  # the fleet's 20 Hz motion rate
CONTACT_M = 0.004  # the simulated bumper presses within this of a wall


# --- the sensor model ----------------------------------------------------------------------


@given(st.floats(0.0, 0.15), st.sampled_from([1023, 4095]))
def test_the_gap_read_back_from_a_signal_is_the_gap(gap: float, full: int) -> None:
    signal = MODEL.signal(gap, full)
    back = MODEL.gap(round(signal), full)
    assert back is not None
    # One count's rounding, at most a millimetre out to 15 cm on the coarser wall sensor.
    assert back == pytest.approx(gap, abs=0.001 + 0.02 * gap)


def test_nothing_seen_reads_as_no_wall_and_the_frame_needs_packet_27() -> None:
    assert MODEL.gap(0, 1023) is None and MODEL.gap(1023, 1023) == 0.0
    assert MODEL.wall_distance(WallReading(0, 0, 0, 0, 0), 0.0) is None
    assert LAW.command(WallReading(0, 0, 0, 0, 0), 0.0, 0.4, 1.5) is None
    # Both side rays must see the wall and agree: one alone, or two that disagree, is no wall.
    w, b = round(MODEL.signal(0.017, 1023)), round(MODEL.signal(0.028, 4095))
    assert MODEL.wall_distance(WallReading(w, b, 0, 0, 0), 0.0) == pytest.approx(0.01, abs=0.001)
    assert MODEL.wall_distance(WallReading(w, 0, 0, 0, 0), 0.0) is None
    assert (
        MODEL.wall_distance(WallReading(w, round(MODEL.signal(0.06, 4095)), 0, 0, 0), 0.0) is None
    )
    assert WallReading.from_packets({PacketId.LIGHT_BUMP_RIGHT_SIGNAL: 900}) is None
    r = WallReading.from_packets({PacketId.WALL_SIGNAL: 600, PacketId.LIGHT_BUMP_RIGHT_SIGNAL: 9})
    assert r == WallReading(600, 9, 0, 0, 0)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="set_point_m"):
        WallFollower(set_point_m=0.08)
    with pytest.raises(ValueError, match="guard_m"):
        WallFollower(guard_m=0.02)
    with pytest.raises(ValueError, match="half_signal_gap_m"):
        ProximityModel(half_signal_gap_m=0.0)


# --- the law on a unicycle along modelled walls --------------------------------------------


@dataclass
class Walls:
    """Wall segments ((x0, y0), (x1, y1)) and the IR rays cast at them, as the simulator's
    sensors do: from the robot's centre, signal ``full / (1 + (gap / 2 cm)²)`` with 3 %
    multiplicative and 2-count additive noise on the light bumpers (the wall sensor a quarter
    of a light bumper's counts)."""

    segments: list[tuple[tuple[float, float], tuple[float, float]]]
    rng: random.Random

    def ray(self, x: float, y: float, a: float) -> float:
        dx, dy = math.cos(a), math.sin(a)
        best = math.inf
        for (x0, y0), (x1, y1) in self.segments:
            ex, ey = x1 - x0, y1 - y0
            den = dx * ey - dy * ex
            if abs(den) < 1e-12:
                continue
            t = ((x0 - x) * ey - (y0 - y) * ex) / den
            u = ((x0 - x) * dy - (y0 - y) * dx) / den
            if t >= 0 and 0 <= u <= 1:
                best = min(best, t)
        return best

    def gap(self, x: float, y: float) -> float:
        """The body's true clearance from the nearest wall."""
        best = math.inf
        for (x0, y0), (x1, y1) in self.segments:
            ex, ey = x1 - x0, y1 - y0
            t = max(0.0, min(1.0, ((x - x0) * ex + (y - y0) * ey) / (ex * ex + ey * ey)))
            best = min(best, math.hypot(x0 + t * ex - x, y0 + t * ey - y))
        return best - R

    def reading(self, x: float, y: float, th: float) -> WallReading:
        def light(rel_deg: float) -> int:
            r = self.ray(x, y, th + math.radians(rel_deg))
            if r - R > 0.25:
                return 0
            n = self.rng.gauss(0.0, 1.0)
            v = MODEL.signal(r - R, 4095)
            return min(4095, max(0, int(v * (1.0 + 0.03 * n) + 2.0 * n)))

        return WallReading(light(-75.0) // 4, light(-65.0), light(-35.0), light(-10.0), light(10.0))


def drive(
    walls: Walls, pose: tuple[float, float, float], path_heading: float, v: float, seconds: float
) -> list[tuple[float, float, float, bool]]:
    """The law alone at 20 Hz through the rate limiter: (x, y, gap, engaged) per tick; where
    the signal is lost the robot goes on straight along the path's heading, as the follower's
    pursuit would."""
    limits = MotionLimits(max_speed=0.5)
    twist = Twist(limits)
    x, y, th = pose
    out = []
    for _ in range(round(seconds / DT)):
        psi = (path_heading - th + math.pi) % math.tau - math.pi
        cmd = LAW.command(walls.reading(x, y, th), psi, v, limits.max_turn_rate)
        if cmd is None:
            want = (v, 2.0 * psi)  # back to the path's heading
        else:
            want = (cmd.v, cmd.omega)
        vv, om = twist.toward(*want, DT)
        w = WheelSpeeds.from_twist(vv, om, limits)
        vl, vr = w.left_mm_s / 1000.0, w.right_mm_s / 1000.0
        vv, om = 0.5 * (vl + vr), (vr - vl) / limits.wheel_base
        x += vv * DT * math.cos(th + 0.5 * om * DT)
        y += vv * DT * math.sin(th + 0.5 * om * DT)
        th = (th + om * DT + math.pi) % math.tau - math.pi
        out.append((x, y, walls.gap(x, y), cmd is not None))
    return out


@settings(max_examples=25, deadline=None)
@given(
    angle=st.floats(-math.pi, math.pi),
    start=st.floats(0.005, 0.05),
    heading=st.floats(-8.0, 8.0),
    map_error=st.floats(-2.0, 2.0),
    v=st.floats(0.15, 0.5),
    seed=st.integers(0, 2**16),
)
def test_the_distance_to_a_straight_wall_is_held_and_never_touched(
    angle: float, start: float, heading: float, map_error: float, v: float, seed: int
) -> None:
    """Any wall direction, start 0.5-5 cm off at up to 8 degrees, a path heading up to 2
    degrees off the wall's (the map's error), 0.15-0.5 m/s."""
    c, s = math.cos(angle), math.sin(angle)
    # The wall runs along ``angle`` through the origin, the robot on its left (wall on the right).
    walls = Walls([((-5 * c, -5 * s), (20 * c, 20 * s))], random.Random(seed))
    d0 = R + start
    pose = (-d0 * s, d0 * c, angle - math.radians(heading))
    track = drive(walls, pose, angle + math.radians(map_error), v, 8.0 / v * 0.5)
    gaps = [g for _, _, g, _ in track]
    assert min(gaps) > CONTACT_M  # never touches (the bumper would press)
    assert all(engaged for *_, engaged in track)
    settled = gaps[round(1.0 / v / DT) :]  # after a metre
    assert max(abs(g - LAW.set_point_m) for g in settled) < 0.004


@settings(max_examples=15, deadline=None)
@given(
    start=st.floats(0.005, 0.04),
    ahead=st.floats(0.6, 1.5),
    v=st.floats(0.2, 0.42),  # faster, 25 cm of sight is too short to stop (the path turns)
    seed=st.integers(0, 2**16),
)
def test_an_inner_corner_stops_it_short_of_the_wall_ahead(
    start: float, ahead: float, v: float, seed: int
) -> None:
    """An L: the wall on the right along +x, another across the way at ``ahead``."""
    walls = Walls([((-5.0, 0.0), (ahead, 0.0)), ((ahead, 0.0), (ahead, 3.0))], random.Random(seed))
    track = drive(walls, (0.0, R + start, 0.0), 0.0, v, 2.0 * ahead / v + 2.0)
    assert min(g for *_, g, _ in track) > CONTACT_M
    x_end = track[-1][0]
    assert ahead - R - x_end > 0.01  # stopped before the wall ahead ...
    assert ahead - R - x_end < 0.1  # ... close to it


@settings(max_examples=15, deadline=None)
@given(start=st.floats(0.005, 0.04), end=st.floats(0.5, 1.2), seed=st.integers(0, 2**16))
def test_an_outer_corner_loses_the_signal_and_hands_back(
    start: float, end: float, seed: int
) -> None:
    """The wall on the right ends at ``end`` and turns away: past it the signal drops, the
    law lets go (the path takes over) and never turns the robot into the corner."""
    walls = Walls([((-5.0, 0.0), (end, 0.0)), ((end, 0.0), (end, -3.0))], random.Random(seed))
    track = drive(walls, (0.0, R + start, 0.0), 0.0, 0.4, (end + 1.0) / 0.4)
    assert min(g for *_, g, _ in track) > CONTACT_M
    assert not track[-1][3]  # let go
    first_lost = next(x for x, _, _, engaged in track if not engaged)
    assert end - 0.15 < first_lost < end  # as the right light bumper's ray passes the end
    assert min(y for x, y, _, _ in track if x > end) > R - 0.02  # never curled round it


@given(
    d=st.floats(0.0, LAW.guard_m - 0.0005),  # half a millimetre for the counts' rounding
    psi=st.floats(-0.5, 0.5),
    v=st.floats(0.0, 0.5),
)
def test_within_the_guard_it_always_turns_away(d: float, psi: float, v: float) -> None:
    """A reading that puts the body within ``guard_m`` of the wall: never a command that
    turns (or drives) the nose further in."""
    gap = (d + R) / math.sin(MODEL.wall_angle_rad + psi) - R
    wall = round(MODEL.signal(gap, 1023))
    right = round(MODEL.signal((d + R) / math.sin(MODEL.right_angle_rad + psi) - R, 4095))
    cmd = LAW.command(WallReading(wall, right, 0, 0, 0), psi, v, 1.5)
    assert cmd is not None
    # omega > 0 turns the nose away from a wall on the right; nose in, it does not drive.
    assert cmd.omega >= 0.0 or psi < -LAW.max_approach_rad
    if psi > 0:
        assert cmd.v == 0.0


# --- the map: which steps run along a wall on the right ------------------------------------


def test_the_map_says_which_steps_have_a_wall_on_the_right() -> None:
    free = np.ones((3, 5), dtype=bool)
    free[1, 4] = False  # a pillar
    g = Grid(free, 0.3)
    # Along the south edge eastwards (the map's edge on the right), then north beside the
    # pillar's west face? No: the pillar is on the right of a step south, not north.
    assert wall_on_right((2, 0), (2, 1), g.neighbors)
    assert not wall_on_right((2, 1), (2, 0), g.neighbors)  # westwards: the wall on the left
    assert wall_on_right((0, 3), (1, 3), g.neighbors) is False  # (0, 4) is free
    assert wall_on_right((2, 3), (1, 3), g.neighbors) is False  # northwards: pillar on right
    assert wall_on_right((0, 2), (0, 3), g.neighbors) is False  # north edge on the left
    assert wall_on_right((0, 3), (0, 2), g.neighbors)  # westwards along the north edge
    cells = [(2, 0), (2, 1), (2, 2), (2, 3), (1, 3), (0, 3), (0, 2)]
    assert stretch_ends(cells, g.neighbors) == [2, 2, 2, -1, -1, 5]
    assert heading_of((2, 0), (2, 1)) == 0.0
    assert heading_of((2, 3), (1, 3)) == pytest.approx(math.pi / 2)


# --- the follower on the simulated robot -----------------------------------------------------

ROOM_COLS = 12  # 0.3 m cells along a 3.6 m wall
CELL = 0.3


def _along_the_wall(
    wall: bool, pose_error_m: float, seed: int, *, path: list[tuple[int, int]] | None = None
) -> tuple[float, CellPathFollower, int, list[tuple[int, int]]]:
    """Drives a row of cells with the room's south wall on the right on a simulated Create
    (its own IR sensors, slip, the calibrated head, side brush on), the follower fed a pose
    ``pose_error_m`` off towards the room (a localizer a few cm out).  The map's points keep
    3 cm from the wall (the 2 cm margin and the lattice).  Returns the share of the 5 cm
    band's deposit left, the follower, bumps seen and the cells done."""
    world, _ = build_world(np.zeros((30, round(ROOM_COLS * CELL / 0.05)), dtype=bool), 0.05, (0, 0))
    xs = world.origin[0] + (np.arange(world.shape[1]) + 0.5) * world.resolution
    ys = world.origin[1] + (np.arange(world.shape[0]) + 0.5) * world.resolution
    X, Y = np.meshgrid(xs, ys)
    band = (Y > 0.0) & (Y < 0.05) & (X > 0.6) & (X < 3.0)
    laid = world.dirt.add(band, 10.0)
    grid = Grid(np.ones((5, ROOM_COLS), dtype=bool), CELL, (0.0, 0.0))
    y_point = R + 0.03

    def point(r: int, c: int) -> tuple[float, float]:
        x, y = grid.center_of(r, c)
        return (x, y_point) if r == 4 else (x, y)

    cells = path if path is not None else [(4, c) for c in range(1, ROOM_COLS - 1)]
    follower = CellPathFollower(
        "r1",
        steps_from(cells),
        CellCenters(point),
        limits=MotionLimits(max_speed=0.4),
        neighbors=grid.neighbors,
        centres=grid,
        wall=WallFollower() if wall else None,
    )
    start = point(*cells[0])
    body = SimBody(world, (start[0] - 0.1, start[1] + pose_error_m, 0.0), seed=seed)
    dev = VirtualCreate2(body, seed=seed)
    dev.receive(C.start() + C.safe() + C.motors(main_brush=True, side_brush=True, vacuum=True))
    t, next_motion, bumps, done = 0.0, 0.0, 0, []
    while t < 30.0:
        if t >= next_motion:
            next_motion += DT
            s = body.sense()
            bumps += s.bump_left or s.bump_right
            lb = s.light_bumper_signals
            reading = WallReading(s.wall_signal, lb[5], lb[4], lb[3], lb[2])
            pose = Pose2D(body.x, body.y - pose_error_m, body.theta)
            out = follower.update(pose, t, reading)
            done += out.cells_done
            dev.receive(C.drive_direct(out.wheels.right_mm_s, out.wheels.left_mm_s))
            if out.phase is Phase.DONE:
                break
        dev.step(0.015)
        t += 0.015
    return float(world.dirt.amount[band].sum()) / laid, follower, bumps, done


@pytest.mark.parametrize("seed", [3, 11])
def test_a_wall_stretch_on_the_sensors_leaves_the_band_cleaner_than_the_points(seed: int) -> None:
    """The same stretch, seed and pose error (3 cm off the wall): on the map's points the body
    runs 6 cm off and the side brush misses the band; on the wall sensors 1 cm off, and it
    sweeps the band's loose pool.  Fails with the wall follower off (both runs alike)."""
    on, f_on, bumps_on, done_on = _along_the_wall(True, 0.03, seed)
    off, f_off, _, done_off = _along_the_wall(False, 0.03, seed)
    assert f_off.stats.wall_ticks == 0 and f_on.stats.wall_ticks > 50
    assert done_on == done_off  # the same cells, done in order
    assert bumps_on == 0
    assert off > 0.35  # the points leave most of it (the embedded pool is 10 %)
    assert on < off - 0.2


def test_a_wall_on_the_left_or_no_readings_leave_the_points_in_charge() -> None:
    west = [(4, c) for c in range(ROOM_COLS - 2, 0, -1)]  # westwards: the wall on the left
    _, f, _, _ = _along_the_wall(True, 0.0, 5, path=west)
    assert f.stats.wall_ticks == 0


def test_after_a_bump_the_recovery_leg_is_driven_on_the_points() -> None:
    grid = Grid(np.ones((3, 6), dtype=bool), CELL)
    f = CellPathFollower(
        "r1",
        steps_from([(2, c) for c in range(6)]),
        grid,
        neighbors=grid.neighbors,
        wall=WallFollower(),
    )
    near = WallReading(round(MODEL.signal(0.017, 1023)), round(MODEL.signal(0.02, 4095)), 0, 0, 0)
    x, y = grid.center_of(2, 0)
    pose = Pose2D(x, y, 0.0)
    t = 0.0
    for _ in range(40):
        f.update(pose, t, near)
        t += DT
        pose = Pose2D(pose.x + 0.02, y, 0.0)
    assert f.stats.wall_ticks > 0
    f.halt()  # a safety stop: the next leg heads straight back on the points
    before = f.stats.wall_ticks
    for _ in range(20):
        f.update(pose, t, near)
        t += DT
    assert f.stats.wall_ticks == before


def test_the_option_reaches_the_fleet_and_a_bad_value_names_its_key() -> None:
    from controller.app.service import options_of
    from controller.runtime.config import ConfigError, parse_config

    doc = {
        "fleet": {
            "name": "f",
            "state_dir": "/tmp/cleanfleet-test-state",
            "control_socket": "/tmp/cleanfleet-test.sock",
            "wall_follow": True,
        },
        "robots": [{"name": "r1", "oi": "socket://127.0.0.1:1", "dock": [0.0, 0.0, 0.0]}],
    }
    assert options_of(parse_config(doc, "x.toml")).wall_follow
    doc["fleet"]["wall_follow"] = "yes"
    with pytest.raises(ConfigError, match=r"fleet\.wall_follow"):
        parse_config(doc, "x.toml")


def test_the_fleets_stream_carries_the_wall_packets_and_they_read_the_true_distance() -> None:
    """The stream a wall-following fleet asks for (the default and WALL_PACKETS) fits the
    baud rate, and its frames from a simulated Create 1.5 cm from a wall decode to that."""
    from controller.motion.wallfollow import WALL_PACKETS
    from controller.robot.linkconfig import DEFAULT_STREAM, SupervisorConfig
    from oi.stream import Frame, StreamParser

    ids = DEFAULT_STREAM + WALL_PACKETS
    SupervisorConfig("socket://127.0.0.1:1", packet_ids=ids)  # raises if it does not fit
    inner = np.zeros((30, 60), dtype=bool)
    world, _ = build_world(inner, 0.05, (0.0, 0.0))
    body = SimBody(world, (1.0, R + 0.015, 0.0), seed=2, slip_noise=0.0, slip_bias_sigma=0.0)
    dev = VirtualCreate2(body, seed=2)
    dev.receive(C.start() + C.safe() + C.stream(ids))
    parser = StreamParser(ids)
    frames: list[Frame] = []
    for _ in range(20):
        dev.step(0.015)
        frames += [f for f in parser.feed(dev.output()) if isinstance(f, Frame)]
    assert frames
    for f in frames[1:]:
        reading = WallReading.from_packets(f)
        assert reading is not None
        d = MODEL.wall_distance(reading, 0.0)
        assert d is not None and d == pytest.approx(0.015, abs=0.002)


def test_a_leg_cut_short_on_a_wall_stretch_still_stops_there() -> None:
    """Low battery mid-stretch: the leg is cut to the next cell the robot can stop at, and the
    wall follower hands back to the points there instead of reading past the leg's end."""
    grid = Grid(np.ones((3, 8), dtype=bool), CELL)
    f = CellPathFollower(
        "r1",
        steps_from([(2, c) for c in range(8)]),
        grid,
        neighbors=grid.neighbors,
        wall=WallFollower(),
    )
    body_y = grid.center_of(2, 0)[1]
    near = WallReading(round(MODEL.signal(0.027, 1023)), round(MODEL.signal(0.04, 4095)), 0, 0, 0)
    body = Unicycle(Pose2D(grid.center_of(2, 0)[0], body_y, 0.0))
    t, done = 0.0, []
    for k in range(400):
        if k == 30:
            f.finish_current_cell()
        out = f.update(body.pose, t, near)
        done += out.cells_done
        body.step(out.wheels, DT)
        t += DT
        if out.phase is Phase.DONE:
            break
    assert f.phase is Phase.DONE and 2 <= len(done) < 8
    assert f.stats.wall_ticks > 0


class Unicycle:
    """Differential drive integrated exactly from Drive Direct wheel speeds."""

    def __init__(self, pose: Pose2D) -> None:
        self.x, self.y, self.th = pose.x, pose.y, pose.theta

    def step(self, w: WheelSpeeds, dt: float) -> None:
        vl, vr = w.left_mm_s / 1000.0, w.right_mm_s / 1000.0
        v, om = 0.5 * (vl + vr), (vr - vl) / 0.235
        self.x += v * dt * math.cos(self.th + 0.5 * om * dt)
        self.y += v * dt * math.sin(self.th + 0.5 * om * dt)
        self.th = (self.th + om * dt + math.pi) % math.tau - math.pi

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.th)
