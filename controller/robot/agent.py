"""One robot's agent — its link supervisor and behaviour tasks in a TaskGroup.

The agent glues the layers together for one robot: every sensor frame from the
:class:`~controller.robot.supervisor.LinkSupervisor` goes first through the safety layer (a stop is
queued ahead of everything in the same loop iteration, so motors stop within one stream
period), then its hazard and link events through the state table, whose actions the agent
carries out.  A motion task at ``motion_rate_hz`` (>= 20 Hz) runs the cell-path follower in
the driving states.  Dirt readings go to the store once per cell visit, cleaned cells as
cleaning events, transitions as robot events.

A coordinator drives N agents through :meth:`RobotAgent.command`, :meth:`RobotAgent.assign`
and the ``on_report`` callback, and reads :meth:`RobotAgent.snapshot`.  A crash inside one
agent is logged and reported, never raised into the fleet.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import structlog

from controller.motion.cells import Cell, CellGeometry, PathStep
from controller.motion.follower import CellPathFollower, Phase
from controller.motion.pursuit import MotionLimits
from controller.motion.reservations import CellReservations
from controller.motion.wallfollow import WallFollower, WallReading
from controller.robot.linkconfig import SensorFrame, SupervisorConfig
from controller.robot.linkfaults import LinkLoss, PoseLost
from controller.robot.safety import Hazard, SafetyConfig, assess
from controller.robot.state import (
    DRIVING_STATES,
    Action,
    DropRecovery,
    Event,
    RobotStateMachine,
    State,
    Transition,
)
from controller.robot.supervisor import LinkEvent, LinkSupervisor, Opener, _default_opener
from controller.runtime.clock import Clock, LoopClock
from controller.runtime.store import Store
from oi import commands
from oi.odometry import Pose2D, wrap_angle
from oi.packets import ChargingSources, ChargingState, OIMode, PacketId

_HALTING = Hazard.ESTOP | Hazard.CLIFF | Hazard.WHEEL_DROP
# What drops Safe to Passive, or must be gone before a task resumes after a drop.
_DROP_CAUSES = Hazard.CLIFF | Hazard.WHEEL_DROP | Hazard.BUMP
_SAFE_MODES = frozenset({OIMode.SAFE, OIMode.FULL})
_HOME_BASE = int(ChargingSources.HOME_BASE)
# States a task ends in where the robot stands: its follower keeps only the cells its body
# is in (CellPathFollower.stand_down), the others may have the rest.
_STANDING = frozenset({State.IDLE, State.FAULT, State.ESTOP})


@dataclass(frozen=True)
class AgentConfig:
    motion_rate_hz: float = 20.0
    back_off_mm_s: int = 100
    back_off_s: float = 0.4
    undock_s: float = 1.5
    charged_frac: float = 0.95
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    limits: MotionLimits = field(default_factory=MotionLimits)
    wait_timeout_s: float = 5.0
    drop_recovery: DropRecovery = field(default_factory=DropRecovery)
    #: Follow walls on the wall signal and light bumpers (controller.motion.wallfollow); the
    #: stream must carry its packets (WALL_PACKETS).
    wall_follow: bool = False

    def __post_init__(self) -> None:
        if not 20.0 <= self.motion_rate_hz <= 200.0:
            raise ValueError(f"motion_rate_hz must be in [20, 200] Hz, got {self.motion_rate_hz!r}")
        if not 0 < self.back_off_mm_s <= 500:
            raise ValueError(f"back_off_mm_s must be in 1..500 mm/s, got {self.back_off_mm_s!r}")
        for name, v in (("back_off_s", self.back_off_s), ("undock_s", self.undock_s)):
            if not 0.0 <= v <= 30.0:
                raise ValueError(f"{name} must be in [0, 30] s, got {v!r}")
        if not 0.0 < self.charged_frac <= 1.0:
            raise ValueError(f"charged_frac must be in (0, 1], got {self.charged_frac!r}")


Report = Callable[["RobotAgent", str, dict[str, Any]], None]
# Where a cell lies on the floor: its centre in the map frame and its size (either None
# when not known), stored with each reading and cleaning event.
Frame = tuple[tuple[float, float] | None, float | None]


def compose(a: Pose2D, b: Pose2D) -> Pose2D:
    """Pose ``b`` (in frame ``a``) expressed in ``a``'s parent frame."""
    c, s = math.cos(a.theta), math.sin(a.theta)
    return Pose2D(a.x + c * b.x - s * b.y, a.y + s * b.x + c * b.y, wrap_angle(a.theta + b.theta))


class RobotAgent:
    """One robot: supervisor + behaviour, everything the coordinator needs to drive it."""

    def __init__(
        self,
        name: str,
        link: SupervisorConfig,
        geometry: CellGeometry,
        *,
        clock: Clock | None = None,
        config: AgentConfig | None = None,
        reservations: CellReservations | None = None,
        neighbors: Callable[[int, int], Iterable[Cell]] | None = None,
        cell_of: Callable[[float, float], Cell] | None = None,
        start_pose: Pose2D | None = None,
        pose_source: Callable[[], Pose2D | None] | None = None,
        pose_vouched: Callable[[], bool] | None = None,
        store: Store | None = None,
        mission_id: int | None = None,
        opener: Opener = _default_opener,
        on_report: Report | None = None,
        centres: CellGeometry | None = None,
        cell_size: Callable[[], float] | None = None,
    ) -> None:
        self.name = name
        self.clock: Clock = clock if clock is not None else LoopClock()
        self.config = config if config is not None else AgentConfig()
        self.geometry = geometry
        # Plain cell centres: the follower's fallback when a wall-hugging point cannot be
        # reached (see CellPathFollower.centres); None: no fallback.
        self.centres = centres
        # The size of today's cells, stored with each centre (None: not recorded).
        self.cell_size = cell_size
        self.reservations = reservations
        self.neighbors = neighbors
        self.cell_of = cell_of
        self.start_pose = start_pose if start_pose is not None else Pose2D()
        self.pose_source = pose_source
        #: Whether the localizer vouches for the pose now (None: no localizer, odometry is
        #: all there is).  A cell passed while it does not is not counted cleaned: after a
        #: restart the re-run once counted 40 cells from poses up to 5.2 m off.
        self.pose_vouched = pose_vouched
        self.cells_unvouched = 0
        self.store = store
        self.mission_id = mission_id
        self.on_report = on_report
        self.log = structlog.get_logger("cleanfleet.agent").bind(robot=name)
        self.machine = RobotStateMachine(recovery=self.config.drop_recovery)
        #: Clock time of the first loss of the link outage in progress (None: the link is
        #: up): the fleet's fail_after_s counts from here, through reopens and flapping.
        self.link_lost_since: float | None = None
        self.link_loss: LinkLoss | None = None
        self.supervisor = LinkSupervisor(
            name, link, self.clock, opener=opener, on_frame=self._on_frame, on_event=self._on_link
        )
        self.follower: CellPathFollower | None = None
        self._assigned: list[PathStep] = []
        self._hazards = Hazard.NONE
        self._values: Mapping[int, int] = {}  # the last frame's packets
        self._estop = False
        self._on_dock = False
        self._maneuver_until = -1.0  # back off / undock: reverse until then
        self._undocking = False  # reversing off the dock in Full mode
        self._dock_after_cell = False
        #: The follower of the task a robot left for its dock: its reservations are given
        #: back cell by cell as the robot drives out of them on its way.
        self._leaving: CellPathFollower | None = None
        self._cleaning = False
        self._cleaning_epoch = -1
        self._charged_reported = False
        # Sent home by a low battery: it stays on its dock, taking no task, until charged
        # (AgentConfig.charged_frac, the config's battery.resume_above_pct).
        self.recharging = False
        self.cells_done: list[Cell] = []
        self.cells_skipped: list[Cell] = []
        self.skip_reasons: list[str] = []  # one per cells_skipped entry
        self.dirt_observations = 0  # cell visits with the vacuum on, handed to the store
        # Dirt-detect counts per cell over this agent's cleaning visits (closed-loop Dirt
        # Detect, controller/robot/dirtdetect.py, reads them after each clean round).
        self.clean_counts: dict[Cell, float] = {}
        self.bump_count = 0  # bumper presses seen (rising edges), in any state
        # cell, entered t, dirt sum, where the cell lies (centre and size, or None)
        self._visit: tuple[Cell, float, float, Frame] | None = None
        self._dwell: dict[Cell, float] = {}
        self.crashed: BaseException | None = None

    # --- coordinator API -------------------------------------------------------------------

    @property
    def state(self) -> State:
        return self.machine.state

    def assign(self, steps: Sequence[PathStep]) -> None:
        """The cell path the next SURVEY / CLEAN drives (replaces the remaining one)."""
        self._assigned = list(steps)

    @property
    def remaining(self) -> list[PathStep]:
        """Cells not yet done: the follower's, or the assigned path if none is running."""
        return self.follower.remaining if self.follower is not None else list(self._assigned)

    def command(self, event: Event) -> Transition:
        """An operator or coordinator command (SURVEY, CLEAN, DOCK, STOP, PAUSE, RESUME, RESET,
        ESTOP).  E-stop latches inside the safety layer too; RESET clears it."""
        if event is Event.ESTOP:
            self._estop = True
        elif event is Event.RESET:
            self._estop = False
        return self._handle(event)

    @property
    def needs_relocalization(self) -> PoseLost | None:
        """Set when odometry could not bridge a link gap (a reboot, a possible counter wrap):
        the pose is a guess until the robot is relocalized; clear with :meth:`relocalized`."""
        return self.supervisor.pose_lost

    def relocalized(self) -> None:
        """The fleet has found the robot again: its pose is trusted."""
        self.supervisor.clear_pose_lost()

    def pose(self) -> Pose2D | None:
        """World pose: localization's if given, else odometry from the start pose."""
        if self.pose_source is not None:
            p = self.pose_source()
            if p is not None:
                return p
        latest = self.supervisor.latest
        return None if latest is None else compose(self.start_pose, latest.pose)

    def snapshot(self) -> dict[str, Any]:
        latest = self.supervisor.latest
        return {
            "name": self.name,
            "state": self.state.value,
            "link": self.supervisor.state.value,
            "battery_frac": None if latest is None else latest.battery_frac,
            "recharging": self.recharging,
            "cells_done": len(self.cells_done),
            "dirt_observations": self.dirt_observations,
            "cells_remaining": len(self.remaining),
            "cells_unvouched": self.cells_unvouched,
            "hazards": str(self._hazards),
            "link_lost_since": self.link_lost_since,
            "needs_relocalization": (
                None
                if self.needs_relocalization is None
                else self.needs_relocalization.reason.value
            ),
            "stats": self.supervisor.stats.as_dict(),
        }

    async def run(self) -> None:
        """Run until cancelled; a crash is logged and reported, not raised."""
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self.supervisor.run(), name=f"{self.name}:link")
                tg.create_task(self._motion_loop(), name=f"{self.name}:motion")
        except asyncio.CancelledError:
            raise
        except BaseException as exc:  # an ExceptionGroup from a task: contain it
            self.crashed = exc
            self.log.exception("agent_crashed")
            self._report("crashed", {"error": repr(exc)})

    async def shutdown(self) -> None:
        """Drive 0, then Passive and Stop on the robot (docs/design.md §7)."""
        if self.follower is not None:
            self.follower.release()
        await self.supervisor.close()

    # --- frames ----------------------------------------------------------------------------

    def _on_frame(self, f: SensorFrame) -> None:
        verdict = assess(f.values, self._hazards, self.config.safety, estop=self._estop)
        self._values = f.values
        self._hazards = verdict.hazards
        rising = verdict.rising
        if rising:  # Flag arithmetic is slow, and nearly every frame raises nothing
            if rising & Hazard.BUMP:
                self.bump_count += 1
            if rising & _HALTING or verdict.stop:
                # Before anything else looks at the frame: this is the within-one-period stop.
                self.supervisor.stop_motors(brushes_too=verdict.brushes_off)
            elif rising & (Hazard.BRUSH_OVERCURRENT | Hazard.WHEEL_OVERCURRENT):
                self.supervisor.send_priority(commands.pwm_motors(0, 0, 0))
            for event in verdict.events:
                self._handle(event)
        on_dock = bool(f.get(PacketId.CHARGING_SOURCES) & _HOME_BASE)
        if on_dock and not self._on_dock:
            self._handle(Event.DOCKED)
            if self.state is State.CHARGING and self.reservations is not None:
                # On its contacts the robot holds no cell: its last one may be another's way in.
                self.reservations.release_all(self.name)
                self._leaving = None
        self._on_dock = on_dock
        if self.state is State.CHARGING:
            frac = f.battery_frac
            full = f.get(PacketId.CHARGING_STATE) == ChargingState.TRICKLE_CHARGING
            if (full or (frac is not None and frac >= self.config.charged_frac)) and not (
                self._charged_reported
            ):
                # Once per stay on the dock: on every frame it was 66 events a second per
                # robot (400 at --speed 6), each a transition, a log line and a report.
                self._charged_reported = True
                self.recharging = False
                self._handle(Event.CHARGED)
        else:
            self._charged_reported = False
        self._observe_dirt(f)
        m = self.machine
        if m.drop_tries:
            m.tick(f.t, self._safe_restored())
        else:
            m.now = f.t

    @property
    def on_dock(self) -> bool:
        """The last frame's charging sources showed a powered home base."""
        return self._on_dock

    def _safe_restored(self) -> bool:
        """After a drop to Passive: Safe confirmed by packet 35 and the drop's cause gone."""
        sup = self.supervisor
        return (
            sup.connected
            and sup.mode_confirmed
            and sup.desired_mode in _SAFE_MODES
            and not self._hazards & _DROP_CAUSES
            and not self._on_dock
        )

    def _observe_dirt(self, f: SensorFrame) -> None:
        if self.cell_of is None:
            return
        pose = self.pose()
        if pose is None:
            return
        try:
            cell = self.cell_of(pose.x, pose.y)
        except ValueError:
            return  # off the map (localization still settling)
        reading = float(f.get(PacketId.DIRT_DETECT))
        if self._visit is not None and self._visit[0] == cell:
            self._visit = (cell, self._visit[1], self._visit[2] + reading, self._visit[3])
            return
        self._end_visit()
        self._visit = (cell, f.t, reading, self._frame(cell))

    def _frame(self, cell: Cell) -> Frame:
        """The cell's plain centre in the map frame and its size, stored beside (row, col):
        the grid of a later map may lay its cells elsewhere or make them another size, and
        the reading must find its floor again."""
        if self.centres is None:
            return None, None
        try:
            xy = self.centres.center_of(*cell)
        except ValueError:
            return None, None  # a cell of a grid just replaced
        try:
            size = None if self.cell_size is None else float(self.cell_size())
        except ValueError:
            size = None
        return xy, size

    def _end_visit(self) -> None:
        # One observation per cell visit: the sum of the dirt detector over the visit.
        # Only a pass with the vacuum running reads the floor: not Seek Dock, not a transit
        # with the motors off.
        if self._visit is not None and self._cleaning and self.state is State.CLEAN:
            cell = self._visit[0]
            self.clean_counts[cell] = self.clean_counts.get(cell, 0.0) + self._visit[2]
        if (
            self._visit is not None
            and self.store is not None
            and self._cleaning
            and self.state in (State.SURVEY, State.CLEAN)
        ):
            cell, t, total, (xy, size) = self._visit
            # The store keeps calendar time; the visit began at loop time t.
            wall_t = t + (self.clock.wall() - self.clock.now())
            self.store.add_dirt(self.name, cell, wall_t, total, self.mission_id, xy=xy, cell_m=size)
            self.dirt_observations += 1
        self._visit = None

    def _on_link(self, event: LinkEvent, detail: dict[str, Any]) -> None:
        if event is LinkEvent.UP:
            self.link_lost_since = None
            self.link_loss = None
            self._handle(Event.LINK_UP)
            # Restarting the link sent Start/Safe again: put the robot back in the state's mode.
            want = self.machine.desired_mode
            if want is not None and want is not self.supervisor.desired_mode:
                self.supervisor.set_desired_mode(want)
        elif event is LinkEvent.STALE:
            # Silence and a link that ended alike: one STALE at the first loss of an outage.
            self.link_lost_since = self.clock.now()
            cause = detail.get("cause")
            self.link_loss = cause if isinstance(cause, LinkLoss) else None
            self._handle(Event.LINK_STALE)
        elif event is LinkEvent.POSE_LOST:
            lost = detail.get("pose_lost")
            if isinstance(lost, PoseLost):
                self._report(
                    "pose_lost", {"reason": lost.reason.value, "gap_s": lost.gap_s, "t": lost.t}
                )
        elif event is LinkEvent.MODE_DROPPED:
            self._handle(Event.MODE_DROPPED)
        elif event is LinkEvent.FIRMWARE:
            self._report("firmware", detail)

    # --- the state table's actions ---------------------------------------------------------

    def _handle(self, event: Event) -> Transition:
        t = self.machine.handle(event)
        if not t.changed and not t.actions:
            return t
        if event is Event.LOW_BATTERY:
            self.recharging = True
        self.log.info(
            "robot_state",
            old=t.source.value,
            new=t.target.value,
            robot_event=event.value,
            actions=[a.value for a in t.actions],
        )
        if self.store is not None and t.changed:
            self.store.add_robot_event(
                self.name,
                self.clock.wall(),
                event.value,
                {"from": t.source.value, "to": t.target.value},
            )
        for action in t.actions:
            self._do(action, t)
        if t.changed and t.target in _STANDING:
            # Where it stands it keeps what its body covers (the task's follower, or the one
            # it left for its dock), and gives back the rest.
            for f in (self.follower, self._leaving):
                if f is not None:
                    f.stand_down()
        return t

    def _do(self, action: Action, t: Transition) -> None:
        sup = self.supervisor
        now = self.clock.now()
        if action is Action.DRIVE_ZERO:
            sup.stop_motors(brushes_too=False)
            self._maneuver_until = -1.0
            if self._undocking:  # never leave a stopped robot in Full mode
                self._undocking = False
                sup.set_desired_mode(OIMode.SAFE)
            if self.follower is not None:
                self.follower.halt()
        elif action is Action.BRUSHES_OFF:
            sup.send_priority(commands.pwm_motors(0, 0, 0))
            self._cleaning = False
        elif action is Action.BACK_OFF:
            self._maneuver_until = now + self.config.back_off_s
        elif action is Action.UNDOCK:
            self._maneuver_until = now + self.config.undock_s
            if self._on_dock:
                # Safe drops to Passive while the charger is seen (OI note 3): back off the
                # contacts in Full, and go Safe once they are clear (OI note 26).
                sup.set_desired_mode(OIMode.FULL)
                self._undocking = True
        elif action is Action.ENTER_SAFE:
            sup.set_desired_mode(OIMode.SAFE)
        elif action is Action.GO_PASSIVE:
            sup.set_desired_mode(OIMode.PASSIVE)
        elif action in (Action.BEGIN_SURVEY, Action.BEGIN_CLEAN):
            self._start_follower()
        elif action is Action.RESUME_TASK:
            if t.target is State.DOCKING:
                sup.expect_mode(OIMode.PASSIVE)
                sup.send(commands.seek_dock())
            elif self.follower is not None:
                self.follower.halt()
        elif action is Action.FINISH_CELL_THEN_DOCK:
            self._dock_after_cell = True
            if self.follower is not None:
                self.follower.finish_current_cell()
        elif action is Action.SEEK_DOCK:
            if self.follower is not None:
                self._assigned = self.follower.remaining
                # Its cells are given back as it drives out of them (see _motion_step).
                self._leaving = self.follower
                self.follower = None
            self._set_cleaning(False)  # brushes and vacuum off before the robot takes over
            sup.expect_mode(OIMode.PASSIVE)
            sup.send(commands.seek_dock())
        elif action is Action.REPORT:
            self._report(t.target.value, {"from": t.source.value, "event": t.event.value})

    def _start_follower(self) -> None:
        if self._leaving is not None:
            self._leaving.release()
            self._leaving = None
        if self.follower is not None:
            self.follower.release()
        self.follower = CellPathFollower(
            self.name,
            self._assigned,
            self.geometry,
            limits=self.config.limits,
            reservations=self.reservations,
            neighbors=self.neighbors,
            wait_timeout_s=self.config.wait_timeout_s,
            centres=self.centres,
            wall=WallFollower() if self.config.wall_follow else None,
        )
        self._dwell = {st.cell: st.dwell_s for st in self._assigned}
        self._assigned = []
        self._dock_after_cell = False

    def _report(self, what: str, detail: dict[str, Any]) -> None:
        if self.on_report is None:
            return
        try:
            self.on_report(self, what, detail)
        except Exception:
            self.log.exception("report_callback_failed", what=what)

    # --- motion ----------------------------------------------------------------------------

    def _set_cleaning(self, on: bool) -> None:
        sup = self.supervisor
        # Also re-send "on" when the link may have lost it (a restart, a mode change, a stop
        # by the watchdog): the robot does not report its motors, so believing it is not enough.
        if on != self._cleaning or (on and self._cleaning_epoch != sup.actuator_epoch):
            self._cleaning = on
            self._cleaning_epoch = sup.actuator_epoch
            sup.set_cleaning(on)

    async def _motion_loop(self) -> None:
        period = 1.0 / self.config.motion_rate_hz
        while True:
            await self.clock.sleep(period)
            try:
                self._motion_step()
            except Exception:
                # A motion bug stops this robot, it does not kill its link or the fleet.
                self.log.exception("motion_failed")
                self.supervisor.stop_motors()
                self._handle(Event.STOP)

    def _motion_step(self) -> None:
        sup = self.supervisor
        if not sup.connected or self.state not in DRIVING_STATES:
            return
        if self._hazards and self._hazards & _HALTING:
            return
        now = self.clock.now()
        still_docked = (
            self._undocking
            and self._on_dock
            and now < self._maneuver_until + 3.0 * self.config.undock_s
        )
        if now < self._maneuver_until or still_docked:
            sup.drive_direct(-self.config.back_off_mm_s, -self.config.back_off_mm_s)
            if self.follower is not None:
                self.follower.halt()
            return
        if self._undocking:
            self._undocking = False
            sup.set_desired_mode(OIMode.SAFE)
        if self.state is State.DOCKING and self._leaving is not None:
            pose = self.pose()
            if pose is not None:
                self._leaving.leaving(pose)  # give back the cells it drives out of
        if self.state is State.DOCKING or self.follower is None:
            return  # Seek Dock drives itself
        pose = self.pose()
        if pose is None:
            return
        wall = WallReading.from_packets(self._values) if self.config.wall_follow else None
        out = self.follower.update(pose, now, wall)
        sup.drive_direct(out.wheels.left_mm_s, out.wheels.right_mm_s)
        self._set_cleaning(out.cleaning)
        vouched = self.pose_vouched is None or self.pose_vouched()
        for cell in out.cells_done:
            if not vouched and self.state is State.CLEAN:
                self.cells_unvouched += 1  # passed, but nobody knows where: clean it again
                continue
            self.cells_done.append(cell)
            if self.store is not None and self.state is State.CLEAN:
                xy, size = self._frame(cell)
                self.store.add_cleaning(
                    self.name,
                    cell,
                    self.clock.wall(),
                    self._dwell.get(cell, 0.0),
                    self.mission_id,
                    xy=xy,
                    cell_m=size,
                )
        if out.cells_skipped:
            self.cells_skipped.extend(out.cells_skipped)
            reasons = list(out.skip_reasons)  # one per cell: the follower appends both at once
            self.skip_reasons.extend(reasons)
            cells = [list(c) for c in out.cells_skipped]
            # One line per report: a cell given up is a cell the mission must sweep later,
            # and why (bumps, another robot's reservation) is what tells the two apart.
            self.log.info("cells_skipped", state=self.state.value, cells=cells, reasons=reasons)
            self._report("skipped", {"cells": list(out.cells_skipped), "reasons": reasons})
        if out.phase is Phase.DONE:
            self._end_visit()
            self._set_cleaning(False)
            done = Event.SURVEY_DONE if self.state is State.SURVEY else Event.CLEAN_DONE
            dock = self._dock_after_cell
            self._assigned = self.follower.remaining
            if dock:
                self._leaving = self.follower  # as for SEEK_DOCK: its cells go as it leaves
            self.follower = None
            self._handle(done)
            if dock:
                self._handle(Event.DOCK)


async def run_agents(agents: Sequence[RobotAgent]) -> None:
    """Run several agents side by side; one agent's crash never stops the others."""
    async with asyncio.TaskGroup() as tg:
        for a in agents:
            tg.create_task(a.run(), name=f"agent:{a.name}")
