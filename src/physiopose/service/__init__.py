"""The physiopose backend service: streaming refinement over the network, landmarks only, per-person memory.

``create_app(db_url, ...)`` builds the FastAPI application (see ``docs/SERVICE.md``); ``physiopose serve`` runs it
with uvicorn (:mod:`physiopose.service.cli`). Importing this package is cheap: the web stack is imported only
when :func:`create_app` is first used, so ``physiopose --help`` works without the ``service`` extra.
"""

from __future__ import annotations

from typing import Any

__all__ = ["create_app", "ServiceSettings"]


def __getattr__(name: str) -> Any:
    if name == "create_app":
        from physiopose.service.app import create_app

        return create_app
    if name == "ServiceSettings":
        from physiopose.service.settings import ServiceSettings

        return ServiceSettings
    raise AttributeError(f"module 'physiopose.service' has no attribute {name!r}")
