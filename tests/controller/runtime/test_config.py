"""Fleet config validation: every error names the file and the key; the example is valid."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.fleet.options import FleetOptions
from controller.runtime.config import ConfigError, load_config, parse_config
from planner.dwell import PAPER_DWELL

EXAMPLE = Path(__file__).resolve().parents[3] / "config" / "fleet.example.toml"
GOOD: dict[str, Any] = {
    "fleet": {"name": "f1"},
    "robots": [{"name": "r1", "oi": "socket://127.0.0.1:1", "dock": [0, 0, 0]}],
}

# (path into the document, a bad value, the key the error must name)
BREAKS: list[tuple[tuple[Any, ...], Any, str]] = [
    (("fleet", "name"), "", "fleet.name"),
    (("fleet", "name"), "has space", "fleet.name"),
    (("fleet", "name"), 7, "fleet.name"),
    (("fleet", "cell_size_m"), 0.0, "fleet.cell_size_m"),
    (("fleet", "cell_size_m"), "big", "fleet.cell_size_m"),
    (("fleet", "tcp_control"), "0.0.0.0:80", "fleet.tcp_control"),
    (("fleet", "tcp_control"), "127.0.0.1:99999", "fleet.tcp_control"),
    (("fleet", "log_level"), "loud", "fleet.log_level"),
    (("fleet", "bogus"), 1, "fleet.bogus"),
    (("robots", 0, "oi"), 5, "robots[0].oi"),
    (("robots", 0, "dock"), [0, 0], "robots[0].dock"),
    (("robots", 0, "dock"), [0, 0, "x"], "robots[0].dock[2]"),
    (("robots", 0, "baud"), 9600, "robots[0].baud"),
    (("robots", 0, "enabled"), "yes", "robots[0].enabled"),
    (("robots", 0, "wheels"), 2, "robots[0].wheels"),
    (("motion", "max_speed_m_s"), 0.9, "motion.max_speed_m_s"),
    (("motion", "cleaning_speed_m_s"), -1, "motion.cleaning_speed_m_s"),
    (("battery", "dock_below_pct"), 95, "battery.dock_below_pct"),
    (("battery", "resume_above_pct"), 10, "battery.resume_above_pct"),
    (("dwell", "edges"), [13, 5], "dwell.edges"),
    (("dwell", "seconds"), [0, 1], "dwell.seconds"),
    (("extra",), {}, "extra"),
]


def _set(doc: dict[str, Any], path: tuple[Any, ...], value: Any) -> None:
    node: Any = doc
    for key in path[:-1]:
        if isinstance(key, str):
            node = node.setdefault(key, {})
        else:
            node = node[key]
    node[path[-1]] = value


def test_example_config_is_valid_and_complete() -> None:
    cfg = load_config(EXAMPLE)
    assert cfg.name == "factory" and len(cfg.robots) == 3
    text = EXAMPLE.read_text()
    for key in (
        "state_dir",
        "control_socket",
        "map",
        "cell_size_m",
        "tcp_control",
        "log_level",
        "cleaning_speed_m_s",
        "max_speed_m_s",
        "max_accel_m_s2",
        "dock_below_pct",
        "resume_above_pct",
        "edges",
        "seconds",
        "oi",
        "laser",
        "dock",
        "baud",
        "enabled",
    ):
        assert key in text, f"example does not document {key}"


def test_minimal_config_gets_defaults() -> None:
    cfg = parse_config(copy.deepcopy(GOOD), "x.toml")
    assert cfg.cell_size_m == 0.3 and cfg.motion.cleaning_speed_m_s == 0.4
    assert str(cfg.control_socket) == "/run/cleanfleet/f1/control.sock"
    # The service, the simulator and the experiment all run on the same cell and speed, and
    # the example file shows them.
    opts = FleetOptions()
    assert (opts.cell_size_m, opts.clean_speed_m_s) == (0.3, 0.4)
    example = load_config(EXAMPLE)
    assert (example.cell_size_m, example.motion.cleaning_speed_m_s) == (0.3, 0.4)
    # ... and the same battery thresholds (the example had said 90 % while the fleet used 95).
    assert (example.battery.dock_below_pct, example.battery.resume_above_pct) == (
        100.0 * opts.dock_below_frac,
        100.0 * opts.charged_frac,
    )


@given(st.sampled_from(BREAKS), st.sampled_from(["a.toml", "/etc/cleanfleet/f.toml"]))
def test_every_error_names_key_and_file(brk: tuple[tuple[Any, ...], Any, str], fname: str) -> None:
    path, value, key = brk
    doc = copy.deepcopy(GOOD)
    _set(doc, path, value)
    with pytest.raises(ConfigError) as e:
        parse_config(doc, fname)
    assert e.value.key == key
    assert str(e.value).startswith(f"{fname}: {key}: ")


@given(
    st.dictionaries(
        st.text(min_size=1, max_size=8),
        st.one_of(st.integers(), st.text(max_size=5), st.none().map(lambda _: {})),
        max_size=4,
    )
)
def test_random_documents_error_cleanly(doc: dict[str, Any]) -> None:
    try:
        parse_config(doc, "r.toml")
    except ConfigError as e:
        assert str(e).startswith("r.toml: ")


def test_duplicate_robot_names(tmp_path: Path) -> None:
    doc = copy.deepcopy(GOOD)
    doc["robots"].append(dict(doc["robots"][0]))
    with pytest.raises(ConfigError, match=r"robots\[1\]\.name: duplicate"):
        parse_config(doc, "d.toml")


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[fleet\nname=1")
    with pytest.raises(ConfigError, match=r"bad.toml: <toml>: not valid TOML"):
        load_config(bad)
    assert tomllib.loads(EXAMPLE.read_text())


def test_cli_config_check(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from controller.cli import main

    assert main(["config", "check", str(EXAMPLE)]) == 0
    bad = tmp_path / "b.toml"
    bad.write_text('[fleet]\nname = "x"\n[[robots]]\nname = "r1"\noi = "socket://h:1"\n')
    assert main(["config", "check", str(bad)]) == 2
    assert "robots[0].dock: missing" in capsys.readouterr().err


def test_every_tuning_key_reaches_the_fleet() -> None:
    from controller.app.service import options_of

    doc = copy.deepcopy(GOOD)
    doc["fleet"]["cell_size_m"] = 0.35
    doc["motion"] = {"cleaning_speed_m_s": 0.3, "max_speed_m_s": 0.45, "max_accel_m_s2": 0.8}
    doc["battery"] = {"dock_below_pct": 25, "resume_above_pct": 80}
    doc["dwell"] = {"edges": [5, 10], "seconds": [0, 2, 4]}
    opts = options_of(parse_config(doc, "x.toml"))
    assert (opts.cell_size_m, opts.clean_speed_m_s, opts.max_accel_m_s2) == (0.35, 0.3, 0.8)
    assert opts.dock_below_frac == pytest.approx(0.25)
    assert opts.charged_frac == pytest.approx(0.8)
    assert opts.dwell_table.edges == (5, 10) and opts.dwell_table.seconds == (0, 2, 4)
    # The defaults a file without these keys gets are the fleet's own, the dwell the paper's.
    base = options_of(parse_config(copy.deepcopy(GOOD), "x.toml"))
    assert base.dwell_table == PAPER_DWELL
    fleet_default = FleetOptions()
    assert base.cell_size_m == fleet_default.cell_size_m
    assert base.clean_speed_m_s == fleet_default.clean_speed_m_s
    assert base.max_accel_m_s2 == fleet_default.max_accel_m_s2
    assert base.charged_frac == fleet_default.charged_frac
    assert base.dock_below_frac == fleet_default.dock_below_frac
