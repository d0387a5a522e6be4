"""Scores localization against the simulator's truth on the laser's clock, and checks the files."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.eval.replay import RunRecord
from controller.eval.run_pictures import write_localization
from controller.eval.truthscore import laser_origins, localization_scores, map_error

F64 = npt.NDArray[np.float64]


ORIGIN_S = 3.36  # the laser was reset (its stamps start) this long into the world's time


def _truth(n: int = 400, dt: float = 0.25, origin: float | None = ORIGIN_S) -> list[dict[str, Any]]:
    """One robot driving a 2 m circle at 0.3 m/s, as truth lines of the world's time."""
    out = []
    for k in range(n):
        t = k * dt
        a = 0.15 * t
        robot: dict[str, Any] = {"name": "r1", "pose": [2 * math.cos(a), 2 * math.sin(a), a]}
        if origin is not None:
            robot["laser_timer_origin_s"] = origin
        out.append({"t": t, "robots": [robot]})
    return out


def _on_circle(t: F64) -> tuple[F64, F64]:
    a = 0.15 * t
    return 2 * np.cos(a), 2 * np.sin(a)


def _trace(world_t: F64, host_t: F64, bias_m: float = 0.0) -> F64:
    """Matched poses at world times ``world_t``, stamped by the controller at ``host_t`` and
    by the laser at its own clock (counting from ORIGIN_S)."""
    x, y = _on_circle(world_t)
    return np.column_stack((host_t, x + bias_m, y, 0.15 * world_t, world_t - ORIGIN_S))


@given(
    lag=st.lists(st.floats(0.0, 1.5), min_size=2, max_size=6),
    offset=st.floats(-5000.0, 5000.0),
)
@settings(max_examples=30, deadline=None)
def test_a_world_falling_behind_does_not_look_like_a_lost_robot(
    lag: list[float], offset: float
) -> None:
    """The controller's clock runs ahead of the world's by a lag that changes during the
    run (the world caught up, fell behind): perfect estimates score zero on the laser's
    clock, and are off on the host clock however it is aligned."""
    from controller.eval.truthscore import _truth_tracks

    laser_t = np.arange(1.0, 95.0, 0.2)
    # Piecewise-constant lag over the run.
    pieces = np.array_split(np.arange(laser_t.size), len(lag))
    shift = np.concatenate([np.full(p.size, v) for p, v in zip(pieces, lag, strict=True)])
    host_t = laser_t - offset + shift
    truth = _truth()
    laser, host, used = localization_scores(
        {"r1": _trace(laser_t, host_t)}, _truth_tracks(truth), offset, laser_origins(truth)
    )
    assert laser["r1"].size == laser_t.size
    assert float(laser["r1"].max()) < 1e-3  # the truth interpolated between 0.25 s lines
    spread = max(lag) - min(lag)
    if spread > 0.1:
        # 0.3 m/s: a constant offset cannot fit lags that differ by more than 0.1 s.
        assert float(np.sqrt(np.mean(host["r1"] ** 2))) > 0.003
    assert used is not None


def test_a_robot_really_off_is_off_on_both_clocks() -> None:
    from controller.eval.truthscore import _truth_tracks

    laser_t = np.arange(1.0, 95.0, 0.2)
    truth = _truth()
    laser, host, _ = localization_scores(
        {"r1": _trace(laser_t, laser_t + 100.0, bias_m=0.2)},
        _truth_tracks(truth),
        -100.0,
        laser_origins(truth),
    )
    assert np.allclose(laser["r1"], 0.2, atol=1e-3)
    assert float(np.sqrt(np.mean(host["r1"] ** 2))) > 0.19


def test_scans_without_a_laser_clock_are_scored_on_the_host_clock_only() -> None:
    from controller.eval.truthscore import _truth_tracks

    laser_t = np.arange(1.0, 95.0, 0.2)
    tr = _trace(laser_t, laser_t)
    tr[:, 4] = np.nan  # e.g. scans from a log
    truth = _truth()
    laser, host, _ = localization_scores(
        {"r1": tr}, _truth_tracks(truth), 0.0, laser_origins(truth)
    )
    assert laser["r1"].size == 0 and host["r1"].size == laser_t.size
    # A world that does not say where its lasers count from: host clock only.
    plain = _truth(origin=None)
    laser, host, _ = localization_scores(
        {"r1": _trace(laser_t, laser_t)}, _truth_tracks(plain), 0.0, laser_origins(plain)
    )
    assert laser == {} and host["r1"].size == laser_t.size


def test_a_laser_reset_mid_run_moves_the_origin() -> None:
    """The laser restarts at world time 50 s and counts from there: both halves of the trace
    map to the right world times."""
    from controller.eval.truthscore import _truth_tracks

    truth = _truth()
    for line in truth:
        if line["t"] >= 50.0:
            line["robots"][0]["laser_timer_origin_s"] = 50.0
    world_t = np.arange(1.0, 95.0, 0.2)
    tr = _trace(world_t, world_t)
    late = world_t >= 50.0
    tr[late, 4] = world_t[late] - 50.0
    laser, _, _ = localization_scores({"r1": tr}, _truth_tracks(truth), 0.0, laser_origins(truth))
    assert laser["r1"].size == world_t.size and float(laser["r1"].max()) < 1e-3


def test_write_localization_writes_the_csv_and_the_picture(tmp_path: Path) -> None:
    laser_t = np.arange(1.0, 95.0, 0.5)
    tr = _trace(laser_t, laser_t + 7.0, bias_m=0.05)
    files = write_localization(tmp_path, RunRecord(tmp_path / "x.mcap", _truth(), {"r1": tr}))
    assert files == ["localization.csv", "localization.png"]
    assert (tmp_path / "localization.png").stat().st_size > 1000
    rows = list(csv.DictReader((tmp_path / "localization.csv").open()))
    assert len(rows) == laser_t.size
    assert {r["robot"] for r in rows} == {"r1"}
    assert all(abs(float(r["error_m"]) - 0.05) < 1e-3 for r in rows)
    # Without truth there is nothing to score and nothing is written.
    assert write_localization(tmp_path / "none", RunRecord(tmp_path, [], {"r1": tr})) == []


def test_map_error_is_zero_for_the_world_itself_and_shows_a_shifted_map() -> None:
    from controller.sim.worldfile import load_world

    world, _ = load_world()  # the shipped factory floor
    occ = np.where(world.occupied, 100, 0).astype(np.int8)
    same = map_error(occ, world.resolution, (*world.origin, 0.0), world)
    assert same["mean_m"] == 0.0 and same["over_10cm_frac"] == 0.0
    assert same["occupied_px"] == int(world.occupied.sum())
    # The same map placed 20 cm east: the faces of walls and machines are 20 cm off (most of
    # the world's solid is deep inside the padded border and still lands on solid).
    shifted = map_error(occ, world.resolution, (world.origin[0] + 0.2, world.origin[1], 0.0), world)
    assert shifted["over_10cm_frac"] > 0.03 and shifted["mean_m"] > 0.005
    # The rigid fit finds the shift back (and no turn), and what is left is what the
    # unshifted map had.
    fit = shifted["rigid_fit"]
    assert abs(fit["rotation_deg"]) < 0.1
    assert abs(fit["shift_m"][0] + 0.2) < 0.02 and abs(fit["shift_m"][1]) < 0.02
    assert fit["mean_after_m"] < 0.005
    assert abs(same["rigid_fit"]["rotation_deg"]) < 0.1
