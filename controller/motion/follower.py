"""Motion — a pure-pursuit cell-path follower with dwell, and cell reservations.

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

:class:`CellReservations` is shared by every agent of a fleet (one event loop, so plain dicts
are atomic).  A robot may only head for a cell it has reserved, so two robots never head for
the same cell.  A robot that cannot reserve its next cell stops and waits; if the wait forms a
cycle (A waits for B waits for A) or lasts longer than ``wait_timeout_s``, it re-routes around
the blocked cell, and if there is no way round it gives the cell up and reports it skipped,
so waiting can never deadlock the fleet.
"""

from __future__ import annotations

import enum
import itertools
import math
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from oi.odometry import Pose2D
from oi.virtual_create2 import ROBOT_RADIUS_MM

Cell = tuple[int, int]

MAX_SPEED_M_S = 0.5  # the Create 2's top wheel speed (spec: Drive Direct ±500 mm/s)
DEFAULT_CLEAN_SPEED_M_S = 0.25
# Slowest slow pass: below it the robot stands at the cell's centre for the rest of the dwell.
MIN_PASS_SPEED_M_S = 0.05
WHEEL_BASE_M = 0.235


class CellGeometry(Protocol):
    """Anything that knows where a cell's centre is in world metres (planner.grid.Grid does)."""

    def center_of(self, r: int, c: int) -> tuple[float, float]: ...


class CellCenters:
    """Adapts a bare ``center_of(r, c)`` function to :class:`CellGeometry`."""

    def __init__(self, center_of: Callable[[int, int], tuple[float, float]]) -> None:
        self._center_of = center_of

    def center_of(self, r: int, c: int) -> tuple[float, float]:
        return self._center_of(r, c)


@dataclass(frozen=True)
class PathStep:
    cell: Cell
    dwell_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dwell_s) and self.dwell_s >= 0):
            raise ValueError(f"dwell_s must be in [0, inf) seconds, got {self.dwell_s!r}")


def steps_from(cells: Iterable[Cell], dwell_s: Iterable[float] | None = None) -> list[PathStep]:
    """A cell path from the planner's tour cells and (optionally) per-cell dwell seconds."""
    cs = [(int(r), int(c)) for r, c in cells]
    ds = [0.0] * len(cs) if dwell_s is None else [float(d) for d in dwell_s]
    if len(ds) != len(cs):
        raise ValueError(f"dwell_s must have one value per cell ({len(cs)}), got {len(ds)}")
    return [PathStep(c, d) for c, d in zip(cs, ds, strict=True)]


@dataclass(frozen=True)
class MotionLimits:
    """Speed and acceleration limits of the follower."""

    max_speed: float = DEFAULT_CLEAN_SPEED_M_S  # m/s, forward
    max_accel: float = 0.5  # m/s², linear, both ways
    max_turn_rate: float = 1.5  # rad/s
    max_turn_accel: float = 4.0  # rad/s²
    wheel_base: float = WHEEL_BASE_M
    max_wheel_speed: float = MAX_SPEED_M_S

    def __post_init__(self) -> None:
        checks = (
            ("max_speed", self.max_speed, 0.0, MAX_SPEED_M_S),
            ("max_accel", self.max_accel, 0.0, 10.0),
            ("max_turn_rate", self.max_turn_rate, 0.0, 10.0),
            ("max_turn_accel", self.max_turn_accel, 0.0, 50.0),
            ("wheel_base", self.wheel_base, 0.0, 2.0),
            ("max_wheel_speed", self.max_wheel_speed, 0.0, MAX_SPEED_M_S),
        )
        for name, value, lo, hi in checks:
            if not (math.isfinite(value) and lo < value <= hi):
                raise ValueError(f"{name} must be in ({lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class WheelSpeeds:
    """Drive Direct arguments, mm/s, already within ±500."""

    left_mm_s: int
    right_mm_s: int

    @classmethod
    def from_twist(cls, v: float, omega: float, limits: MotionLimits) -> WheelSpeeds:
        half = 0.5 * limits.wheel_base * omega
        left, right = v - half, v + half
        # Scale both wheels together so the curvature survives the wheel-speed limit.
        peak = max(abs(left), abs(right))
        if peak > limits.max_wheel_speed:
            k = limits.max_wheel_speed / peak
            left, right = left * k, right * k
        return cls(round(left * 1000.0), round(right * 1000.0))


STOPPED = WheelSpeeds(0, 0)


class Twist:
    """Acceleration-limited linear and angular velocity (the state of the rate limiter)."""

    def __init__(self, limits: MotionLimits) -> None:
        self.limits = limits
        self.v = 0.0
        self.omega = 0.0

    def toward(self, v: float, omega: float, dt: float) -> tuple[float, float]:
        lim = self.limits
        dv = lim.max_accel * dt
        dw = lim.max_turn_accel * dt
        v = min(max(v, -lim.max_speed), lim.max_speed)
        omega = min(max(omega, -lim.max_turn_rate), lim.max_turn_rate)
        self.v += min(max(v - self.v, -dv), dv)
        self.omega += min(max(omega - self.omega, -dw), dw)
        return self.v, self.omega

    def reset(self) -> None:
        self.v = self.omega = 0.0


def arc_lengths(points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Arc length from the first point to every point of a polyline (n x 2)."""
    return np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PurePursuit:
    """Pure pursuit on a polyline, with rotate-in-place for large heading errors."""

    def __init__(
        self, lookahead_m: float = 0.3, rotate_above_rad: float = math.radians(60)
    ) -> None:
        if not 0.02 <= lookahead_m <= 5.0:
            raise ValueError(f"lookahead_m must be in [0.02, 5] m, got {lookahead_m!r}")
        if not 0.0 < rotate_above_rad <= math.pi:
            raise ValueError(f"rotate_above_rad must be in (0, pi], got {rotate_above_rad!r}")
        self.lookahead = lookahead_m
        self.rotate_above = rotate_above_rad

    @staticmethod
    def progress(
        points: npt.NDArray[np.float64],
        x: float,
        y: float,
        start_seg: int,
        window: int = 12,
        cum: npt.NDArray[np.float64] | None = None,
        horizon: float | None = None,
    ) -> tuple[int, float]:
        """Closest segment and arc length of the closest point, searching forward only.

        Progress is monotonic (from ``start_seg``, at most ``window`` segments on) so that a
        path that doubles back past itself is never short-cut.  ``horizon`` (m) also stops
        the search at segments that begin more than that far along the path beyond the
        closest point on ``start_seg``: a path that comes back to where the robot stands
        within the window (a tour up one aisle lane and back down the next, 12 cells later)
        would otherwise jump to the return and count the loop as driven.  ``cum`` (the arc
        length at every point, as :func:`arc_lengths` gives) spares measuring the path on
        every call.
        """
        if horizon is not None and not (horizon >= 0):
            raise ValueError(f"horizon must be in [0, inf) m, got {horizon!r}")
        n = len(points) - 1
        if n <= 0:
            return 0, 0.0
        lo, hi = min(start_seg, n - 1), min(start_seg + window, n)
        if cum is not None:
            along = float(cum[lo])
        else:
            along = float(arc_lengths(points[: lo + 1])[-1]) if lo else 0.0
        # Plain floats over the few segments of the window: this runs on every motion step,
        # and a dozen numpy calls on a dozen segments cost more than the loop.
        pts = points[lo : hi + 1].tolist()
        ax, ay = pts[0]
        best_d, best_k, best_s = math.inf, 0, along
        limit = math.inf
        for k in range(hi - lo):
            if along > limit:
                break
            bx, by = pts[k + 1]
            abx, aby = bx - ax, by - ay
            l2 = abx * abx + aby * aby
            t = ((x - ax) * abx + (y - ay) * aby) / l2 if l2 > 0 else 0.0
            t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
            seg = math.sqrt(l2)
            d = math.hypot(ax + t * abx - x, ay + t * aby - y)
            if d < best_d:  # the first of equals, as argmin
                best_d, best_k, best_s = d, k, along + t * seg
            if k == 0 and horizon is not None:
                limit = along + t * seg + horizon
            along += seg
            ax, ay = bx, by
        return lo + best_k, best_s

    @staticmethod
    def point_at(
        points: npt.NDArray[np.float64], s: float, cum: npt.NDArray[np.float64] | None = None
    ) -> tuple[float, float]:
        """The point ``s`` metres along the path (its end beyond it); ``cum`` as for
        :meth:`progress`."""
        if len(points) == 1:
            return float(points[0, 0]), float(points[0, 1])
        if cum is None:
            cum = arc_lengths(points)
        if s >= cum[-1]:
            return float(points[-1, 0]), float(points[-1, 1])
        i = int(np.searchsorted(cum, s, side="right") - 1)
        seg = float(cum[i + 1] - cum[i])
        t = 0.0 if seg == 0 else (s - float(cum[i])) / seg
        (x0, y0), (x1, y1) = points[i], points[i + 1]
        return float(x0 + t * (x1 - x0)), float(y0 + t * (y1 - y0))

    @staticmethod
    def heading_error(pose: Pose2D, target: tuple[float, float]) -> float:
        """Angle (rad, CCW positive) from the robot's heading to the direction of ``target``."""
        dx, dy = target[0] - pose.x, target[1] - pose.y
        if dx * dx + dy * dy < 1e-12:
            return 0.0
        return _wrap(math.atan2(dy, dx) - pose.theta)

    def steer(
        self,
        pose: Pose2D,
        target: tuple[float, float],
        remaining_m: float,
        limits: MotionLimits,
        v_cap: float | None = None,
    ) -> tuple[float, float]:
        """Desired (v, omega) towards a lookahead ``target`` with ``remaining_m`` to the stop,
        at most ``v_cap`` forward (a slow pass)."""
        dx, dy = target[0] - pose.x, target[1] - pose.y
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        xl, yl = c * dx + s * dy, -s * dx + c * dy
        d2 = xl * xl + yl * yl
        if d2 < 1e-12:
            return 0.0, 0.0
        alpha = math.atan2(yl, xl)
        if abs(alpha) > self.rotate_above:
            return 0.0, math.copysign(limits.max_turn_rate, alpha)
        # Slow down so that the stop point is reached at the deceleration limit.
        v = min(limits.max_speed, math.sqrt(2.0 * limits.max_accel * max(remaining_m, 0.0)))
        if v_cap is not None:
            v = min(v, v_cap)
        v *= max(0.2, math.cos(alpha))
        omega = v * 2.0 * yl / d2
        if abs(omega) > limits.max_turn_rate:
            v *= limits.max_turn_rate / abs(omega)
            omega = math.copysign(limits.max_turn_rate, omega)
        return v, omega


# --- reservations -------------------------------------------------------------------------


def clearance_offsets(cell_size: float, clearance_m: float) -> tuple[Cell, ...]:
    """Cell offsets whose centres lie closer than ``clearance_m`` to a cell's centre.

    Two robots in cells that close could touch: with 0.3 m cells and a 0.34 m body, robots
    in side-by-side cells overlap by 4 cm; with 0.4 m cells no neighbour is that close."""
    for name, v in (("cell_size", cell_size), ("clearance_m", clearance_m)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be in [0, inf) m, got {v!r}")
    if cell_size <= 0:
        raise ValueError(f"cell_size must be in (0, inf) m, got {cell_size!r}")
    k = math.ceil(clearance_m / cell_size)
    return tuple(
        (dr, dc)
        for dr in range(-k, k + 1)
        for dc in range(-k, k + 1)
        if (dr, dc) != (0, 0) and cell_size * math.hypot(dr, dc) < clearance_m
    )


class CellReservations:
    """Which robot may head for which cell.  One instance per fleet, used from one loop.

    ``spread``: offsets of cells a reserved cell keeps other robots out of as well (see
    :func:`clearance_offsets`), so that robots in the cells they hold never touch."""

    def __init__(self, spread: Iterable[Cell] = ()) -> None:
        self._holder: dict[Cell, str] = {}
        self._held: dict[str, set[Cell]] = {}
        self._waiting: dict[str, Cell] = {}
        self.spread = tuple((int(dr), int(dc)) for dr, dc in spread)

    def holder(self, cell: Cell) -> str | None:
        return self._holder.get(cell)

    def shadow(self, robot: str) -> set[Cell]:
        """The cells ``robot`` keeps the others out of: those it holds and their spread."""
        held = self._held.get(robot, set())
        return set(held) | {(r + dr, c + dc) for r, c in held for dr, dc in self.spread}

    def blocker(self, robot: str, cell: Cell) -> str | None:
        """Another robot holding ``cell`` or a cell within the spread of it, else None."""
        owner = self._holder.get(cell)
        if owner is not None and owner != robot:
            return owner
        r, c = cell
        for dr, dc in self.spread:
            owner = self._holder.get((r + dr, c + dc))
            if owner is not None and owner != robot:
                return owner
        return None

    def held_by(self, robot: str) -> frozenset[Cell]:
        return frozenset(self._held.get(robot, ()))

    def waiting_for(self, robot: str) -> Cell | None:
        return self._waiting.get(robot)

    def try_reserve(self, robot: str, cell: Cell) -> bool:
        """Reserve ``cell`` for ``robot``; False (and ``robot`` is marked waiting) if another
        robot holds it or a cell within its spread."""
        if self.blocker(robot, cell) is None:
            self._holder[cell] = robot
            self._held.setdefault(robot, set()).add(cell)
            if self._waiting.get(robot) == cell:
                del self._waiting[robot]
            return True
        self._waiting[robot] = cell
        return False

    def stop_waiting(self, robot: str) -> None:
        self._waiting.pop(robot, None)

    def release(self, robot: str, cell: Cell) -> None:
        if self._holder.get(cell) == robot:
            del self._holder[cell]
            self._held[robot].discard(cell)

    def release_all(self, robot: str, keep: Iterable[Cell] = ()) -> None:
        keep_set = set(keep)
        for cell in list(self._held.get(robot, ())):
            if cell not in keep_set:
                self.release(robot, cell)
        self._waiting.pop(robot, None)

    def deadlock_cycle(self, robot: str) -> tuple[str, ...] | None:
        """The robots of a wait-for cycle through ``robot`` (A waits for B waits for A)."""
        chain: list[str] = []
        current = robot
        while current not in chain:
            chain.append(current)
            cell = self._waiting.get(current)
            owner = None if cell is None else self.blocker(current, cell)
            if owner is None:
                return None
            if owner == robot:
                return tuple(chain)
            current = owner
        return None  # a cycle that does not pass through ``robot``: theirs to break

    def deadlocked(self, robot: str) -> bool:
        return self.deadlock_cycle(robot) is not None


def detour(
    start: Cell,
    goal: Cell,
    neighbors: Callable[[int, int], Iterable[Cell]],
    blocked: Callable[[Cell], bool],
    max_cells: int = 10_000,
) -> list[Cell] | None:
    """Shortest 4-connected path start→goal (inclusive) avoiding blocked cells, or None."""
    if start == goal:
        return [start]
    prev: dict[Cell, Cell] = {start: start}
    todo: deque[Cell] = deque([start])
    while todo and len(prev) <= max_cells:
        cell = todo.popleft()
        for nb in neighbors(*cell):
            nb = (int(nb[0]), int(nb[1]))
            if nb in prev or (nb != goal and blocked(nb)):
                continue
            prev[nb] = cell
            if nb == goal:
                path = [nb]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                return path[::-1]
            todo.append(nb)
    return None


# --- the follower -------------------------------------------------------------------------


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

    def update(self, pose: Pose2D, now: float) -> MotionOutput:
        dt = 0.0 if self._last_t is None else max(0.0, now - self._last_t)
        self._last_t = now
        self._pose = pose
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
        if self.centres is not None and (r, c) in self._plain:
            return self.centres.center_of(r, c)
        return self.geometry.center_of(r, c)

    def _moved(self, i: int) -> bool:
        """Step ``i`` is headed for a point moved off its cell's plain centre (wall hugging),
        with the centre still to fall back on."""
        cell = self._steps[i].cell
        if self.centres is None or cell in self._plain:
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
        if self.centres is None or cell in self._plain:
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
        self._seg = 0
        self._align = True
        self._truncated = False
        self._zones = self._zones_of(self._next, end)
        self._zone_t = {z.step: now for z in self._zones if z.start <= 0}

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
        v, w = self.pursuit.steer(pose, target, remaining, self.limits, self._speed_cap(s, now))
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
