"""The house as docs/concepts.md ("Packages") draws it: layers that import only downward, no import
circles, and no module that defines one name twice.

Every ``import`` counts, at module level or inside a function: a lazy import is still an arrow.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("scenarios", "networks", "risk", "results", "sim")
# package -> the packages it may import (docs/concepts.md, "Packages"): scenarios is the base; networks, risk
# and results build on it alone; sim (planning, protocols, engine, CLI) sits on top of all four.
ALLOWED = {
    "scenarios": set(),
    "networks": {"scenarios"},
    "risk": {"scenarios"},
    "results": {"scenarios"},
    "sim": {"scenarios", "networks", "risk", "results"},
}
# Inside sim, layers that import only their own or lower ones (docs/concepts.md, "Packages"): the SUMO side and
# planning; the run's config and the protocols with their one episode loop; the engine and the scene corpora;
# the command line, the benchmarks and the animations.
SIM_LAYERS = (
    ("sim.sumo", "sim.traffic", "sim.planning", "sim.timing"),
    ("sim.config", "sim.protocols"),
    ("sim.engine", "sim.corpus", "sim.corpora"),
    ("sim.cli", "sim.bench", "sim.animate", "sim"),
)


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            modules[name] = path
    return modules


def _import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = defaultdict(set)
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    module = ".".join([*base, node.module] if node.module else base)
                else:
                    module = node.module or ""
                targets = [module] + [f"{module}.{alias.name}" for alias in node.names]
            else:
                continue
            graph[name].update(t for t in targets if t in modules and t != name)
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_the_checker_sees_a_circle_and_a_lazy_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _circles(graph) == [["a", "b", "c"]]
    modules = _modules()
    assert "sim.cli.main" in modules and "scenarios" in modules
    # sim.engine.executor names the Ray backend by module path only; sim.engine.ray imports sim.engine.executor
    assert "sim.engine.executor" in _import_graph(modules)["sim.engine.ray"]


def test_no_import_circles():
    assert _circles(_import_graph(_modules())) == []


def test_packages_import_only_downward():
    upward = sorted(f"{source} -> {target}" for source, targets in _import_graph(_modules()).items()
                    for target in targets
                    if (a := source.split(".")[0]) != (b := target.split(".")[0]) and b not in ALLOWED[a])
    assert upward == []


def _sim_layer(module: str) -> int:
    parts = module.split(".")
    group = ".".join(parts[:2]) if len(parts) > 1 else module
    return next(k for k, layer in enumerate(SIM_LAYERS) if group in layer)


def test_sim_layers_import_only_their_own_or_lower_ones():
    upward = sorted(f"{source} -> {target}" for source, targets in _import_graph(_modules()).items()
                    for target in targets if source.startswith("sim") and target.startswith("sim")
                    and _sim_layer(target) > _sim_layer(source))
    assert upward == []


def test_no_module_defines_a_top_level_name_twice():
    twice = []
    for name, path in _modules().items():
        seen: set[str] = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                if node.name in seen:
                    twice.append(f"{name}.{node.name} (line {node.lineno})")
                seen.add(node.name)
    assert twice == []
