"""Runs the paper's experiment in miniature, as two runs on a small room in virtual time."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.cli import main as cli_main
from controller.eval.arms import ARMS, ArmSpec
from controller.eval.experiment import (
    MAX_JOBS,
    ExperimentConfig,
    default_jobs,
    run_arm,
    run_experiment,
    run_seeds,
)
from controller.eval.plots import write_figures
from controller.eval.tables import check_targets, markdown_table, summarise, targets_text
from controller.fleet.options import FleetOptions

ROOM_W_PX, ROOM_H_PX = 60, 48  # 3.0 m x 2.4 m at 5 cm


def small_world(tmp: Path) -> Path:
    """A 3 m x 2.4 m room with two docks on the south wall and two dirty spots."""
    img = np.full((ROOM_H_PX, ROOM_W_PX), 254, dtype=np.uint8)
    img[:2, :] = img[-2:, :] = img[:, :2] = img[:, -2:] = 0
    header = f"P5\n{ROOM_W_PX} {ROOM_H_PX}\n255\n".encode()
    (tmp / "room.pgm").write_bytes(header + img.tobytes())
    (tmp / "room.yaml").write_text(
        "image: room.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    spec = {
        "name": "room",
        "map": "room.yaml",
        "resolution": 0.05,
        "docks": [
            {"name": "d1", "pose": [1.0, 0.36, -math.pi / 2]},
            {"name": "d2", "pose": [2.0, 0.36, -math.pi / 2]},
        ],
        "dirt": {
            "cycle_s": 3600,
            "initial_cycles": 1,
            "background": 2,
            "hotspots": [
                {"center": [0.8, 1.8], "peak": 60, "sigma": 0.3},
                {"center": [2.3, 1.4], "peak": 35, "sigma": 0.3},
            ],
        },
    }
    path = tmp / "room.json"
    path.write_text(json.dumps(spec))
    return path


def _numbers(result: dict[str, Any]) -> dict[str, Any]:
    """A result without its wall and CPU time (the only things allowed to differ on replay)."""
    return {k: v for k, v in result.items() if k not in ("wall_s", "cpu_s")}


def test_run_seeds_are_stable_and_distinct() -> None:
    ten = run_seeds(7, 10)
    assert run_seeds(7, 2) == ten[:2]
    assert len(set(ten)) == 10
    assert run_seeds(8, 2) != ten[:2]
    with pytest.raises(ValueError, match="seed"):
        run_seeds(-1, 2)
    with pytest.raises(ValueError, match="runs"):
        run_seeds(0, 0)


def test_an_experiment_runs_one_arm_process_per_usable_cpu() -> None:
    n = default_jobs()
    assert 1 <= n <= MAX_JOBS and ExperimentConfig().jobs == n
    if hasattr(os, "sched_getaffinity"):
        assert n == min(MAX_JOBS, len(os.sched_getaffinity(0)))


def test_specs_reject_out_of_range() -> None:
    with pytest.raises(ValueError, match="arm"):
        ArmSpec("z", 1)
    with pytest.raises(ValueError, match="robots"):
        ArmSpec("b", 1, robots=0)
    with pytest.raises(ValueError, match="jobs"):
        ExperimentConfig(jobs=0)
    with pytest.raises(ValueError, match="arms"):
        ExperimentConfig(arms=("q",))
    # The factory has three docks: a fourth fleet robot would have none to go home to.
    with pytest.raises(ValueError, match=r"robots must be in 1\.\.3 for factory\.json"):
        ExperimentConfig(robots=4)
    with pytest.raises(ValueError, match=r"robots must be in 1\.\.3"):
        ArmSpec("c", 1, robots=4)
    assert ExperimentConfig(robots=4, arms=("a",)).robots == 4  # the built-in arm is alone


@pytest.fixture(scope="module")
def miniature(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path, Path]:
    tmp = tmp_path_factory.mktemp("experiment")
    world = small_world(tmp)
    cfg = ExperimentConfig(runs=2, robots=2, world=str(world), seed=3, jobs=2)
    out = tmp / "out"
    lines: list[str] = []
    results = run_experiment(cfg, out, log=lines.append)
    # Every arm of every run, and each fleet arm's survey.
    assert len(lines) == 2 * (len(cfg.arms) + 2)
    return results, out, world


def test_results_structure(miniature: tuple[dict[str, Any], Path, Path]) -> None:
    _results, out, _ = miniature
    saved = json.loads((out / "results.json").read_text())
    assert saved["schema"] == "cleanfleet.experiment/1"
    assert saved["config"]["runs"] == 2
    assert [r["seed"] for r in saved["runs"]] == run_seeds(3, 2)
    for run in saved["runs"]:
        for arm, res in run["arms"].items():
            assert arm in ARMS and res["arm"] == arm and res["seed"] == run["seed"]
            assert res["duration_s"] > 0
            assert res["all_docked"], "the built-in cycle ends on the dock"
            # Battery from the robot's own packets: integer mAh, % of the reported capacity.
            for r in res["robots"]:
                assert r["battery_used_mah"] == r["battery_start_mah"] - r["battery_end_mah"] > 0
                pct = 100 * r["battery_used_mah"] / r["battery_capacity_mah"]
                assert r["battery_used_pct"] == pytest.approx(pct)
            d = res["dirt"]
            assert d["deposited_during"] == 0  # the deposit only, by default
            assert d["initial"] == pytest.approx(d["removed"] + d["remaining"])
            assert 0 < d["remaining_frac"] < 1
            # Of what is left, the share no inlet passed over: part of it, and more than
            # none on a floor this size (the bands along the walls, the lanes' strips).
            assert 0 < d["remaining_unpassed_frac"] < d["remaining_frac"]
            assert d["remaining_unpassed"] == pytest.approx(
                d["remaining_unpassed_frac"] * (d["initial"] + d["deposited_during"])
            )
            assert 0 < res["coverage"] <= 1
            assert "--replay" in run["replay"][arm]
            # The physics' floor for this arm's own cleaning time, and what 2 % would take.
            bound = res["dirt_bound"]
            assert bound["cleaning_robot_s"] <= res["n_robots"] * res["sim_s"]
            assert 0 <= bound["least_remaining_frac"] < d["remaining_frac"]
            assert bound["robot_s_for_target"] > 0
            # The paper's table driven perfectly: a property of the deposit, not of the arm.
            assert (
                bound["paper_table_pass_frac"]
                == run["arms"]["a"]["dirt_bound"]["paper_table_pass_frac"]
            )
            assert 0 < bound["paper_table_pass_frac"] < 1
        b, c = run["arms"]["b"], run["arms"]["c"]
        # A survey per fleet arm, of the same survey world; the same deposit for all three.
        assert b["survey"]["survey_seed"] == c["survey"]["survey_seed"]
        assert b["survey"]["status"] == c["survey"]["status"] == "done"
        for res in (b, c):
            survey = out / f"run-{run['run']:02d}" / f"survey-{res['arm']}" / "survey.json"
            info = json.loads(survey.read_text())
            assert info["method"] == res["method"]
            # Either arm's survey splits the floor into equal work: the paper's partition,
            # balancing the dirt no survey has seen yet, gave it all to one robot.
            first = info["mission"]["plans"][0]
            assert first["tag"] == "survey" and len(first["robots"]) == 2
            # (Its makespan counts turns at the fleet's turn cost, its lower bound none: the
            # shares' balance says it.  All to one robot of two is 2.0.)
            assert first["max_over_mean"] <= 1.25, first
            assert first["turn_s"] == FleetOptions().plan_turn_s, first  # a fresh store
        assert b["n_robots"] == c["n_robots"] == 2 and len(b["robots"]) == 2
        assert b["method"] == "paper" and c["method"] == "default"
        assert run["arms"]["a"]["dirt"]["initial"] == b["dirt"]["initial"] == c["dirt"]["initial"]
        for res in (b, c):
            assert res["mission"]["status"] == "done"
            # Localization audited against the truth, once a second, for every robot.
            for name, loc in res["localization"].items():
                assert loc["samples"] >= 0.5 * res["duration_s"], name
                assert 0 <= loc["rmse_m"] <= loc["max_m"] < 0.5, name
            assert res["battery_used_mah"] == sum(r["battery_used_mah"] for r in res["robots"])
            plan = json.loads(
                (out / f"run-{run['run']:02d}" / f"plan-{res['arm']}.json").read_text()
            )
            assert plan["method"] == res["method"] and len(plan["robots"]) == 2
    assert set(saved["targets"]) >= {"b_duration_over_a", "c_duration_s_over_b"}
    bound = saved["targets"]["b_dirt_remaining_pct"]["bound"]
    assert bound["makespan_for_2pct_s"] > 0 and bound["duration_limit_s"] > 0
    assert "the paper's dwell table" in targets_text(saved["targets"])
    table = markdown_table(saved["summary"])
    assert "least possible dirt (%)" in table and "localization RMSE" in table
    assert table.splitlines()[2].endswith("| — |")  # the built-in robot has no estimate
    s = saved["summary"]["a"]
    assert s["n"] == 2
    vals = s["duration_s"]["values"]
    assert s["duration_s"]["mean"] == pytest.approx(np.mean(vals))
    assert s["duration_s"]["std"] == pytest.approx(np.std(vals, ddof=1))
    # Runs differ (different seeds) but share a world.
    a0, a1 = (r["arms"]["a"] for r in saved["runs"])
    assert a0["dirt"]["initial"] != a1["dirt"]["initial"]


def test_same_seed_same_deposit_across_arms(tmp_path: Path) -> None:
    from controller.sim.inprocess import SimWorld
    from controller.sim.worldfile import load_world

    world = small_world(tmp_path)
    grids = []
    for n in (1, 2):
        w, settings = load_world(world)
        grids.append(SimWorld(w, n, seed=99, dirt=settings).dirt_grid())
    np.testing.assert_array_equal(grids[0], grids[1])


def test_replay_gives_identical_numbers(miniature: tuple[dict[str, Any], Path, Path]) -> None:
    results, _out, world = miniature
    run = results["runs"][1]
    again, _ = run_arm(ArmSpec("a", run["seed"], 1, str(world)))
    assert _numbers(again) == _numbers(run["arms"]["a"])


def test_fleet_arm_replays_with_its_own_survey(
    miniature: tuple[dict[str, Any], Path, Path],
) -> None:
    results, _out, world = miniature
    run = results["runs"][0]
    # No survey directory given: the replay surveys again from the seed and must land on the
    # same numbers as the experiment, whose survey ran in a process of its own.
    again, arrays = run_arm(ArmSpec("c", run["seed"], 2, str(world)))
    plan = again.pop("plan")
    assert _numbers(again) == _numbers(run["arms"]["c"])
    assert arrays["expected_dirt"].shape == (plan["grid"]["rows"], plan["grid"]["cols"])


def test_replay_cli_prints_and_saves(
    miniature: tuple[dict[str, Any], Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    results, _, world = miniature
    seed = results["runs"][0]["seed"]
    code = cli_main(
        ["experiment", "--replay", str(seed), "--arm", "a", "--world", str(world),
         "--out", str(tmp_path)]
    )  # fmt: skip
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert _numbers(printed) == _numbers(results["runs"][0]["arms"]["a"])
    assert (tmp_path / "arm-a.json").is_file() and (tmp_path / "arm-a.npz").is_file()


def test_cli_rejects_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["experiment", "--world", str(tmp_path / "nope.json")]) == 2
    assert "not found" in capsys.readouterr().err
    world = small_world(tmp_path)
    assert cli_main(["experiment", "--world", str(world), "--replay", "1"]) == 2
    assert "--arm" in capsys.readouterr().err
    assert cli_main(["experiment", "--world", str(world), "--robots", "2", "--jobs", "0"]) == 2
    assert "jobs" in capsys.readouterr().err
    # Three robots (the default) on a world of two docks: said before any run starts.
    assert cli_main(["experiment", "--world", str(world)]) == 2
    assert "robots must be in 1..2 for room.json" in capsys.readouterr().err
    assert cli_main(["experiment", "--world", str(world), "--replay", "1", "--arm", "c"]) == 2
    assert "a dock per robot" in capsys.readouterr().err


def test_figures_written(miniature: tuple[dict[str, Any], Path, Path]) -> None:
    results, out, _ = miniature
    paths = write_figures(results, out)
    names = {p.name for p in paths}
    assert names == {"fig6.png", "run-maps.png", "run-00-plan-b.png", "run-00-plan-c.png"}
    for p in paths:
        assert p.stat().st_size > 10_000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table_and_targets() -> None:
    def arm(duration: float, battery: float, left: float) -> dict[str, Any]:
        return {
            "duration_s": duration,
            "battery_used_pct": battery,
            "battery_used_mah": battery * 20.68,
            "dirt": {"removed": 100.0, "remaining_frac": left},
            "coverage": 0.9,
            "all_docked": True,
        }

    runs = [
        {"arms": {"a": arm(1000, 30, 0.5), "b": arm(350, 33, 0.01), "c": arm(300, 30, 0.01)}},
        {"arms": {"a": arm(1100, 31, 0.5), "b": arm(390, 35, 0.02), "c": arm(320, 31, 0.005)}},
    ]
    summary = summarise(runs, ("a", "b", "c"))
    assert summary["b"]["duration_s"]["mean"] == 370
    targets = check_targets(summary)
    assert targets["b_duration_over_a"]["met"]  # 370 / 1050
    assert targets["b_battery_over_a"]["met"]
    assert targets["b_dirt_remaining_pct"]["met"]  # 1.5 %
    assert targets["c_duration_s_over_b"]["met"]
    assert targets["c_minus_b_dirt_remaining_pct"]["met"]
    runs[0]["arms"]["c"]["dirt"]["remaining_frac"] = 0.5
    assert not check_targets(summarise(runs, ("a", "b", "c")))["c_minus_b_dirt_remaining_pct"][
        "met"
    ]
    table = markdown_table(summary)
    assert table.count("\n") == 4 and "370 ± 28" in table
    # No dirt split in these results: the column says so instead of "nan".
    assert "nan" not in table and "| — |" in table


def test_floor_plan_holds_the_dock_towers(tmp_path: Path) -> None:
    from controller.eval.fleet_arms import floor_plan
    from controller.sim.inprocess import SimWorld
    from controller.sim.worldfile import load_world

    w, settings = load_world(small_world(tmp_path))
    sim = SimWorld(w, 2, seed=1, dirt=settings)
    occ, res, origin = floor_plan(sim)
    assert occ.shape == w.occupied.shape and res == w.resolution
    assert np.array_equal(occ[w.occupied], np.full(int(w.occupied.sum()), 100))
    for d in sim.docks:
        col = int((d.ex - origin[0]) / res)
        row = int((d.ey - origin[1]) / res)
        assert occ[row, col] == 100 and not w.occupied[row, col]
    # Nothing else of the free floor is marked.
    extra = (occ == 100) & ~w.occupied
    assert 0 < extra.sum() <= 2 * 13  # two discs of 8 cm radius on a 5 cm grid


def test_batched_coverage_marks_what_each_tick_would(tmp_path: Path) -> None:
    from controller.eval.measure import CoverageTracker
    from controller.sim.body import FOOTPRINT
    from controller.sim.inprocess import SimWorld
    from controller.sim.worldfile import load_world
    from oi import commands as C

    w, settings = load_world(small_world(tmp_path))
    sim = SimWorld(w, 2, seed=5, dirt=settings)
    for dev in sim.devices:
        dev.receive(C.start() + C.clean())
    tracker = CoverageTracker(sim)
    tracker.BATCH = 97  # batches end mid-run, at odd places
    ref = np.zeros(w.shape, dtype=bool)
    res, (gx, gy), ncols = w.resolution, w.origin, w.shape[1]
    for _ in range(1500):
        sim.step()
        tracker.on_tick(sim)
        for body, dev in zip(sim.bodies, sim.devices, strict=True):
            act = dev.actuators
            if act.vacuum <= 0 and act.main_brush == 0:
                continue
            c, s = math.cos(body.theta), math.sin(body.theta)
            for px, py in FOOTPRINT:
                col = int((body.x + c * px - s * py - gx) / res)
                row = int((body.y + s * px + c * py - gy) / res)
                ref.reshape(-1)[row * ncols + col] = True
    assert ref.sum() > 200  # the robots cleaned
    np.testing.assert_array_equal(tracker.covered, ref)
    assert tracker.coverage == pytest.approx(
        float((ref & tracker.cleanable).sum()) / tracker.cleanable.sum()
    )
