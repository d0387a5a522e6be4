"""Records one mission as an MCAP file that Foxglove opens: each robot's scans, odometry and
estimated pose as it runs, then its matched poses, the simulator's truth (in simulation), the
dirt readings, the map, the dirt map and the plan.

The file is the run's source of truth after the fact: the run directory's localization and
dirt-left pictures, ``localization.csv`` and the truth-scored figures of ``report.json`` are
made from it as read back (:mod:`controller.eval.replay`), not from the simulator's side file.

Every message is JSON with a JSON schema, the Foxglove ones where one fits
(``foxglove.LaserScan``, ``foxglove.PoseInFrame``, ``foxglove.FrameTransform``,
``foxglove.PosesInFrame``, ``foxglove.Grid``) and ``cleanfleet.DirtReading`` for a dirt
reading, which has none.  Times are the fleet's calendar time (``Clock.wall``, what the store
keeps), so the dirt readings of the store and the scans of the run share one timeline.

Topics: ``/ROBOT/scan`` (frame ``ROBOT/base_link``), ``/ROBOT/odom`` (the wheels' pose,
frame ``ROBOT/odom``), ``/ROBOT/pose`` (the localizer's, frame ``map``), ``/tf``
(``map`` -> ``ROBOT/base_link`` at each estimated pose, so the 3D panel draws the scans on the
map), ``/ROBOT/match`` (each pose the localizer matched, with its controller time and the
scan's laser stamp), ``/ROBOT/truth`` (the simulator's pose, frame ``map``), ``/sim/truth``
(the simulator's whole truth record: poses, laser clock origins, batteries, dirt totals),
``/dirt/truth`` (the simulator's dirt per cell, when it gave one), ``/ROBOT/dirt``, ``/map``,
``/dirt/expected`` and ``/plan/ROBOT`` (the tour's cell centres).  The metadata record
``cleanfleet.clocks`` keeps the offset from the controller's clock to the world's.

The event loop only queues: the live messages go through a bounded queue (drop-newest,
counted) to a writer thread that encodes and writes them, so the loop never touches the disk
(docs/design.md §6).  Scans are kept at ``scan_hz`` per robot (the URG-04LX gives 10 a second;
a 30-minute clean of three robots at 10 Hz is ~250 MB of JSON); odometry and poses at every
scan.  A beam with no return is 0 m in ``ranges`` (JSON has no NaN or infinity).

Beside it, unless ``ros2=False``, the same scans, odometry, estimated poses, ``/tf`` and map go
as CDR-encoded ROS 2 messages into ``NAME.ros2.mcap`` (:mod:`controller.eval.recording_ros2`;
a file of its own because rosbag2 opens no file that mixes JSON and CDR channels), written by
the same thread from the same queue.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import queue
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
from mcap.writer import CompressionType, Writer

from controller.eval import recording_ros2 as _ros2
from controller.lidar.scan import Scan
from oi.odometry import Pose2D

if TYPE_CHECKING:
    from controller.fleet.fleet import Fleet
    from controller.fleet.unit import RobotUnit
    from controller.mission.context import MissionContext
    from controller.runtime.config import FleetConfig
    from controller.runtime.store import CellSeries

#: Live messages waiting for the writer before new ones are dropped (and counted).
QUEUE_LIMIT = 20_000
FILE_NAME = "recording.mcap"

_TIME = {
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0},
    },
}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.LaserScan": {
        "title": "foxglove.LaserScan",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "start_angle": {"type": "number"},
            "end_angle": {"type": "number"},
            "ranges": {"type": "array", "items": {"type": "number"}},
            "intensities": {"type": "array", "items": {"type": "number"}},
        },
    },
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
    },
    "foxglove.PosesInFrame": {
        "title": "foxglove.PosesInFrame",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "poses": {"type": "array", "items": _POSE},
        },
    },
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VEC3,
            "rotation": _QUAT,
        },
    },
    "foxglove.Grid": {
        "title": "foxglove.Grid",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "column_count": {"type": "integer"},
            "cell_size": {
                "type": "object",
                "properties": {"x": {"type": "number"}, "y": {"type": "number"}},
            },
            "row_stride": {"type": "integer"},
            "cell_stride": {"type": "integer"},
            "fields": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "name": {"type": "string"},
                        "offset": {"type": "integer"},
                        "type": {"type": "integer"},
                    },
                },
            },
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
    "cleanfleet.DirtReading": {
        "title": "cleanfleet.DirtReading",
        "description": "one cell visit's dirt detect counts (the Create's packet 15, summed)",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "robot": {"type": "string"},
            "row": {"type": "integer"},
            "col": {"type": "integer"},
            "x": {"type": ["number", "null"]},
            "y": {"type": ["number", "null"]},
            "cell_m": {"type": ["number", "null"]},
            "counts": {"type": "number"},
        },
    },
}
_NUM_OR_NULL = {"type": ["number", "null"]}
SCHEMAS["cleanfleet.MatchedPose"] = {
    "title": "cleanfleet.MatchedPose",
    "description": "a pose the localizer matched: foxglove.PoseInFrame's fields, the "
    "controller's time of the scan, the heading as matched (rad) and the scan's own laser "
    "time stamp (null if none)",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": _POSE,
        "t_controller_s": {"type": "number"},
        "theta_rad": {"type": "number"},
        "laser_stamp_s": _NUM_OR_NULL,
    },
}
_TRUE_ROBOT = {
    "type": "object",
    "properties": {
        "name": {"type": "string"},
        "pose": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "laser_timer_origin_s": _NUM_OR_NULL,
        "battery_mah": _NUM_OR_NULL,
        "odometer_m": _NUM_OR_NULL,
        "dirt_picked": _NUM_OR_NULL,
    },
    "required": ["name", "pose"],
}
SCHEMAS["cleanfleet.SimTruth"] = {
    "title": "cleanfleet.SimTruth",
    "description": "the simulator's ground truth at one world time t (s), as cleanfleet "
    "sim-world reports it: what the run's scores and pictures are made from",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "t": {"type": "number"},
        "robots": {"type": "array", "items": _TRUE_ROBOT},
        "dirt": {"type": "object"},
        "cleanable": {"type": "object"},
        "where": {"type": "object"},
        "dirt_grid": {
            "type": "object",
            "properties": {
                "cell_m": {"type": "number"},
                "origin": {"type": "array", "items": {"type": "number"}},
                "rows_from_bottom": {"type": "array", "items": {"type": "array"}},
            },
        },
    },
    "required": ["t", "robots"],
}
#: The metadata record that keeps the clocks: ``clock_offset_s`` (world - controller time,
#: JSON, "null" when unknown) and ``wall_offsets`` (JSON pairs: controller t, calendar - t).
CLOCKS_METADATA = "cleanfleet.clocks"

#: foxglove.NumericType
INT8, FLOAT32 = 2, 7


def _stamp(t: float) -> dict[str, int]:
    ns = max(0, round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x: float, y: float, theta: float) -> dict[str, Any]:
    return {
        "position": {"x": x, "y": y, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)},
    }


def _grid(
    t: float, values: np.ndarray[Any, Any], cell: float, origin: Sequence[float], kind: int
) -> dict[str, Any]:
    """A foxglove.Grid of ``values`` (row 0 at the origin's edge, as ROS keeps a map)."""
    data = np.ascontiguousarray(values, dtype=np.int8 if kind == INT8 else "<f4")
    theta = float(origin[2]) if len(origin) > 2 else 0.0
    return {
        "timestamp": _stamp(t),
        "frame_id": "map",
        "pose": _pose(float(origin[0]), float(origin[1]), theta),
        "column_count": int(data.shape[1]),
        "cell_size": {"x": float(cell), "y": float(cell)},
        "row_stride": int(data.shape[1] * data.itemsize),
        "cell_stride": int(data.itemsize),
        "fields": [{"name": "occupancy" if kind == INT8 else "dirt", "offset": 0, "type": kind}],
        "data": base64.b64encode(data.tobytes()).decode("ascii"),
    }


def ros2_path(path: Path) -> Path:
    """The ROS 2 file beside the recording ``path`` (``X.mcap`` -> ``X.ros2.mcap``)."""
    return path.with_suffix(".ros2.mcap")


@dataclass
class RecordingStats:
    """What went into the file: messages per topic, and live messages dropped (queue full);
    the ROS 2 file's name (None if not written), messages per topic, and the scans left out
    of it (beams not evenly spaced)."""

    path: Path
    messages: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    ros2_path: Path | None = None
    ros2_messages: dict[str, int] = field(default_factory=dict)
    ros2_uneven_scans: int = 0

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "file": self.path.name,
            "messages": dict(self.messages),
            "dropped": self.dropped,
        }
        if self.ros2_path is not None:
            out["ros2"] = {
                "file": self.ros2_path.name,
                "messages": dict(self.ros2_messages),
                "uneven_scans": self.ros2_uneven_scans,
            }
        return out


class Recording:
    """One mission's MCAP file: :meth:`attach` to the fleet before it runs, :meth:`finish`
    after (it writes what only the end knows and closes the file).  ``ros2``: also write the
    ROS 2 file (:func:`ros2_path`)."""

    def __init__(
        self, path: Path, fleet: Fleet, *, scan_hz: float = 2.0, ros2: bool = True
    ) -> None:
        if not (scan_hz >= 0 and math.isfinite(scan_hz)):
            raise ValueError(f"scan_hz must be finite and >= 0, got {scan_hz!r}")
        self.path = path
        self.fleet = fleet
        self.scan_every_s = 0.0 if scan_hz == 0 else 1.0 / scan_hz
        self.stats = RecordingStats(path)
        self._t0 = fleet.clock.now()  # matched poses from here on are this recording's
        self._last_scan: dict[str, float] = {}
        #: (controller t, wall - t) whenever that offset moved: the controller's times of the
        #: truth and the plan go onto the calendar through it (a night moves it on).
        self._offsets: list[tuple[float, float]] = []
        self._queue: queue.Queue[tuple[str, float, dict[str, Any]] | None] = queue.Queue(
            QUEUE_LIMIT
        )
        self._file: IO[bytes] = path.open("wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="cleanfleet")
        self._schemas = {
            name: self._writer.register_schema(name, "jsonschema", json.dumps(s).encode())
            for name, s in SCHEMAS.items()
        }
        self._channels: dict[str, int] = {}
        self._ros2 = _ros2.Ros2File(ros2_path(path)) if ros2 else None
        self.stats.ros2_path = None if self._ros2 is None else self._ros2.path
        self._thread = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self._thread.start()
        self._attached: list[RobotUnit] = []

    # -- live, on the loop: queue only ------------------------------------------------------
    def attach(self) -> None:
        for u in self.fleet.units.values():
            u.scan_listeners.append(self._on_scan)
            self._attached.append(u)

    def detach(self) -> None:
        """No more live messages (the mission ended; :meth:`finish` writes the rest)."""
        for u in self._attached:
            if self._on_scan in u.scan_listeners:
                u.scan_listeners.remove(self._on_scan)
        self._attached.clear()

    def _wall_offset(self) -> float:
        clock = self.fleet.clock
        now = clock.now()
        off = clock.wall() - now
        if not self._offsets or abs(self._offsets[-1][1] - off) > 1e-3:
            self._offsets.append((now, off))
        return off

    def wall_of(self, t: float) -> float:
        """Controller time ``t`` on the calendar, by the offset in force at ``t``."""
        if not self._offsets:
            self._wall_offset()  # on the loop: nothing recorded yet
        off = self._offsets[0][1]
        for t0, o in self._offsets:
            if t0 > t:
                break
            off = o
        return t + off

    def _put(self, topic: str, schema: str, t_wall: float, msg: dict[str, Any]) -> None:
        try:
            self._queue.put_nowait((f"{schema}|{topic}", t_wall, msg))
        except queue.Full:
            self.stats.dropped += 1

    def _put_ros2(self, topic: str, type_name: str, t_wall: float, msg: dict[str, Any]) -> None:
        if self._ros2 is not None:
            self._put(topic, f"ros2|{type_name}", t_wall, msg)

    def _on_scan(self, unit: RobotUnit, scan: Scan, od: Pose2D) -> None:
        t = self._wall_offset() + scan.t
        name = unit.name
        self._put(f"/{name}/odom", "foxglove.PoseInFrame", t,
                  {"timestamp": _stamp(t), "frame_id": f"{name}/odom", "pose": _pose(od.x, od.y, od.theta)})  # fmt: skip
        est = unit.tracker.pose(od)
        self._put(f"/{name}/pose", "foxglove.PoseInFrame", t,
                  {"timestamp": _stamp(t), "frame_id": "map", "pose": _pose(est.x, est.y, est.theta)})  # fmt: skip
        p = _pose(est.x, est.y, est.theta)
        self._put("/tf", "foxglove.FrameTransform", t, {
            "timestamp": _stamp(t), "parent_frame_id": "map", "child_frame_id": f"{name}/base_link",
            "translation": p["position"], "rotation": p["orientation"],
        })  # fmt: skip
        last = self._last_scan.get(name, -math.inf)
        if scan.t - last >= self.scan_every_s or scan.t < last:
            self._last_scan[name] = scan.t
            # Copies: the writer thread encodes them after the loop has moved on.
            self._put(f"/{name}/scan", "foxglove.LaserScan", t, {
                "timestamp": _stamp(t), "frame_id": f"{name}/base_link", "pose": _pose(0.0, 0.0, 0.0),
                "start_angle": float(scan.angles[0]) if len(scan.angles) else 0.0,
                "end_angle": float(scan.angles[-1]) if len(scan.angles) else 0.0,
                "ranges": np.where(scan.valid, scan.ranges, 0.0).astype(np.float32),
                "intensities": [],
            })  # fmt: skip
            if self._ros2 is not None:
                ls = _ros2.laser_scan(t, name, scan)
                if ls is None:
                    self.stats.ros2_uneven_scans += 1
                else:
                    self._put_ros2(f"/{name}/scan", _ros2.LASER_SCAN, t, ls)
        if self._ros2 is not None:
            self._put_ros2(f"/{name}/odom", _ros2.ODOMETRY, t,
                           _ros2.odometry(t, name, od.x, od.y, od.theta))  # fmt: skip
            self._put_ros2(f"/{name}/pose", _ros2.POSE_STAMPED, t,
                           _ros2.pose_stamped(t, est.x, est.y, est.theta))  # fmt: skip
            self._put_ros2("/tf", _ros2.TF_MESSAGE, t,
                           _ros2.transform(t, name, est.x, est.y, est.theta))  # fmt: skip

    # -- the writer thread ------------------------------------------------------------------
    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            self._write(*item)

    def _write(self, key: str, t_wall: float, msg: dict[str, Any]) -> None:
        schema, topic = key.split("|", 1)
        if schema == "ros2":
            type_name, topic = topic.split("|", 1)
            if self._ros2 is not None:
                self._ros2.write(type_name, topic, t_wall, msg)
                n = self.stats.ros2_messages
                n[topic] = n.get(topic, 0) + 1
            return
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._writer.register_channel(topic, "json", self._schemas[schema])
            self._channels[topic] = ch
        ranges = msg.get("ranges")
        if isinstance(ranges, np.ndarray):
            msg = {**msg, "ranges": [round(float(v), 4) for v in ranges]}
        ns = max(0, round(t_wall * 1e9))
        self._writer.add_message(ch, log_time=ns, data=json.dumps(msg).encode(), publish_time=ns)
        self.stats.messages[topic] = self.stats.messages.get(topic, 0) + 1

    # -- the end ----------------------------------------------------------------------------
    async def finish(
        self,
        mission: MissionContext | None,
        *,
        truth: Sequence[Mapping[str, Any]] = (),
        clock_offset: float | None = None,
        dirt: CellSeries | None = None,
    ) -> RecordingStats:
        """Write the end's channels (truth, dirt readings, map, dirt map, plan) and close.

        ``truth``: the simulator's lines (world time; ``clock_offset`` = world - controller
        time, as the run report takes it); ``dirt``: the store's readings (calendar time).
        The writing is done on a thread: the loop reads only the clock and copies each
        robot's matched poses (those since the recording began)."""
        self.detach()
        self._wall_offset()  # the clock's offset now, for times past the last scan
        end = self.fleet.clock.wall()
        traces = {
            u.name: [row for row in u.tracker.trace if row[0] >= self._t0]
            for u in self.fleet.units.values()
        }
        await asyncio.to_thread(self._finish, mission, truth, clock_offset, dirt, end, traces)
        return self.stats

    def _finish(
        self,
        mission: MissionContext | None,
        truth: Sequence[Mapping[str, Any]],
        clock_offset: float | None,
        dirt: CellSeries | None,
        end: float,
        traces: Mapping[str, Sequence[tuple[float, float, float, float, float]]],
    ) -> None:
        self._queue.put(None)  # after every live message: the thread writes them all first
        self._thread.join()
        for name, rows in traces.items():
            for t, x, y, th, stamp in rows:
                tw = self.wall_of(t)
                self._write(f"cleanfleet.MatchedPose|/{name}/match", tw, {
                    "timestamp": _stamp(tw), "frame_id": "map", "pose": _pose(x, y, th),
                    "t_controller_s": t, "theta_rad": th, "laser_stamp_s": stamp if math.isfinite(stamp) else None,
                })  # fmt: skip
        if truth:
            self._truth(truth, clock_offset, end)
        self._writer.add_metadata(CLOCKS_METADATA, {
            "clock_offset_s": json.dumps(clock_offset),
            "wall_offsets": json.dumps(self._offsets),
        })  # fmt: skip
        if dirt is not None:
            self._dirt(dirt)
        f = self.fleet
        if f.occupancy is not None:
            occ, res, origin = f.occupancy
            self._write("foxglove.Grid|/map", end, _grid(end, occ, res, origin, INT8))
            if self._ros2 is not None:
                self._write(f"ros2|{_ros2.OCCUPANCY_GRID}|/map", end,
                            _ros2.occupancy_grid(end, occ, res, origin))  # fmt: skip
        if mission is not None and mission.expected is not None and f.grid.grid is not None:
            g = f.grid.grid
            ox, oy = g.origin
            # The planner's grid keeps row 0 at the top; a Grid's row 0 is at its origin.
            self._write("foxglove.Grid|/dirt/expected", end,
                        _grid(end, np.asarray(mission.expected)[::-1], g.cell_size, (ox, oy, 0.0), FLOAT32))  # fmt: skip
            plan = mission.plan
            if plan is not None:
                clean = mission.stats.phases.get("clean")
                tp = self.wall_of(clean.start) if clean is not None else end
                for rp in plan.robots:
                    poses = [_pose(*g.center_of(r, c), 0.0) for r, c in rp.path]
                    self._write(f"foxglove.PosesInFrame|/plan/{rp.name}", tp,
                                {"timestamp": _stamp(tp), "frame_id": "map", "poses": poses})  # fmt: skip
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._file.close()
        if self._ros2 is not None:
            self._ros2.close()

    def _truth(
        self, truth: Sequence[Mapping[str, Any]], clock_offset: float | None, end: float
    ) -> None:
        """The simulator's lines, whole (``/sim/truth``), and as standard messages: each
        robot's true pose and the true dirt per cell.  On the calendar through the clock
        offset; without one (the world never answered) they are stamped at the end."""
        for line in truth:
            t_world = float(line["t"])
            tw = end if clock_offset is None else self.wall_of(t_world - clock_offset)
            self._write("cleanfleet.SimTruth|/sim/truth", tw, {"timestamp": _stamp(tw), **line})
            for r in line.get("robots", []):
                x, y, th = (float(v) for v in r["pose"])
                self._write(f"foxglove.PoseInFrame|/{r['name']}/truth", tw,
                            {"timestamp": _stamp(tw), "frame_id": "map", "pose": _pose(x, y, th)})  # fmt: skip
            g = line.get("dirt_grid")
            if g is not None and len(g["rows_from_bottom"]):
                cells = np.asarray(g["rows_from_bottom"], dtype=np.float64)
                ox, oy = (float(v) for v in g["origin"])
                self._write("foxglove.Grid|/dirt/truth", tw,
                            _grid(tw, cells, float(g["cell_m"]), (ox, oy, 0.0), FLOAT32))  # fmt: skip

    def _dirt(self, s: CellSeries) -> None:
        cells = np.asarray(s.cells).reshape(-1, 2)
        xy = None if s.xy is None else np.asarray(s.xy).reshape(-1, 2)
        size = None if s.cell_m is None else np.asarray(s.cell_m)
        order = np.argsort(np.asarray(s.times), kind="stable")
        for i in order:
            t = float(s.times[i])

            def num(v: float) -> float | None:
                return float(v) if math.isfinite(v) else None

            self._write(f"cleanfleet.DirtReading|/{s.robots[i]}/dirt", t, {
                "timestamp": _stamp(t), "robot": s.robots[i],
                "row": int(cells[i, 0]), "col": int(cells[i, 1]),
                "x": None if xy is None else num(xy[i, 0]), "y": None if xy is None else num(xy[i, 1]),
                "cell_m": None if size is None else num(size[i]), "counts": float(s.values[i]),
            })  # fmt: skip


#: Recordings a service keeps in its state directory; older ones are deleted as new ones start.
KEEP_RECORDINGS = 50


class MissionRecorder:
    """Records every mission of a running service (``cleanfleet run``), one MCAP file each in
    ``directory`` (``STATE_DIR/recordings/``), named by the mission's calendar start: a
    service extension (controller.app.service's ``extensions``), started by a mission's first
    ``phase`` event and finished by its ``mission_end``.  Keeps the newest ``keep`` recordings
    (each with its ROS 2 file, when ``ros2``)."""

    def __init__(
        self,
        fleet: Fleet,
        directory: Path,
        *,
        scan_hz: float = 2.0,
        keep: int = KEEP_RECORDINGS,
        ros2: bool = True,
    ) -> None:
        self.fleet = fleet
        self.directory = directory
        self.scan_hz = scan_hz
        self.keep = keep
        self.ros2 = ros2
        self.current: tuple[str, Recording, float] | None = None  # mission, file, start (wall)
        self.finished: list[RecordingStats] = []
        self._pending: set[asyncio.Task[None]] = set()

    def publish(self, event: dict[str, Any]) -> None:
        kind, name = str(event.get("event")), event.get("mission")
        if name is None:
            return
        if kind == "phase" and (self.current is None or self.current[0] != name):
            self._end()  # a mission that never said it ended: close its file first
            self._start(str(name))
        elif kind == "mission_end" and self.current is not None and self.current[0] == name:
            self._end()

    def _start(self, name: str) -> None:
        import datetime as dt

        self.directory.mkdir(parents=True, exist_ok=True)
        old = sorted(p for p in self.directory.glob("*.mcap") if not p.name.endswith(".ros2.mcap"))
        for p in old[: max(0, len(old) - self.keep + 1)]:
            p.unlink(missing_ok=True)
            ros2_path(p).unlink(missing_ok=True)
        wall = self.fleet.clock.wall()
        stamp = dt.datetime.fromtimestamp(wall, dt.UTC).strftime("%Y%m%d-%H%M%S")
        rec = Recording(
            self.directory / f"{stamp}-{name}.mcap",
            self.fleet,
            scan_hz=self.scan_hz,
            ros2=self.ros2,
        )
        rec.attach()
        self.current = (name, rec, wall)

    def _end(self) -> None:
        if self.current is None:
            return
        _, rec, since = self.current
        self.current = None
        rec.detach()
        mission = self.fleet.mission

        async def finish() -> None:
            dirt = await self.fleet.store.dirt_history(since=since)
            self.finished.append(await rec.finish(mission, dirt=dirt))

        task = asyncio.ensure_future(finish())
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)

    async def close(self) -> None:
        self._end()
        if self._pending:
            await asyncio.gather(*self._pending, return_exceptions=True)


async def start_recorder(fleet: Fleet, cfg: FleetConfig) -> MissionRecorder:
    """The service's recorder of every mission (``cfg``: the fleet config, its ``state_dir``)."""
    return MissionRecorder(fleet, cfg.state_dir / "recordings")
