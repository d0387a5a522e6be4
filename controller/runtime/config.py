"""Reads the fleet configuration from a TOML file (stdlib tomllib) and validates it before any
robot is touched.

Every error names the file and the key (``fleet.toml: robots[1].oi: ...``) so a user can fix
it without reading code. ``config/fleet.example.toml`` documents every key; this module is
the single source of the defaults it shows.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import itertools
import math
import os
import re
import tomllib
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.robot.dirtdetect import DEFAULT_DIRT_DETECT, DirtDetectOptions

# cleanfleet's cleaning cell and tour speed (controller.fleet.options.FleetOptions takes them from here).
# Lanes one cell apart under the 0.30 m head: at 0.4 m cells and 0.25 m/s a quarter of the
# open floor lay between lanes; 0.3 m cells at 0.4 m/s pass over all of it in the same time.
# Measured on the experiment (docs/experiment.md), not chosen by eye.
DEFAULT_CELL_SIZE_M = 0.3
DEFAULT_CLEANING_SPEED_M_S = 0.4
# The dirt survey's own cells (controller.mission.surveygrid); None surveys on the cleaning
# grid.  Measured on the experiment's arm (c), three factory runs and the workshop
# (docs/results.md §3.4): 0.4 m survey cells under the 0.3 m clean took the two survey
# passes 19 % less time on average (-2 to -36 %), and the clean after them left the same
# dirt (-0.7 to +0.4 points) in 2 % less time and 3 % less battery.
DEFAULT_SURVEY_CELL_SIZE_M: float | None = 0.4
# Battery thresholds (percent of capacity), one source for the config file and FleetOptions.
DEFAULT_DOCK_BELOW_PCT = 20.0
DEFAULT_RESUME_ABOVE_PCT = 95.0
#: Worker processes for tracking scan matches (controller.fleet.matchpool); 0: threads.
DEFAULT_LOCALIZATION_PROCESSES = 2

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,31}$")
BAUDS = (115200, 19200)
#: pyserial's URL handlers (serial.urlhandler.protocol_*): ``SCHEME://...``; anything else
#: without ``://`` is a device path.
URL_SCHEMES = ("socket", "rfc2217", "loop", "spy", "alt", "hwgrep", "cp2110")
#: sun_path holds 108 bytes on Linux, one of them the terminating NUL.
SOCKET_PATH_MAX = 107
#: Keep-out coordinates are map metres; anything past this is a typo, not a building.
COORD_MAX_M = 10_000.0


class ConfigError(ValueError):
    """A config problem, already phrased as ``FILE: KEY: what is wrong``."""

    def __init__(self, path: str | Path, key: str, message: str) -> None:
        self.path = str(path)
        self.key = key
        self.message = message
        super().__init__(f"{path}: {key}: {message}")


@dataclass(frozen=True)
class RobotConfig:
    """One robot: name, OI and laser URLs, its dock in the map frame (the fleet's RobotSpec)."""

    name: str
    oi: str  # pyserial URL: /dev/serial/by-id/..., socket://host:port, a pty path
    laser: str | None
    dock: tuple[float, float, float]  # x m, y m, heading rad, in the map frame
    baud: int = 115200
    enabled: bool = True


@dataclass(frozen=True)
class KeepoutRect:
    """A no-go rectangle in map metres (``[[keepout]]`` with x0, y0, x1, y1; x0 < x1, y0 < y1)."""

    x0: float
    y0: float
    x1: float
    y1: float
    name: str | None = None

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax)."""
        return (self.x0, self.y0, self.x1, self.y1)


@dataclass(frozen=True)
class KeepoutPolygon:
    """A no-go polygon in map metres (``[[keepout]]`` with ``points = [[x, y], ...]``)."""

    points: tuple[tuple[float, float], ...]
    name: str | None = None

    def bounds(self) -> tuple[float, float, float, float]:
        """The bounding rectangle (xmin, ymin, xmax, ymax): all of the polygon and more."""
        xs = [p[0] for p in self.points]
        ys = [p[1] for p in self.points]
        return (min(xs), min(ys), max(xs), max(ys))


Keepout = KeepoutRect | KeepoutPolygon


@dataclass(frozen=True)
class MotionConfig:
    cleaning_speed_m_s: float = DEFAULT_CLEANING_SPEED_M_S
    max_speed_m_s: float = 0.5
    max_accel_m_s2: float = 0.5


@dataclass(frozen=True)
class BatteryConfig:
    dock_below_pct: float = DEFAULT_DOCK_BELOW_PCT
    resume_above_pct: float = DEFAULT_RESUME_ABOVE_PCT


@dataclass(frozen=True)
class DwellConfig:
    edges: tuple[float, ...] = (13, 27, 40, 52, 65)
    seconds: tuple[float, ...] = (0, 1, 1.5, 2, 2.5, 3)


#: The dashboard's port when the config names none (``cleanfleet run`` and ``cleanfleet sim``
#: fall back to a free port when it is taken; a port the config names is used or fails).
DEFAULT_DASHBOARD_PORT = 8780
#: A token shorter than this is a password, not a secret: refused.
DASHBOARD_TOKEN_MIN = 16


def is_loopback(host: str) -> bool:
    """True when ``host`` (a name or an address) can only be reached from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve to anything


@dataclass(frozen=True)
class DashboardConfig:
    """The ``[dashboard]`` section: where the web dashboard listens and its token.

    Beyond loopback a token is required (the config is refused without one), and every
    request must carry it; on loopback a token, when set, is required as well."""

    enabled: bool = True
    host: str = "127.0.0.1"
    #: None: DEFAULT_DASHBOARD_PORT, or a free port when that one is taken.
    port: int | None = None
    token: str | None = field(default=None, repr=False)

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)


@dataclass(frozen=True)
class FleetConfig:
    name: str
    robots: tuple[RobotConfig, ...]
    state_dir: Path
    control_socket: Path
    map: Path | None = None
    cell_size_m: float = DEFAULT_CELL_SIZE_M
    #: The dirt survey's cells; None: the cleaning grid's (controller.mission.surveygrid).
    survey_cell_size_m: float | None = DEFAULT_SURVEY_CELL_SIZE_M
    #: Strip cells driven again through their centre after the edge pass; 0: never.
    strip_again_m: float = 0.0
    wall_follow: bool = False  # edge stretches on the wall signal (controller.motion.wallfollow)
    localization_processes: int = DEFAULT_LOCALIZATION_PROCESSES
    tcp_control: tuple[str, int] | None = None
    log_level: str = "info"
    motion: MotionConfig = field(default_factory=MotionConfig)
    battery: BatteryConfig = field(default_factory=BatteryConfig)
    dwell: DwellConfig = field(default_factory=DwellConfig)
    dirt_detect: DirtDetectOptions = DEFAULT_DIRT_DETECT  # [dirt_detect], the closed loop
    keepout: tuple[Keepout, ...] = ()
    dashboard: DashboardConfig = field(default_factory=DashboardConfig)
    source: str = "<memory>"


_TOP_KEYS = {"fleet", "robots", "motion", "battery", "dwell", "dirt_detect", "keepout", "dashboard"}
_DASHBOARD_KEYS = {"enabled", "host", "port", "token", "token_file"}
_FLEET_KEYS = {
    "name",
    "state_dir",
    "control_socket",
    "map",
    "cell_size_m",
    "survey_cell_size_m",
    "strip_again_m",
    "wall_follow",
    "localization_processes",
    "tcp_control",
    "log_level",
}
_ROBOT_KEYS = {"name", "oi", "laser", "dock", "baud", "enabled"}
_KEEPOUT_KEYS = {"name", "x0", "y0", "x1", "y1", "points"}
_LOG_LEVELS = ("debug", "info", "warning", "error")


class _Checker:
    def __init__(self, path: str | Path) -> None:
        self.path = path

    def fail(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.path, key, message)

    def table(self, data: dict[str, Any], key: str, required: bool = False) -> dict[str, Any]:
        value = data.get(key.rsplit(".", 1)[-1])
        if value is None:
            if required:
                raise self.fail(key, "missing table")
            return {}
        if not isinstance(value, dict):
            raise self.fail(key, f"must be a table, got {type(value).__name__}")
        return value

    def unknown(self, data: dict[str, Any], allowed: set[str], prefix: str) -> None:
        for k in data:
            if k not in allowed:
                where = f"{prefix}.{k}" if prefix else k
                raise self.fail(where, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def string(self, data: dict[str, Any], key: str, full: str, default: str | None = None) -> str:
        if key not in data:
            if default is None:
                raise self.fail(full, "missing (a string is required)")
            return default
        value = data[key]
        if not isinstance(value, str) or not value.strip():
            raise self.fail(full, f"must be a non-empty string, got {value!r}")
        return value

    def number(
        self,
        data: dict[str, Any],
        key: str,
        full: str,
        default: float,
        lo: float,
        hi: float,
    ) -> float:
        value = data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(full, f"must be a number in {lo}..{hi}, got {value!r}")
        if not math.isfinite(value) or not lo <= value <= hi:
            raise self.fail(full, f"must be in {lo}..{hi}, got {value!r}")
        return float(value)

    def numbers(self, value: Any, full: str, n: int | None = None) -> tuple[float, ...]:
        if not isinstance(value, list) or (n is not None and len(value) != n):
            want = f"a list of {n} numbers" if n else "a list of numbers"
            raise self.fail(full, f"must be {want}, got {value!r}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise self.fail(f"{full}[{i}]", f"must be a finite number, got {v!r}")
            out.append(float(v))
        return tuple(out)


def url_problem(url: str) -> str | None:
    """Why ``url`` is not a serial URL pyserial opens (None when it is one).

    ``SCHEME://...`` for one of pyserial's handlers (:data:`URL_SCHEMES`), with a
    ``HOST:PORT`` for ``socket://`` and ``rfc2217://`` and a URL inside for ``spy://`` and
    ``alt://``; otherwise an absolute device path (``/dev/...``, a pty)."""
    if url != url.strip() or any(ch.isspace() or ord(ch) < 32 for ch in url):
        return f"must not contain spaces or control characters, got {url!r}"
    if "://" in url:
        scheme, _, rest = url.partition("://")
        if scheme.lower() not in URL_SCHEMES:
            return (
                f"unknown scheme {scheme!r} in {url!r} (pyserial opens a device path or "
                f"{', '.join(s + '://' for s in URL_SCHEMES)})"
            )
        scheme = scheme.lower()
        if scheme in ("socket", "rfc2217"):
            try:
                parts = urllib.parse.urlsplit(url)
                port = parts.port
            except ValueError:
                port = None
                parts = None
            if parts is None or not parts.hostname or port is None or not 1 <= port <= 65535:
                return f"must be {scheme}://HOST:PORT with a port in 1..65535, got {url!r}"
            if parts.path not in ("", "/"):
                return f"{scheme}:// takes HOST:PORT and no path, got {url!r}"
        elif scheme in ("spy", "alt"):
            inner = rest.split("?", 1)[0]
            why = url_problem(inner) if inner else "is empty"
            if why is not None:
                return f"{scheme}:// wraps a port URL, which {why}"
        elif scheme == "hwgrep":
            pattern = rest.split("&", 1)[0]
            if not pattern:
                return f"hwgrep:// needs a pattern, got {url!r}"
            try:
                re.compile(pattern)
            except re.error as e:
                return f"hwgrep:// pattern {pattern!r} is not a regular expression: {e}"
        elif scheme == "cp2110" and not rest:
            return f"cp2110:// needs a HID device path, got {url!r}"
        return None
    if not url.startswith("/"):
        return (
            f"must be an absolute device path (/dev/...) or SCHEME://... "
            f"({', '.join(URL_SCHEMES)}), got {url!r}"
        )
    return None


def _url_identity(url: str) -> str:
    """What makes two URLs one port: the resolved device path, or the lower-cased URL."""
    if "://" not in url:
        return os.path.realpath(url)
    scheme, _, rest = url.partition("://")
    return f"{scheme.lower()}://{rest.split('?', 1)[0].lower()}"


def _path_problems(
    c: _Checker, state_dir: Path, control_socket: Path, map_path: Path | None
) -> None:
    if state_dir.exists() and not state_dir.is_dir():
        raise c.fail("fleet.state_dir", f"{state_dir} exists and is not a directory")
    n = len(os.fsencode(str(control_socket)))
    if n > SOCKET_PATH_MAX:
        raise c.fail(
            "fleet.control_socket",
            f"{n} bytes long; a Unix socket path holds at most {SOCKET_PATH_MAX}",
        )
    parent = control_socket.parent
    if parent.exists() and not parent.is_dir():
        raise c.fail("fleet.control_socket", f"{parent} exists and is not a directory")
    if control_socket.exists() and control_socket.is_dir():
        raise c.fail("fleet.control_socket", f"{control_socket} is a directory")
    if map_path is not None:
        if not map_path.exists():
            raise c.fail("fleet.map", f"no such file: {map_path}")
        if not map_path.is_file():
            raise c.fail("fleet.map", f"{map_path} is not a file")


def _keepouts(c: _Checker, raw: Any) -> tuple[Keepout, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise c.fail("keepout", "must be an array of tables ([[keepout]])")
    out: list[Keepout] = []
    for i, k in enumerate(raw):
        key = f"keepout[{i}]"
        if not isinstance(k, dict):
            raise c.fail(key, f"must be a table, got {type(k).__name__}")
        c.unknown(k, _KEEPOUT_KEYS, key)
        name = c.string(k, "name", f"{key}.name") if "name" in k else None
        corners = [x for x in ("x0", "y0", "x1", "y1") if x in k]
        if "points" in k:
            if corners:
                raise c.fail(f"{key}.{corners[0]}", "a keep-out is a rectangle or points, not both")
            pts_raw = k["points"]
            if not isinstance(pts_raw, list) or len(pts_raw) < 3:
                raise c.fail(
                    f"{key}.points", f"must be a list of 3 or more [x, y], got {pts_raw!r}"
                )
            pts = []
            for j, p in enumerate(pts_raw):
                xy = c.numbers(p, f"{key}.points[{j}]", 2)
                for v in xy:
                    if abs(v) > COORD_MAX_M:
                        raise c.fail(f"{key}.points[{j}]", f"must be within ±{COORD_MAX_M:g} m")
                pts.append((xy[0], xy[1]))
            area2 = sum(
                a[0] * b[1] - b[0] * a[1] for a, b in zip(pts, pts[1:] + pts[:1], strict=True)
            )
            if abs(area2) < 1e-9:
                raise c.fail(f"{key}.points", "encloses no area")
            out.append(KeepoutPolygon(tuple(pts), name))
            continue
        for x in ("x0", "y0", "x1", "y1"):
            if x not in k:
                raise c.fail(
                    f"{key}.{x}", "missing (a keep-out is x0, y0, x1, y1 or points = [[x, y], ...])"
                )
        box = {q: c.number(k, q, f"{key}.{q}", 0.0, -COORD_MAX_M, COORD_MAX_M) for q in corners}
        if box["x1"] <= box["x0"]:
            raise c.fail(f"{key}.x1", f"must be greater than x0 ({box['x0']}), got {box['x1']}")
        if box["y1"] <= box["y0"]:
            raise c.fail(f"{key}.y1", f"must be greater than y0 ({box['y0']}), got {box['y1']}")
        out.append(KeepoutRect(box["x0"], box["y0"], box["x1"], box["y1"], name))
    return tuple(out)


def _dashboard(c: _Checker, raw: dict[str, Any]) -> DashboardConfig:
    c.unknown(raw, _DASHBOARD_KEYS, "dashboard")
    enabled = raw.get("enabled", True)
    if not isinstance(enabled, bool):
        raise c.fail("dashboard.enabled", f"must be true or false, got {enabled!r}")
    host = c.string(raw, "host", "dashboard.host", "127.0.0.1").strip()
    port: int | None = None
    if "port" in raw:
        p = raw["port"]
        if isinstance(p, bool) or not isinstance(p, int) or not 0 <= p <= 65535:
            raise c.fail(
                "dashboard.port", f"must be an integer in 0..65535 (0: any free), got {p!r}"
            )
        port = p
    if "token" in raw and "token_file" in raw:
        raise c.fail(
            "dashboard.token_file", "give dashboard.token or dashboard.token_file, not both"
        )
    token: str | None = None
    key = "dashboard.token"
    if "token" in raw:
        token = c.string(raw, "token", key).strip()
    elif "token_file" in raw:
        key = "dashboard.token_file"
        tpath = Path(c.string(raw, "token_file", key))
        try:
            token = tpath.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as e:
            raise c.fail(key, f"cannot read {tpath}: {e}") from None
    if token is not None and (
        len(token) < DASHBOARD_TOKEN_MIN or any(ch.isspace() for ch in token)
    ):
        raise c.fail(key, f"the token must be at least {DASHBOARD_TOKEN_MIN} characters, no spaces")
    if enabled and token is None and not is_loopback(host):
        raise c.fail(
            "dashboard.host",
            f"{host!r} is beyond loopback: set dashboard.token (or token_file) to bind there, "
            "or keep 127.0.0.1 and reach it by ssh -L",
        )
    return DashboardConfig(enabled, host, port, token)


def parse_config(data: dict[str, Any], path: str | Path = "<memory>") -> FleetConfig:
    """Validate a parsed TOML document; raise :class:`ConfigError` naming file and key."""
    c = _Checker(path)
    if not isinstance(data, dict):
        raise c.fail("<root>", "must be a TOML table")
    c.unknown(data, _TOP_KEYS, "")
    fleet = c.table(data, "fleet", required=True)
    c.unknown(fleet, _FLEET_KEYS, "fleet")
    name = c.string(fleet, "name", "fleet.name")
    if not NAME_RE.match(name):
        raise c.fail(
            "fleet.name",
            f"must match {NAME_RE.pattern} (used in unit and file names), got {name!r}",
        )
    state_dir = Path(c.string(fleet, "state_dir", "fleet.state_dir", f"/var/lib/cleanfleet/{name}"))
    control_socket = Path(
        c.string(
            fleet, "control_socket", "fleet.control_socket", f"/run/cleanfleet/{name}/control.sock"
        )
    )
    map_path = Path(c.string(fleet, "map", "fleet.map")) if "map" in fleet else None
    cell = c.number(fleet, "cell_size_m", "fleet.cell_size_m", DEFAULT_CELL_SIZE_M, 0.1, 2.0)
    survey_cell: float | None = DEFAULT_SURVEY_CELL_SIZE_M
    if "survey_cell_size_m" in fleet:
        # 0 is how a TOML file says "none": survey on the cleaning grid.
        size = c.number(fleet, "survey_cell_size_m", "fleet.survey_cell_size_m", 0.0, 0.0, 2.0)
        if 0 < size < 0.1:
            raise c.fail("fleet.survey_cell_size_m", f"must be 0 or in 0.1..2.0, got {size!r}")
        survey_cell = size or None
    strip = c.number(fleet, "strip_again_m", "fleet.strip_again_m", 0.0, 0.0, 1.0)
    wall_follow = fleet.get("wall_follow", False)
    if not isinstance(wall_follow, bool):
        raise c.fail("fleet.wall_follow", f"must be true or false, got {wall_follow!r}")
    procs = fleet.get("localization_processes", DEFAULT_LOCALIZATION_PROCESSES)
    if isinstance(procs, bool) or not isinstance(procs, int) or not 0 <= procs <= 64:
        raise c.fail("fleet.localization_processes", f"must be an integer 0..64, got {procs!r}")
    tcp: tuple[str, int] | None = None
    if "tcp_control" in fleet:
        raw = c.string(fleet, "tcp_control", "fleet.tcp_control")
        host, _, port_s = raw.rpartition(":")
        if host not in ("127.0.0.1", "localhost", "::1", "[::1]"):
            raise c.fail(
                "fleet.tcp_control", f"must listen on loopback only (127.0.0.1:PORT), got {raw!r}"
            )
        if not port_s.isdigit() or not 1 <= int(port_s) <= 65535:
            raise c.fail("fleet.tcp_control", f"port must be in 1..65535, got {port_s!r}")
        tcp = (host.strip("[]"), int(port_s))
    level = c.string(fleet, "log_level", "fleet.log_level", "info").lower()
    if level not in _LOG_LEVELS:
        raise c.fail("fleet.log_level", f"must be one of {', '.join(_LOG_LEVELS)}, got {level!r}")

    robots_raw = data.get("robots")
    if not isinstance(robots_raw, list) or not robots_raw:
        raise c.fail("robots", "must be a non-empty array of tables ([[robots]])")
    robots: list[RobotConfig] = []
    seen: set[str] = set()
    ports: dict[str, str] = {}  # a port's identity -> the key that named it first
    for i, r in enumerate(robots_raw):
        key = f"robots[{i}]"
        if not isinstance(r, dict):
            raise c.fail(key, f"must be a table, got {type(r).__name__}")
        c.unknown(r, _ROBOT_KEYS, key)
        rname = c.string(r, "name", f"{key}.name")
        if not NAME_RE.match(rname):
            raise c.fail(f"{key}.name", f"must match {NAME_RE.pattern}, got {rname!r}")
        if rname in seen:
            raise c.fail(f"{key}.name", f"duplicate robot name {rname!r}")
        seen.add(rname)
        oi_url = c.string(r, "oi", f"{key}.oi")
        laser = c.string(r, "laser", f"{key}.laser") if "laser" in r else None
        for which, url in (("oi", oi_url), ("laser", laser)):
            if url is None:
                continue
            why = url_problem(url)
            if why is not None:
                raise c.fail(f"{key}.{which}", why)
            ident = _url_identity(url)
            if ident in ports:
                raise c.fail(
                    f"{key}.{which}", f"{url!r} is already {ports[ident]}: one port, one use"
                )
            ports[ident] = f"{key}.{which}"
        if "dock" not in r:
            raise c.fail(f"{key}.dock", "missing (dock pose [x_m, y_m, heading_rad])")
        dock = c.numbers(r["dock"], f"{key}.dock", 3)
        baud = r.get("baud", 115200)
        if baud not in BAUDS or isinstance(baud, bool):
            raise c.fail(f"{key}.baud", f"must be one of {BAUDS}, got {baud!r}")
        enabled = r.get("enabled", True)
        if not isinstance(enabled, bool):
            raise c.fail(f"{key}.enabled", f"must be true or false, got {enabled!r}")
        robots.append(
            RobotConfig(rname, oi_url, laser, (dock[0], dock[1], dock[2]), int(baud), enabled)
        )

    m = c.table(data, "motion")
    c.unknown(m, {"cleaning_speed_m_s", "max_speed_m_s", "max_accel_m_s2"}, "motion")
    max_speed = c.number(m, "max_speed_m_s", "motion.max_speed_m_s", 0.5, 0.01, 0.5)
    clean_speed = c.number(
        m, "cleaning_speed_m_s", "motion.cleaning_speed_m_s", DEFAULT_CLEANING_SPEED_M_S, 0.01, 0.5
    )
    if clean_speed > max_speed:
        raise c.fail(
            "motion.cleaning_speed_m_s",
            f"must not exceed motion.max_speed_m_s ({max_speed}), got {clean_speed}",
        )
    accel = c.number(m, "max_accel_m_s2", "motion.max_accel_m_s2", 0.5, 0.05, 5.0)

    b = c.table(data, "battery")
    c.unknown(b, {"dock_below_pct", "resume_above_pct"}, "battery")
    dock_below = c.number(
        b, "dock_below_pct", "battery.dock_below_pct", DEFAULT_DOCK_BELOW_PCT, 1.0, 90.0
    )
    resume = c.number(
        b, "resume_above_pct", "battery.resume_above_pct", DEFAULT_RESUME_ABOVE_PCT, 2.0, 100.0
    )
    if resume <= dock_below:
        raise c.fail(
            "battery.resume_above_pct",
            f"must be above battery.dock_below_pct ({dock_below}), got {resume}",
        )

    d = c.table(data, "dwell")
    c.unknown(d, {"edges", "seconds"}, "dwell")
    edges = c.numbers(d.get("edges", [13, 27, 40, 52, 65]), "dwell.edges")
    seconds = c.numbers(d.get("seconds", [0, 1, 1.5, 2, 2.5, 3]), "dwell.seconds")
    if any(b2 <= a for a, b2 in itertools.pairwise(edges)) or any(e < 0 for e in edges):
        raise c.fail(
            "dwell.edges", f"must be non-negative and strictly increasing, got {list(edges)}"
        )
    if len(seconds) != len(edges) + 1:
        raise c.fail(
            "dwell.seconds",
            f"must have len(dwell.edges) + 1 = {len(edges) + 1} entries, got {len(seconds)}",
        )
    if any(s < 0 or s > 60 for s in seconds):
        raise c.fail("dwell.seconds", f"each must be in 0..60 s, got {list(seconds)}")

    dirt_detect = _dirt_detect(c, c.table(data, "dirt_detect"))
    keepout = _keepouts(c, data.get("keepout"))
    _path_problems(c, state_dir, control_socket, map_path)
    dashboard = _dashboard(c, c.table(data, "dashboard"))

    return FleetConfig(
        name=name,
        robots=tuple(robots),
        state_dir=state_dir,
        control_socket=control_socket,
        map=map_path,
        cell_size_m=cell,
        survey_cell_size_m=survey_cell,
        strip_again_m=strip,
        wall_follow=wall_follow,
        localization_processes=procs,
        tcp_control=tcp,
        log_level=level,
        motion=MotionConfig(clean_speed, max_speed, accel),
        battery=BatteryConfig(dock_below, resume),
        dwell=DwellConfig(edges, seconds),
        dirt_detect=dirt_detect,
        keepout=keepout,
        dashboard=dashboard,
        source=str(path),
    )


def _dirt_detect(c: _Checker, raw: dict[str, Any]) -> DirtDetectOptions:
    """``[dirt_detect]``: closed-loop Dirt Detect's rule (controller/robot/dirtdetect.py)."""
    c.unknown(raw, {f.name for f in dataclasses.fields(DirtDetectOptions)}, "dirt_detect")
    if "enabled" in raw and not isinstance(raw["enabled"], bool):
        raise c.fail("dirt_detect.enabled", f"must be true or false, got {raw['enabled']!r}")
    if "max_passes" in raw and (
        isinstance(raw["max_passes"], bool) or not isinstance(raw["max_passes"], int)
    ):
        raise c.fail("dirt_detect.max_passes", f"must be a whole number, got {raw['max_passes']!r}")
    for k, v in raw.items():
        if k not in ("enabled", "max_passes") and (
            isinstance(v, bool) or not isinstance(v, (int, float))
        ):
            raise c.fail(f"dirt_detect.{k}", f"must be a number, got {v!r}")
    try:
        return dataclasses.replace(DEFAULT_DIRT_DETECT, **raw)
    except ValueError as exc:
        key = next((k for k in raw if str(exc).startswith(k)), next(iter(raw)))
        raise c.fail(f"dirt_detect.{key}", str(exc)) from exc


def load_config(path: str | Path) -> FleetConfig:
    """Read and validate a fleet config file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(p, "<file>", "no such file") from None
    except OSError as e:
        raise ConfigError(p, "<file>", f"cannot read: {e.strerror}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(p, "<file>", f"not UTF-8 text: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(p, "<toml>", f"not valid TOML: {e}") from None
    return parse_config(data, p)
