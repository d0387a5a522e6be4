"""`cleanfleet plan` turns MovingAI and ROS maps into plan JSON and picture; bad input → exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.cli import main
from controller.mapping.starts import default_starts
from controller.robot.turncost import DEFAULT_TURN_S
from planner.grid import Grid
from planner.plan import Plan

MAP = """type octile
height 6
width 8
map
........
........
..@@....
..@@....
........
......@@
"""


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    m = tmp_path / "room.map"
    m.write_text(MAP)
    dirt = np.random.default_rng(0).gamma(0.6, 25.0, size=(6, 8))
    npy = tmp_path / "dirt.npy"
    np.save(npy, dirt)
    csv = tmp_path / "dirt.csv"
    np.savetxt(csv, dirt, delimiter=",")
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((5, 8)))
    return {"map": m, "npy": npy, "csv": csv, "bad": bad, "dir": tmp_path}


def test_grid_info_prints_the_shape(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["plan", "--map", str(files["map"]), "--grid-info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["rows"], info["cols"], info["n_free"]) == (6, 8, 42)


def test_plan_writes_json_and_png(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = files["dir"] / "plan.json"
    png = files["dir"] / "plan.png"
    rc = main(
        ["plan", "--map", str(files["map"]), "--dirt", str(files["csv"]), "--robots", "2",
         "--starts", "0,0", "5,0", "--out", str(out), "--png", str(png)]
    )  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    d = json.loads(out.read_text())
    assert d["grid"]["free"][2] == "..##...."
    assert [r["start"] for r in d["robots"]] == [[0, 0], [5, 0]]
    p = Plan.from_json(d)
    assert sum(len(r.region) for r in p.robots) == 42
    assert p.makespan_s >= p.lower_bound_s
    # The robots' times count their turns at the fleet's turn cost until it has its own.
    assert p.turn_s == DEFAULT_TURN_S
    for r in p.robots:
        assert r.time_s == pytest.approx(r.moves * p.step_s + r.turns * p.turn_s + sum(r.dwell_s))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plan_on_a_ros_map_with_default_starts(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.mapping.mapfiles import save_ros_map

    occ = np.zeros((48, 64), dtype=np.int8)  # 2.4 x 3.2 m at 0.05 m/px
    occ[:, 30:34] = 100
    occ[20:28, 30:34] = 0  # a door in the wall
    yaml = files["dir"] / "ros.yaml"
    save_ros_map(yaml, occ, 0.05)
    # The fleet's 0.3 m cells by default; this test's arithmetic is on 0.4 m ones.
    assert main(["plan", "--map", str(yaml), "--grid-info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["cell_size_m"] == 0.3 and (info["rows"], info["cols"]) == (8, 10)
    assert main(["plan", "--map", str(yaml), "--grid-info", "--cell-size", "0.4"]) == 0
    info = json.loads(capsys.readouterr().out)
    grid_rows, grid_cols = info["rows"], info["cols"]
    assert (grid_rows, grid_cols) == (6, 8)  # 0.4 m cells
    dirt = files["dir"] / "ros_dirt.npy"
    np.save(dirt, np.full((grid_rows, grid_cols), 20.0))
    out = files["dir"] / "ros_plan.json"
    rc = main(
        [
            "plan",
            "--map",
            str(yaml),
            "--dirt",
            str(dirt),
            "--robots",
            "2",
            "--out",
            str(out),
            "--method",
            "paper",
            "--cell-size",
            "0.4",
        ]
    )
    assert rc == 0
    d = json.loads(out.read_text())
    assert len(d["robots"]) == 2 and d["method"] == "paper"


def test_default_starts_spread_far_apart() -> None:
    grid = Grid(np.ones((5, 9), dtype=bool))
    assert default_starts(grid, 2) == [(0, 0), (4, 8)]
    assert default_starts(grid, 1) == [(0, 0)]


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--dirt", "{npy}", "--robots", "2", "--map", "{dir}/missing.map"], "map file not found"),
        (["--dirt", "{dir}/missing.npy", "--robots", "2"], "dirt file not found"),
        (["--dirt", "{bad}", "--robots", "2"], "shape"),
        (["--dirt", "{npy}", "--starts", "2,2"], "wall"),
        (["--dirt", "{npy}", "--starts", "9,0"], "outside"),
        (["--dirt", "{npy}", "--starts", "a,b"], "R,C"),
        (["--dirt", "{npy}", "--robots", "43"], "43 robots"),
        (["--dirt", "{npy}", "--robots", "0"], "--robots"),
        (["--dirt", "{npy}", "--robots", "3", "--starts", "0,0"], "--starts"),
        (["--robots", "2"], "--dirt"),
        (["--dirt", "{npy}", "--robots", "2", "--turn-s", "-1"], "--turn-s"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str], extra: list[str], needle: str
) -> None:
    fmt = {k: str(v) for k, v in files.items()}
    args = [a.format(**fmt) for a in extra]
    if "--map" not in args:
        args = ["--map", str(files["map"]), *args]
    rc = main(["plan", *args, "--out", str(files["dir"] / "o.json")])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1
    assert needle in err
    assert not (files["dir"] / "o.json").exists()


def test_dwell_follows_the_cell_size(files: dict[str, Path]) -> None:
    # The same dirt density on cells half as wide: a quarter of the counts per cell, and
    # each cell dwells a quarter as long (the paper's table is per 0.4 m cell).
    seconds = {}
    for cell, counts in ((0.4, 40.0), (0.2, 10.0)):
        dirt = files["dir"] / f"flat-{cell}.npy"
        np.save(dirt, np.full((6, 8), counts))
        out = files["dir"] / f"flat-{cell}.json"
        rc = main(
            ["plan", "--map", str(files["map"]), "--dirt", str(dirt), "--robots", "1",
             "--cell-size", str(cell), "--out", str(out)]
        )  # fmt: skip
        assert rc == 0
        p = Plan.from_json(json.loads(out.read_text()))
        seconds[cell] = max(p.robots[0].dwell_s)
    assert seconds[0.4] == 2.0  # [40, 52) -> 2 s
    assert seconds[0.2] == pytest.approx(seconds[0.4] / 4)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0, 100), min_size=1, max_size=200), st.floats(1.5, 20))
def test_a_few_outliers_do_not_wash_out_the_dirt_map(values: list[float], k: float) -> None:
    from controller.eval.plan_picture import dirt_scale

    d = np.array(values)
    free = np.ones(d.shape, dtype=bool)
    vmax, extend = dirt_scale(d, free)
    p99 = float(np.percentile(d, 99))
    if vmax is None:
        assert extend == "neither" and (d.max() < 1.5 * p99 or p99 == 0)
    else:
        assert extend == "max" and vmax == pytest.approx(p99) and d.max() >= 1.5 * p99
    # One cell k times the 99th percentile of an even floor is clipped, the floor is not.
    even = np.concatenate([np.full(300, 10.0), [10.0 * k]])
    vmax, extend = dirt_scale(even, np.ones(even.shape, dtype=bool))
    assert vmax == pytest.approx(10.0) and extend == "max"
    assert dirt_scale(np.full(5, 3.0), np.ones(5, dtype=bool)) == (None, "neither")
    assert dirt_scale(np.full(5, 3.0), np.zeros(5, dtype=bool)) == (None, "neither")
