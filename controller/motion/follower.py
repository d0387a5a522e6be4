"""Follows a cell path, driving one robot through the planner's tour, with dwell, in wheel speeds.

The follower is a synchronous object fed the latest pose and the clock's time; it returns the
wheel speeds for Drive Direct and whether the cleaning motors should run.  The agent calls it
at >= 20 Hz and turns the result into OI bytes, so this module never touches a link or a
clock and the same code drives a simulated unicycle in tests.

A cell path is the planner's tour: ``(row, col)`` cells, each with a dwell time.  Dwell is a
*slow pass*: the robot drives through a dwell cell at the speed that makes its time in the
cell the transit time plus the dwell, ``v = L / (L / v_max + dwell)``, so every part of the
swath under the 0.2 m-deep cleaning head gets the extra time, not just a head-sized patch at
the centre.  Below ``min_pass_speed`` the rest is spent standing at the centre, and the last
cell of a path (or of a leg that must stop there) ends with a stop that makes up the time.
A dwell cell where the path turns is such a stop: a slow pass would cut the corner through
its inside quarter and leave the rest of the cell dirty.

Where the path turns round an obstacle's corner (the cell inside the turn is not free), the
robot stops at the corner cell's centre and turns in place: pure pursuit would cut the corner
and a cell beside an obstacle leaves the robot only a few centimetres.  Every leg starts by
turning in place to face its path, so a robot never sweeps an arc into a wall.  After a safety
stop (a bump) the robot heads straight for the centre of the cell it was going to, and when
``max_recoveries`` such retries end in a bump too it gives that cell up (reported skipped,
the coordinator sweeps it later) instead of pushing into the same obstacle until it is
declared stuck.  Where ``geometry`` moves a cell's point off its centre (towards a wall, see
controller/mapping/sweep.py) and ``centres`` gives the plain centres, the moved point gets one
straight retry and the cell is then tried at its centre, where the cleaning grid says the
robot fits, before it is given up: a point squeezed against a machine that the map or the
pose is a few centimetres off about is not worth losing the cell for, nor worth ramming.
A step marked ``plain`` is driven through its cell's plain centre: the tour's second pass of
a cell whose edge pass hugged its wall and left its far side out of the inlet's reach
(controller.motion.cells.plain_passes).
With ``wall`` (a :class:`~controller.motion.wallfollow.WallFollower`) and the sensor readings
handed to :meth:`CellPathFollower.update`, a straight stretch of a leg with a wall on its right
(the map: the cell on the right of both ends is not free) is driven on the wall signal and the
right light bumpers instead of the points: the path gives the direction and where the stretch
ends, the sensors the distance; a recovery leg after a bump, a lost signal and the last
lookahead before a turn are the points' pursuit again.

With :class:`~controller.motion.reservations.CellReservations` (shared by the fleet) the
robot heads only for a cell it has reserved; it waits while another robot holds it, and after
a wait-for cycle or ``wait_timeout_s`` re-routes round it or gives it up (reported skipped).
Pure pursuit and the speed limits are in controller/motion/pursuit.py, the cell path itself in
controller/motion/cells.py.  This stays one module (~730 lines): :class:`CellPathFollower` is one
state machine whose legs, slow passes, reservations and recoveries all share its state.
"""

from __future__ import annotations

import enum
import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from controller.motion.cells import Cell, CellGeometry, PathStep
from controller.motion.pursuit import (
    MIN_PASS_SPEED_M_S,
    STOPPED,
    MotionLimits,
    PurePursuit,
    Twist,
    WheelSpeeds,
    arc_lengths,
)
from controller.motion.reservations import CellReservations, detour
from controller.motion.wallfollow import WallFollower, WallReading, heading_of, stretch_ends
from oi.body import ROBOT_RADIUS_MM
from oi.odometry import Pose2D

#: A robot further than this off its leg's points is not following the wall they run along.
WALL_OFF_PATH_M = 0.08


class Phase(enum.Enum):
    DRIVE = "drive"
    DWELL = "dwell"
    WAIT = "wait"  # next cell reserved by another robot
    DONE = "done"


@dataclass(frozen=True)
class MotionOutput:
    wheels: WheelSpeeds
    cleaning: bool  # vacuum and brushes on
    phase: Phase
    cells_done: tuple[Cell, ...] = ()  # finished (dwelt in or driven through) this update
    cells_skipped: tuple[Cell, ...] = ()  # given up: blocked with no way round
    skip_reasons: tuple[str, ...] = ()  # one per skipped cell: "bumps", "reserved by r2", ...


@dataclass
class FollowerStats:
    waits: int = 0
    reroutes: int = 0
    skipped: int = 0
    cells_done: int = 0
    wall_ticks: int = 0  # updates driven on the wall sensors (controller.motion.wallfollow)


@dataclass(frozen=True)
class _Zone:
    """A dwell cell's stretch of a leg (arc length, m) and the speed of its slow pass."""

    start: float
    end: float
    speed: float
    step: int


@dataclass
class CellPathFollower:
    """Drives one robot through a cell path; call :meth:`update` at >= 20 Hz.

    The robot follows a *leg* at a time: the polyline from where it stands through the
    cells up to the next place it must stop (a reversal, a corner round an obstacle, a cell
    whose dwell is too long for a slow pass, or the last cell).  It holds a reservation for
    the cell it heads for and the one it is leaving; ``neighbors`` (e.g. ``Grid.neighbors``,
    free 4-neighbours) tells which corners have an obstacle inside and enables re-routing
    around reserved cells; without it corners are cut and a blocked robot waits until
    timeout and then skips the cell.
    """

    robot: str
    steps: Sequence[PathStep]
    geometry: CellGeometry
    limits: MotionLimits = field(default_factory=MotionLimits)
    reservations: CellReservations | None = None
    neighbors: Callable[[int, int], Iterable[Cell]] | None = None
    pursuit: PurePursuit = field(default_factory=PurePursuit)
    arrive_tol_m: float = 0.05
    wait_timeout_s: float = 5.0
    give_up_factor: float = 4.0  # skip a blocked cell with no way round after this many timeouts
    clean_in_transit: bool = True
    min_pass_speed: float = MIN_PASS_SPEED_M_S
    align_tol_rad: float = math.radians(12.0)
    max_recoveries: int = 3  # straight retries after safety stops before a cell is given up
    # The cells' plain centres when ``geometry`` moves points off them (wall hugging): the
    # fallback after the retries on a moved point run out.  None: no fallback.
    centres: CellGeometry | None = None
    # The body: a stopped robot keeps the cells it reaches into (:meth:`stand_down`).
    body_radius_m: float = ROBOT_RADIUS_MM / 1000.0
    #: Follow walls on the right on the proximity sensors (module docstring); None: never.
    wall: WallFollower | None = None
    stats: FollowerStats = field(default_factory=FollowerStats)

    def __post_init__(self) -> None:
        if not 0.005 <= self.arrive_tol_m <= 1.0:
            raise ValueError(f"arrive_tol_m must be in [0.005, 1] m, got {self.arrive_tol_m!r}")
        if not 0.0 < self.wait_timeout_s <= 3600.0:
            raise ValueError(f"wait_timeout_s must be in (0, 3600] s, got {self.wait_timeout_s!r}")
        if not 0.0 < self.min_pass_speed <= self.limits.max_speed:
            raise ValueError(
                f"min_pass_speed must be in (0, {self.limits.max_speed}] m/s, "
                f"got {self.min_pass_speed!r}"
            )
        if not 0.0 < self.align_tol_rad <= math.pi:
            raise ValueError(f"align_tol_rad must be in (0, pi], got {self.align_tol_rad!r}")
        if not 1 <= self.max_recoveries <= 1000:
            raise ValueError(f"max_recoveries must be in 1..1000, got {self.max_recoveries!r}")
        if not 0.0 <= self.body_radius_m <= 1.0:
            raise ValueError(f"body_radius_m must be in [0, 1] m, got {self.body_radius_m!r}")
        self._steps: list[PathStep] = list(self.steps)
        self._twist = Twist(self.limits)
        self._next = 0  # index of the step being headed for
        self._leg: npt.NDArray[np.float64] | None = None
        self._leg_cum: npt.NDArray[np.float64] = np.zeros(1)
        self._leg_first = 0  # step index of leg point 1 (point 0 is where the leg began)
        self._leg_end = 0  # step index of the leg's stop
        self._leg_recovery = False  # the leg heads straight back after a safety stop
        # Per leg segment: the last segment of its straight wall stretch (-1: none), heading.
        self._wall_ends: list[tuple[int, float]] = []
        self._reading: WallReading | None = None
        self._zones: list[_Zone] = []
        self._seg = 0
        self._align = False  # turning in place to face the leg before driving it
        self._truncated = False  # the leg was cut short for finish_current_cell
        self._zone_t: dict[int, float] = {}  # step -> when the robot entered its slow pass
        self._halted = False  # a safety stop since the last leg was made
        self._recoveries = 0  # safety stops since the last cell was done
        self._phase = Phase.DRIVE if self._steps else Phase.DONE
        self._dwell_until = 0.0
        self._wait_since: float | None = None
        self._last_t: float | None = None
        self._pose: Pose2D | None = None  # where the last update saw the robot
        self._finish_after_current = False
        self._done: list[Cell] = []
        self._skipped: list[Cell] = []
        self._skip_why: list[str] = []
        self._given_up: set[Cell] = set()  # cells skipped: never part of a detour again
        self._plain: set[Cell] = set()  # cells driven to their plain centre (``centres``)
        self._cell_len = self._typical_step()
        # How far along the leg the closest point may move in one update: the lookahead
        # (pure pursuit cuts corners by up to that) plus a cell.  A loop back to the same
        # point is at least four cells long, so its return is never taken for progress.
        self._horizon = self.pursuit.lookahead + self._cell_len

    # --- public ---------------------------------------------------------------------------

    @property
    def phase(self) -> Phase:
        return self._phase

    @property
    def remaining(self) -> list[PathStep]:
        """Steps not yet done, the one in progress first."""
        return self._steps[self._next :]

    @property
    def current_cell(self) -> Cell | None:
        return self._steps[self._next].cell if self._next < len(self._steps) else None

    def pass_speed(self, dwell_s: float) -> float:
        """Forward speed of a slow pass through a cell with ``dwell_s`` (before the minimum):
        the cell's transit time at full speed plus the dwell, spread over the cell."""
        if not (math.isfinite(dwell_s) and dwell_s >= 0):
            raise ValueError(f"dwell_s must be in [0, inf) seconds, got {dwell_s!r}")
        length = self._cell_len
        return length / (length / self.limits.max_speed + dwell_s)

    def finish_current_cell(self) -> None:
        """Low battery: complete the cell in progress, then report DONE."""
        self._finish_after_current = True

    def halt(self) -> None:
        """Forget velocity and leg (after a safety stop the robot stands still somewhere else)."""
        self._twist.reset()
        self._leg = None
        if self._phase in (Phase.DRIVE, Phase.WAIT):
            self._halted = True

    def release(self) -> None:
        """Give up every reservation (the robot stopped, faulted or left the mission)."""
        if self.reservations is not None:
            self.reservations.release_all(self.robot)

    def stand_down(self) -> None:
        """The task ended where the robot stands (STOP, a fault, an emergency stop): keep the
        held cells its body reaches into (and the nearest), give back the rest, so that the
        cell it was heading for is free to the others once the body is clear of it.  Before,
        a stopped robot held its next cell until its next task, and a neighbour routed
        through it waited out its wait timeout."""
        res = self.reservations
        if res is None:
            return
        held = res.held_by(self.robot)
        keep: set[Cell] = set()
        if held and self._pose is not None:
            px, py = self._pose.x, self._pose.y
            half = 0.5 * self._cell_len
            # The cells' squares, not the points driven to in them (wall hugging moves those).
            squares = self.centres if self.centres is not None else self.geometry

            def gap(c: Cell) -> float:
                """From the robot's centre to the cell's square."""
                cx, cy = squares.center_of(*c)
                return math.hypot(max(abs(px - cx) - half, 0.0), max(abs(py - cy) - half, 0.0))

            keep = {min(held, key=lambda c: (gap(c), c))}
            keep |= {c for c in held if gap(c) < self.body_radius_m}
        elif self._next > 0 and self._steps[self._next - 1].cell in held:
            keep = {self._steps[self._next - 1].cell}  # never updated since: the cell done
        res.release_all(self.robot, keep=keep)

    def leaving(self, pose: Pose2D) -> None:
        """The robot drives off on its own (Seek Dock to its dock) from ``pose``: keep only
        the held cells its body still reaches into, as :meth:`stand_down` does where it
        stands.  Called on every step of the drive, so the cells behind it are given back as
        it goes; before, a robot sent home mid-floor held its cells until it docked, and the
        robots finishing the floor skipped them as reserved (two cells of a clean left)."""
        self._pose = pose
        self.stand_down()

    def update(self, pose: Pose2D, now: float, wall: WallReading | None = None) -> MotionOutput:
        """One tick: the pose, the clock's time and (for ``wall``) the latest proximity
        signals, None when the stream has none."""
        dt = 0.0 if self._last_t is None else max(0.0, now - self._last_t)
        self._last_t = now
        self._pose = pose
        self._reading = wall
        if self._phase is Phase.DWELL and now >= self._dwell_until:
            self._complete_current()
        if self._phase is Phase.DONE:
            self._twist.reset()
            return self._out(STOPPED, False)
        if self._phase is Phase.DWELL:
            return self._out(STOPPED, True)
        if not self._reserve(self._next, pose, now):
            return self._coast(dt, Phase.WAIT)
        if self._given_up_last():
            return self._out(STOPPED, False)
        return self._drive(pose, now, dt)

    # --- internals ------------------------------------------------------------------------

    def _typical_step(self) -> float:
        """The distance between neighbouring cell centres (the cell size), from the path."""
        pts = [self.geometry.center_of(*st.cell) for st in self._steps[:64]]
        d = [math.dist(a, b) for a, b in itertools.pairwise(pts)]
        d = [x for x in d if x > 1e-6]
        return float(np.median(d)) if d else 0.4

    def _given_up_last(self) -> bool:
        """A re-route inside :meth:`_reserve` gave up the last cell of the path."""
        return self._phase is Phase.DONE

    def _out(self, wheels: WheelSpeeds, cleaning: bool) -> MotionOutput:
        out = MotionOutput(
            wheels,
            cleaning,
            self._phase,
            tuple(self._done),
            tuple(self._skipped),
            tuple(self._skip_why),
        )
        self._done.clear()
        self._skipped.clear()
        self._skip_why.clear()
        return out

    def _coast(self, dt: float, phase: Phase) -> MotionOutput:
        """Decelerate to a stop at the limit (waiting for a cell)."""
        if self._phase is not Phase.DONE:
            self._phase = phase
        v, w = self._twist.toward(0.0, 0.0, dt)
        self._leg = None  # the next leg starts from wherever the robot comes to rest
        return self._out(WheelSpeeds.from_twist(v, w, self.limits), self.clean_in_transit)

    def _centre(self, i: int) -> tuple[float, float]:
        r, c = self._steps[i].cell
        if self.centres is not None and ((r, c) in self._plain or self._steps[i].plain):
            return self.centres.center_of(r, c)
        return self.geometry.center_of(r, c)

    def _moved(self, i: int) -> bool:
        """Step ``i`` is headed for a point moved off its cell's plain centre (wall hugging),
        with the centre still to fall back on."""
        cell = self._steps[i].cell
        if self.centres is None or cell in self._plain or self._steps[i].plain:
            return False
        return math.dist(self.geometry.center_of(*cell), self.centres.center_of(*cell)) >= 0.01

    def _recovery_limit(self, i: int) -> int:
        """Straight retries after safety stops before step ``i``'s point is given up: one on a
        moved point, whose centre is tried next, ``max_recoveries`` on a plain centre.

        Measured (experiment runs 0 and 1, arm c): bumps at moved points came in fours at one
        spot, the first and three retries none of which got there.  With one retry the two
        runs bumped 58 times instead of 78, with the same dirt left (26.1 / 25.0 %) and
        +4 / -5 s."""
        return 1 if self._moved(i) else self.max_recoveries

    def _retry_at_centre(self, i: int) -> bool:
        """The bounded retries ran out on the way to step ``i``'s moved (wall-hugging) point:
        aim at the cell's plain centre instead, with the retries counted afresh; False when
        there is no other point to try (no ``centres``, already there, or the same point).

        Measured (factory, a SLAM map a few cm off): the point of a cell at a machine's corner
        lay where the body touches the machine; the robot bumped four times, gave the cell
        up, and every sweep round after sent it there the same way (coverage 273 of 274).
        """
        cell = self._steps[i].cell
        if self.centres is None or cell in self._plain or self._steps[i].plain:
            return False
        moved = self.geometry.center_of(*cell)
        plain = self.centres.center_of(*cell)
        if math.dist(moved, plain) < 0.01:
            return False
        self._plain.add(cell)
        self._recoveries = 0  # the centre gets its own retries; still a straight recovery leg
        return True

    def _must_stop_at(self, i: int) -> bool:
        d = self._steps[i].dwell_s
        if d > 0 and self.pass_speed(d) < self.min_pass_speed:
            return True  # the slow pass cannot take that long: stand for the rest
        if d > 0 and self._turns_at(i):
            # Pure pursuit cuts a corner through its inside quarter: a slow pass there spends
            # the dwell where the cell is not, and the outer part keeps its dirt (measured:
            # 36 % left on corner dwell cells against 19 % stopping at the centre).  Stop,
            # stand for what the way in did not give, and turn in place over the cell.
            return True
        return self._sharp_turn_at(i) or self._tight_corner_at(i)

    def _turn_cos(self, i: int) -> float:
        """Cosine of the path's change of direction at step ``i`` (1.0 = straight on, also at
        either end of the path or where two points coincide)."""
        if i == 0 or i + 1 >= len(self._steps):
            return 1.0
        a, b, c = self._centre(i - 1), self._centre(i), self._centre(i + 1)
        u = (b[0] - a[0], b[1] - a[1])
        w = (c[0] - b[0], c[1] - b[1])
        nu, nw = math.hypot(*u), math.hypot(*w)
        if nu == 0 or nw == 0:
            return 1.0
        return (u[0] * w[0] + u[1] * w[1]) / (nu * nw)

    def _turns_at(self, i: int) -> bool:
        """The path changes direction at step ``i`` (by more than 20 degrees)."""
        return self._turn_cos(i) < math.cos(math.radians(20))

    def _make_leg(self, pose: Pose2D, now: float) -> None:
        recovering = self._halted
        if recovering:
            self._recoveries += 1
            self._halted = False
        end = self._next
        # After a safety stop, straight to the centre of the cell headed for: the robot is
        # off its path, and looking further ahead drives it back into what it hit.
        if not recovering and not self._finish_after_current:
            while end < len(self._steps) - 1 and not self._must_stop_at(end):
                end += 1
        pts = [(pose.x, pose.y)] + [self._centre(k) for k in range(self._next, end + 1)]
        self._leg = np.array(pts, dtype=np.float64)
        self._leg_cum = arc_lengths(self._leg)
        self._leg_first = self._next
        self._leg_end = end
        self._leg_recovery = recovering
        self._wall_ends = self._wall_stretches() if self.wall is not None else []
        self._seg = 0
        self._align = True
        self._truncated = False
        self._zones = self._zones_of(self._next, end)
        self._zone_t = {z.step: now for z in self._zones if z.start <= 0}

    def _wall_stretches(self) -> list[tuple[int, float]]:
        """Per segment of the leg just made: its wall stretch's last segment and heading."""
        n = len(self._leg_cum) - 1
        if self.neighbors is None or self._leg_recovery:
            return [(-1, 0.0)] * n
        # Leg point 0 is where the robot stands, at (or near) the previous step's point; on
        # the path's first leg nothing says where that is, and its first segment is no stretch.
        first = max(self._leg_first - 1, 0)
        cells = [self._steps[k].cell for k in range(first, self._leg_end + 1)]
        ends = stretch_ends(cells, self.neighbors)
        out = [(e, heading_of(cells[j], cells[j + 1])) for j, e in enumerate(ends)]
        if self._leg_first == 0:
            out = [(-1, 0.0)] + [(e + 1 if e >= 0 else -1, h) for e, h in out]
        return out

    def _along_wall(
        self, pose: Pose2D, s: float, remaining: float, cap: float
    ) -> tuple[float, float] | None:
        """(v, omega) from the wall follower on a wall stretch of the leg; None: pursuit."""
        wf, reading, leg = self.wall, self._reading, self._leg
        if wf is None or reading is None or leg is None or self._seg >= len(self._wall_ends):
            return None
        last, heading = self._wall_ends[self._seg]
        if last < 0:
            return None
        last = min(last, len(self._leg_cum) - 2)  # a leg cut short (finish_current_cell)
        # Hand back to the points where the path leaves the wall: pure pursuit starts its
        # turn a lookahead before a corner, and arrives at the leg's stop on the points.
        end_s = float(self._leg_cum[last + 1])
        at_stop = last + 2 == len(self._leg_cum)
        if s > end_s - (2.0 * self.arrive_tol_m if at_stop else self.pursuit.lookahead):
            return None
        ax, ay = (float(v) for v in leg[self._seg])
        bx, by = (float(v) for v in leg[self._seg + 1])
        seg = math.hypot(bx - ax, by - ay)
        if seg > 1e-9 and abs((bx - ax) * (pose.y - ay) - (by - ay) * (pose.x - ax)) > (
            WALL_OFF_PATH_M * seg
        ):
            return None  # further off the points than a wall along them explains
        psi = (heading - pose.theta + math.pi) % (2.0 * math.pi) - math.pi
        lim = self.limits
        v_want = min(lim.max_speed, math.sqrt(2.0 * lim.max_accel * max(remaining, 0.0)), cap)
        cmd = wf.command(reading, psi, v_want, lim.max_turn_rate)
        return None if cmd is None else (cmd.v, cmd.omega)

    def _zones_of(self, first: int, end: int) -> list[_Zone]:
        """The slow-pass stretches of the leg through steps ``first..end``."""
        half = 0.5 * self._cell_len
        total = float(self._leg_cum[-1])
        zones = []
        for k in range(first, end + 1):
            d = self._steps[k].dwell_s
            if d <= 0:
                continue
            s_k = float(self._leg_cum[k - first + 1])
            hi = s_k if k == end else min(total, s_k + half)
            speed = max(self.min_pass_speed, self.pass_speed(d))
            zones.append(_Zone(max(0.0, s_k - half), hi, speed, k))
        return zones

    def _speed_cap(self, s: float, now: float) -> float:
        """The highest speed at arc length ``s`` that still enters every slow pass ahead at
        its speed (with some margin on the deceleration, for the rate limiter's lag).

        Inside a slow pass the speed keeps to a schedule: the rest of the stretch in the rest
        of the cell's time.  Where pure pursuit cuts a corner the robot's progress along the
        leg runs ahead of its speed, and a fixed speed would leave the cell early.
        """
        cap = self.limits.max_speed
        decel = 0.8 * self.limits.max_accel
        for z in self._zones:
            if s > z.end:
                continue
            if s >= z.start:
                t0 = self._zone_t.setdefault(z.step, now)
                budget = (z.end - z.start) / z.speed
                left = t0 + budget - now
                v = (z.end - s) / left if left > 1e-3 else self.min_pass_speed
                cap = min(cap, max(self.min_pass_speed, min(z.speed, v)))
            else:
                cap = min(cap, math.sqrt(z.speed * z.speed + 2.0 * decel * (z.start - s)))
        return cap

    def _truncate_for_finish(self, s: float) -> None:
        """Finishing early: end the leg at the first cell centre the robot can still stop at."""
        assert self._leg is not None
        brake = self._twist.v * self._twist.v / (2.0 * self.limits.max_accel)
        k = self._next
        while k < self._leg_end and float(self._leg_cum[k - self._leg_first + 1]) - s < brake:
            k += 1
        j = k - self._leg_first + 1
        self._leg = self._leg[: j + 1]
        self._leg_cum = self._leg_cum[: j + 1]
        self._leg_end = k
        zones = [z for z in self._zones if z.step <= k]
        if zones and zones[-1].step == k:
            z = zones[-1]
            zones[-1] = _Zone(z.start, float(self._leg_cum[-1]), z.speed, z.step)
        self._zones = zones

    def _sharp_turn_at(self, i: int) -> bool:
        """The path turns back on itself at step ``i``: stop there and turn in place.

        Pure pursuit cannot follow a reversal (its closest point is ambiguous on a path that
        overlaps itself), and a differential drive turns on the spot anyway.
        """
        return self._turn_cos(i) < math.cos(math.radians(100))

    def _tight_corner_at(self, i: int) -> bool:
        """The path turns at step ``i`` round a cell that is not free (a machine's corner).

        Pure pursuit cuts every corner by up to its lookahead, and a robot centred in a cell
        next to an obstacle has only a few centimetres to spare: round an obstacle the robot
        stops at the corner and turns in place.  Without ``neighbors`` nothing is known about
        the cells beside the path, and corners are driven round.
        """
        if self.neighbors is None or i == 0 or i + 1 >= len(self._steps):
            return False
        a, b, c = self._steps[i - 1].cell, self._steps[i].cell, self._steps[i + 1].cell
        u = (b[0] - a[0], b[1] - a[1])
        w = (c[0] - b[0], c[1] - b[1])
        if abs(u[0]) + abs(u[1]) != 1 or abs(w[0]) + abs(w[1]) != 1 or u[0] * w[0] + u[1] * w[1]:
            return False  # straight on, a reversal, or not a grid step: nothing to cut round
        inside = (a[0] + w[0], a[1] + w[1])
        try:
            free = {(int(r), int(cc)) for r, cc in self.neighbors(*a)}
        except ValueError:
            return True
        return inside not in free

    def _reserve(self, i: int, pose: Pose2D, now: float) -> bool:
        """Hold step ``i``'s cell; wait, then re-route or skip if another robot has it."""
        res = self.reservations
        if res is None:
            return True
        if res.try_reserve(self.robot, self._steps[i].cell):
            self._wait_since = None
            return True
        if self._wait_since is None:
            self._wait_since = now
            self.stats.waits += 1
        waited = now - self._wait_since
        cycle = res.deadlock_cycle(self.robot)
        # In a cycle exactly one robot — the greatest name — breaks it without waiting.
        breaker = cycle is not None and self.robot == max(cycle)
        if waited >= self.wait_timeout_s or breaker:
            give_up = breaker or waited >= self.give_up_factor * self.wait_timeout_s
            holder = res.blocker(self.robot, self._steps[i].cell)
            why = f"{'deadlock with' if breaker else 'reserved by'} {holder}"
            if self._route_around(i, give_up, why=why):
                if self._phase is Phase.DONE:
                    return True
                return res.try_reserve(self.robot, self._steps[i].cell)
        return False

    def _route_around(self, i: int, give_up: bool, why: str = "") -> bool:
        """Go round step ``i``'s cell (reserved by another robot, or the robot keeps hitting
        something on its way there) to the step after it; False = keep trying.

        With no way round, the cell is given up (reported skipped, the coordinator re-plans
        it) only when ``give_up``: a cell that frees soon is worth waiting for.
        """
        res = self.reservations
        blocked = self._steps[i].cell
        here = self._steps[i - 1].cell if i > 0 else None
        path: list[Cell] | None = None
        if self.neighbors is not None and here is not None and i + 1 < len(self._steps):
            path = detour(
                here,
                self._steps[i + 1].cell,
                self.neighbors,
                lambda c: (
                    c == blocked
                    or c in self._given_up
                    or (res is not None and res.blocker(self.robot, c) is not None)
                ),
            )
        if path is None and not give_up:
            return False
        if res is not None:
            res.stop_waiting(self.robot)
        self._wait_since = None
        # Never route back through a cell given up: a detour round an obstacle the map does
        # not show (or a pose estimate that is off) may run into it again, and going round
        # that by the first cell would loop for ever.
        self._given_up.add(blocked)
        self._steps[i : i + 1] = [PathStep(c, 0.0) for c in (path or [])[1:-1]]
        if path is not None:
            self.stats.reroutes += 1
        self.stats.skipped += 1
        self._skipped.append(blocked)
        self._skip_why.append(why)
        self._leg = None
        self._recoveries = 0
        self._halted = False
        if self._next >= len(self._steps):
            self._phase = Phase.DONE
            self.release()
        return True

    def _release_behind(self) -> None:
        """Keep the cell headed for and the one just left (the body may still overlap it)."""
        res = self.reservations
        if res is None:
            return
        keep = {
            self._steps[k].cell
            for k in range(max(0, self._next - 1), self._next + 1)
            if k < len(self._steps)
        }
        for cell in res.held_by(self.robot) - keep:
            res.release(self.robot, cell)

    def _cell_finished(self) -> None:
        self._done.append(self._steps[self._next].cell)
        self.stats.cells_done += 1
        self._next += 1
        self._recoveries = 0

    def _drive(self, pose: Pose2D, now: float, dt: float) -> MotionOutput:
        if self._leg is None:
            # Safety stops again and again on the way to this cell: something the map does
            # not show (or a body) is in the way.  Try its plain centre if it was headed for
            # a point moved towards a wall; else go round it, or give it up.
            if (
                self._halted
                and self._recoveries >= self._recovery_limit(self._next)
                and not self._retry_at_centre(self._next)
            ):
                self._route_around(self._next, give_up=True, why="bumps")
                return self._coast(dt, Phase.DRIVE)
            self._make_leg(pose, now)
        assert self._leg is not None
        self._seg, s = PurePursuit.progress(
            self._leg, pose.x, pose.y, self._seg, cum=self._leg_cum, horizon=self._horizon
        )
        # Transit cells whose centre is behind the robot along the leg are done.
        while self._next < self._leg_end and self._leg_cum[self._next - self._leg_first + 1] <= s:
            self._cell_finished()
            self._release_behind()
            if not self._reserve(self._next, pose, now):
                return self._coast(dt, Phase.WAIT)
            if self._leg is None:  # re-routed: the leg changed under us
                return self._coast(dt, Phase.DRIVE)
        if self._finish_after_current and not self._truncated:
            self._truncated = True  # once per leg: the stop chosen must not move back
            if self._leg_end > self._next:
                self._truncate_for_finish(s)
        stop = self._leg[-1]
        to_stop = math.hypot(float(stop[0]) - pose.x, float(stop[1]) - pose.y)
        # Arrive only once slow enough to stop within one update, so that stopping never
        # breaks the deceleration limit.
        if to_stop <= self.arrive_tol_m and abs(self._twist.v) <= self.limits.max_accel * max(
            dt, 1e-3
        ):
            return self._arrive(now)
        target = PurePursuit.point_at(self._leg, s + self.pursuit.lookahead, self._leg_cum)
        self._phase = Phase.DRIVE
        if self._align:
            err = PurePursuit.heading_error(pose, target)
            if abs(err) > self.align_tol_rad and to_stop > self.arrive_tol_m:
                # Turn on the spot, braking so as to stop turning at the heading.
                lim = self.limits
                rate = min(lim.max_turn_rate, math.sqrt(2.0 * lim.max_turn_accel * abs(err)))
                v, w = self._twist.toward(0.0, math.copysign(rate, err), dt)
                return self._out(WheelSpeeds.from_twist(v, w, lim), self.clean_in_transit)
            self._align = False
        remaining = max(float(self._leg_cum[-1]) - s, to_stop)
        cap = self._speed_cap(s, now)
        along = self._along_wall(pose, s, remaining, cap)
        if along is None:
            v, w = self.pursuit.steer(pose, target, remaining, self.limits, cap)
        else:
            v, w = along
            self.stats.wall_ticks += 1
        v, w = self._twist.toward(v, w, dt)
        return self._out(WheelSpeeds.from_twist(v, w, self.limits), self.clean_in_transit)

    def _arrive(self, now: float) -> MotionOutput:
        while self._next < self._leg_end:  # transit cells the leg cut short
            self._cell_finished()
        self._leg = None
        self._twist.reset()
        step = self._steps[self._next]
        if step.dwell_s > 0:
            stand = step.dwell_s
            last = self._zones[-1] if self._zones else None
            t0 = self._zone_t.get(self._next)
            if last is not None and last.step == self._next and t0 is not None:
                # What the slow way in did not give: transit plus dwell in the cell in all.
                entry = (last.end - last.start) / self.limits.max_speed
                stand = step.dwell_s + entry - (now - t0)
            if stand > 1e-6:
                self._phase = Phase.DWELL
                self._dwell_until = now + stand
                return self._out(STOPPED, True)
        self._complete_current()
        return self._out(STOPPED, self.clean_in_transit)

    def _complete_current(self) -> None:
        self._cell_finished()
        if self._next >= len(self._steps) or self._finish_after_current:
            self._phase = Phase.DONE
            # Stay in the last cell: keep it, release the rest.
            if self.reservations is not None:
                self.reservations.release_all(self.robot, keep=(self._steps[self._next - 1].cell,))
        else:
            self._phase = Phase.DRIVE
            self._release_behind()
