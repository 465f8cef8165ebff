"""The layout's never-rules, read from the source: which package may import which, no import
loop, imports at the top of modules unless marked lazy."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "t2s"

#: importer prefix -> prefixes it must never import (DESIGN.md: nothing goes back up the chain)
NEVER = {
    "t2s.data": ("t2s.models", "t2s.engine", "t2s.commands", "t2s.viz", "t2s.workbench",
                 "t2s.sweep", "t2s.cli", "t2s.demo"),
    "t2s.eval": ("t2s.models", "t2s.engine", "t2s.commands", "t2s.viz", "t2s.workbench",
                 "t2s.sweep", "t2s.cli", "t2s.demo"),
    "t2s.geometry": ("t2s.models", "t2s.engine", "t2s.commands", "t2s.data", "t2s.eval",
                     "t2s.viz", "t2s.workbench"),
    "t2s.models": ("t2s.engine", "t2s.commands", "t2s.viz", "t2s.workbench", "t2s.sweep",
                   "t2s.cli", "t2s.demo"),
    "t2s.engine": ("t2s.commands", "t2s.viz", "t2s.workbench", "t2s.cli", "t2s.demo"),
    "t2s.viz": ("t2s.workbench", "t2s.engine", "t2s.commands", "t2s.cli", "t2s.demo"),
}
#: the one marker that allows an import inside a function (a heavy or optional dependency)
LAZY = "# lazy:"


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path):
    """(line, imported t2s module, at module level?) for every import of a t2s module."""
    name = module_name(path)
    is_pkg = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            if t == "t2s" or t.startswith("t2s."):
                yield node.lineno, t, id(node) in top


def known_module(target: str, modules: set) -> str | None:
    """The t2s module a dotted import target names (``t2s.models.build`` may be a function)."""
    while target and target not in modules:
        target = target.rpartition(".")[0]
    return target or None


@pytest.fixture(scope="module")
def graph():
    files = sorted(PKG.rglob("*.py"))
    modules = {module_name(p): p for p in files}
    edges = {}
    for m, p in modules.items():
        edges[m] = sorted({(line, known_module(t, set(modules)), top)
                           for line, t, top in imports(p) if known_module(t, set(modules))})
    return modules, edges


def test_never_rules_of_the_layout(graph):
    modules, edges = graph
    bad = []
    for m, targets in edges.items():
        for prefix, forbidden in NEVER.items():
            if m == prefix or m.startswith(prefix + "."):
                for line, t, _ in targets:
                    if any(t == f or t.startswith(f + ".") for f in forbidden):
                        bad.append(f"{modules[m].relative_to(PKG.parent)}:{line}: {m} imports {t}")
    assert not bad, "\n".join(bad)


def test_no_import_loop(graph):
    """No cycle among t2s modules, counting imports inside functions too (a package's
    ``__init__`` re-exporting its submodules is not a loop)."""
    modules, edges = graph
    adj = {m: {t for _, t, _ in e if t != m and not m.startswith(t + ".")} for m, e in edges.items()}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(adj.get(m, ())):
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2
    for m in sorted(adj):
        if m not in state:
            visit(m)
    assert not cycles, "import loops:\n" + "\n".join(cycles)


def test_internal_imports_sit_at_the_top_unless_marked_lazy(graph):
    modules, edges = graph
    bad = []
    for m, targets in edges.items():
        lines = modules[m].read_text(encoding="utf-8").splitlines()
        for line, t, top in targets:
            if not top and LAZY not in lines[line - 1] and LAZY not in lines[line - 2]:
                bad.append(f"{modules[m].relative_to(PKG.parent)}:{line}: {t}")
    assert not bad, (f"{len(bad)} t2s imports inside functions without a '{LAZY} why' "
                     f"comment:\n" + "\n".join(bad))
