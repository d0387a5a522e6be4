"""The layering of the code base, checked by walking every module's imports.

The rules are the ones docs/design.md draws: ``oi`` and ``planner`` import nothing of
``controller``; only the evaluation, benchmark, command-line and simulator packages import the
simulator; the fleet never imports the mission; the lower layers never import the layers built on
them; and no module reaches itself through its imports.  Imports inside functions and under
``TYPE_CHECKING`` count: a lazy import is still an arrow.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("oi", "planner", "controller")

# Packages of controller/ by rank: a package imports only packages of its rank or below.
RANK = {
    **dict.fromkeys(("runtime", "robot", "motion", "mapping", "lidar", "localization", "sim"), 0),
    "fleet": 1,
    "mission": 2,
    **dict.fromkeys(("app", "eval", "web"), 3),
    **dict.fromkeys(("cli", "bench"), 4),
}
# Who may import the simulator (the product never does: it cannot tell the sim from robots).
SIM_USERS = ("controller.sim", "controller.eval", "controller.bench", "controller.cli")
# Who may import the dashboard: the commands that start it and the benchmark that measures it
# (the service is handed it as a hook, so app never imports it).
WEB_USERS = ("controller.web", "controller.cli", "controller.bench")
MAX_LINES = 650


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def modules() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            found[module_name(path)] = path
    return found


def imports_of(path: Path, name: str, known: Iterable[str]) -> set[str]:
    """Every project module ``name`` imports, wherever in the file the import stands."""
    known_set = set(known)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            # ``from pkg import mod`` names a module; ``from mod import name`` names the module.
            targets = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in known_set else base for a in node.names
            ]
        for t in targets:
            # The longest known module the name falls in (``a.b.c`` for ``a.b.c.Symbol``).
            while t and t not in known_set:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports_of(path, name, mods) for name, path in mods.items()}


def _in(mod: str, pkg: str) -> bool:
    return mod == pkg or mod.startswith(pkg + ".")


def _layer(mod: str) -> str | None:
    """The package of controller/ a module is in (None for oi, planner and controller itself)."""
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "controller" else None


def _rank(mod: str) -> int:
    # controller/__main__.py and cli entry points stand above every package.
    layer = _layer(mod)
    return RANK.get(layer, max(RANK.values()) + 1) if layer else -1


def violations(g: Mapping[str, set[str]]) -> list[str]:
    """Every import arrow that breaks a rule, as 'a -> b: why'."""
    bad: list[str] = []
    for a, targets in sorted(g.items()):
        for b in sorted(targets):
            why = None
            if (_in(a, "oi") or _in(a, "planner")) and _in(b, "controller"):
                why = "oi and planner import nothing of controller"
            elif _in(b, "controller.sim") and not any(_in(a, p) for p in SIM_USERS):
                why = "only sim, eval, bench and cli import the simulator"
            elif _in(b, "controller.web") and not any(_in(a, p) for p in WEB_USERS):
                why = "only cli and bench import the dashboard"
            elif _in(a, "controller.fleet") and _in(b, "controller.mission"):
                why = "the fleet never imports the mission"
            elif _in(a, "controller.bench") and _in(b, "controller.cli"):
                why = "benchmarks do not import the command line"
            elif _rank(a) < _rank(b):
                why = f"{_layer(a)} is below {_layer(b)}"
            if why:
                bad.append(f"{a} -> {b}: {why}")
    return bad


def cycles(g: Mapping[str, set[str]]) -> list[list[str]]:
    """The import circles: strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return found


# --- the checker catches what it is meant to -------------------------------------------------


def test_the_checker_sees_a_circle_and_forbidden_arrows() -> None:
    g = {
        "controller.fleet.fleet": {"controller.mission.clean"},
        "controller.mission.clean": {"controller.fleet.fleet"},
        "planner.plan": {"controller.runtime.clock"},
        "controller.robot.agent": {"controller.sim.world", "controller.fleet.unit"},
        "controller.bench.fleet": {"controller.cli.sim"},
        "controller.app.service": {"controller.web.server"},
    }
    assert cycles(g) == [["controller.fleet.fleet", "controller.mission.clean"]]
    assert set(violations(g)) == {
        "controller.fleet.fleet -> controller.mission.clean: the fleet never imports the mission",
        "planner.plan -> controller.runtime.clock: oi and planner import nothing of controller",
        "controller.robot.agent -> controller.sim.world: only sim, eval, bench and cli import the simulator",
        "controller.robot.agent -> controller.fleet.unit: robot is below fleet",
        "controller.bench.fleet -> controller.cli.sim: benchmarks do not import the command line",
        "controller.app.service -> controller.web.server: only cli and bench import the dashboard",
    }


def test_a_lazy_import_counts(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text(
        "def f():\n    from controller.mission.mission import Mission\n    return Mission\n"
    )
    known = {"controller.mission.mission", "controller.fleet.fleet"}
    assert imports_of(src, "controller.fleet.fleet", known) == {"controller.mission.mission"}


# --- the code base obeys them -----------------------------------------------------------------


def test_no_import_breaks_a_layering_rule() -> None:
    assert violations(graph()) == []


def test_no_import_circles() -> None:
    assert cycles(graph()) == []


def test_planner_and_oi_stay_without_io() -> None:
    # The planner is synchronous numpy; in oi only the serial link touches asyncio or ports.
    io = {"asyncio", "socket", "serial", "serial_asyncio_fast", "subprocess"}
    for name, path in modules().items():
        if not (_in(name, "planner") or _in(name, "oi")) or name == "oi.link":
            continue
        tree = ast.parse(path.read_text())
        used = {
            a.name.split(".")[0]
            for n in ast.walk(tree)
            if isinstance(n, ast.Import)
            for a in n.names
        } | {
            (n.module or "").split(".")[0]
            for n in ast.walk(tree)
            if isinstance(n, ast.ImportFrom) and not n.level
        }
        assert not (used & io), f"{name} imports {sorted(used & io)}"


def _docstring(path: Path) -> str:
    return ast.get_docstring(ast.parse(path.read_text())) or ""


@pytest.mark.parametrize("name", sorted(modules()))
def test_every_module_says_what_it_does(name: str) -> None:
    first = _docstring(modules()[name]).strip().splitlines()
    assert first, f"{name} has no module docstring"
    # A label ("Planner room:", "oi room:") says where a module is, not what it does.
    assert not re.match(r"^[\w ,-]*\broom\b[^:]*:", first[0], re.IGNORECASE), first[0]


def test_modules_stay_small_or_say_why() -> None:
    big = []
    for name, path in modules().items():
        lines = len(path.read_text().splitlines())
        if lines > MAX_LINES and not re.search(r"\bone (module|file)\b", _docstring(path)):
            big.append(f"{name}: {lines} lines")
    assert big == []


def _sources() -> list[Path]:
    return [p for pkg in (*PACKAGES, "tests") for p in sorted((REPO / pkg).rglob("*.py"))]


def test_oi_notes_cited_by_the_code_exist() -> None:
    notes = (REPO / "docs" / "oi-notes.md").read_text()
    numbers = {int(n) for n in re.findall(r"^(?:#+ )?(\d+)\. ", notes, re.MULTILINE)}
    cited: set[int] = set()
    for path in _sources():
        for m in re.finditer(r"OI notes? (\d+(?:\s*(?:,|and|–|-)\s*\d+)*)", path.read_text()):
            cited |= {int(n) for n in re.findall(r"\d+", m.group(1))}
            for a, b in re.findall(r"(\d+)\s*[–-]\s*(\d+)", m.group(1)):
                cited |= set(range(int(a), int(b) + 1))
    assert cited, "no OI note is cited: the pattern is broken"
    assert cited <= numbers, f"cited but not in docs/oi-notes.md: {sorted(cited - numbers)}"


def test_docs_cited_by_the_code_exist() -> None:
    cited: set[tuple[str, str]] = set()
    for path in _sources():
        for m in re.finditer(r"docs/([\w.-]+\.md)(?: §(\d+))?", path.read_text()):
            cited.add((m.group(1), m.group(2) or ""))
    assert cited, "no doc is cited: the pattern is broken"
    for doc, section in sorted(cited):
        text = (REPO / "docs" / doc).read_text() if (REPO / "docs" / doc).is_file() else None
        assert text is not None, f"docs/{doc} is cited but missing"
        if section:
            assert re.search(rf"^#+ {section}\. ", text, re.MULTILINE), f"docs/{doc} §{section}"


# Documents outside the repository: the team's reference folder and its design file.  Written as
# patterns so that this file, which must name them, does not cite them itself.
OUTSIDE = re.compile(r"shared[/]reference|DESIGN[ ]§|DESIGN[.]md")


def test_every_cited_document_is_in_the_repo() -> None:
    cites = [f"{p}: {m.group(0)}" for p in _sources() for m in OUTSIDE.finditer(p.read_text())]
    assert cites == []
