"""Runs the bring-up checks of one robot's Hokuyo laser: the port, SCIP 2.0 VV, PP and II,
and the scan rate measured against the rate PP promises.

The sensor is driven by the service's own client (:class:`controller.lidar.link.LaserClient`,
the driver recipe of docs/scip-notes.md §10: QT, RS, VV, PP, BM, MD); II is asked once the
stream runs, as the sensor answers it at any time.  The laser is switched off (QT) and its
port closed at the end, whatever happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

import numpy as np

from controller.app.doctor_checks import (
    Check,
    CheckResult,
    DoctorOptions,
    Emit,
    PortFailure,
    Report,
    Status,
    Value,
    open_port,
)
from controller.lidar.link import LaserClient, LaserError
from controller.lidar.scip_host import StatusInfo
from controller.runtime.clock import LoopClock
from controller.runtime.config import RobotConfig
from oi.link import LinkError

#: A scan rate this far from PP's is a warning, twice as far a failure.
RATE_TOLERANCE = 0.15
_LATER = (Check.LASER_VV, Check.LASER_PP, Check.LASER_II, Check.LASER_STREAM)


class _ProbeClient(LaserClient):
    """The service's client plus the one request it never makes: II."""

    async def status_info(self) -> StatusInfo | None:
        reply = await self._request(self.protocol.request_status())
        return reply if isinstance(reply, StatusInfo) else None


async def check_laser(robot: RobotConfig, options: DoctorOptions, report: Report) -> None:
    """The laser checks of ``robot``, each result handed to ``report`` as soon as it is known."""

    def result(check: Check, status: Status, summary: str, fix: str = "", **values: Value) -> None:
        report(CheckResult(robot.name, check, status, summary, fix, dict(values)))

    if robot.laser is None:
        result(Check.LASER_PORT, Status.SKIP, "no laser in the config (robots[].laser)")
        return
    url = robot.laser
    opened = await open_port(url, 115200, options.open_timeout_s)
    if isinstance(opened, PortFailure):
        result(Check.LASER_PORT, Status.FAIL, f"laser port {opened.summary}", opened.fix)
        for c in _LATER:
            result(c, Status.SKIP, "not checked: the laser port did not open")
        return
    result(Check.LASER_PORT, Status.PASS, f"laser port {url} opened")
    client = _ProbeClient(opened, LoopClock(), timeout=options.reply_timeout_s)
    try:
        await _identify(client, url, options, result)
    finally:
        with contextlib.suppress(LaserError, LinkError, OSError, TimeoutError):
            await asyncio.shield(_shutdown(client))


async def _shutdown(client: LaserClient) -> None:
    await client.stop()
    await client.link.aclose()


async def _identify(client: _ProbeClient, url: str, options: DoctorOptions, result: Emit) -> None:
    try:
        await client.start()
    except (LaserError, TimeoutError, LinkError, OSError) as exc:
        _start_failed(client, url, exc, options, result)
        return
    version, params = client.version, client.parameters
    assert version is not None and params is not None
    v = version.fields
    result(
        Check.LASER_VV,
        Status.PASS,
        f"{v.get('VEND', '?')} {v.get('PROD', '?')}, firmware {v.get('FIRM', '?')}, "
        f"protocol {v.get('PROT', '?')}, serial {v.get('SERI', '?')}",
        **{k.lower(): val for k, val in v.items()},
    )
    rate = params.scan_rpm / 60.0 / (client.scan_interval + 1)
    result(
        Check.LASER_PP,
        Status.PASS,
        f"{params.model}: {params.dmin_mm}..{params.dmax_mm} mm, steps {params.amin}.."
        f"{params.amax} of {params.ares}, front {params.afrt}, {params.scan_rpm} rpm",
        model=params.model,
        scan_rpm=params.scan_rpm,
    )
    try:
        info = await client.status_info()
    except (TimeoutError, LaserError) as exc:
        info = None
        why = str(exc) or "no reply"
    else:
        why = "the reply was not an II reply"
    if info is None:
        result(
            Check.LASER_II,
            Status.FAIL,
            f"II (state) not answered: {why}",
            "a sensor that answers VV and PP but not II runs old firmware: update it or "
            "replace the sensor",
        )
    else:
        f = info.fields
        result(
            Check.LASER_II,
            Status.PASS,
            f"laser {f.get('LASR', '?')}, motor {f.get('SCSP', '?')}, {f.get('STAT', '?')}",
            **{k.lower(): val for k, val in f.items()},
        )
    await _rate(client, rate, options, result)


def _start_failed(
    client: LaserClient, url: str, exc: BaseException, options: DoctorOptions, result: Emit
) -> None:
    why = str(exc) or type(exc).__name__
    rest: tuple[Check, ...]
    if client.version is None:
        result(
            Check.LASER_VV,
            Status.FAIL,
            f"laser {url}: {why}",
            "is the laser powered (its green light on), on this port (a URG-04LX is a "
            "/dev/ttyACM device, not the robot's ttyUSB), and a SCIP 2.0 Hokuyo?",
            resyncs=client.resyncs,
        )
        rest = _LATER[1:]
    elif client.parameters is None:
        result(Check.LASER_VV, Status.PASS, "answered VV")
        result(Check.LASER_PP, Status.FAIL, f"PP failed: {why}", "power-cycle the laser")
        rest = _LATER[2:]
    else:
        result(Check.LASER_VV, Status.PASS, "answered VV")
        result(Check.LASER_PP, Status.PASS, "answered PP")
        result(
            Check.LASER_STREAM,
            Status.FAIL,
            f"the laser did not start its stream (BM/MD): {why}",
            "a laser that will not switch on is faulty or too cold/hot; power-cycle it",
        )
        rest = (Check.LASER_II,)
    for c in rest:
        result(c, Status.SKIP, "not checked: the laser did not get that far")


async def _rate(
    client: LaserClient, expected_hz: float, options: DoctorOptions, result: Emit
) -> None:
    loop = asyncio.get_running_loop()
    times: list[float] = []
    valid = total = 0
    try:
        async with asyncio.timeout(options.measure_s + client.scan_timeout):
            async for scan in client.scans():
                times.append(loop.time())
                valid += int(np.isfinite(scan.ranges).sum())
                total += scan.ranges.size
                if times[-1] - times[0] >= options.measure_s:
                    break
    except (TimeoutError, LaserError, LinkError, OSError) as exc:
        if len(times) < 2:
            result(
                Check.LASER_STREAM,
                Status.FAIL,
                f"{len(times)} scans, then none for {client.scan_timeout:g} s ({exc})",
                "the laser stopped streaming: check its USB cable and power",
                scans=len(times),
            )
            return
    n = len(times)
    if n < 2:
        result(
            Check.LASER_STREAM,
            Status.FAIL,
            f"{n} scans in {options.measure_s:g} s",
            "the laser does not stream: check its cable and power",
            scans=n,
        )
        return
    hz = (n - 1) / (times[-1] - times[0])
    share = valid / total if total else 0.0
    values: dict[str, Value] = {
        "scans": n,
        "rate_hz": hz,
        "expected_hz": expected_hz,
        "valid_share": share,
        "checksum_errors": client.checksum_errors,
        "resyncs": client.resyncs,
    }
    text = (
        f"{n} scans at {hz:.1f}/s (PP promises {expected_hz:.1f}/s), {share:.0%} of beams "
        f"valid, {client.checksum_errors} bad checksums, {client.resyncs} resyncs"
    )
    off = abs(hz / expected_hz - 1.0) if expected_hz > 0 else math.inf
    if off > 2 * RATE_TOLERANCE:
        result(
            Check.LASER_STREAM,
            Status.FAIL,
            text,
            "the scans do not arrive at the sensor's rate: a slow USB hub or bridge, or a "
            "busy host; localization pairs scans with odometry by time",
            **values,
        )
    elif off > RATE_TOLERANCE or client.checksum_errors or client.resyncs:
        result(
            Check.LASER_STREAM,
            Status.WARN,
            text,
            "scans are lost or late: check the cable and the host's load",
            **values,
        )
    elif valid == 0:
        result(
            Check.LASER_STREAM,
            Status.WARN,
            text,
            "every beam reports an error: is the window dirty or covered?",
            **values,
        )
    else:
        result(Check.LASER_STREAM, Status.PASS, text, **values)
