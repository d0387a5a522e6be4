"""Reads a mission's MCAP recording back as what its pictures and scores are made of: the
simulator's truth, each robot's matched poses and the clock offset between the two processes.

The run directory's ``localization.csv``, ``localization.png``, ``dirt_left.png`` and the
truth-scored figures of ``report.json`` are derived from this (``cleanfleet sim`` reads its
own ``recording.mcap`` back before it writes them, and ``cleanfleet replay FILE.mcap`` does the
same for any recording), so what a person looks at is what the file holds.  The simulator's
``truth.jsonl`` is only the live transport from the world's process to the controller's.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from mcap.exceptions import McapError
from mcap.reader import make_reader

from controller.eval.recording import CLOCKS_METADATA

F64 = npt.NDArray[np.float64]

TRUTH_TOPIC = "/sim/truth"
MATCH_SUFFIX = "/match"


class RecordingError(ValueError):
    """A file that is not a readable cleanfleet recording (the message names the file)."""


@dataclass
class RunRecord:
    """One recording as read back.

    ``truth``: the simulator's lines in world time, as it wrote them (empty for a real
    robot's mission); ``traces``: per robot an (n, 5) array of its matched poses, controller
    time, x, y, theta and the scan's laser stamp (NaN if none), as
    :attr:`controller.fleet.pose.PoseTracker.trace` keeps them; ``clock_offset``: world minus
    controller time (None if the world never answered); ``messages``: per topic the count."""

    path: Path
    truth: list[dict[str, Any]] = field(default_factory=list)
    traces: dict[str, F64] = field(default_factory=dict)
    clock_offset: float | None = None
    messages: dict[str, int] = field(default_factory=dict)


def read_recording(path: Path) -> RunRecord:
    """Read ``path`` (an MCAP file a :class:`controller.eval.recording.Recording` wrote)."""
    rec = RunRecord(path)
    rows: dict[str, list[tuple[float, float, float, float, float]]] = {}
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            if reader.get_header().profile == "ros2":
                # The ROS 2 twin holds no truth and no matched poses: replaying it would give
                # an empty report, not an error, so say which file to give instead.
                twin = path.name.removesuffix(".ros2.mcap") + ".mcap"
                raise RecordingError(
                    f"{path}: a ROS 2 recording (for ros2 bag and Foxglove); replay reads "
                    f"the cleanfleet recording beside it, {twin}"
                )
            for meta in reader.iter_metadata():
                if meta.name == CLOCKS_METADATA:
                    off = json.loads(meta.metadata.get("clock_offset_s", "null"))
                    rec.clock_offset = None if off is None else float(off)
            f.seek(0)
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                topic = channel.topic
                rec.messages[topic] = rec.messages.get(topic, 0) + 1
                if topic == TRUTH_TOPIC:
                    line = json.loads(message.data)
                    line.pop("timestamp", None)
                    rec.truth.append(line)
                elif topic.endswith(MATCH_SUFFIX):
                    m = json.loads(message.data)
                    p = m["pose"]
                    stamp = m.get("laser_stamp_s")
                    rows.setdefault(topic[1 : -len(MATCH_SUFFIX)], []).append((
                        float(m["t_controller_s"]),
                        float(p["position"]["x"]),
                        float(p["position"]["y"]),
                        float(m["theta_rad"]) if "theta_rad" in m else _yaw(p["orientation"]),
                        math.nan if stamp is None else float(stamp),
                    ))  # fmt: skip
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such recording") from None
    except (McapError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f"{path}: not a readable recording: {exc}") from None
    # The writer writes in order, but a reader need not keep it: world time orders the truth.
    rec.truth.sort(key=lambda line: float(line["t"]))
    for name, r in rows.items():
        a = np.array(r, dtype=np.float64).reshape(-1, 5)
        rec.traces[name] = a[np.argsort(a[:, 0], kind="stable")]
    return rec


def _yaw(q: dict[str, Any]) -> float:
    """The heading of a quaternion turned about z only (what the recording writes)."""
    return math.atan2(float(q["z"]), float(q["w"])) * 2.0 if q else 0.0
