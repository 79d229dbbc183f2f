"""physiopose: physics-informed refinement of MediaPipe BlazePose landmarks into anatomically consistent 3D posture.

Public API::

    from physiopose import refine_sequence, Refiner, Camera
    result = refine_sequence(normalized, world, visibility, fps=30.0)
    result.world, result.camera_frame, result.angles, result.bone_ratios
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from physiopose._exports import lazy_exports

if TYPE_CHECKING:
    from physiopose.angles import ANGLE_NAMES, body_angles
    from physiopose.bones import BoneRatioState
    from physiopose.camera import Camera
    from physiopose.config import RefinementConfig
    from physiopose.pipeline import FrameResult, RefinementResult, Refiner, refine_sequence
    from physiopose.prior import PosturePrior, load_prior

_PUBLIC = {
    "ANGLE_NAMES": "physiopose.angles",
    "body_angles": "physiopose.angles",
    "BoneRatioState": "physiopose.bones",
    "Camera": "physiopose.camera",
    "RefinementConfig": "physiopose.config",
    "PosturePrior": "physiopose.prior",
    "load_prior": "physiopose.prior",
    "FrameResult": "physiopose.pipeline",
    "RefinementResult": "physiopose.pipeline",
    "Refiner": "physiopose.pipeline",
    "refine_sequence": "physiopose.pipeline",
}
"""The public API, imported on first use (PEP 562): importing a submodule (``physiopose.service.cli``, which the
service's supervisor process runs) then does not load the engine (numba, SciPy: ~120 MiB per process)."""


__getattr__, __dir__ = lazy_exports(__name__, globals(), _PUBLIC)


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
