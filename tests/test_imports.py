"""The package's imports follow its flow (docs/architecture.md, module layers): no import cycle,
the core never imports figures, experiments or front ends, and figures never import experiments.

Imports are read from the sources (anywhere in a file: a function-level import that dodges a cycle
still makes one), except under `if TYPE_CHECKING:`.
"""

from __future__ import annotations

import ast
from pathlib import Path

import cegt

PACKAGE = Path(cegt.__file__).parent
CORE = ("config", "jit", "storage", "lanechange", "random", "rewards", "scenarios", "causal",
        "kernels", "road", "metrics", "state", "dynamics", "policies", "fused", "simulate",
        "results", "api")
ABOVE_CORE = ("viz", "experiments", "sumo", "realtraffic", "bench", "cli")


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (a package's own parent is not counted)."""
    edges = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skipped = {id(n) for node in ast.walk(tree)
                   if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
                   for n in ast.walk(node)}
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        targets = set()
        for node in ast.walk(tree):
            if id(node) in skipped:
                continue
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(here[:len(here) - node.level + 1] + ([base] if base else []))
                targets.update([base] + [f"{base}.{a.name}" for a in node.names])
        found = set()
        for t in targets:
            while t not in modules and "." in t:
                t = t.rsplit(".", 1)[0]
            if t in modules and t != name and t != "cegt" and not name.startswith(t + "."):
                found.add(t)
        edges[name] = found
    return edges


def _cycles(edges: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(component)

    for v in edges:
        if v not in index:
            visit(v)
    return out


EDGES = _imports(_modules())


def _within(module: str, names) -> bool:
    return any(module == f"cegt.{n}" or module.startswith(f"cegt.{n}.") for n in names)


def test_no_import_cycle_outside_the_policy_registry():
    # policies/base <-> policies/available is the registry, being replaced by an explicit table.
    cycles = [c for c in _cycles(EDGES) if not all(_within(m, ("policies",)) for m in c)]
    assert cycles == []


def test_the_core_never_imports_figures_experiments_or_front_ends():
    bad = {m: sorted(t for t in targets if _within(t, ABOVE_CORE))
           for m, targets in EDGES.items() if _within(m, CORE)}
    assert {m: t for m, t in bad.items() if t} == {}


def test_figures_never_import_experiments():
    bad = {m: sorted(t for t in targets if _within(t, ("experiments",)))
           for m, targets in EDGES.items() if _within(m, ("viz",))}
    assert {m: t for m, t in bad.items() if t} == {}


def test_figures_never_import_the_real_traffic_package():
    """viz/realtraffic.py is told what to draw (docs/architecture.md)."""
    bad = {m: sorted(t for t in targets if _within(t, ("realtraffic",)))
           for m, targets in EDGES.items() if _within(m, ("viz",))}
    assert {m: t for m, t in bad.items() if t} == {}


def test_the_check_sees_function_level_imports():
    """The reader counts an import inside a function (the kind that used to hide cycles)."""
    assert "cegt.viz.calibration" in EDGES["cegt.experiments.calibrate"]
