"""physiopose: physics-informed refinement of MediaPipe BlazePose landmarks into anatomically consistent 3D posture.

Public API::

    from physiopose import refine_sequence, Refiner, Camera
    result = refine_sequence(normalized, world, visibility, fps=30.0)
    result.world, result.camera_frame, result.angles, result.bone_ratios
"""

from physiopose.angles import ANGLE_NAMES, body_angles
from physiopose.bones import BoneRatioState
from physiopose.camera import Camera
from physiopose.pipeline import FrameResult, RefinementResult, Refiner, refine_sequence

__version__ = "0.2.0"
"""The package version (the only place it is written: pyproject.toml reads it from here)."""

__all__ = [
    "ANGLE_NAMES",
    "BoneRatioState",
    "Camera",
    "FrameResult",
    "RefinementResult",
    "Refiner",
    "body_angles",
    "refine_sequence",
    "__version__",
]
