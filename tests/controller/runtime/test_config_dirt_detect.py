"""Tests the ``[dirt_detect]`` section of the fleet config: the closed-loop rule's
parameters, their defaults, and errors that name the key."""

from __future__ import annotations

import copy
from typing import Any

import pytest

from controller.robot.dirtdetect import DEFAULT_DIRT_DETECT
from controller.runtime.config import ConfigError, parse_config

BASE: dict[str, Any] = {
    "fleet": {"name": "f", "state_dir": "/tmp/cleanfleet-test-state"},
    "robots": [{"name": "r1", "oi": "/dev/ttyUSB0", "dock": [0, 0, 0]}],
}


def _with(section: dict[str, Any] | None) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    if section is not None:
        d["dirt_detect"] = section
    return d


def test_defaults_when_the_section_is_absent() -> None:
    assert parse_config(_with(None), "fleet.toml").dirt_detect == DEFAULT_DIRT_DETECT
    assert not DEFAULT_DIRT_DETECT.enabled


def test_values_are_read() -> None:
    got = parse_config(
        _with({"enabled": True, "take_per_pass": 0.8, "max_passes": 2, "threshold_per_m2": 5}),
        "fleet.toml",
    ).dirt_detect
    assert got.enabled and got.take_per_pass == 0.8 and got.max_passes == 2
    assert got.threshold_per_m2 == 5.0 and got.prior_weight == DEFAULT_DIRT_DETECT.prior_weight


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ({"take_per_pass": 2.0}, "dirt_detect.take_per_pass"),
        ({"bogus": 1}, "dirt_detect.bogus"),
        ({"max_passes": 1.5}, "dirt_detect.max_passes"),
        ({"max_passes": 0}, "dirt_detect.max_passes"),
        ({"enabled": "yes"}, "dirt_detect.enabled"),
        ({"min_battery_frac": "low"}, "dirt_detect.min_battery_frac"),
    ],
)
def test_bad_values_name_the_file_and_key(section: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError, match=rf"fleet\.toml: {key}"):
        parse_config(_with(section), "fleet.toml")
