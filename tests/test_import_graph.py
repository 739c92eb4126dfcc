"""The import graph of the project's packages, read from the sources (ast, every import statement, at the top of a
module or inside a function): each package imports only the ones below it, and there is no cycle between
packages. The layers (docs/ARCHITECTURE.md, "Layers and exceptions"), lowest first:

    plant_fmu    the plant, and the C toolchain (plant_fmu.toolchain) every C build goes through
    bus          the DBC, codec, timing, channel, buses, logs
    controller   design, observers, laws, firmware (imports bus.codec and plant_fmu's reference model)
    hil          the rig (hil.rig, hil.realtime, hil.outputs, hil.batch, hil.cli, hil.errors)
    hil.paper, hil.bench   applications of the rig: nothing else imports them

The CLI's subcommand table names command modules as strings (imported when the command runs, hil.cli.main):
that is dispatch, not an import, and the applications' commands are found that way.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("plant_fmu", "bus", "controller", "hil")
APPLICATIONS = ("hil.paper", "hil.bench")
# the layer of each unit: a unit may import its own and lower layers only
LAYER = {"plant_fmu": 0, "bus": 1, "controller": 2, "hil": 3, "hil.paper": 4, "hil.bench": 4}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path) -> set[str]:
    """Every module an import statement of the file names (relative imports resolved), as written."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names)  # `from pkg import module`
    return out


def unit(module: str) -> str | None:
    """The layering unit of a project module (hil.paper and hil.bench apart from the rest of hil), or None when
    the module is not the project's."""
    top = module.split(".")[0]
    if top not in PACKAGES:
        return None
    for app in APPLICATIONS:
        if module == app or module.startswith(app + "."):
            return app
    return top


def project_edges() -> dict[tuple[str, str], list[str]]:
    """(importer's unit, imported unit) -> the imports that make the edge ("module -> module")."""
    edges: dict[tuple[str, str], list[str]] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            src = module_name(path)
            for target in imported_modules(path):
                a, b = unit(src), unit(target)
                if b is not None and a != b:
                    edges.setdefault((a, b), []).append(f"{src} -> {target}")
    return edges


def layering_violations(edges: dict[tuple[str, str], list[str]]) -> list[str]:
    return [f"{a} imports {b} above it: {', '.join(sorted(set(why)))}"
            for (a, b), why in sorted(edges.items()) if LAYER[b] > LAYER[a] or (LAYER[b] == LAYER[a] == 4)]


def cycles(edges) -> list[list[str]]:
    """Every strongly connected set of more than one unit (Tarjan), i.e. the package cycles."""
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


@pytest.fixture(scope="module")
def edges() -> dict[tuple[str, str], list[str]]:
    """project_edges(), read once for the module's tests (every source file parsed: about half a second)."""
    return project_edges()


def test_every_module_is_read():
    """The walk sees every package's modules (a moved folder cannot drop out of the check), and imports in
    functions count as much as those at the top."""
    names = {module_name(p) for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    for expected in ("plant_fmu.toolchain", "bus.fast", "controller.cbuild", "controller.firmware", "hil.rig.master",
                     "hil.paper.reproduce", "hil.bench.cli"):
        assert expected in names
    assert "bus.codec" in imported_modules(ROOT / "controller" / "firmware.py")
    assert "plant_fmu.toolchain" in imported_modules(ROOT / "bus" / "fast.py")


def test_no_package_imports_one_above_it(edges):
    assert layering_violations(edges) == []


def test_there_is_no_cycle_between_packages(edges):
    assert cycles(edges) == []


def test_the_applications_are_on_top(edges):
    """Nothing but an application imports hil.paper or hil.bench, and they do not import each other."""
    assert [e for e in edges if e[1] in APPLICATIONS] == []


@pytest.mark.parametrize("edge, violation", [
    (("bus", "controller"), "bus imports controller above it"),  # what bus/fast.py did before the toolchain
    (("plant_fmu", "hil"), "plant_fmu imports hil above it"),
    (("hil", "hil.paper"), "hil imports hil.paper above it"),
    (("hil.paper", "hil.bench"), "hil.paper imports hil.bench above it"),
])
def test_the_checks_catch_an_upward_import_and_a_cycle(edges, edge, violation):
    """The checks fail on the graph they guard against: an upward edge added to today's graph is named, and an
    edge back down closes a cycle that is found."""
    planted = {**edges, edge: ["planted"]}
    assert any(v.startswith(violation) for v in layering_violations(planted))
    assert cycles({**planted, (edge[1], edge[0]): ["planted"]})
