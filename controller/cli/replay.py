"""Implements `cleanfleet replay`, which rebuilds a recording's truth-scored exports from its
MCAP file alone.

From a ``recording.mcap`` (``cleanfleet sim``'s, or a mission's of ``cleanfleet run``):
``localization.csv`` and ``localization.png`` (each matched pose against the simulator's
truth), ``dirt_left.png`` (the true dirt at the end) and ``replay.json`` (messages per topic,
each robot's localization error on the laser's and on the controller's clock), the same as
the run directory's, since those are made from the recording too.  A recording without truth
(a real robot's mission) gives the counts and the matched poses' number only.  Not to be
confused with ``cleanfleet experiment --replay``, which runs one arm of an experiment again.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="an MCAP file cleanfleet wrote")
    parser.add_argument(
        "--out", type=Path, default=None, help="where the exports go (default: FILE-replay/)"
    )


def replay(path: Path, out: Path) -> dict[str, Any]:
    """Write the exports of the recording at ``path`` into ``out``; return ``replay.json``."""
    from controller.eval.replay import read_recording
    from controller.eval.run_pictures import write_dirt_left, write_localization
    from controller.eval.truthscore import _rmse, _truth_tracks, laser_origins, localization_scores

    record = read_recording(path)
    out.mkdir(parents=True, exist_ok=True)
    files = write_localization(out, record) + write_dirt_left(out, record.truth)
    robots: dict[str, dict[str, Any]] = {
        n: {"matched_poses": len(tr)} for n, tr in record.traces.items()
    }
    tracks = _truth_tracks(record.truth)
    if tracks:
        laser, host, offset = localization_scores(
            record.traces, tracks, record.clock_offset, laser_origins(record.truth)
        )
        for n, r in robots.items():
            r["localization_rmse_m"] = _rmse(laser.get(n))
            r["localization_rmse_host_clock_m"] = _rmse(host.get(n))
    else:
        offset = None
    summary: dict[str, Any] = {
        "recording": str(path),
        "messages": record.messages,
        "truth_lines": len(record.truth),
        "clock_offset_s": record.clock_offset,
        "clock_offset_aligned_s": offset,
        "robots": robots,
        "files": [*files, "replay.json"],
    }
    (out / "replay.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def run(args: argparse.Namespace) -> int:
    from controller.eval.replay import RecordingError

    path: Path = args.recording
    out: Path = args.out or path.with_name(f"{path.stem}-replay")
    try:
        summary = replay(path, out)
    except RecordingError as exc:
        print(f"cleanfleet replay: {exc}", file=sys.stderr)
        return 2
    for name, r in summary["robots"].items():
        rmse = r.get("localization_rmse_m")
        err = "no truth" if rmse is None else f"localization {100 * rmse:.1f} cm rms"
        print(f"{name}: {r['matched_poses']} matched poses, {err}")
    if not summary["truth_lines"]:
        print("no simulator truth in this recording: nothing to score")
    print(f"{', '.join(summary['files'])} -> {out}")
    return 0
