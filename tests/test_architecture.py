"""Structure rules of issue 9 that a refactor can silently break: no import cycle inside the package, no source
file over 700 lines.

The import graph is read with :mod:`ast` (no import is executed). An edge is an import at module level, outside
``if TYPE_CHECKING:``: the imports that run when the module is imported. Imports inside functions (lazy imports of
heavy optional parts) do not make an import-time cycle and are left out. No project dependency covers this
(import-linter / grimp would be a new dev dependency for one test), so the cycle search is a plain DFS.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "lightning_vrob"
MAX_LINES = 700


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _top_level_imports(tree: ast.Module, name: str, is_pkg: bool) -> set[str]:
    """Modules of the package imported when ``name`` is imported (relative imports resolved)."""
    out: set[str] = set()
    stack: list[ast.stmt] = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If):
            if not _is_type_checking(node):
                stack += node.body + node.orelse
        elif isinstance(node, ast.Try):
            stack += node.body + node.orelse + node.finalbody + [s for h in node.handlers for s in h.body]
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}  # `from pkg import submodule`
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        imported = _top_level_imports(ast.parse(path.read_text()), name, path.name == "__init__.py")
        # importing a.b.c runs a/__init__ and a/b/__init__ first: every package on the way is a dependency too
        deps = {".".join(m.split(".")[:i]) for m in imported for i in range(1, m.count(".") + 2)}
        graph[name] = {d for d in deps if d in files and d != name and not name.startswith(d + ".")}
    return graph


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 = on the DFS path, 2 = done
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return path[path.index(m) :] + [m]
            if m not in state and (found := visit(m)):
                return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_graph_sees_module_level_imports_only(tmp_path):
    tree = ast.parse(
        "from typing import TYPE_CHECKING\nfrom . import x\nfrom .y import z\nimport p.q\n"
        "if TYPE_CHECKING:\n    from .t import T\ndef f():\n    from .lazy import L\n"
    )
    got = _top_level_imports(tree, "pkg.sub.mod", is_pkg=False)
    assert {"pkg.sub", "pkg.sub.x", "pkg.sub.y", "pkg.sub.y.z", "p.q"} <= got
    assert not any("lazy" in m or m.startswith("pkg.sub.t") for m in got)


def test_no_import_cycle_inside_the_package():
    graph = _graph()
    assert len(graph) > 50 and "lightning_vrob.callbacks.fast_at" in graph
    cycle = _find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_no_source_file_over_700_lines():
    sizes = {str(p.relative_to(SRC)): len(p.read_text().splitlines()) for p in PACKAGE.rglob("*.py")}
    assert not {k: v for k, v in sizes.items() if v > MAX_LINES}, f"files over {MAX_LINES} lines"
