"""The module import graph of t2s_data and t2s_train has no cycle (issue 17: layering).

The graph is read from the source (AST), nothing is imported. Nodes are the modules of both
packages (``pkg/mod.py`` → ``pkg.mod``, ``pkg/__init__.py`` → ``pkg``); an edge A → B is an
``import B`` / ``from B import x`` anywhere in A — at module level, inside functions, under
``if TYPE_CHECKING:`` or in ``try`` blocks alike (a function-level import is a dependency too, only
a later one). Relative imports are resolved against A's package. ``from P import name`` is an edge
to ``P.name`` when that is a module of ours, else to ``P``. Imports of other packages are ignored.

Package ``__init__`` modules: an edge from a submodule to one of its own ancestor packages (``import
t2s_train.models.x`` executes ``t2s_train/models/__init__.py``) is *not* counted, nor is any edge into
an ``__init__`` that only re-exports; those would make every re-export a "cycle" without any module
needing the other's body. Concretely: edges whose target is a package (``__init__``) that is an
ancestor of the importing module are dropped; all other edges — including ``from pkg import name``
of a name defined in ``pkg/__init__.py`` by a module outside ``pkg`` — are kept.

Asserted: no cycle at all, in either package.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("t2s_data", "t2s_train")


def module_files() -> dict[str, Path]:
    """{dotted module name: file} of every module of PACKAGES."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _is_package(name: str, files: dict[str, Path]) -> bool:
    return name in files and files[name].name == "__init__.py"


def import_graph() -> dict[str, set[str]]:
    """{module: modules of ours it imports} (see the module docstring for what counts)."""
    files = module_files()
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, path in files.items():
        package = mod if _is_package(mod, files) else mod.rpartition(".")[0]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                for a in node.names:
                    targets.add(a.name)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                for a in node.names:
                    sub = f"{src}.{a.name}"
                    targets.add(sub if sub in files else src)
        for t in targets:
            while t and t not in files:  # `import t2s_data.x.y` of a non-module attribute: its module
                t = t.rpartition(".")[0]
            if not t or t == mod:
                continue
            if _is_package(t, files) and mod.startswith(t + "."):
                continue  # a submodule "importing" its own ancestor package (re-exports only)
            graph[mod].add(t)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each with one cycle through it."""
    index, low, on, stack, comps = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
                comps.append(sorted(comp))

    import sys

    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 10_000))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(old)
    return [_one_cycle(graph, c) for c in comps]


def _one_cycle(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """A concrete cycle a → … → a inside a strongly connected component (breadth-first from its first module)."""
    members, start = set(comp), comp[0]
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start] + path[::-1][1:] + [start] if len(path) > 1 else [start, v, start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return comp  # pragma: no cover - a component always has a cycle


def test_graph_sees_function_level_and_relative_imports():
    g = import_graph()
    # reconstruct imports the inference pipeline inside run() (function level, relative)
    assert "t2s_train.inference" in g["t2s_train.reconstruct"]
    # from .models.latent_diffusion import ... (module-level, relative, two dots from a subpackage)
    assert "t2s_train.models.latent_diffusion" in g["t2s_train.recipes.diffusion"]


def test_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(" → ".join(c) for c in found)
