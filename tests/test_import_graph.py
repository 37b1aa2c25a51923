"""The import graph of the package: no cycles, and every import points down the layers of the architecture.

The modules are discovered by walking the package's folder and their imports read with ``ast`` (nothing is
imported). :data:`LAYERS` is the architecture of ``docs/architecture.md``, bottom first: a module may import
its own subpackage and the layers below its own, never a sibling of its layer or anything above it. So the
brain (with everything it is made of) never imports a transport, the simulator, a process host, analysis or
the command line.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

import sitl_formation

ROOT = Path(sitl_formation.__file__).resolve().parent
PACKAGE = "sitl_formation"

LAYERS: tuple[frozenset[str], ...] = tuple(
    frozenset(layer)
    for layer in (
        {"state", "names", "limits", "errors", "extras", "_jit"},  # the foundations: they import nothing of the package
        {"_state_kernels"},  # the angle wrap compiled, for the kernels of the plant and the EKF
        {"plant"},
        {"estimation", "guidance", "control"},
        {"config", "messages"},
        {"brain", "transport"},
        {"sim"},
        {"host", "analysis"},
        {"launch"},
        {"__main__"},
    )
)
"""The groups (first name below ``sitl_formation``) of each layer, bottom first."""


def _group(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _rank(module: str) -> int:
    """The layer of ``module``; the package's own ``__init__`` (which imports nothing) is the bottom."""
    group = _group(module)
    if not group:
        return -1
    for rank, layer in enumerate(LAYERS):
        if group in layer:
            return rank
    raise AssertionError(
        f"{module}: its group {group!r} is in no layer of LAYERS (add it, and to docs/architecture.md)"
    )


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


@functools.cache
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


def test_the_walk_finds_the_package() -> None:
    mods = _modules()
    assert {"sitl_formation.state", "sitl_formation.plant.model", "sitl_formation.brain.vehicle"} <= set(mods)
    assert any(n.startswith("sitl_formation.control.") for n in mods)


def test_the_parser_sees_relative_absolute_and_lazy_imports(tmp_path: Path) -> None:
    graph = _graph()
    assert "sitl_formation.state" in graph["sitl_formation.plant.model"]  # absolute, at the top
    assert "sitl_formation.plant._model_kernels" in graph["sitl_formation.plant.model"]  # inside a function
    src = tmp_path / "mod.py"
    src.write_text("from .model import plant_step\nfrom .. import state\n")
    known = set(_modules())
    # ``from .. import state`` names the package (an edge _graph drops) and its module
    assert _imports("sitl_formation.plant.mod", src, known) == {
        "sitl_formation",
        "sitl_formation.plant.model",
        "sitl_formation.state",
    }


def test_no_import_cycles_among_the_packages_modules() -> None:
    assert _cycles(_graph()) == []


def test_the_state_module_is_the_bottom() -> None:
    assert _graph()["sitl_formation.state"] == set()


def test_every_module_is_in_a_layer() -> None:
    for name in _modules():
        _rank(name)  # raises, naming the module, when its group is in no layer


def test_every_import_points_down_the_layers() -> None:
    graph = _graph()
    up = sorted(
        f"{n} -> {d}" for n, deps in graph.items() for d in deps if _group(d) != _group(n) and _rank(d) >= _rank(n)
    )
    assert up == []


@pytest.mark.parametrize("above", ["transport", "sim", "host", "analysis", "launch"])
def test_the_brain_and_its_numerics_never_import_io_analysis_or_the_command_line(above: str) -> None:
    graph = _graph()
    numerics = {"plant", "estimation", "guidance", "control", "brain", "state", "_state_kernels"}
    bad = {(n, d) for n, deps in graph.items() if _group(n) in numerics for d in deps if _group(d) == above}
    assert bad == set()


def test_the_layer_rule_catches_an_upward_import() -> None:
    """The rule is not vacuous: the brain importing a transport, or the plant the brain, would be refused."""
    assert _rank("sitl_formation.transport.bus") >= _rank("sitl_formation.brain.vehicle")
    assert _rank("sitl_formation.brain.vehicle") > _rank("sitl_formation.plant.model")
    assert _group("sitl_formation.transport.bus") != _group("sitl_formation.brain.vehicle")


def test_the_codecs_parts_sit_below_it() -> None:
    """The codec's jobs, one a module: the framer and the duplicate-sysid policy never import the codec, and
    the plan's layout (which the policy reads) imports no other wire module."""
    graph = _graph()
    m = "sitl_formation.messages."
    assert graph[m + "framing"] <= {m + "signing", m + "plan"}
    assert graph[m + "plan"] <= {"sitl_formation.limits"}
    assert graph[m + "dupsysid"] <= {m + "plan", m + "types", "sitl_formation.limits"}
    assert {m + "framing", m + "plan", m + "dupsysid"} <= graph[m + "codec"]
