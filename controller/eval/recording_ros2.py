"""Writes a mission's ROS 2 copy of its recording: scans, odometry, estimated poses, ``/tf`` and
the map as CDR-encoded ROS 2 messages (``ros2msg`` schemas), so ``ros2 bag`` and rviz open it.

It is a file of its own beside ``recording.mcap`` (``recording.ros2.mcap``), not more channels
in it: rosbag2's reader refuses a file whose topics do not all share one serialization format
("Topics with different rwm serialization format have been found"), and the JSON channels are
what Foxglove and the replay read.  The encoding is ``mcap-ros2-support``'s (Foxglove's
reference writer for the ROS 2 profile); this module only builds the messages and keeps the
message definitions, in the form ROS 2 bags store them (the type's .msg text, then each
dependency after a line of 80 ``=`` and ``MSG: pkg/msg/Type``).

Each robot's ``/ROBOT/scan`` (``sensor_msgs/msg/LaserScan``, frame ``ROBOT/base_link``),
``/ROBOT/odom`` (``nav_msgs/msg/Odometry``: the wheels' pose, frame ``ROBOT/odom``, child
``ROBOT/base_link``; no twist or covariance is known, so they are zero), ``/ROBOT/pose``
(``geometry_msgs/msg/PoseStamped``, frame ``map``), ``/tf`` (``tf2_msgs/msg/TFMessage``:
``map`` -> ``ROBOT/base_link`` at each estimated pose) and ``/map``
(``nav_msgs/msg/OccupancyGrid``).  A beam with no return keeps its NaN (REP 117 lets
consumers tell it from a range); ``time_increment`` and ``scan_time`` are 0 (not known per
scan).  A scan whose beams are not evenly spaced has no LaserScan form and is left out
(counted).
"""

from __future__ import annotations

import array
import math
import re
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer

from controller.lidar.scan import Scan

#: The .msg fields of each type the file holds and of their dependencies (without comments;
#: defaults as the ROS 2 definitions give them).
MSG_FIELDS: dict[str, str] = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/msg/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\nPose pose",
    "geometry_msgs/msg/PoseWithCovariance": "Pose pose\nfloat64[36] covariance",
    "geometry_msgs/msg/Twist": "Vector3 linear\nVector3 angular",
    "geometry_msgs/msg/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "geometry_msgs/msg/Transform": "Vector3 translation\nQuaternion rotation",
    "geometry_msgs/msg/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform"
    ),
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "nav_msgs/msg/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist"
    ),
    "nav_msgs/msg/MapMetaData": (
        "builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\n"
        "uint32 height\ngeometry_msgs/Pose origin"
    ),
    "nav_msgs/msg/OccupancyGrid": "std_msgs/Header header\nMapMetaData info\nint8[] data",
    "sensor_msgs/msg/LaserScan": (
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\n"
        "float32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\n"
        "float32 range_min\nfloat32 range_max\nfloat32[] ranges\nfloat32[] intensities"
    ),
}
LASER_SCAN, ODOMETRY, POSE_STAMPED = (
    "sensor_msgs/msg/LaserScan",
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
)
TF_MESSAGE, OCCUPANCY_GRID = "tf2_msgs/msg/TFMessage", "nav_msgs/msg/OccupancyGrid"
TYPES = (LASER_SCAN, ODOMETRY, POSE_STAMPED, TF_MESSAGE, OCCUPANCY_GRID)
_PRIMITIVE = re.compile(r"^(bool|byte|char|u?int(8|16|32|64)|float(32|64)|w?string)$")
#: Beams whose spacing differs from the mean by more than this (rad) are not evenly spaced.
_UNEVEN_RAD = 1e-6


def _deps(name: str) -> list[str]:
    """``name``'s field types that are messages, as full names (``pkg/msg/Type``)."""
    pkg = name.split("/")[0]
    out = []
    for line in MSG_FIELDS[name].splitlines():
        t = re.sub(r"\[.*\]$", "", line.split()[0])
        if _PRIMITIVE.match(t):
            continue
        p, _, short = t.rpartition("/")
        out.append(f"{p or pkg}/msg/{short}")
    return out


def msgdef(name: str) -> str:
    """The complete ``ros2msg`` definition of ``name``: its fields, then every type it needs
    (depth first, each once) after rosbag2's two-line delimiter."""
    order: list[str] = []

    def visit(n: str) -> None:
        for d in _deps(n):
            if d not in order:
                order.append(d)
                visit(d)

    visit(name)
    parts = [MSG_FIELDS[name]] + [f"{'=' * 80}\nMSG: {d}\n{MSG_FIELDS[d]}" for d in order]
    return "\n".join(parts) + "\n"


def header(t_wall: float, frame: str) -> dict[str, Any]:
    # Seconds and their fraction apart: t * 1e9 as a float is only good to ~256 ns today.
    t = max(0.0, t_wall)
    sec = math.floor(t)
    ns = round((t - sec) * 1e9)
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    return {"stamp": {"sec": sec, "nanosec": ns}, "frame_id": frame}


def pose(x: float, y: float, theta: float) -> dict[str, Any]:
    return {
        "position": {"x": x, "y": y, "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)},
    }


def odometry(t_wall: float, robot: str, x: float, y: float, theta: float) -> dict[str, Any]:
    zero36 = [0.0] * 36
    return {
        "header": header(t_wall, f"{robot}/odom"),
        "child_frame_id": f"{robot}/base_link",
        "pose": {"pose": pose(x, y, theta), "covariance": zero36},
        "twist": {"twist": {}, "covariance": zero36},
    }


def pose_stamped(t_wall: float, x: float, y: float, theta: float) -> dict[str, Any]:
    return {"header": header(t_wall, "map"), "pose": pose(x, y, theta)}


def transform(t_wall: float, robot: str, x: float, y: float, theta: float) -> dict[str, Any]:
    p = pose(x, y, theta)
    return {
        "transforms": [
            {
                "header": header(t_wall, "map"),
                "child_frame_id": f"{robot}/base_link",
                "transform": {"translation": p["position"], "rotation": p["orientation"]},
            }
        ]
    }


def laser_scan(t_wall: float, robot: str, scan: Scan) -> dict[str, Any] | None:
    """A LaserScan of ``scan`` (ranges copied as float32), or None if its beams are not
    evenly spaced.  Called on the loop: the copy is what the writer thread encodes."""
    a = scan.angles
    n = len(a)
    inc = float(a[-1] - a[0]) / (n - 1) if n > 1 else 0.0
    if n > 2 and float(np.max(np.abs(np.diff(a) - inc))) > _UNEVEN_RAD:
        return None
    return {
        "header": header(t_wall, f"{robot}/base_link"),
        "angle_min": float(a[0]) if n else 0.0,
        "angle_max": float(a[-1]) if n else 0.0,
        "angle_increment": inc,
        "time_increment": 0.0,
        "scan_time": 0.0,
        "range_min": float(scan.min_range),
        "range_max": float(scan.max_range),
        "ranges": np.asarray(scan.ranges, dtype=np.float32),
        "intensities": [],
    }


def occupancy_grid(
    t_wall: float, occ: npt.NDArray[np.int8], resolution: float, origin: tuple[float, ...]
) -> dict[str, Any]:
    """The map (row 0 at the origin's edge, values as ROS keeps them: -1 unknown, 0-100)."""
    h = header(t_wall, "map")
    theta = float(origin[2]) if len(origin) > 2 else 0.0
    return {
        "header": h,
        "info": {
            "map_load_time": h["stamp"],
            "resolution": float(resolution),
            "width": int(occ.shape[1]),
            "height": int(occ.shape[0]),
            "origin": pose(float(origin[0]), float(origin[1]), theta),
        },
        "data": np.ascontiguousarray(occ, dtype=np.int8).ravel(),
    }


class Ros2File:
    """The ROS 2 file, written from one thread (the recording's writer): :meth:`write` each
    message as built above, :meth:`close` at the end."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: IO[bytes] = path.open("wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._schemas = {t: self._writer.register_msgdef(t, msgdef(t)) for t in TYPES}

    def write(self, type_name: str, topic: str, t_wall: float, msg: dict[str, Any]) -> None:
        # The library's encoder takes lists or array.array, not numpy arrays.
        for k, v in msg.items():
            if isinstance(v, np.ndarray):
                msg[k] = array.array("f" if v.dtype == np.float32 else "b", v.tobytes())
        ns = max(0, round(t_wall * 1e9))
        self._writer.write_message(topic, self._schemas[type_name], msg, ns, ns)

    def close(self) -> None:
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._file.close()
