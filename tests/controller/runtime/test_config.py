"""Fleet config validation names the file and the key in every error, and the example is valid."""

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
    (("fleet", "survey_cell_size_m"), 0.05, "fleet.survey_cell_size_m"),
    (("fleet", "survey_cell_size_m"), 3.0, "fleet.survey_cell_size_m"),
    (("fleet", "strip_again_m"), -0.1, "fleet.strip_again_m"),
    (("fleet", "strip_again_m"), "wide", "fleet.strip_again_m"),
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
    (("robots", 0, "oi"), "htp:/nonsense", "robots[0].oi"),
    (("robots", 0, "oi"), "http://example.com", "robots[0].oi"),
    (("robots", 0, "oi"), "socket://host", "robots[0].oi"),
    (("robots", 0, "oi"), "socket://host:0", "robots[0].oi"),
    (("robots", 0, "oi"), "socket://host:99999", "robots[0].oi"),
    (("robots", 0, "oi"), "rfc2217://:23", "robots[0].oi"),
    (("robots", 0, "oi"), "spy://htp:/x", "robots[0].oi"),
    (("robots", 0, "oi"), "hwgrep://(", "robots[0].oi"),
    (("robots", 0, "oi"), "dev/ttyUSB0", "robots[0].oi"),
    (("robots", 0, "oi"), "/dev/tty USB0", "robots[0].oi"),
    (("robots", 0, "laser"), "htp:/nonsense", "robots[0].laser"),
    (("robots", 0, "laser"), "socket://127.0.0.1:1", "robots[0].laser"),  # the OI's port
    (("fleet", "control_socket"), "/run/" + "x" * 110 + ".sock", "fleet.control_socket"),
    (("fleet", "map"), "/nonexistent/factory.yaml", "fleet.map"),
    (("keepout",), {"x0": 1}, "keepout"),
    (("keepout",), [5], "keepout[0]"),
    (("keepout",), [{"x0": 0, "y0": 0, "x1": 1}], "keepout[0].y1"),
    (("keepout",), [{"x0": 1, "y0": 0, "x1": 0, "y1": 1}], "keepout[0].x1"),
    (("keepout",), [{"x0": 0, "y0": 1, "x1": 1, "y1": 1}], "keepout[0].y1"),
    (("keepout",), [{"x0": "a", "y0": 0, "x1": 1, "y1": 1}], "keepout[0].x0"),
    (("keepout",), [{"x0": 0, "y0": 0, "x1": 1, "y1": 1, "z": 1}], "keepout[0].z"),
    (("keepout",), [{"points": [[0, 0], [1, 1]]}], "keepout[0].points"),
    (("keepout",), [{"points": [[0, 0], [1, 1], [2, 2]]}], "keepout[0].points"),
    (("keepout",), [{"points": [[0, 0], [1, 0], [1, "x"]]}], "keepout[0].points[2][1]"),
    (("keepout",), [{"points": [[0, 0], [1, 0], [0, 1]], "x0": 0}], "keepout[0].x0"),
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
        "survey_cell_size_m",
        "strip_again_m",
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
        "keepout",
        "points",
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
    doc["fleet"]["survey_cell_size_m"] = 0.45
    doc["fleet"]["strip_again_m"] = 0.05
    doc["motion"] = {"cleaning_speed_m_s": 0.3, "max_speed_m_s": 0.45, "max_accel_m_s2": 0.8}
    doc["battery"] = {"dock_below_pct": 25, "resume_above_pct": 80}
    doc["dwell"] = {"edges": [5, 10], "seconds": [0, 2, 4]}
    opts = options_of(parse_config(doc, "x.toml"))
    assert (opts.cell_size_m, opts.clean_speed_m_s, opts.max_accel_m_s2) == (0.35, 0.3, 0.8)
    assert opts.survey_cell_size_m == 0.45
    assert opts.strip_again_m == 0.05
    assert opts.dock_below_frac == pytest.approx(0.25)
    assert opts.charged_frac == pytest.approx(0.8)
    assert opts.dwell_table.edges == (5, 10) and opts.dwell_table.seconds == (0, 2, 4)
    # The defaults a file without these keys gets are the fleet's own, the dwell the paper's.
    base = options_of(parse_config(copy.deepcopy(GOOD), "x.toml"))
    assert base.dwell_table == PAPER_DWELL
    fleet_default = FleetOptions()
    assert base.cell_size_m == fleet_default.cell_size_m
    assert base.survey_cell_size_m == fleet_default.survey_cell_size_m == 0.4
    assert base.strip_again_m == fleet_default.strip_again_m == 0.0
    assert base.clean_speed_m_s == fleet_default.clean_speed_m_s
    assert base.max_accel_m_s2 == fleet_default.max_accel_m_s2
    assert base.charged_frac == fleet_default.charged_frac
    assert base.dock_below_frac == fleet_default.dock_below_frac


def test_pyserial_urls_are_accepted() -> None:
    from controller.runtime.config import url_problem

    for url in (
        "/dev/serial/by-id/usb-FTDI_FT231X_USB_UART_DN01ABCD-if00-port0",
        "/dev/pts/7",
        "socket://192.0.2.12:8881",
        "socket://localhost:1?logging=debug",
        "socket://[::1]:7000",
        "rfc2217://robot3.local:2217?ign_set_control",
        "loop://",
        "loop://?logging=debug",
        "spy:///dev/ttyUSB0?file=/tmp/spy.txt",
        "alt:///dev/ttyUSB0?class=PosixPollSerial",
        "hwgrep://0403:6015&skip_busy",
        "cp2110:///dev/hidraw0",
    ):
        assert url_problem(url) is None, url
    why = url_problem("htp:/nonsense")
    assert why is not None and "absolute device path" in why


def test_two_robots_may_not_share_a_port(tmp_path: Path) -> None:
    doc = copy.deepcopy(GOOD)
    doc["robots"].append({"name": "r2", "oi": "SOCKET://127.0.0.1:1", "dock": [1, 0, 0]})
    with pytest.raises(ConfigError, match=r"robots\[1\]\.oi: .* is already robots\[0\]\.oi"):
        parse_config(doc, "d.toml")
    # Two names of one device are one port too.
    dev = tmp_path / "ttyUSB0"
    dev.touch()
    (tmp_path / "by-id").symlink_to(dev)
    doc["robots"] = [
        {"name": "r1", "oi": str(dev), "dock": [0, 0, 0]},
        {"name": "r2", "oi": "socket://h:2", "laser": str(tmp_path / "by-id"), "dock": [1, 0, 0]},
    ]
    with pytest.raises(ConfigError, match=r"robots\[1\]\.laser"):
        parse_config(doc, "d.toml")


def test_paths_are_checked(tmp_path: Path) -> None:
    doc = copy.deepcopy(GOOD)
    afile = tmp_path / "state"
    afile.write_text("")
    doc["fleet"]["state_dir"] = str(afile)
    with pytest.raises(ConfigError, match=r"fleet\.state_dir: .* is not a directory"):
        parse_config(doc, "p.toml")
    doc["fleet"]["state_dir"] = str(tmp_path / "state.d")  # absent is fine: the store makes it
    doc["fleet"]["control_socket"] = str(afile / "control.sock")
    with pytest.raises(ConfigError, match=r"fleet\.control_socket: .* is not a directory"):
        parse_config(doc, "p.toml")
    doc["fleet"]["control_socket"] = "/run/cf/" + "s" * (107 - len("/run/cf/"))  # 107 bytes fit
    doc["fleet"]["map"] = str(tmp_path)
    with pytest.raises(ConfigError, match=r"fleet\.map: .* is not a file"):
        parse_config(doc, "p.toml")
    (tmp_path / "m.yaml").write_text("image: m.pgm\n")
    doc["fleet"]["map"] = str(tmp_path / "m.yaml")
    assert parse_config(doc, "p.toml").map == tmp_path / "m.yaml"


def test_keepouts_are_typed_and_reach_the_fleet() -> None:
    from controller.app.service import options_of
    from controller.runtime.config import KeepoutPolygon, KeepoutRect

    cfg = load_config(EXAMPLE)
    assert cfg.keepout == (
        KeepoutRect(4.0, 2.0, 5.5, 3.0, "loading pit"),
        KeepoutPolygon(((8.0, 1.0), (9.5, 1.0), (9.5, 2.5)), "stairwell"),
    )
    zones = options_of(cfg).keepout
    assert zones[0] == (4.0, 2.0, 5.5, 3.0)
    # The stairwell's triangle as rows of rectangles inside its bounding box, not the box.
    stairs = zones[1:]
    assert len(stairs) == 30 and all(
        8.0 <= x0 < x1 <= 9.5 and 1.0 <= y0 < y1 <= 2.5 + 1e-9 for x0, y0, x1, y1 in stairs
    )
    assert sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in stairs) < 0.7 * 1.5 * 1.5
    assert options_of(parse_config(copy.deepcopy(GOOD))).keepout == ()


# -- a property over whole files: what the checker accepts loads; one bad key is named --------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def _to_toml(doc: dict[str, Any]) -> str:
    """Enough of a TOML writer for the documents below (tables, arrays of tables)."""
    lines: list[str] = []
    for top, body in doc.items():
        if isinstance(body, list):
            for item in body:
                lines.append(f"[[{top}]]")
                lines += [f"{k} = {_toml_value(v)}" for k, v in item.items()]
        else:
            lines.append(f"[{top}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
    return "\n".join(lines) + "\n"


_coord = st.floats(-50, 50, allow_nan=False).map(lambda v: round(v, 3))


@st.composite
def _documents(draw: st.DrawFn) -> dict[str, Any]:
    n = draw(st.integers(1, 4))
    robots = []
    for i in range(n):
        r: dict[str, Any] = {
            "name": f"r{i}",
            "oi": draw(
                st.sampled_from(
                    [f"socket://127.0.0.1:{8000 + i}", f"/dev/cf-r{i}-oi", f"rfc2217://h{i}:23"]
                )
            ),
            "dock": [draw(_coord), draw(_coord), 0.0],
        }
        if draw(st.booleans()):
            r["laser"] = draw(st.sampled_from([f"socket://127.0.0.1:{9000 + i}", f"/dev/cf-{i}-l"]))
        if draw(st.booleans()):
            r["baud"] = draw(st.sampled_from([115200, 19200]))
        robots.append(r)
    keepouts = []
    for _ in range(draw(st.integers(0, 3))):
        x0, y0 = draw(_coord), draw(_coord)
        if draw(st.booleans()):
            keepouts.append({"x0": x0, "y0": y0, "x1": x0 + 0.5, "y1": y0 + 1.0})
        else:
            keepouts.append({"points": [[x0, y0], [x0 + 1, y0], [x0, y0 + 2]]})
    doc: dict[str, Any] = {
        "fleet": {
            "name": draw(st.sampled_from(["f", "factory", "hall-2"])),
            "cell_size_m": draw(st.sampled_from([0.3, 0.4, 0.25])),
        },
        "robots": robots,
    }
    if keepouts:
        doc["keepout"] = keepouts
    if draw(st.booleans()):
        doc["battery"] = {"dock_below_pct": 15, "resume_above_pct": 90}
    return doc


# One key per kind of value: a bad value for each, and the key the error must name.
_MUTATIONS: list[tuple[str, Any]] = [
    ("fleet.name", "no spaces"),
    ("fleet.cell_size_m", 5.0),
    ("fleet.control_socket", "/" + "c" * 120),
    ("fleet.map", "/no/such/map.yaml"),
    ("robots[*].oi", "htp:/nonsense"),
    ("robots[*].oi", "socket://nohost"),
    ("robots[*].dock", [0, 0]),
    ("robots[*].baud", 57600),
    ("keepout[*].x1", -1000.0),
    ("keepout[*].points", [[0, 0]]),
    ("battery.resume_above_pct", 1.0),
]


@given(_documents(), st.sampled_from(_MUTATIONS), st.data())
def test_accepted_configs_load_and_one_bad_key_is_named(
    doc: dict[str, Any], mutation: tuple[str, Any], data: st.DataObject
) -> None:
    import tempfile

    cfg = parse_config(copy.deepcopy(doc), "gen.toml")
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "gen.toml"
        f.write_text(_to_toml(doc))
        loaded = load_config(f)
    assert loaded == cfg.__class__(**{**cfg.__dict__, "source": str(f)})

    key, bad = mutation
    top, _, leaf = key.partition(".")
    if top.endswith("[*]"):
        table = top[:-3]
        if table not in doc:
            return  # nothing of that kind in this document
        i = data.draw(st.integers(0, len(doc[table]) - 1))
        if leaf == "x1" and "points" in doc[table][i]:
            leaf = "points"
            bad = [[0, 0]]
        if leaf == "points" and "x0" in doc[table][i]:
            leaf = "x1"
            bad = -1000.0
        doc[table][i][leaf] = bad
        named = f"{table}[{i}].{leaf}"
    else:
        doc.setdefault(top, {})[leaf] = bad
        named = key
    with pytest.raises(ConfigError) as e:
        parse_config(doc, "gen.toml")
    assert e.value.key == named
    assert str(e.value).startswith(f"gen.toml: {named}: ")
