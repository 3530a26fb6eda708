"""The project's import graph, read from the AST of cvmljax/ and data_prep/ (nothing is imported).

cvmljax's subpackages are layers (LAYERS, lowest first): a module imports its own layer and the
ones below, never one above. data_prep sits on `core`, `bopkit` and `data` (the shards are the
contract) and nothing in cvmljax below the top imports it; cvmljax.commands, cvmljax.demo and
cvmljax.cli sit on top. Every `import` and `from ... import` counts, at module level or inside a
function (a circle through a lazy import is still a circle).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("cvmljax", "data_prep")
TOP = ("cvmljax.commands", "cvmljax.demo", "cvmljax.cli")  # may import anything, nothing imports them
# cvmljax's layers, lowest first (DEVELOPERS.md, Layout and rules).
LAYERS = ("core", "bopkit", "data", "viz", "nn", "training", "pose", "run", "serve", "tracking")
DATA_PREP_SITS_ON = "data"  # the highest layer data_prep may import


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


def layer_of(module: str) -> int | None:
    """The index of a cvmljax module's layer in LAYERS (len(LAYERS) for the top), None elsewhere."""
    if _is_top(module):
        return len(LAYERS)
    parts = module.split(".")
    if parts[0] != "cvmljax" or len(parts) < 2 or parts[1] not in LAYERS:
        return None
    return LAYERS.index(parts[1])


def layer_violations(edges) -> list[str]:
    """Every edge that imports a layer above the importer's, as 'a line N imports b (why)'."""
    bad = []
    limit = LAYERS.index(DATA_PREP_SITS_ON)
    for a, b, line, _ in edges:
        where = f"{a} line {line} imports {b}"
        la, lb = layer_of(a), layer_of(b)
        if a.startswith("data_prep") and lb is not None and lb > limit:
            bad.append(where + f" (data_prep sits on {', '.join(LAYERS[: limit + 1])})")
        elif la is not None and lb is not None and lb > la:
            above = "the top" if lb == len(LAYERS) else f"layer {LAYERS[lb]}"
            bad.append(where + f" ({above} is above layer {LAYERS[la]})")
    return bad


def test_graph_is_read():
    modules = _modules()
    edges = import_edges(modules)
    assert {"cvmljax.training.train", "cvmljax.pose.readout", "data_prep.prep"} <= set(modules)
    assert ("cvmljax.run.pipeline", "cvmljax.pose.readout") in {(a, b) for a, b, _, _ in edges}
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


def test_every_module_sits_in_a_layer():
    loose = [m for m in _modules() if m.startswith("cvmljax.") and layer_of(m) is None]
    assert not loose, f"modules outside the layers {LAYERS} and the top: {loose}"


def test_layers_run_one_way():
    bad = layer_violations(import_edges(_modules()))
    assert not bad, "\n".join(bad)


def test_a_layer_violation_is_caught():
    edges = [
        ("cvmljax.core.atomic", "cvmljax.serve.predictor", 3, False),  # up: caught, lazy or not
        ("cvmljax.pose.readout", "cvmljax.commands.predict", 4, True),  # into the top: caught
        ("data_prep.prep", "cvmljax.pose.readout", 5, True),  # above data_prep's footing: caught
        ("cvmljax.serve.predictor", "cvmljax.core.atomic", 6, True),  # down: fine
        ("cvmljax.pose.heads", "cvmljax.pose.knn", 7, True),  # within a layer: fine
        ("data_prep.prep", "cvmljax.data.shards", 8, True),  # fine
    ]
    bad = layer_violations(edges)
    assert [b.split(" line ")[0] for b in bad] == ["cvmljax.core.atomic", "cvmljax.pose.readout", "data_prep.prep"]
    assert "layer serve is above layer core" in bad[0]
