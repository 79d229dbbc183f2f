"""Calibrated multi-view geometry: calibration readers, robust triangulation and a leave-one-out 3D reference.

The package's modules: :mod:`~physiopose.multiview.calibration` (:class:`CalibratedCamera`, Qualisys and
OpenCV/Pose2Sim calibration files, with the axis and unit conventions), :mod:`~physiopose.multiview.triangulation`
(:func:`triangulate`) and :mod:`~physiopose.multiview.reference` (:class:`MultiviewReference`,
:func:`build_reference`); ``python -m physiopose.multiview RECORDING_DIR OUT.npz`` builds and saves a reference.
Every public name is importable from ``physiopose.multiview`` itself.
"""

from __future__ import annotations

from physiopose.multiview.calibration import (
    QUALISYS_SUBPIXEL,
    CalibratedCamera,
    read_calibration,
    read_qualisys_calibration,
    read_toml_calibration,
    write_toml_calibration,
)
from physiopose.multiview.reference import MultiviewReference, build_reference, find_calibration
from physiopose.multiview.triangulation import TriangulationResult, triangulate

__all__ = [
    "QUALISYS_SUBPIXEL",
    "CalibratedCamera",
    "MultiviewReference",
    "TriangulationResult",
    "build_reference",
    "find_calibration",
    "read_calibration",
    "read_qualisys_calibration",
    "read_toml_calibration",
    "triangulate",
    "write_toml_calibration",
]
