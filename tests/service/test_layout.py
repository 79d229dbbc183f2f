"""The service's own layout rule, checked on its source: the build's helper (``page_assets``, run by ``setup.py``
before anything is installed) imports nothing but the standard library. (No import cycle and no private name
imported across modules: ``tests/test_layout.py``, for the whole package.)"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import physiopose

PACKAGE = Path(physiopose.__file__).resolve().parent
SERVICE = PACKAGE / "service"


def test_the_builds_asset_helper_needs_only_the_standard_library() -> None:
    path = SERVICE / "page_assets.py"
    imported = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
        elif isinstance(node, ast.Import):
            imported.update(alias.name.split(".")[0] for alias in node.names)
    assert imported and imported <= set(sys.stdlib_module_names) | {"__future__"}, imported
