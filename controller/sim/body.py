"""Simulates a Create 2 body in the world as it drives, collides, senses and cleans.

Implements :class:`oi.body.Body` for :class:`oi.virtual_create2.VirtualCreate2`.  Wheel travel is what
the encoders count; the ground moves by that travel with a per-wheel slip bias plus slip noise
that grows with the square root of the distance, so odometry drifts as on a real floor.  A robot is a circle of
0.17 m that never enters a wall, another robot or a dock tower: blocked motion is cut short
(the wheels still turn and count, as they slip on a real floor), and a contact in the front
half presses the bumper.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from controller.sim.builtin import Clean, Drive, Percept, SeekDock, Spot
from controller.sim.dirt import (
    MAIN_HEAD_DEPTH_M,
    MAIN_HEAD_WIDTH_M,
    MAIN_HEAD_X_M,
    HeadKind,
    footprint_masks,
    pickup_fraction,
)
from controller.sim.dock import TOWER_RADIUS_M, Dock, receivers
from controller.sim.world import ROBOT_RADIUS_M, World, first_edge
from oi.body import Actuators, Behaviour, BodySense

WHEEL_BASE_M = 0.235
MAX_WHEEL_MM_S = 500.0
CONTACT_M = 0.004
# Sensor layout in the robot frame (angles from the heading, CCW).
CLIFF_SENSORS = tuple(
    (0.155 * math.cos(math.radians(a)), 0.155 * math.sin(math.radians(a)))
    for a in (60.0, 20.0, -20.0, -60.0)
)
WHEELS = ((0.0, 0.5 * WHEEL_BASE_M), (0.0, -0.5 * WHEEL_BASE_M))
LIGHT_BUMPER_ANGLES = tuple(math.radians(a) for a in (65.0, 35.0, 10.0, -10.0, -35.0, -65.0))
WALL_SENSOR_ANGLE = math.radians(-75.0)
PROXIMITY_RANGE_M = 0.25
# The main cleaning head (controller.sim.dirt documents the model) sampled every 5 cm, for
# those who mark the floor it passed over; the pick-up itself tests every cell's centre.
FOOTPRINT = tuple(
    (MAIN_HEAD_X_M[0] + 0.05 * i, -0.5 * MAIN_HEAD_WIDTH_M + 0.05 * j)
    for i in range(round(MAIN_HEAD_DEPTH_M / 0.05) + 1)
    for j in range(round(MAIN_HEAD_WIDTH_M / 0.05) + 1)
)
# The footprint's cells depend on where the axle sits inside its cell and on the heading;
# quantized to 1/8 cell and 1/128 turn (under 1 cm at the footprint's edge) they are
# computed once and reused: (resolution, cols, qx, qy, qh) -> flat offsets (head, side).
_POS_BINS = 8
_HEADING_BINS = 128
_Offsets = npt.NDArray[np.intp]
# (head, side, both): both is head then side, for one pick when the side brush runs at full.
_FOOTPRINT_CACHE: dict[tuple[float, int, int, int, int], tuple[_Offsets, _Offsets, _Offsets]] = {}
IR_PERIOD_S = 0.06
PROXIMITY_EVERY = 2
WHEEL_DROP_DEPTH_M = 0.06  # a wheel this far over an edge falls in
STALL_OVERCURRENT_S = 1.0
_CONTACT_SEARCH_M = ROBOT_RADIUS_M + 0.05
_PROXIMITY_ANGLES = (*LIGHT_BUMPER_ANGLES, WALL_SENSOR_ANGLE)


def _cache_heading(res: float, ncols: int, qh: int) -> None:
    """Footprint offsets of every sub-cell position at one heading bin, in one numpy pass
    (a position at a time costs a dozen numpy calls each)."""
    q = np.arange(_POS_BINS)
    gx, gy = np.meshgrid(q, q, indexing="ij")
    qx, qy = gx.ravel(), gy.ravel()
    (dr, dc), head, side = footprint_masks(
        (qx + 0.5) / _POS_BINS, (qy + 0.5) / _POS_BINS, qh * math.tau / _HEADING_BINS, res
    )
    flat = (dr * ncols + dc).ravel()
    heads, sides = head.reshape(len(qx), -1), side.reshape(len(qx), -1)
    for i in range(len(qx)):
        # Row-major order, as footprint_cells lists them.
        head, side = flat[heads[i]], flat[sides[i]]
        _FOOTPRINT_CACHE[(res, ncols, int(qx[i]), int(qy[i]), qh)] = (
            head,
            side,
            np.concatenate((head, side)),
        )


def _cliff_signal(over_drop: bool, noise: float) -> int:
    return min(4095, max(0, int((15.0 if over_drop else 2600.0) + noise)))


class SimBody:
    """One robot's physics.  ``fleet`` is the shared list of bodies (for robot-robot contact)."""

    def __init__(
        self,
        world: World,
        pose: tuple[float, float, float],
        *,
        seed: int = 0,
        fleet: list[SimBody] | None = None,
        docks: Sequence[Dock] = (),
        slip_noise: float = 0.0015,
        slip_bias_sigma: float = 0.003,
        clean_duration_s: float = 1800.0,
        pickup_tau_s: float = 0.5,
        name: str = "r",
    ) -> None:
        if not slip_noise >= 0:
            raise ValueError(f"slip_noise must be >= 0 m per sqrt(m), got {slip_noise!r}")
        if not slip_bias_sigma >= 0:
            raise ValueError(f"slip_bias_sigma must be >= 0, got {slip_bias_sigma!r}")
        if not pickup_tau_s > 0:
            raise ValueError(f"pickup_tau_s must be > 0 s, got {pickup_tau_s!r}")
        if not clean_duration_s > 0:
            raise ValueError(f"clean_duration_s must be > 0 s, got {clean_duration_s!r}")
        self.world = world
        self.name = name
        self.x, self.y, self.theta = (float(v) for v in pose)
        self.fleet = fleet if fleet is not None else [self]
        if self not in self.fleet:
            self.fleet.append(self)
        self.docks = list(docks)
        self.rng = random.Random(seed)
        self.np_rng = np.random.default_rng(seed)
        self.slip_noise = slip_noise  # m of slip per sqrt(m) of wheel travel (1 sigma)
        self.bias_l = self.rng.gauss(0.0, slip_bias_sigma)
        self.bias_r = self.rng.gauss(0.0, slip_bias_sigma)
        self.clean_duration_s = clean_duration_s
        self.pickup_tau_s = pickup_tau_s
        self.fallen = False  # a wheel went over a drop-off: stuck until moved by hand
        self.odometer_m = 0.0
        self.dirt_picked = 0.0
        # The vacuum tick each fine cell was last under this robot's head: a cell not under it
        # on the tick before starts a new pass (DirtField.passes).
        self._vac_tick = 0
        self._under = np.full(world.dirt.amount.size, -2, dtype=np.int64)
        self._sense = BodySense()
        self._behaviour: Clean | Spot | SeekDock | None = None
        self._behaviour_kind = Behaviour.NONE
        self._done = False
        self._ir_t = IR_PERIOD_S
        self._ir: tuple[int, int, int, float | None] = (0, 0, 0, None)
        self._stall_t = 0.0
        self._prox_t = 0
        self._round: list[tuple[float, float, float]] = []
        self._prox: tuple[tuple[int, int, int, int, int, int], int] = ((0, 0, 0, 0, 0, 0), 0)
        nan = (math.nan, math.nan, (0.0, math.nan))
        self._clear_memo: list[tuple[float, float, tuple[float, float]]] = [nan, nan]
        self._update_sensors(blocked=False, moved=0.0, dt=0.0, cleaning=(0, 0, 0))

    # -- Body protocol ----------------------------------------------------------------------
    def sense(self) -> BodySense:
        return self._sense

    def step(self, dt: float, cmd: Actuators) -> None:
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be a finite number of seconds >= 0, got {dt!r}")
        # Others move only in their own step: one look around serves this whole step.
        self._round = self._round_obstacles()
        vl, vr, motors = self._wheel_commands(dt, cmd)
        dl, dr = vl * dt / 1000.0, vr * dt / 1000.0
        s = self._sense
        # Encoders count wheel rotation whether or not the floor moves (OI note 10).
        s.left_mm += dl * 1000.0
        s.right_mm += dr * 1000.0
        s.left_mm_s, s.right_mm_s = vl, vr
        blocked, moved = False, 0.0
        if not self.fallen and (dl or dr):
            # Slip is a random walk in distance (variance grows with travel, whatever the
            # step length) on top of a per-wheel bias.
            k = self.slip_noise
            gl = dl * (1.0 + self.bias_l) + self.rng.gauss(0.0, k * math.sqrt(abs(dl)))
            gr = dr * (1.0 + self.bias_r) + self.rng.gauss(0.0, k * math.sqrt(abs(dr)))
            blocked, moved = self._move(gl, gr)
        self._update_sensors(blocked, moved, dt, motors)

    # -- driving ----------------------------------------------------------------------------
    def _wheel_commands(
        self, dt: float, cmd: Actuators
    ) -> tuple[float, float, tuple[int, int, int]]:
        if cmd.behaviour == Behaviour.NONE:  # the host drives: no enum lookup per tick
            self._behaviour, self._behaviour_kind, self._done = None, Behaviour.NONE, False
            motors = (cmd.main_brush, cmd.side_brush, cmd.vacuum)
            return float(cmd.left_mm_s), float(cmd.right_mm_s), motors
        kind = Behaviour(cmd.behaviour)
        if kind != self._behaviour_kind or self._behaviour is None:
            self._behaviour_kind, self._done = kind, False
            if kind == Behaviour.SEEK_DOCK:
                self._behaviour = SeekDock()
            elif kind == Behaviour.SPOT:
                self._behaviour = Spot()
            else:  # CLEAN and MAX: MAX cleans until the battery (the device) stops it
                duration = self.clean_duration_s if kind == Behaviour.CLEAN else 1e9
                self._behaviour = Clean(duration)
        if self._done:
            return 0.0, 0.0, (0, 0, 0)
        d: Drive = self._behaviour.update(dt, self._perceive(), self.rng)
        if d.done:
            self._done = True
            return 0.0, 0.0, (0, 0, 0)
        # Motor saturation, not argument checking: a behaviour may ask for more than 500.
        vl = max(-MAX_WHEEL_MM_S, min(MAX_WHEEL_MM_S, d.left_mm_s))
        vr = max(-MAX_WHEEL_MM_S, min(MAX_WHEEL_MM_S, d.right_mm_s))
        # The device switches the brushes and vacuum of a cleaning behaviour on.
        return vl, vr, (cmd.main_brush, cmd.side_brush, cmd.vacuum)

    def _wall_clearance(self, x: float, y: float) -> tuple[float, float]:
        """:meth:`World.clearance` for a robot, remembered for the last two points: a step asks
        at its start (where the last one ended) and twice at its end."""
        memo = self._clear_memo
        for mx, my, hit in memo:
            if mx == x and my == y:
                return hit
        hit = self.world.clearance(x, y, _CONTACT_SEARCH_M)
        memo[1] = memo[0]
        memo[0] = (x, y, hit)
        return hit

    def _contacts_at(self, x: float, y: float) -> tuple[float, list[float]]:
        """Free gap (m) of a robot centred at (x, y) to walls, other robots and dock towers,
        and the directions (rad, world) of everything within contact distance."""
        d, a = self._wall_clearance(x, y)
        gap = d - ROBOT_RADIUS_M
        touching = [a] if gap <= CONTACT_M else []
        for ox, oy, r in self._round:
            g = math.hypot(ox - x, oy - y) - ROBOT_RADIUS_M - r
            if g < gap:
                gap = g
            if g <= CONTACT_M:
                touching.append(math.atan2(oy - y, ox - x))
        return gap, touching

    def _round_obstacles(self) -> list[tuple[float, float, float]]:
        """Other robots and dock towers close enough to matter this step."""
        x, y = self.x, self.y
        out = [
            (o.x, o.y, ROBOT_RADIUS_M)
            for o in self.fleet
            if abs(o.x - x) < 1.0 and abs(o.y - y) < 1.0 and o is not self
        ]
        out += [
            (d.ex, d.ey, TOWER_RADIUS_M)
            for d in self.docks
            if abs(d.ex - x) < 1.0 and abs(d.ey - y) < 1.0
        ]
        return out

    def _move(self, gl: float, gr: float) -> tuple[bool, float]:
        """Move by ground travel (m) of each wheel; returns (blocked, metres moved forward)."""
        d = 0.5 * (gl + gr)
        dth = (gr - gl) / WHEEL_BASE_M
        mid = self.theta + 0.5 * dth
        tx, ty = d * math.cos(mid), d * math.sin(mid)
        self.theta = (self.theta + dth + math.pi) % (2 * math.pi) - math.pi
        if tx == 0 and ty == 0:
            return False, 0.0
        gap0 = self._contacts_at(self.x, self.y)[0]

        def ok(f: float) -> bool:
            g = self._contacts_at(self.x + f * tx, self.y + f * ty)[0]
            return g >= 0 or g > gap0  # never deeper into contact, always free to back out

        f = 1.0
        blocked = not ok(1.0)
        if blocked:
            lo, hi = 0.0, 1.0
            for _ in range(6):
                mid_f = 0.5 * (lo + hi)
                if ok(mid_f):
                    lo = mid_f
                else:
                    hi = mid_f
            f = lo
        self.x += f * tx
        self.y += f * ty
        self.odometer_m += abs(f * d)
        return blocked, f * d

    # -- sensing ----------------------------------------------------------------------------
    def _to_world(self, px: float, py: float) -> tuple[float, float]:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return self.x + c * px - s * py, self.y + s * px + c * py

    def _contact(self) -> tuple[bool, bool]:
        """Bumper (left, right) pressed by a contact in the front half."""
        _, touching = self._contacts_at(self.x, self.y)
        left = right = False
        for a in touching:
            rel = (a - self.theta + math.pi) % (2 * math.pi) - math.pi
            if abs(rel) <= math.pi / 2:
                left |= rel > -math.radians(10.0)
                right |= rel < math.radians(10.0)
        return left, right

    def _proximity(self) -> tuple[tuple[int, int, int, int, int, int], int]:
        reach = ROBOT_RADIUS_M + PROXIMITY_RANGE_M
        round_things = [
            (ox, oy, r)
            for ox, oy, r in self._round
            if math.hypot(ox - self.x, oy - self.y) < reach + r
        ]
        if not round_things and self.world.free_bound(self.x, self.y) > reach:
            return (0, 0, 0, 0, 0, 0), 0  # nothing within reach of any proximity sensor
        g = self.rng.gauss
        sig = []
        x, y = self.x, self.y
        # All seven sensors sit at the centre, within one tile: one edge list serves them all.
        edges = self.world.near_edges(x, y)
        if not edges and not round_things:
            return (0, 0, 0, 0, 0, 0), 0  # every ray would miss: no signal, no noise drawn
        for rel in _PROXIMITY_ANGLES:
            a = self.theta + rel
            dx, dy = math.cos(a), math.sin(a)
            rr = first_edge(edges, x, y, dx, dy)
            if rr > reach:
                rr = math.inf
            if round_things:
                for ox, oy, r in round_things:
                    cx, cy = ox - x, oy - y
                    b = cx * dx + cy * dy
                    disc = b * b - (cx * cx + cy * cy - r * r)
                    if disc >= 0 and b - math.sqrt(disc) >= 0:
                        rr = min(rr, b - math.sqrt(disc))
            if rr > reach:
                sig.append(0)
                continue
            gap = max(rr - ROBOT_RADIUS_M, 0.0)
            # Reflected IR falls off with the square of the distance; half signal at 2 cm.
            v = 4095.0 / (1.0 + (gap / 0.02) ** 2)
            n = g(0.0, 1.0)
            sig.append(min(4095, max(0, int(v * (1.0 + 0.03 * n) + 2.0 * n))))
        light = (sig[0], sig[1], sig[2], sig[3], sig[4], sig[5])
        return light, min(1023, sig[6] // 4)

    def _ir_update(self, dt: float) -> None:
        self._ir_t += dt
        if self._ir_t < IR_PERIOD_S:
            return
        self._ir_t = 0.0
        omni = left = right = 0
        best: tuple[float, float] | None = None
        for dock in self.docks:
            ir = dock.beams_at(self.x, self.y, self.theta)
            if ir.code == 0:
                continue
            # Walls block the beams.
            if not self.world.line_of_sight(dock.ex, dock.ey, self.x, self.y):
                continue
            o, lch, rch = receivers(ir)
            omni |= o
            left |= lch
            right |= rch
            if (lch or rch) and (best is None or ir.distance < best[0]):
                best = (ir.distance, ir.bearing)
        self._ir = (omni, left, right, best[1] if best else None)

    def _update_sensors(
        self, blocked: bool, moved: float, dt: float, cleaning: tuple[int, int, int]
    ) -> None:
        s = self._sense
        s.bump_left, s.bump_right = self._contact()
        if self.world.cliff_bound(self.x, self.y) > ROBOT_RADIUS_M:
            cliffs = [False, False, False, False]
        else:
            cliffs = [self.world.cliff_point(*self._to_world(px, py)) for px, py in CLIFF_SENSORS]
            if any(
                self.world.drop_depth(*self._to_world(px, py)) > WHEEL_DROP_DEPTH_M
                for px, py in WHEELS
            ):
                self.fallen = True
        cl, cfl, cfr, cr = cliffs
        s.cliff_left, s.cliff_front_left, s.cliff_front_right, s.cliff_right = cl, cfl, cfr, cr
        g = self.rng.gauss
        # Left to right, one draw each: the order fixes the noise stream.
        s.cliff_signals = (
            _cliff_signal(cl, g(0.0, 40.0)),
            _cliff_signal(cfl, g(0.0, 40.0)),
            _cliff_signal(cfr, g(0.0, 40.0)),
            _cliff_signal(cr, g(0.0, 40.0)),
        )
        s.wheel_drop_left = s.wheel_drop_right = self.fallen
        # The IR proximity sensors are read every other tick (30 ms): enough to see a wall
        # coming, at half the cost.
        self._prox_t += 1
        if self._prox_t >= PROXIMITY_EVERY or dt == 0:
            self._prox_t = 0
            self._prox = self._proximity()
        light, wall = self._prox
        s.light_bumper_signals = light
        s.wall_signal = wall
        s.wall = wall > 200
        self._ir_update(dt)
        omni, left, right, _ = self._ir
        s.ir_omni, s.ir_left, s.ir_right = omni, left, right
        docked = False
        for d in self.docks:
            if d.contacts(self.x, self.y, self.theta):
                docked = True
                break
        s.on_home_base = docked
        s.stasis = moved > 1e-4
        commanding = abs(s.left_mm_s) + abs(s.right_mm_s) > 0
        self._stall_t = self._stall_t + dt if (blocked and commanding) else 0.0
        stalled = self._stall_t >= STALL_OVERCURRENT_S
        s.wheel_overcurrent_left = s.wheel_overcurrent_right = stalled
        s.dirt_detect = self._vacuum(dt, cleaning)
        # The device's current model already covers wheels, brushes and vacuum (it runs the
        # motors of a built-in behaviour too), so the floor adds nothing of its own.
        s.extra_current_ma = 0.0
        s.behaviour_done = self._done
        s.extra["x_m"], s.extra["y_m"], s.extra["theta"] = self.x, self.y, self.theta

    def _perceive(self) -> Percept:
        """What a built-in behaviour senses: the last tick's sensors (read at the next step,
        before they change, so only a running behaviour pays for it)."""
        s = self._sense
        return Percept(
            bump_left=s.bump_left,
            bump_right=s.bump_right,
            cliff_left=s.cliff_left or s.cliff_front_left,
            cliff_right=s.cliff_right or s.cliff_front_right,
            light=s.light_bumper_signals,
            wall_signal=s.wall_signal,
            ir_code=s.ir_omni & 0x0F,
            dock_bearing=self._ir[3],
            on_home_base=s.on_home_base,
        )

    def _vacuum(self, dt: float, motors: tuple[int, int, int]) -> int:
        """Pick up dirt under the cleaning head and side brush (the world's head model,
        controller.sim.dirt); the dirt-detect reading counts what was picked."""
        main, side, vac = motors
        eff = min(1.0, 0.6 * abs(vac) / 127.0 + 0.4 * abs(main) / 127.0)
        self._vac_tick += 1
        if dt <= 0 or eff <= 0 or self.fallen:
            return 0
        w = self.world
        gx, gy, res, _, ncols = w.grid_scalars
        fc = (self.x - gx) / res
        fr = (self.y - gy) / res
        col, row = int(fc), int(fr)
        qx = min(_POS_BINS - 1, int((fc - col) * _POS_BINS))
        qy = min(_POS_BINS - 1, int((fr - row) * _POS_BINS))
        qh = round(self.theta * _HEADING_BINS / math.tau) % _HEADING_BINS
        key = (res, ncols, qx, qy, qh)
        offsets = _FOOTPRINT_CACHE.get(key)
        if offsets is None:
            _cache_heading(res, ncols, qh)
            offsets = _FOOTPRINT_CACHE[key]
        # The footprint is inside the padded grid, so no bounds checks.
        base = row * ncols + col
        head = offsets[0] + base
        t = self._vac_tick
        fresh = head[self._under[head] < t - 1]
        if fresh.size:
            w.dirt.note_passes(fresh)
        self._under[head] = t
        duty = abs(side) / 127.0
        if w.dirt.head.kind is HeadKind.CALIBRATED:
            got = w.dirt.pick_two_pool(head, offsets[1] + base, dt, eff, duty)
        else:
            frac = pickup_fraction(dt, self.pickup_tau_s, eff)
            if abs(side) == 127:
                # Head and side brush take the same fraction: their (distinct) cells in one pick.
                got = w.dirt.pick_at(offsets[2] + base, frac)
            else:
                got = w.dirt.pick_at(head, frac)
                if side:
                    got += w.dirt.pick_at(offsets[1] + base, frac * duty)
        self.dirt_picked += got
        # One dirt unit is one expected count; the piezo saturates at 255.
        return int(min(255, self.np_rng.poisson(got))) if got > 0 else 0

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.theta
