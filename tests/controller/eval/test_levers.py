"""Tests the experiment's levers for arm (c) -- edge passes, closed-loop Dirt Detect and strip
cells driven again -- from the command line to the fleet's options, and that the paper's arm
never gets them."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.eval.arms import ArmSpec
from controller.eval.experiment import replay_argv
from controller.eval.fleet_arms import fleet_options
from controller.sim.worldfile import DEFAULT_WORLD

WORLD = str(DEFAULT_WORLD)


def test_fleet_options_follow_the_levers() -> None:
    c = fleet_options(WORLD, 1, "default")
    assert c.edge_passes and not c.dirt_detect.enabled  # the fleet's defaults
    c = fleet_options(WORLD, 1, "default", edges=False)
    assert not c.edge_passes
    c = fleet_options(WORLD, 1, "default", edges=True, closed_loop=True)
    assert c.edge_passes and c.dirt_detect.enabled
    b = fleet_options(WORLD, 1, "paper", edges=True, closed_loop=True)
    assert not b.edge_passes and not b.dirt_detect.enabled
    assert fleet_options(WORLD, 1, "default").strip_again_m == 0.0
    assert fleet_options(WORLD, 1, "default", strips_m=0.05).strip_again_m == 0.05
    assert fleet_options(WORLD, 1, "paper", strips_m=0.05).strip_again_m == 0.0
    assert not fleet_options(WORLD, 1, "default").wall_follow
    assert fleet_options(WORLD, 1, "default", wall_follow=True).wall_follow
    assert not fleet_options(WORLD, 1, "paper", wall_follow=True).wall_follow


def test_a_replay_carries_the_levers_of_arm_c_only(tmp_path: Path) -> None:
    c = ArmSpec("c", 5, world=WORLD, edges=True, closed_loop=True)
    argv = replay_argv(c, tmp_path)
    assert "--edges" in argv and "--closed-loop" in argv
    assert "--edges" not in replay_argv(c, tmp_path, survey_only=True)
    plain = replay_argv(ArmSpec("c", 5, world=WORLD), tmp_path)
    assert "--edges" in plain and "--closed-loop" not in plain  # the fleet's defaults
    bare = replay_argv(ArmSpec("c", 5, world=WORLD, edges=False), tmp_path)
    assert "--no-edges" in bare
    b = ArmSpec("b", 5, world=WORLD, edges=True, closed_loop=True)
    assert "--edges" not in replay_argv(b, tmp_path)
    strips = replay_argv(ArmSpec("c", 5, world=WORLD, strips_m=0.05), tmp_path)
    assert strips[strips.index("--strips") + 1] == "0.05"
    assert "--strips" not in plain
    follow = replay_argv(ArmSpec("c", 5, world=WORLD, wall_follow=True), tmp_path)
    assert "--wall-follow" in follow and "--wall-follow" not in plain
    assert "--wall-follow" not in replay_argv(
        ArmSpec("c", 5, world=WORLD, wall_follow=True), tmp_path, survey_only=True
    )
    with pytest.raises(ValueError, match="strips_m"):
        ArmSpec("c", 5, world=WORLD, strips_m=-0.1)
