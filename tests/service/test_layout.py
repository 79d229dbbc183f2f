"""The service's layout rules, checked on its source: no import cycle between its modules, no private name
imported from another module, and the build's helper (``page_assets``, run by ``setup.py`` before anything is
installed) importing nothing but the standard library."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import physiopose

PACKAGE = Path(physiopose.__file__).resolve().parent
SERVICE = PACKAGE / "service"

CROSS_MODULE_PRIVATE_IMPORTS = {
    ("service/cli.py", "physiopose.cli", "_cli_errors"),
}
"""The one that remains: a name private to a module outside the service (physiopose.cli), to be imported under a
public name once that module gives it one (the test fails for a new one, and for one of
these that is gone, so that the list only shrinks)."""


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.parts[-1] == "__init__" else rel.parts
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(SERVICE.rglob("*.py")) if "migrations" not in p.parts}


def _top_level_imports(path: Path, known: dict[str, Path]) -> set[str]:
    """Modules of the package that ``path`` imports when it is imported (not inside functions, nor under
    ``if TYPE_CHECKING:``)."""
    found: set[str] = set()
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        for sub in ast.walk(node) if isinstance(node, (ast.If, ast.Try)) else [node]:
            if isinstance(sub, ast.ImportFrom) and sub.level == 0 and sub.module:
                for alias in sub.names:
                    full = f"{sub.module}.{alias.name}"
                    found.add(full if full in known else sub.module)
            elif isinstance(sub, ast.Import):
                found.update(alias.name for alias in sub.names)
    return {m for m in found if m in known}


def test_no_import_cycle_between_the_services_modules() -> None:
    known = _sources()
    graph = {name: _top_level_imports(path, known) - {name} for name, path in known.items()}
    assert "physiopose.service.routers.device_page" in graph  # (the scan sees the tree)
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(name: str, path: list[str]) -> None:
        state[name] = 1
        for dep in sorted(graph[name]):
            if state.get(dep) == 1:
                cycles.append([*path[path.index(dep) :], dep])
            elif dep not in state:
                visit(dep, [*path, dep])
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles, [" -> ".join(c) for c in cycles]


def test_no_private_name_is_imported_from_another_module() -> None:
    found = set()
    for name, path in _sources().items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module != name:
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        found.add((path.relative_to(PACKAGE).as_posix(), node.module, alias.name))
    assert found == CROSS_MODULE_PRIVATE_IMPORTS


def test_the_builds_asset_helper_needs_only_the_standard_library() -> None:
    path = SERVICE / "page_assets.py"
    imported = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
        elif isinstance(node, ast.Import):
            imported.update(alias.name.split(".")[0] for alias in node.names)
    assert imported and imported <= set(sys.stdlib_module_names) | {"__future__"}, imported
