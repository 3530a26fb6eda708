"""The project's import graph, read from the AST of cvmljax/ and data_prep/ (nothing is imported).

Imports run one way: data_prep -> cvmljax's core, never back; cvmljax.commands, cvmljax.demo and
cvmljax.cli sit on top. Every `import` and `from ... import` counts, at module level or inside a
function (a circle through a lazy import is still a circle).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("cvmljax", "data_prep")
TOP = ("cvmljax.commands", "cvmljax.demo", "cvmljax.cli")  # may import anything, nothing imports them


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def _is_top(name: str) -> bool:
    return any(name == t or name.startswith(t + ".") for t in TOP)


def import_edges(modules: dict[str, Path]) -> list[tuple[str, str, int, bool]]:
    """(importer, imported project module, line, at module level) for every import statement."""
    edges = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        module_level = {id(node) for node in tree.body}
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                # `from pkg import mod` names a module; `from mod import name` names its module.
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                # `import a.b.c` imports a.b.c; keep the longest project module it names.
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name and target not in PACKAGES:
                    edges.append((name, target, node.lineno, id(node) in module_level))
    return edges


def find_cycle(edges) -> list[str] | None:
    """One cycle of the directed graph as [a, b, ..., a], or None."""
    graph: dict[str, set[str]] = {}
    for a, b, _, _ in edges:
        graph.setdefault(a, set()).add(b)
    state: dict[str, int] = {}  # 1 on the current path, 2 finished
    path: list[str] = []

    def visit(node):
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_graph_is_read():
    modules = _modules()
    edges = import_edges(modules)
    assert {"cvmljax.train", "cvmljax.readout", "data_prep.prep"} <= set(modules)
    assert ("cvmljax.pipeline", "cvmljax.readout") in {(a, b) for a, b, _, _ in edges}
    assert find_cycle([("a", "b", 1, True), ("b", "c", 1, False), ("c", "a", 1, True)]) == ["a", "b", "c", "a"]
    assert find_cycle([("a", "b", 1, True), ("a", "c", 1, True), ("b", "c", 1, True)]) is None


def test_no_import_cycles():
    cycle = find_cycle(import_edges(_modules()))
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_imports_run_one_way():
    bad = []
    for a, b, line, module_level in import_edges(_modules()):
        where = f"{a} line {line} imports {b}"
        if a.startswith("data_prep") and b.startswith("cvmljax") and _is_top(b):
            bad.append(where + " (data_prep imports cvmljax's core only)")
        elif a.startswith("cvmljax") and b.startswith("data_prep"):
            if not _is_top(a):
                bad.append(where + " (cvmljax's core never imports data_prep)")
            elif module_level:
                bad.append(where + " at module level (pyrender would load with the package)")
        elif not _is_top(a) and _is_top(b):
            bad.append(where + " (commands, demo and cli sit on top)")
    assert not bad, "\n".join(bad)
