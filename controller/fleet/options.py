"""Defines the options the fleet runs a mission with, and the record of one robot it runs."""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.robot.dirtdetect import DEFAULT_DIRT_DETECT, DirtDetectOptions
from controller.robot.turncost import DEFAULT_TURN_S, MAX_TURN_S
from controller.runtime.config import (
    DEFAULT_CELL_SIZE_M,
    DEFAULT_CLEANING_SPEED_M_S,
    DEFAULT_DOCK_BELOW_PCT,
    DEFAULT_LOCALIZATION_PROCESSES,
    DEFAULT_RESUME_ABOVE_PCT,
    DEFAULT_SURVEY_CELL_SIZE_M,
    RobotConfig,
)
from planner.dwell import PAPER_DWELL, DwellTable

#: One robot as the fleet knows it: name, OI and laser URLs, its dock in the map frame, baud
#: and whether it takes work.  The config file's robot entry is that same record (it was a
#: field-for-field copy of it).
RobotSpec = RobotConfig


# Two robots' bodies kept this far apart at least by the reservations (on top of touching):
# a tour's line is followed to a few centimetres.
BODY_GAP_M = 0.04


@dataclass(frozen=True)
class FleetOptions:
    """How the fleet runs a mission (the defaults suit the shipped factory world)."""

    cell_size_m: float = DEFAULT_CELL_SIZE_M
    #: The dirt survey's cells (controller.mission.surveygrid); None: the cleaning grid's.
    #: The survey only reads the dirt, so its lanes need not overlap as the clean's do.
    survey_cell_size_m: float | None = DEFAULT_SURVEY_CELL_SIZE_M
    robot_radius_m: float = 0.17
    survey_passes: int = 2  # passes over each robot's share collecting dirt readings
    explore_max_s: float = 900.0  # time box of the first robot's mapping survey
    clean_speed_m_s: float = DEFAULT_CLEANING_SPEED_M_S
    plan_method: str = "default"
    seed: int = 0
    dock_below_frac: float = DEFAULT_DOCK_BELOW_PCT / 100.0
    #: Seconds of dirt build-up to plan for: the clean starts this long after the survey
    #: (robots charge meanwhile).  0 plans for the dirt present now.
    wait_before_clean_s: float = 0.0
    #: Seconds between survey passes: 0 drives them back to back (one cleaning session, so
    #: the readings only start each cell's clock unless the store already knew the cell);
    #: a dirt cycle apart, each pass reads what fell since the last one.
    survey_interval_s: float = 0.0
    #: Passes of one cell this close together are one cleaning session in the dirt model:
    #: the second pass reads what the first left behind, not new dirt.
    dirt_session_gap_s: float = 900.0
    #: Drive cells that border a wall or machine as close to it as the robot fits with this
    #: margin (controller.mapping.sweep), and no closer anywhere; 0 drives every cell through its
    #: centre.  Measured from the point to the obstacle's edge.  Arm (c) with the edge passes
    #: walked first (docs/results.md §3.1), 2 cm against 3 cm: factory run 0 14.8 % of the dirt
    #: left against 16.5 % (332 s, 334 mAh against 344 s, 339 mAh), run 1 15.7 % against 17.4 %
    #: (361 s, 348 mAh against 366 s, 336 mAh), the workshop 25.8 % against 26.2 % (228 s,
    #: 213 mAh against 225 s, 212 mAh); 1 cm left 14.4 % on factory run 0 but took 383 s and
    #: 365 mAh, more than the paper's arm (b) uses.  The side brush reaches 0.205 m right of the
    #: axle, so at 0.17 m + 2 cm it just touches the wall the pass keeps on its right.
    hug_margin_m: float = 0.02
    #: ... and let that point leave the cell by up to this much towards a neighbour the grid
    #: does not hold (partly a machine): that floor belongs to no cell, and it is where a
    #: factory's dirt lies.  Measured on the factory, the experiment's 10 runs with 0.4 m cells
    #: placed by ``align_grid`` (not re-measured on 0.3 m cells): 0.08 m left 24.8 % of the dirt, 0.12 m 24.3 %, 0.16 m 24.2 %
    #: (0.20 m the same: where the robot fits bounds it), in 371, 371 and 374 s and 336, 336
    #: and 338 mAh.  (With the cells at the map's corner, 0.15 m had cost 29 % more time.)
    hug_reach_m: float = 0.16
    #: Start each robot's clean with an edge pass along every wall of its region with the wall
    #: on its right, where the side brush is, and tour only the cells the pass did not drive
    #: (planner.edges.walk_first; docs/physics.md §5).  Arm (c) of the experiment, runs 0-1
    #: of the factory and run 0 of the workshop (docs/results.md §3): 0.7-1.5 points less
    #: dirt left, -66..+37 s and -28..+37 mAh.
    edge_passes: bool = True
    #: With the edge passes: a cell the pass drives off its centre, hugging a wall, so that a
    #: strip at least this wide of its own floor stays out of the inlet's reach
    #: (controller.mapping.sweep.strip_cells), is driven once more, through its centre, in the
    #: tour after the pass; 0 never.  Off by default: on the factory (docs/results.md §3.5) it
    #: left 10.3-10.4 % of the dirt against 14.6-16.1 % but took 390-407 mAh, over the paper's
    #: arm (b), and 440 s on one of three runs, over (c)'s duration target.
    strip_again_m: float = 0.0
    #: Drive the straight stretches along a wall on the robot's right on the wall signal and
    #: the light bumpers, 2 cm off the wall, instead of the map's points
    #: (controller.motion.wallfollow; docs/physics.md §5, docs/results.md §6).
    wall_follow: bool = False
    #: Lay the cleaning grid's cells where the map holds the most whole free cells instead of
    #: at its lower-left corner (controller.mapping.explore.cleaning_grid).  The grid is a function of
    #: the map either way, so a stored map gives the same cells after a restart.
    align_grid: bool = True
    match_every_m: float = 0.10  # scan-match whenever the robot moved this far ...
    match_every_rad: float = math.radians(5.0)  # ... or turned this much
    fail_after_s: float = 8.0  # a robot silent (stale link) this long mid-task has failed
    stuck_after_s: float = 30.0  # a driving robot that finishes no cell this long is stopped
    task_timeout_s: float = 3600.0
    dock_timeout_s: float = 180.0
    sweep_rounds: int = 3  # re-plan rounds for cells skipped or left by failed robots
    #: A robot done with its tour docks at once (controller.mission.dock.home_early)
    #: instead of waiting for the last one; False docks them all together after the clean.
    home_when_done: bool = True
    #: No-go rectangles (xmin, ymin, xmax, ymax) in the map frame: drop-offs the laser
    #: cannot see, marked by the operator as a Roomba's virtual walls are.
    keepout: tuple[tuple[float, float, float, float], ...] = ()
    localization_workers: int = 2
    #: Worker processes tracking matches run in (controller.fleet.matchpool), off the loop's
    #: GIL; 0 keeps them on the ``localization_workers`` threads.  Virtual time always does.
    localization_processes: int = DEFAULT_LOCALIZATION_PROCESSES
    #: Watchdog periods before a link is stale, and the laser's timeouts (clock seconds).
    #: Real robots use the defaults; a simulation run N times faster than real time scales
    #: them so that a few milliseconds of wall-clock jitter are not read as a dead link.
    stale_periods: int = 3
    laser_timeout_s: float = 1.0
    laser_scan_timeout_s: float = 1.6
    #: Revolutions the laser skips after each one it sends (MD's scan interval): 1 streams
    #: 5 Hz instead of 10.  Scans are matched every ``match_every_m`` (2.5 a second at
    #: 0.25 m/s) anyway; fewer cost less on the link and the host (and, in simulation, are
    #: never ray-cast).  Measured on three runs of ``cleanfleet sim``: 0.113-0.144 CPU-s per
    #: simulated s instead of 0.157-0.20, localization 1.3-3.4 cm RMSE on every robot.
    laser_scan_skip: int = 1
    #: Dwell seconds per expected dirt for the paper's 0.4 m cell (``[dwell]`` in the fleet
    #: config); a grid of other cells gets it scaled by area (``DwellTable.for_cell``).
    dwell_table: DwellTable = PAPER_DWELL
    #: Closed-loop Dirt Detect (controller/robot/dirtdetect.py): pass a cell again while its
    #: counts say dirt remains (off by default: ``DirtDetectOptions(enabled=True)``).
    dirt_detect: DirtDetectOptions = DEFAULT_DIRT_DETECT
    #: A docked robot reports ``charged`` at this charge (``battery.resume_above_pct``); one
    #: sent home by a low battery takes no task until then.
    charged_frac: float = DEFAULT_RESUME_ABOVE_PCT / 100.0
    max_accel_m_s2: float = 0.5  # the follower's linear acceleration and braking limit
    #: Seconds a change of direction adds to a tour over driving straight on (planner.plan's
    #: ``turn_s``) until the fleet has measured it on its own tours (controller.robot.turncost).
    plan_turn_s: float = DEFAULT_TURN_S

    def __post_init__(self) -> None:
        checks: tuple[tuple[str, float, float, float], ...] = (
            ("cell_size_m", self.cell_size_m, 0.1, 2.0),
            ("robot_radius_m", self.robot_radius_m, 0.0, 1.0),
            ("explore_max_s", self.explore_max_s, 0.0, 86_400.0),
            ("clean_speed_m_s", self.clean_speed_m_s, 0.01, 0.5),
            ("dock_below_frac", self.dock_below_frac, 0.0, 1.0),
            ("charged_frac", self.charged_frac, 0.01, 1.0),
            ("max_accel_m_s2", self.max_accel_m_s2, 0.05, 5.0),
            ("plan_turn_s", self.plan_turn_s, 0.0, MAX_TURN_S),
            ("wait_before_clean_s", self.wait_before_clean_s, 0.0, 86_400.0),
            ("survey_interval_s", self.survey_interval_s, 0.0, 86_400.0),
            ("dirt_session_gap_s", self.dirt_session_gap_s, 0.0, 86_400.0),
            ("hug_margin_m", self.hug_margin_m, 0.0, 1.0),
            ("hug_reach_m", self.hug_reach_m, 0.0, 1.0),
            ("strip_again_m", self.strip_again_m, 0.0, 1.0),
            ("match_every_m", self.match_every_m, 0.0, 10.0),
            ("match_every_rad", self.match_every_rad, 0.0, math.pi),
            ("fail_after_s", self.fail_after_s, 0.1, 3600.0),
            ("stuck_after_s", self.stuck_after_s, 1.0, 3600.0),
            ("task_timeout_s", self.task_timeout_s, 1.0, 86_400.0),
            ("dock_timeout_s", self.dock_timeout_s, 1.0, 86_400.0),
        )
        for name, v, lo, hi in checks:
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        s = self.survey_cell_size_m
        if s is not None and not (math.isfinite(s) and 0.1 <= s <= 2.0):
            raise ValueError(f"survey_cell_size_m must be None or in [0.1, 2.0], got {s!r}")
        if not 1 <= self.survey_passes <= 20:
            raise ValueError(f"survey_passes must be in 1..20, got {self.survey_passes!r}")
        if self.plan_method not in ("default", "paper"):
            raise ValueError(f"plan_method must be 'default' or 'paper', got {self.plan_method!r}")
        if not 0 <= self.sweep_rounds <= 20:
            raise ValueError(f"sweep_rounds must be in 0..20, got {self.sweep_rounds!r}")
        if not 0 <= self.laser_scan_skip <= 9:
            raise ValueError(f"laser_scan_skip must be in 0..9, got {self.laser_scan_skip!r}")
        if not 1 <= self.stale_periods <= 1000:
            raise ValueError(f"stale_periods must be in 1..1000, got {self.stale_periods!r}")
        for name, v in (
            ("laser_timeout_s", self.laser_timeout_s),
            ("laser_scan_timeout_s", self.laser_scan_timeout_s),
        ):
            if not (math.isfinite(v) and 0.01 <= v <= 600.0):
                raise ValueError(f"{name} must be in [0.01, 600] s, got {v!r}")
        if not 0 <= self.localization_processes <= 64:
            raise ValueError(
                f"localization_processes must be in 0..64, got {self.localization_processes!r}"
            )
        if not 1 <= self.localization_workers <= 64:
            raise ValueError(
                f"localization_workers must be in 1..64, got {self.localization_workers!r}"
            )
