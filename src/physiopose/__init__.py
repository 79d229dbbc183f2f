"""physiopose: physics-informed refinement of MediaPipe BlazePose landmarks into anatomically consistent 3D posture.

Public API::

    from physiopose import refine_sequence, Refiner, Camera
    result = refine_sequence(normalized, world, visibility, fps=30.0)
    result.world, result.camera_frame, result.angles, result.bone_ratios
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from physiopose import _moved
from physiopose._exports import lazy_exports

if TYPE_CHECKING:
    from physiopose.engine.angles import ANGLE_NAMES, body_angles
    from physiopose.engine.bones import BoneRatioState
    from physiopose.engine.camera import Camera
    from physiopose.engine.config import RefinementConfig
    from physiopose.engine.pipeline import FrameResult, RefinementResult, Refiner, refine_sequence
    from physiopose.prior import PosturePrior, load_prior

_PUBLIC = {
    "ANGLE_NAMES": "physiopose.engine.angles",
    "body_angles": "physiopose.engine.angles",
    "BoneRatioState": "physiopose.engine.bones",
    "Camera": "physiopose.engine.camera",
    "RefinementConfig": "physiopose.engine.config",
    "PosturePrior": "physiopose.prior",
    "load_prior": "physiopose.prior",
    "FrameResult": "physiopose.engine.pipeline",
    "RefinementResult": "physiopose.engine.pipeline",
    "Refiner": "physiopose.engine.pipeline",
    "refine_sequence": "physiopose.engine.pipeline",
}
"""The public API, imported on first use (PEP 562): importing a submodule (``physiopose.service.cli``, which the
service's supervisor process runs) then does not load the engine (numba, SciPy: ~120 MiB per process)."""


_public_getattr, __dir__ = lazy_exports(__name__, globals(), _PUBLIC)
_moved.install()


def __getattr__(name: str) -> Any:
    """A public name (:data:`_PUBLIC`), or a module of the 0.2 layout (``physiopose.skeleton``: a DeprecationWarning
    and the module where it lives now, :data:`physiopose._moved.MOVED`)."""
    if f"{__name__}.{name}" in _moved.MOVED:
        return importlib.import_module(f"{__name__}.{name}")
    return _public_getattr(name)


__version__ = "0.2.0"
"""The package version (the only place it is written: pyproject.toml reads it from here)."""

__all__ = [
    "ANGLE_NAMES",
    "BoneRatioState",
    "Camera",
    "FrameResult",
    "PosturePrior",
    "RefinementConfig",
    "RefinementResult",
    "Refiner",
    "body_angles",
    "load_prior",
    "refine_sequence",
    "__version__",
]
