"""Checks docs/plan-schema.md against the code; real plans serialised as the code writes them must
have exactly the documented keys at every level, values of the documented types, the documented
schema id, read back as the *on read* column says, obey the documented formulas, and the page's
example must be what the code writes for the inputs it names."""

from __future__ import annotations

import copy
import functools
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from planner.grid import Grid
from planner.plan import SCHEMA, Plan, plan

DOC = Path(__file__).resolve().parents[2] / "docs" / "plan-schema.md"

Json = Any
Row = tuple[str, str]  # (type, on read)


@functools.cache
def doc_text() -> str:
    return DOC.read_text(encoding="utf-8")


@functools.cache
def sections() -> dict[str, dict[str, Row]]:
    """Documented objects: path (``plan``, ``plan.robots[]``, ...) -> key -> (type, on read)."""
    out: dict[str, dict[str, Row]] = {}
    current: dict[str, Row] | None = None
    for line in doc_text().splitlines():
        head = re.fullmatch(r"### `([\w.\[\]]+)`", line.strip())
        if head:
            current = out.setdefault(head.group(1), {})
            continue
        if line.startswith("## "):
            current = None
            continue
        row = re.fullmatch(r"\| `(\w+)` \| ([^|]+?) \| ([^|]+?) \| .+ \|", line.strip())
        if row and current is not None:
            key, typ, on_read = row.groups()
            assert key not in current, f"{key} documented twice"
            current[key] = (typ, on_read)
    assert out, "no key tables found in docs/plan-schema.md"
    return out


# -- plans to check, serialised the way the code writes them --------------------------------
def _as_written(p: Plan) -> Json:
    return json.loads(json.dumps(p.to_json()))


def example_plan() -> Plan:
    """The inputs docs/plan-schema.md's example names."""
    g = Grid.from_strings(["..#.", "..#."])
    dirt = np.zeros((2, 4))
    dirt[0, 1], dirt[1, 0] = 30, 14
    return plan(g, dirt, [(0, 0)], names=["kitchen"], turn_s=0.5)


@functools.cache
def plans() -> tuple[Json, ...]:
    rng = np.random.default_rng(3)
    free = rng.random((12, 14)) >= 0.2
    g = Grid(free)
    comp = g.components()
    big = np.bincount(comp[comp >= 0]).argmax()
    cells = np.argwhere(comp == big)
    starts = [(int(cells[k][0]), int(cells[k][1])) for k in (0, len(cells) // 2, len(cells) - 1)]
    dirt = rng.gamma(0.6, 25, size=free.shape)
    out = [_as_written(example_plan())]
    for method in ("default", "paper"):
        out.append(_as_written(plan(g, dirt, starts, method=method, seed=2, turn_s=0.7)))
    # Two robots on a one-cell component: the second gets an empty region (entry null); the
    # rest of the map holds no start (unreachable).
    crowded = Grid.from_strings([".#...", "##..."])
    out.append(_as_written(plan(crowded, np.zeros((2, 5)), [(0, 0), (0, 0)], turn_s=0.3)))
    return tuple(out)


def objects(value: Json, path: str = "plan") -> dict[str, list[dict[str, Json]]]:
    """Every JSON object in ``value`` by its documented path."""
    out: dict[str, list[dict[str, Json]]] = {}

    def walk(v: Json, p: str) -> None:
        if isinstance(v, dict):
            out.setdefault(p, []).append(v)
            for k, child in v.items():
                walk(child, f"{p}.{k}")
        elif isinstance(v, list):
            for child in v:
                if isinstance(child, dict):
                    walk(child, p + "[]")

    walk(value, path)
    return out


def first(value: Json, path: str) -> dict[str, Json]:
    """The first object at a documented path (``plan.robots[].path[]``: robots[0].path[0])."""
    obj = value
    for part in path.split(".")[1:]:
        if part.endswith("[]"):
            obj = obj[part[:-2]][0]
        else:
            obj = obj[part]
    assert isinstance(obj, dict)
    return obj


# -- types ----------------------------------------------------------------------------------
def _is_cell(v: Json) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(type(x) is int for x in v)


def _list_of(pred: Any) -> Any:
    return lambda v: isinstance(v, list) and all(pred(x) for x in v)


TYPES = {
    "str": lambda v: isinstance(v, str),
    "int": lambda v: type(v) is int,
    "float": lambda v: type(v) is float,
    "cell": _is_cell,
    "cell or null": lambda v: v is None or _is_cell(v),
    "[x, y]": lambda v: isinstance(v, list) and len(v) == 2 and all(type(x) is float for x in v),
    "[str]": _list_of(lambda x: isinstance(x, str)),
    "[float]": _list_of(lambda x: type(x) is float),
    "[cell]": _list_of(_is_cell),
    "[[cell]]": _list_of(_list_of(_is_cell)),
    "object": lambda v: isinstance(v, dict),
    "[object]": _list_of(lambda x: isinstance(x, dict)),
}


# -- the tests ------------------------------------------------------------------------------
def test_every_object_has_exactly_the_documented_keys() -> None:
    doc = sections()
    for js in plans():
        found = objects(js)
        assert set(found) == set(doc), "objects in the JSON vs tables in docs/plan-schema.md"
        for path, objs in found.items():
            for obj in objs:
                assert set(obj) == set(doc[path]), f"keys of {path}"


def test_values_have_the_documented_types() -> None:
    doc = sections()
    for path, keys in doc.items():
        for key, (typ, _) in keys.items():
            assert typ in TYPES, f"{path}.{key}: type {typ!r} is not in the page's vocabulary"
    seen: set[tuple[str, str]] = set()
    for js in plans():
        for path, objs in objects(js).items():
            for obj in objs:
                for key, value in obj.items():
                    typ = doc[path][key][0]
                    if key == "entry" and value is None:
                        seen.add((path, "entry=null"))
                    assert TYPES[typ](value), f"{path}.{key} = {value!r} is not {typ}"
    assert ("plan.robots[]", "entry=null") in seen  # the null case was exercised


def test_schema_id() -> None:
    m = re.search(r"^Schema id: `([^`]+)`$", doc_text(), flags=re.M)
    assert m is not None, "docs/plan-schema.md must state 'Schema id: `...`'"
    assert m.group(1) == SCHEMA
    assert all(js["schema"] == SCHEMA for js in plans())
    bad = copy.deepcopy(plans()[0])
    bad["schema"] = SCHEMA + "x"
    with pytest.raises(ValueError, match="schema"):
        Plan.from_json(bad)


def test_round_trip() -> None:
    for js in plans():
        assert Plan.from_json(js).to_json() == js


def test_keys_read_back_as_documented() -> None:
    for js in plans()[:2]:  # the example and a fleet: every key present, entries not null
        for path, keys in sections().items():
            for key, (_, on_read) in keys.items():
                where = f"{path}.{key} ({on_read})"
                d = copy.deepcopy(js)
                obj = first(d, path)
                if on_read == "required":
                    del obj[key]
                    with pytest.raises((KeyError, ValueError, TypeError)):
                        Plan.from_json(d)
                elif on_read.startswith("optional"):
                    del obj[key]
                    back = Plan.from_json(d).to_json()
                    m = re.fullmatch(r"optional: `(.+)`", on_read)
                    if m is None:
                        continue  # a default given in words
                    try:
                        want = json.loads(m.group(1))
                    except json.JSONDecodeError:
                        want = first(js, path)[m.group(1)]  # the default is a sibling key
                    assert first(back, path)[key] == want, where
                elif on_read == "recomputed":
                    obj[key] = {} if isinstance(obj[key], dict) else -1
                    assert Plan.from_json(d).to_json() == js, where
                else:
                    pytest.fail(f"{where}: on read must be required, optional or recomputed")


FORMULAS = (
    "time_s = moves × cell_size_m / speed_m_s + turns × turn_s + Σ path[].dwell_s",
    "moves = len(path) − 1",
    "distance_m = moves × cell_size_m",
    "makespan_s = max(robots[].time_s)",
    "balance.max_over_mean = balance.max_s / balance.mean_s",
)


def test_the_documented_formulas_hold() -> None:
    for f in FORMULAS:
        assert f"    {f}\n" in doc_text(), f"docs/plan-schema.md no longer states {f!r}"
    for js in plans():
        g = js["grid"]
        for r in js["robots"]:
            t = (
                r["moves"] * g["cell_size_m"] / g["speed_m_s"]
                + r["turns"] * g["turn_s"]
                + sum(p["dwell_s"] for p in r["path"])
            )
            assert math.isclose(r["time_s"], t, rel_tol=1e-12, abs_tol=1e-12)
            assert r["moves"] == len(r["path"]) - 1
            assert math.isclose(r["distance_m"], r["moves"] * g["cell_size_m"], rel_tol=1e-12)
        assert js["makespan_s"] == max(r["time_s"] for r in js["robots"])
        b = js["balance"]
        ratio = b["max_s"] / b["mean_s"] if b["mean_s"] > 0 else 1.0
        assert math.isclose(b["max_over_mean"], ratio, rel_tol=1e-12)
    # turn_s is not zero in the fleet plans and some robot turns, so the turn term is tested
    assert any(r["turns"] > 0 and js["grid"]["turn_s"] > 0 for js in plans() for r in js["robots"])


def test_the_example_is_what_the_code_writes() -> None:
    m = re.search(r"^## Example$.*?^```json\n(.*?)^```$", doc_text(), flags=re.M | re.S)
    assert m is not None, "docs/plan-schema.md must end with a ```json example"
    assert json.loads(m.group(1)) == _as_written(example_plan())
