"""The import graph of the package: no cycles among its modules, and the numerics import nothing above them.

The modules are discovered by walking the package's folder and their imports read with ``ast`` (nothing is
imported), so the test keeps working when modules move into subpackages: it names the forbidden modules by
the last part of their dotted names and by the subpackages that will hold them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import sitl_formation

ROOT = Path(sitl_formation.__file__).resolve().parent
PACKAGE = "sitl_formation"

NUMERICS = {"model", "sensors", "estimation", "control", "guidance", "vehicle", "state", "plant", "brain"}
"""Modules (or subpackages) of the numerics: the brain and everything it is made of."""
FORBIDDEN = {
    "transport",
    "analysis",
    "metrics",
    "report",
    "figures",
    "logreport",
    "experiment",
    "record",
    "launch",
    "cli",
    "procs",
    "monitor",
}
"""What the numerics must never import: I/O, analysis and the command line."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package's modules that ``name`` imports (top level or inside functions, ``TYPE_CHECKING`` too)."""
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                mod = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        for t in targets:
            # the longest known module that t names (``from pkg import mod`` names a module, ``import a.b`` too)
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name and t.startswith(PACKAGE):
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    graph = {n: _imports(n, p, known) for n, p in mods.items()}
    # a module imports its package's __init__ when it is imported: an edge to one's own parent is not a cycle
    return {n: {d for d in deps if not n.startswith(d + ".")} for n, deps in graph.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _parts(name: str) -> set[str]:
    """The dotted parts of a module's name below the package, kernels named as what they speed up."""
    return {p.lstrip("_").removesuffix("_kernels") for p in name.split(".")[1:]}


def test_the_walk_finds_the_package() -> None:
    mods = _modules()
    assert {"sitl_formation.state", "sitl_formation.plant.model", "sitl_formation.brain.vehicle"} <= set(mods)
    assert any(n.startswith("sitl_formation.control.") for n in mods)


def test_the_parser_sees_relative_absolute_and_lazy_imports() -> None:
    graph = _graph()
    assert "sitl_formation.state" in graph["sitl_formation.plant.model"]  # absolute, at the top
    assert "sitl_formation.plant._model_kernels" in graph["sitl_formation.plant.model"]  # inside a function
    assert "sitl_formation.plant.model" in graph["sitl_formation.guidance.path"]  # relative


def test_no_import_cycles_among_the_packages_modules() -> None:
    assert _cycles(_graph()) == []


def test_the_state_module_is_the_bottom() -> None:
    assert _graph()["sitl_formation.state"] == set()


def test_the_numerics_import_no_transport_analysis_or_command_line() -> None:
    graph = _graph()
    bad = {(n, d) for n, deps in graph.items() if _parts(n) & NUMERICS for d in deps if _parts(d) & FORBIDDEN}
    assert bad == set()
