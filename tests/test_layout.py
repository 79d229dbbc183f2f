"""The package's layout rules, checked on its source (``ast``, nothing imported): the engine imports nothing of
the application around it, no module imports another's private names, and no two modules import each other at
import time (directly or round a longer cycle)."""

from __future__ import annotations

import ast
from pathlib import Path

import physiopose

PACKAGE = Path(physiopose.__file__).resolve().parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.parts[-1] == "__init__" else rel.parts
    return ".".join(parts)


SOURCES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py")) if "migrations" not in p.parts}
"""Every module of the package (Alembic's migration scripts aside) → its file."""


def _imports(path: Path, *, top_level_only: bool) -> set[str]:
    """The ``physiopose`` modules (or names of them: ``physiopose.engine.skeleton.JOINTS``) a file imports;
    ``top_level_only``: those executed when the module is imported (not inside functions, nor under
    ``if TYPE_CHECKING:``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes: list[ast.AST] = []
    if top_level_only:
        for node in tree.body:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            nodes.extend(ast.walk(node) if isinstance(node, (ast.If, ast.Try)) else [node])
    else:
        nodes = list(ast.walk(tree))
    found: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("physiopose"):
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("physiopose"))
    return found


def _module_of(name: str) -> str:
    """The module a dotted import target lives in (``physiopose.engine.skeleton.JOINTS`` → its module)."""
    while name not in SOURCES and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


def test_the_scan_sees_the_tree() -> None:
    assert {"physiopose.engine.step", "physiopose.runner", "physiopose.service.app", "physiopose.io.tables"} <= set(
        SOURCES
    )


def test_the_engine_imports_nothing_of_the_application() -> None:
    allowed = ("physiopose.engine", "physiopose._exports")
    found = {
        (name, target)
        for name, path in SOURCES.items()
        if name.startswith("physiopose.engine")
        for target in _imports(path, top_level_only=False)
        if not _module_of(target).startswith(allowed)
    }
    assert not found, sorted(found)


def test_no_module_imports_another_modules_private_names() -> None:
    found = set()
    for name, path in SOURCES.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module != name:
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        found.add((name, node.module, alias.name))
    assert not found, sorted(found)


def test_no_import_cycle_at_import_time() -> None:
    graph = {
        name: {_module_of(t) for t in _imports(path, top_level_only=True)} - {name, "physiopose"}
        for name, path in SOURCES.items()
    }
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(name: str, path: list[str]) -> None:
        state[name] = 1
        for dep in sorted(graph.get(name, ())):
            if state.get(dep) == 1:
                cycles.append([*path[path.index(dep) :], dep])
            elif dep not in state:
                visit(dep, [*path, dep])
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles, [" -> ".join(c) for c in cycles]
