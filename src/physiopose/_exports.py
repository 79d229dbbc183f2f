"""A package's public names imported on first use (PEP 562 module ``__getattr__``).

``import physiopose.service.cli`` (the server's supervisor) or ``import physiopose.cli`` runs ``physiopose``'s
``__init__`` first; importing the engine there (numba, SciPy: ~120 MiB and over a second per process) made every
process that needed one submodule pay for all of it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(
    package: str, namespace: dict[str, Any], where: dict[str, str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: a name of ``where`` (name → module) is imported from its module
    on first access and kept in ``namespace`` (the package's ``globals()``); any other name is an AttributeError."""

    def __getattr__(name: str) -> Any:
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(where))

    return __getattr__, __dir__
