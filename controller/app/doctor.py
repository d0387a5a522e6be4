"""Runs the bring-up checks (`cleanfleet doctor`) over a fleet's robots one by one, after
making sure the fleet's service is not running, and sums them up as an exit code or JSON.

Each robot gets the OI checks of :mod:`controller.app.doctor_oi` (port, FTDI latency timer,
firmware, stream period, OI modes, battery, sensors, dock, and with ``move`` a 2 cm motion
check) and the laser checks of :mod:`controller.app.doctor_laser` (port, SCIP VV/PP/II, scan
rate).  Robots are checked one after the other, not at once, so one robot's traffic never
disturbs another's timing measurement.  Nothing moves unless ``move`` is set, and nothing
reboots unless ``reset`` is set; every robot is left with Drive 0, Passive, then Stop, also
when a check fails or the run is cancelled (docs/design.md §7).
"""

from __future__ import annotations

import contextlib
import json
import socket
from collections.abc import Iterable, Sequence

from controller.app.doctor_checks import CheckResult, DoctorOptions, Report, Status
from controller.app.doctor_laser import check_laser
from controller.app.doctor_oi import check_oi
from controller.runtime.config import ConfigError, FleetConfig, RobotConfig


class ServiceRunning(RuntimeError):
    """The fleet's service is running: the doctor must not share its ports."""


def check_service_stopped(cfg: FleetConfig, timeout_s: float = 0.5) -> None:
    """Raise :class:`ServiceRunning` when the fleet's control socket answers.

    Two processes on one serial port steal each other's bytes, and the mode check would put a
    robot the service is driving into Passive.  A socket file nobody serves (a crashed
    service) is no obstacle.
    """
    path = cfg.control_socket
    with contextlib.closing(socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(str(path))
        except OSError:
            return
    raise ServiceRunning(
        f"the service of fleet {cfg.name!r} is running (its control socket {path} answers): "
        f"stop it first (systemctl stop cleanfleet@{cfg.name}); it and the doctor cannot share "
        "the robots' ports"
    )


def select_robots(cfg: FleetConfig, names: Sequence[str]) -> list[RobotConfig]:
    """The robots to check: those named (in config order), or every enabled one.

    A name not in the config is a config error, phrased like every other one.
    """
    if not names:
        return [r for r in cfg.robots if r.enabled]
    known = {r.name for r in cfg.robots}
    for n in names:
        if n not in known:
            have = ", ".join(sorted(known)) or "none"
            raise ConfigError(cfg.source, "robots", f"no robot named {n!r} (have: {have})")
    wanted = set(names)
    return [r for r in cfg.robots if r.name in wanted]


async def check_robot(
    robot: RobotConfig, options: DoctorOptions, report: Report | None = None
) -> list[CheckResult]:
    """Every check of one robot, OI first, then its laser; never raises for a robot's fault."""
    out: list[CheckResult] = []

    def emit(r: CheckResult) -> None:
        out.append(r)
        if report is not None:
            report(r)

    await check_oi(robot, options, emit)
    await check_laser(robot, options, emit)
    return out


async def check_fleet(
    robots: Iterable[RobotConfig], options: DoctorOptions, report: Report | None = None
) -> list[CheckResult]:
    """Every robot's checks, one robot after the other."""
    out: list[CheckResult] = []
    for robot in robots:
        out += await check_robot(robot, options, report)
    return out


def exit_code(results: Iterable[CheckResult]) -> int:
    """0 when no check failed (warnings and skips included), 1 when any did."""
    return 1 if any(r.status is Status.FAIL for r in results) else 0


def to_json(results: Iterable[CheckResult]) -> str:
    return json.dumps([r.as_json() for r in results], indent=2)
