"""Module paths of physiopose 0.2 that moved in the 0.3 layout, kept importable (with a DeprecationWarning).

``import physiopose.skeleton`` or ``from physiopose.pipeline import Refiner`` still work: a meta path finder
answers the old name with the new module itself (the same object, so ``physiopose.skeleton is
physiopose.engine.skeleton``), and warns once per name. New code imports the new paths (:data:`MOVED`).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import ModuleType

MOVED: dict[str, str] = {
    "physiopose.angles": "physiopose.engine.angles",
    "physiopose.bones": "physiopose.engine.bones",
    "physiopose.camera": "physiopose.engine.camera",
    "physiopose.config": "physiopose.engine.config",
    "physiopose.cost": "physiopose.engine.cost",
    "physiopose.filtering": "physiopose.engine.filtering",
    "physiopose.pipeline": "physiopose.engine.pipeline",
    "physiopose.scapulohumeral": "physiopose.engine.scapulohumeral",
    "physiopose.skeleton": "physiopose.engine.skeleton",
    "physiopose.solver": "physiopose.engine.solver",
    "physiopose.step": "physiopose.engine.step",
    "physiopose.prior.features": "physiopose.engine.posture_prior.features",
    "physiopose.prior.model": "physiopose.engine.posture_prior.model",
    "physiopose.metrics": "physiopose.evaluation.accuracy",
    "physiopose.baselines": "physiopose.evaluation.baselines",
    "physiopose.datasets": "physiopose.evaluation.references",
    "physiopose.report": "physiopose.clinical_report",
    "physiopose.evaluation.runners": "physiopose.evaluation.procedures",
}
"""Old dotted module path → where the module lives now."""


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, target: str) -> None:
        self.target = target

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        warnings.warn(
            f"{spec.name} moved to {self.target}; the old path will be removed in a future release",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(self.target)

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run: the target module was executed when it was imported under its own name."""


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """Finds the old names of :data:`MOVED` (and only those)."""

    def find_spec(
        self, fullname: str, path: object = None, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        new = MOVED.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(new))


def install() -> None:
    """Put the finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedModuleFinder())
