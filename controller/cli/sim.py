"""Implements `cleanfleet sim`, which runs the whole mission on a simulated fleet — world and
controller, two processes.

``cleanfleet sim-world`` runs as a subprocess and serves every robot's Create 2 and laser on
``socket://`` ports, as ser2net bridges on real robots would; its one JSON line names them.
This process is the controller: one :class:`~controller.fleet.fleet.Fleet` against those URLs on a
clock scaled by ``--speed``, through survey → plan → clean → dock, with live progress on the
terminal.  At the end (or on Ctrl-C or an error) every robot gets Drive 0, Start and Stop, the
world is stopped, and the run directory is written: ``recording.mcap``, map, dirt map,
partition, tours, dwell map, timelines and ``report.json``.  The world's ground truth comes to
this process through its side file (``truth.jsonl``, the live transport: read at start for the
clock offset and at the end); it goes into the recording, and the localization and dirt
scores, ``localization.csv`` and the truth pictures are made from the recording as read back
(:mod:`controller.eval.replay`).  The side file is deleted once the recording holds it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import json
import math
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from controller.app.commands import command, start_mission
from controller.app.control import SUN_PATH_MAX, ControlServer
from controller.fleet.fleet import Fleet
from controller.fleet.options import FleetOptions, RobotSpec
from controller.robot.linkconfig import STREAM_PERIOD_S
from controller.runtime.clock import ScaledClock
from controller.runtime.store import Store
from controller.sim.launch import start_world, stop_world

if TYPE_CHECKING:
    from controller.web.server import Dashboard

_BAR = 30
# Wall seconds of scheduling jitter the watchdogs tolerate in a sim run: two processes on a
# loaded 2-core laptop are descheduled for tens of milliseconds (0.03 s gave 37 laser restarts
# in one run at load 6; 0.06 s still gave 2-4 stale episodes per robot at --speed 6, each a
# stop, a back-off and a restart, and every link of the fleet at once when a third busy process
# shared the cores).  Only the simulation is this lenient: a real robot's watchdog keeps its
# three stream periods, and cliffs and bumps act on every frame whatever the watchdog says.
JITTER_S = 0.1


def configure(parser: argparse.ArgumentParser) -> None:
    from controller.sim.worldfile import DEFAULT_WORLD

    parser.add_argument("--robots", type=int, default=3, help="number of robots (1..32)")
    parser.add_argument("--world", type=Path, default=DEFAULT_WORLD, help="world JSON file")
    # 7, not more: the world and the controller need ~0.19 CPU-s per simulated second (0.22
    # before the localizer's fast path), so at 7x they use ~1.35 of a 2-core laptop's cores.
    # At 10x it was saturated (measured: links stale, 70-180 ms scan matches, 0.4-1.9 m
    # localization error); at 7x three runs took 135-160 wall s, localized to 2-10 cm, and no
    # link went stale.
    parser.add_argument(
        "--speed", type=float, default=7.0, help="simulated s per wall s (default 7)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="run directory (runs/<time>)")
    parser.add_argument(
        "--survey-passes", type=int, default=2, help="passes over each share for dirt readings"
    )
    parser.add_argument(
        "--explore-max", type=float, default=900.0, help="time box of the mapping survey (sim s)"
    )
    parser.add_argument(
        "--night",
        type=float,
        default=None,
        help="seconds of dirt that fall between survey passes and before the clean, skipped "
        "at once (default: the world's dirt cycle; 0 = passes back to back, clean at once)",
    )
    parser.add_argument(
        "--no-keepout",
        action="store_true",
        help="do not mark the world's drop-offs as no-go zones (robots will find the pit)",
    )
    parser.add_argument(
        "--wall-follow",
        action="store_true",
        help="drive wall stretches on the wall signal and light bumpers (wall_follow in the "
        "fleet config; docs/physics.md §5), not on the map's points",
    )
    parser.add_argument("--timeout", type=float, default=1800.0, help="wall-clock limit (s)")
    parser.add_argument(
        "--no-dashboard",
        action="store_true",
        help="serve no web dashboard (default: one on loopback)",
    )
    parser.add_argument(
        "--dashboard-port",
        type=int,
        default=None,
        help="the dashboard's port (default 8780, or a free one when that is taken)",
    )
    parser.add_argument(
        "--record-scan-hz",
        type=float,
        default=2.0,
        help="laser scans per robot per second kept in the run's recording.mcap (0: every "
        "scan; odometry and poses are kept at every scan)",
    )
    parser.add_argument(
        "--socket",
        type=Path,
        default=None,
        help="the control socket for `cleanfleet console --socket` (default: RUNDIR/control.sock)",
    )


def _check(args: argparse.Namespace) -> None:
    if not 1 <= args.robots <= 32:
        raise SystemExit(f"--robots must be in 1..32, got {args.robots}")
    if not (math.isfinite(args.speed) and 0 < args.speed <= 200):
        raise SystemExit(f"--speed must be in (0, 200], got {args.speed}")
    if not 1 <= args.survey_passes <= 20:
        raise SystemExit(f"--survey-passes must be in 1..20, got {args.survey_passes}")
    if not args.world.is_file():
        raise SystemExit(f"--world: no such file {args.world}")
    # Every robot of a fleet has its dock (the config requires one per robot): a robot the
    # world starts on free floor would have nowhere to go home to.
    from controller.sim.worldfile import dock_count

    try:
        docks = dock_count(args.world)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"--world: cannot read {args.world}: {exc}") from None
    if args.robots > docks:
        raise SystemExit(
            f"--robots must be in 1..{docks} for {args.world.name} (one dock per robot, "
            f"it has {docks}), got {args.robots}"
        )
    if args.night is not None and not (math.isfinite(args.night) and 0 <= args.night <= 86_400):
        raise SystemExit(f"--night must be in [0, 86400] s, got {args.night}")
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise SystemExit(f"--timeout must be > 0 s, got {args.timeout}")
    if not (math.isfinite(args.record_scan_hz) and 0 <= args.record_scan_hz <= 100):
        raise SystemExit(f"--record-scan-hz must be in [0, 100], got {args.record_scan_hz}")
    if args.dashboard_port is not None and not 0 <= args.dashboard_port <= 65535:
        raise SystemExit(f"--dashboard-port must be in 0..65535, got {args.dashboard_port}")


def socket_path(args: argparse.Namespace, out: Path) -> Path:
    """Where the control socket goes: ``--socket``, else the run directory's ``control.sock``,
    else (a run directory too deep for a Unix socket's 107 bytes) one in the temp directory."""
    if args.socket is not None:
        return Path(args.socket).absolute()
    path = (out / "control.sock").absolute()
    if len(os.fsencode(str(path))) <= SUN_PATH_MAX:
        return path
    return Path(tempfile.gettempdir()) / f"cleanfleet-sim-{os.getpid()}.sock"


# --- the world subprocess --------------------------------------------------------------------


def world_night(args: argparse.Namespace) -> float:
    """Seconds of dirt per night: ``--night``, else the world file's dirt cycle."""
    if args.night is not None:
        return float(args.night)
    spec = json.loads(args.world.read_text())
    return float(spec.get("dirt", {}).get("cycle_s", 0.0))


async def night_in_world(
    proc: subprocess.Popen[bytes], clock: ScaledClock, seconds: float, timeout_s: float = 30.0
) -> None:
    """Let ``seconds`` of dirt fall in the world at once, and move the controller's calendar
    time on by as much: the night between two cleanings, without waiting it out."""
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write((json.dumps({"cmd": "night", "seconds": seconds}) + "\n").encode())
    proc.stdin.flush()
    line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), timeout_s)
    reply = json.loads(line) if line else {"ok": False, "error": "sim-world closed its stdout"}
    if not reply.get("ok"):
        raise RuntimeError(f"sim-world refused the night: {reply.get('error')}")
    clock.skip_wall(seconds)


# --- progress on the terminal ----------------------------------------------------------------


class Progress:
    """Per robot state, battery and cells; a mission bar.  Redrawn in place on a TTY, plain
    lines every few seconds otherwise."""

    def __init__(self, fleet: Fleet, stream: IO[str]) -> None:
        from controller.web.progress import PhaseMeter

        self.fleet = fleet
        self.meter = PhaseMeter(fleet)  # each phase's own work: frontiers, survey cells, ...
        self.stream = stream
        self.tty = stream.isatty()
        self._drawn = 0
        self._last_plain = -math.inf
        self._last_phase = ""

    def lines(self) -> list[str]:
        f = self.fleet
        p = self.meter.measure()
        phase = "starting" if f.mission is None else p.phase
        if p.fraction is not None:
            filled = round(p.fraction * _BAR)
            bar = "#" * filled + "-" * (_BAR - filled)
        else:  # no total known ahead (a frontier search), or a phase with no work to count
            bar = "?" * _BAR if p.unit else "-" * _BAR
        out = [f"t={f.clock.now():7.1f} s  phase {phase:<12} [{bar}] {p.text()}".rstrip()]
        for u in f.units.values():
            latest = u.agent.supervisor.latest
            batt = (
                "  ?"
                if latest is None or latest.battery_frac is None
                else (f"{100 * latest.battery_frac:3.0f}")
            )
            extra = f"  FAILED: {u.failed}" if u.failed else ""
            out.append(
                f"  {u.name:<6} {u.state.value:<10} battery {batt} %  "
                f"cells {len(u.agent.cells_done):4d}  link {u.agent.supervisor.state.value}"
                f"{extra}"
            )
        return out

    def draw(self, now_wall: float, force: bool = False) -> None:
        lines = self.lines()
        m = self.fleet.mission
        phase = m.phase if m is not None else ""
        if self.tty:
            if self._drawn:
                self.stream.write(f"\x1b[{self._drawn}F")
            for line in lines:
                self.stream.write("\x1b[2K" + line + "\n")
            self._drawn = len(lines)
        elif force or phase != self._last_phase or now_wall - self._last_plain >= 10.0:
            self.stream.write(" | ".join(x.strip() for x in lines) + "\n")
            self._last_plain = now_wall
        self._last_phase = phase
        self.stream.flush()


# --- the controller ------------------------------------------------------------------------


async def _truth_time(path: Path, timeout_s: float = 10.0) -> float | None:
    """The world's latest simulated time from its truth file (None if it wrote nothing)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        if path.exists():
            # On a thread: the truth file grows to megabytes, and the loop runs the robots.
            lines = (await asyncio.to_thread(path.read_text)).splitlines()
            for line in reversed(lines):
                with contextlib.suppress(json.JSONDecodeError):
                    return float(json.loads(line)["t"])
        await asyncio.sleep(0.05)  # wall time: waiting for another process's file
    return None


def sim_options(args: argparse.Namespace) -> FleetOptions:
    """The fleet's options for a simulated run of these command-line arguments."""
    from controller.sim.worldfile import keepout_of

    # The watchdogs count clock (simulated) seconds; at N x real time a few ms of wall-clock
    # jitter would look like a dead link, so they get JITTER_S of wall time at least.
    stale = max(3, math.ceil(JITTER_S * args.speed / STREAM_PERIOD_S))
    night = world_night(args)
    return FleetOptions(
        stale_periods=stale,
        laser_timeout_s=max(1.0, 10 * JITTER_S * args.speed),
        laser_scan_timeout_s=max(1.6, 10 * JITTER_S * args.speed),
        survey_passes=args.survey_passes,
        seed=args.seed,
        explore_max_s=args.explore_max,
        survey_interval_s=night,
        wait_before_clean_s=night,
        keepout=() if args.no_keepout else keepout_of(args.world),
        wall_follow=args.wall_follow,
    )


async def _control(
    args: argparse.Namespace, world: dict[str, Any], out: Path, proc: subprocess.Popen[bytes]
) -> dict[str, Any]:
    from controller.eval.replay import TRUTH_TOPIC, read_recording
    from controller.eval.runreport import write_run_dir
    from controller.eval.truthscore import read_truth

    clock = ScaledClock(args.speed)
    specs = [RobotSpec(r["name"], r["oi"], r["laser"], tuple(r["dock"])) for r in world["robots"]]
    night = world_night(args)
    options = sim_options(args)
    store = Store(out / "state")
    control: ControlServer | None = None
    dashboard: Dashboard | None = None

    def publish(event: dict[str, Any]) -> None:
        if control is not None:
            control.publish(event)
        if dashboard is not None:
            dashboard.publish(event)

    fleet = Fleet(specs, store, clock=clock, options=options, publish=publish)
    from controller.eval.recording import FILE_NAME, Recording

    # The mission's scans, odometry and poses as they come (an MCAP file that Foxglove
    # opens); the matched poses, truth, dirt, map and plan are added at the end.
    recording = Recording(out / FILE_NAME, fleet, scan_hz=args.record_scan_hz)
    recording.attach()

    async def handler(method: str, params: dict[str, Any]) -> Any:
        return await command(fleet, method, params)

    control = ControlServer(handler, socket_path(args, out))
    await control.start()
    print(
        f"control socket: {control.socket_path}  (cleanfleet console --socket {control.socket_path})"
    )
    if not args.no_dashboard:
        from controller.runtime.config import DashboardConfig
        from controller.web.server import Dashboard

        # Its history lists the run directories beside this one (`runs/` by default).
        dash = Dashboard(fleet, DashboardConfig(port=args.dashboard_port), runs_dir=out.parent)
        try:
            print(f"dashboard: {await dash.start()}")
        except BaseException:
            await control.close()  # no robot was moved: nothing else to undo but the store
            await store.aclose()
            raise
        dashboard = dash

    async def skip(seconds: float) -> None:
        await night_in_world(proc, clock, seconds)

    fleet.skip_time = skip
    progress = Progress(fleet, sys.stdout)
    truth_path = Path(world["truth"])
    wall0 = time.perf_counter()
    fleet_task = asyncio.create_task(fleet.run(), name="fleet")
    loop = asyncio.get_running_loop()
    main = asyncio.current_task()
    assert main is not None
    loop.add_signal_handler(signal.SIGTERM, main.cancel)
    summary: dict[str, Any] | None = None
    offset: float | None = None
    try:
        await fleet.started()
        t_sim = await _truth_time(truth_path)
        if t_sim is not None:
            offset = t_sim - clock.now()
        mission = start_mission(fleet)
        mission_task = fleet.mission_task
        assert mission_task is not None
        deadline = wall0 + args.timeout
        # Until the last mission ends: an operator's `dock` (console, dashboard) replaces the
        # mission with a dock mission, and the run goes on until that one has them home.
        while fleet.mission_running():
            progress.draw(time.perf_counter())
            if time.perf_counter() > deadline:
                fleet.cancel_mission()
                break
            await clock.sleep(0.5 * args.speed)  # half a wall second
        progress.draw(time.perf_counter(), force=True)
        with contextlib.suppress(asyncio.CancelledError):
            summary = await mission_task
    except BaseException:
        # No report follows: close the recording with what it has, a valid file (the truth
        # file stays beside it).
        truth = read_truth(truth_path) if truth_path.exists() else []
        await recording.finish(None, truth=truth, clock_offset=offset)
        raise
    finally:
        # Safe exit first: Drive 0, Start (Passive), Stop on every robot, store flushed.
        await fleet.shutdown()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await asyncio.wait_for(fleet_task, 5.0)
        loop.remove_signal_handler(signal.SIGTERM)
        if dashboard is not None:
            await dashboard.close()
        await control.close()
    wall = time.perf_counter() - wall0
    truth = read_truth(truth_path) if truth_path.exists() else []
    since = recording.wall_of(mission.started_t)
    rec = await recording.finish(
        mission,
        truth=truth,
        clock_offset=offset,
        dirt=await store.dirt_history(since=since),
    )
    # The report's truth is the recording's: read back, it is what the pictures, the CSV
    # and the scores are made from; the side file was only the way here.
    record = await asyncio.to_thread(read_recording, out / FILE_NAME)
    if record.messages.get(TRUTH_TOPIC, 0) == len(truth):
        truth_path.unlink(missing_ok=True)
    report = write_run_dir(
        out,
        fleet,
        mission,
        record=record,
        wall_s=wall,
        extra={
            "speed": args.speed,
            "seed": args.seed,
            "world": str(args.world),
            "survey_passes": args.survey_passes,
            "night_s": night,
            "summary": summary,
        },
    )
    report["recording"] = rec.as_dict()
    report["files"].append(FILE_NAME)
    if fleet.occupancy is not None:
        from controller.eval.truthscore import map_error
        from controller.sim.worldfile import load_world

        # The map against the world it was made of: a map off the world is every robot's
        # error.  Turned about the dock of the robot that mapped (where the map starts).
        occ, res, origin = fleet.occupancy
        mapper = (mission.stats.mapping or {}).get("robot")
        pivot = fleet.units[mapper].spec.dock if mapper in fleet.units else specs[0].dock
        report["map_error"] = map_error(occ, res, origin, load_world(args.world)[0], pivot)
    await store.aclose()
    fleet.executor.shutdown(wait=True)
    return report


def run(args: argparse.Namespace) -> int:
    from controller.runtime.logsetup import configure_logging

    _check(args)
    out: Path = args.out or Path("runs") / dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    log = (out / "controller.log").open("w")
    configure_logging("info", stream=log, json=True)
    world_log = (out / "sim-world.log").open("w")
    truth = out / "truth.jsonl"
    print(
        f"cleanfleet sim: {args.robots} robots, world {args.world.name}, speed {args.speed}x, "
        f"seed {args.seed} -> {out}"
    )
    proc, world = start_world(args, truth, world_log)
    print("world: " + ", ".join(f"{r['name']} {r['oi']}" for r in world["robots"]))
    try:
        report = asyncio.run(_control(args, world, out, proc))
    except KeyboardInterrupt:
        print("interrupted: robots stopped, world stopped", file=sys.stderr)
        return 130
    except asyncio.CancelledError:  # SIGTERM
        print("terminated: robots stopped, world stopped", file=sys.stderr)
        return 143
    except OSError as e:  # the control socket or the dashboard's port: before any robot moved
        from controller.app.control import ControlSocketError
        from controller.web.server import DashboardError

        if not isinstance(e, ControlSocketError | DashboardError):
            raise
        print(f"cleanfleet sim: {e.strerror or e}", file=sys.stderr)
        return 2
    finally:
        stop_world(proc)
        world_log.close()
        log.close()
    # CPU of both processes: what decides how fast a run can go on this machine.
    me = resource.getrusage(resource.RUSAGE_SELF)
    world_ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    report["cpu_s"] = {
        "controller": round(me.ru_utime + me.ru_stime, 1),
        "world": round(world_ru.ru_utime + world_ru.ru_stime, 1),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    parts = []
    for r in report["robots"]:
        rmse = r["localization_rmse_m"]
        loc = "-" if rmse is None else f"{100 * rmse:.1f} cm"
        parts.append(
            f"{r['name']} {r['final_state']} battery {r['battery_used_pct'] or 0:.1f} % loc {loc}"
        )
    robots = ", ".join(parts)
    frac = report["dirt_remaining_frac"]
    obstructed = (report.get("summary") or {}).get("obstructed_cells") or []
    if obstructed:
        # Out of the coverage figure, so said out loud: cells the robots bumped at, centre
        # included, round after round (an obstacle the map does not show).
        print(f"obstructed cells, left out of coverage: {obstructed}")
    print(
        f"done: {report['status']} in {report['duration_s']:.0f} sim s ({report['wall_s']:.0f} "
        f"wall s), coverage {100 * report['coverage']:.1f} %, dirt remaining "
        f"{'-' if frac is None else f'{100 * frac:.1f} %'} of the cleanable floor; {robots}"
    )
    cpu = report["cpu_s"]
    print(
        f"cpu: controller {cpu['controller']:.0f} s, world {cpu['world']:.0f} s "
        f"({(cpu['controller'] + cpu['world']) / max(report['duration_s'], 1e-9):.3f} CPU-s per "
        "simulated s)"
    )
    merr: dict[str, Any] = report.get("map_error") or {}
    if "mean_m" in merr:
        fit = merr["rigid_fit"]
        print(
            f"map: its walls lie {100 * merr['mean_m']:.1f} cm from the world's on average, "
            f"{100 * merr['over_10cm_frac']:.1f} % of them more than 10 cm off; turned "
            f"{fit['rotation_deg']:+.2f} deg as a whole, {100 * fit['mean_after_m']:.1f} cm "
            "once turned back"
        )
    print(f"run directory: {out}")
    return 0 if report["status"] == "done" and report["coverage"] >= 1.0 else 1
