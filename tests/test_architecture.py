"""The package's layers: imports flow one way (docs/architecture.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import koopreach

ROOT = Path(koopreach.__file__).parent
#: Layer of each module or subpackage: a module may import only its own
#: layer and lower ones.
LAYERS = {
    "_blas": 0, "_rows": 0, "_typing": 0, "_warnings": 0, "config": 0, "executors": 0,
    "systems": 1, "koopman": 2, "sets": 3, "estimator": 4, "analysis": 5,
    "plot": 6, "paper": 7, "cli": 7, "__init__": 8,
}
#: The one upward edge: ReachableSet.plot, python-control's TimeResponseData.plot pattern.
ALLOWED = {("koopreach.estimator.reachable_set", "koopreach.plot")}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """koopreach modules imported anywhere in the file, function bodies included."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("koopreach"):
                for alias in node.names:  # `from . import config` names a module
                    sub = f"{target}.{alias.name}"
                    found.add(sub if _exists(sub) else target)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("koopreach")}
    return {m for m in found if m != name}


def _exists(module: str) -> bool:
    rel = Path(*module.split(".")[1:])
    return (ROOT / rel).with_suffix(".py").exists() or (ROOT / rel / "__init__.py").exists()


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in ROOT.rglob("*.py")}


def _layer(module: str) -> int:
    parts = module.split(".")
    return LAYERS[parts[1] if len(parts) > 1 else "__init__"]


def test_every_module_has_a_layer():
    for module in _graph():
        _layer(module)


def test_imports_flow_downward_only():
    upward = sorted((a, b) for a, deps in _graph().items() for b in deps
                    if b != "koopreach" and _layer(b) > _layer(a) and (a, b) not in ALLOWED)
    assert not upward, upward


def _find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One cycle of a directed graph as a list of nodes (first = last), or []."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node: str, path: list[str]) -> list[str]:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [node, nxt] if nxt in path else [node, nxt]
            if state.get(nxt) is None:
                found = visit(nxt, path + [node])
                if found:
                    return found
        state[node] = 2
        return []

    for node in sorted(graph):
        if state.get(node) is None:
            found = visit(node, [])
            if found:
                return found
    return []


def test_the_cycle_finder_finds_planted_cycles():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    assert _find_cycle({"a": {"a"}}) == ["a", "a"]


def test_import_graph_has_no_cycle_but_the_plot_method():
    full = _graph()
    graph = {a: {b for b in deps if (a, b) not in ALLOWED and b in full}
             for a, deps in full.items()}
    cycle = _find_cycle(graph)
    assert not cycle, " -> ".join(cycle)
    # The allowed back-edge is real (the check above is not vacuous).
    assert "koopreach.plot" in full["koopreach.estimator.reachable_set"]
