"""The import graph of `simbench/`: no circles, and the layer order of shared/DESIGN.md.

Every import statement of every module counts — top-level ones, deferred ones inside
functions and ``if TYPE_CHECKING:`` ones — since each is a dependency that a reader (and, at
run time or under a type checker, Python) follows. Layers, bottom up:

    foundation → roads, uncertainty → scenario → perception, traffic, metrics, fusion → data
    → models → train → planning → env → bench → cli

An import may point down, or within its own package. Packages that share a layer import each
other only along `WITHIN_LAYER`, and `FORBIDDEN` lists the downward edges the design still
rules out. A new top-level module or package must be classified in `LAYERS`.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import simbench

ROOT = Path(simbench.__file__).resolve().parent

# Bottom up; a layer is a set of top-level modules and packages (`simbench.<name>`).
LAYERS: tuple[tuple[str, frozenset[str]], ...] = (
    # Top-level helpers that import nothing of simbench but each other: errors, config and
    # registries, atomic files, frames, executors (process pools, Ray), CLI argument types, the
    # package data (scenarios, model configs, reference models), the SUMO installation,
    # append-only JSON-lines journals.
    (
        "foundation",
        frozenset(
            {
                "simbench",
                "errors",
                "config",
                "registry",
                "io",
                "geometry",
                "executors",
                "cli_args",
                "resources",
                "sumo_install",
                "journal",
            }
        ),
    ),
    ("roads, uncertainty", frozenset({"roads", "uncertainty"})),
    # A scenario file names its road source (and tables the layers above read).
    ("scenario", frozenset({"scenario"})),
    (
        "perception, traffic, metrics, fusion",
        frozenset({"perception", "traffic", "metrics", "fusion"}),
    ),
    ("data", frozenset({"data"})),
    ("models", frozenset({"models"})),
    ("train", frozenset({"train"})),
    ("planning", frozenset({"planning"})),
    ("env", frozenset({"env"})),
    ("bench", frozenset({"bench"})),
    # The `simbench` command; every area's `commands` module (its `add_commands`) is part of it.
    ("cli", frozenset({"cli", "__main__"})),
)
# Imports between packages of one layer that the design allows (importer, imported): fusion
# reads the perception's observations and associates elements with the metrics' ordering-
# invariant Chamfer matching, scores read the traffic's rules (never the reverse).
WITHIN_LAYER = frozenset({("fusion", "perception"), ("fusion", "metrics"), ("metrics", "traffic")})
# Downward imports the design still rules out: (importer, imported) -> why.
FORBIDDEN = {
    ("env", "train"): "the env loads trained runs through models/ (inference), not training code",
    ("planning", "train"): "a planner reads observations, not training code",
}


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package."""
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imported_modules(name: str, path: Path, known: set[str]) -> set[str]:
    """The simbench modules that module `name` (file `path`) imports, anywhere in its body."""

    def owner(dotted: str) -> str:
        while dotted and dotted not in known:
            dotted = dotted.rpartition(".")[0]
        return dotted

    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found |= {owner(a.name) for a in node.names if a.name.split(".")[0] == "simbench"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            if module.split(".")[0] != "simbench":
                continue
            for alias in node.names:  # `from pkg import module` imports that module
                sub = f"{module}.{alias.name}"
                found.add(sub if sub in known else owner(module))
    found.discard(name)
    found.discard("")
    return found


def import_graph() -> dict[str, set[str]]:
    files = module_files()
    known = set(files)
    return {name: imported_modules(name, path, known) for name, path in files.items()}


def area(module: str) -> str:
    """The `LAYERS` entry a module belongs to: its top-level name, or "cli" for `commands`."""
    parts = module.split(".")
    if parts[-1] == "commands":
        return "cli"
    return parts[1] if len(parts) > 1 else "simbench"


def layer_of(module: str) -> int:
    name = area(module)
    for rank, (_, members) in enumerate(LAYERS):
        if name in members:
            return rank
    raise AssertionError(f"{module}: classify `{name}` in LAYERS of {__file__}")


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for importer, targets in sorted(graph.items()):
        a, rank_a = area(importer), layer_of(importer)
        for imported in sorted(targets):
            b, rank_b = area(imported), layer_of(imported)
            why = ""
            if rank_b > rank_a:
                why = f"points up ({LAYERS[rank_a][0]} -> {LAYERS[rank_b][0]})"
            elif rank_b == rank_a and a != b and rank_a not in (0, len(LAYERS) - 1):
                if (a, b) not in WITHIN_LAYER:
                    why = f"crosses packages of one layer ({LAYERS[rank_a][0]})"
            elif (a, b) in FORBIDDEN:
                why = FORBIDDEN[(a, b)]
            if why:
                out.append(f"{importer} -> {imported}: {why}")
    return out


def test_the_graph_sees_every_kind_of_import() -> None:
    graph = import_graph()
    # a deferred import (inside a function) and a module imported by `from package import`
    assert "simbench.cli" in graph["simbench.__main__"]
    assert "simbench.planning.kernels" in graph["simbench.planning.path"]
    assert len(graph) > 150


def test_checker_finds_a_circle_and_an_upward_import() -> None:
    graph = {"simbench.a.x": {"simbench.a.y"}, "simbench.a.y": {"simbench.a.x"}}
    assert cycles(graph) == [["simbench.a.x", "simbench.a.y"]]
    up = {"simbench.roads.types": {"simbench.env.env"}, "simbench.env.env": set()}
    assert layer_violations(up) == [
        "simbench.roads.types -> simbench.env.env: points up (roads, uncertainty -> env)"
    ]
    across = {
        "simbench.traffic.sumo": {"simbench.metrics.safety"},
        "simbench.metrics.safety": set(),
    }
    assert "crosses packages" in layer_violations(across)[0]


def test_no_import_circles() -> None:
    assert cycles(import_graph()) == []


def test_layer_order() -> None:
    assert layer_violations(import_graph()) == []


@pytest.mark.parametrize("module", ["simbench.env", "simbench.planning"])
def test_importing_the_env_needs_no_torch(module: str) -> None:
    """A learned model imports torch when it is built, not when the env is imported."""
    code = f"import sys, {module}; assert 'torch' not in sys.modules, 'torch imported'"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
