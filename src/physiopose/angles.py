"""Body angles: the paper's eight (elbow flexion, shoulder elevation, knee flexion, hip flexion; left and right).

All angles are in degrees, computed from 3D landmark positions ``(..., 33, 3)`` (any unit, any frame: they are
invariant to translation, rotation and scale). With ``∠(a, b) = atan2(‖a × b‖, a · b)`` the unsigned angle
between two vectors:

* **elbow flexion** = 180° − ∠(shoulder − elbow, wrist − elbow): 0° with the arm straight.
* **knee flexion** = 180° − ∠(hip − knee, ankle − knee): 0° with the leg straight.
* **shoulder elevation** (humerothoracic elevation) = ∠(elbow − shoulder, hip − shoulder), same side: 0° with the
  arm hanging along the trunk, 90° horizontal, 180° overhead; plane of elevation ignored.
* **hip flexion** = 180° − ∠(shoulder − hip, knee − hip), same side: 0° standing upright, 90° with the thigh
  perpendicular to the trunk. Unsigned: hyper-extension also gives a positive angle.
"""

from __future__ import annotations

import numpy as np

from physiopose.skeleton import (
    L_ANKLE, L_ELBOW, L_HIP, L_KNEE, L_SHOULDER, L_WRIST,
    R_ANKLE, R_ELBOW, R_HIP, R_KNEE, R_SHOULDER, R_WRIST,
)

ANGLE_NAMES: tuple[str, ...] = (
    "left_elbow_flexion",
    "right_elbow_flexion",
    "left_shoulder_elevation",
    "right_shoulder_elevation",
    "left_knee_flexion",
    "right_knee_flexion",
    "left_hip_flexion",
    "right_hip_flexion",
)

# name -> (a, vertex, b, flexion): angle at `vertex` between (a - vertex) and (b - vertex);
# flexion angles are reported as 180° minus that angle.
_DEFINITIONS: dict[str, tuple[int, int, int, bool]] = {
    "left_elbow_flexion": (L_SHOULDER, L_ELBOW, L_WRIST, True),
    "right_elbow_flexion": (R_SHOULDER, R_ELBOW, R_WRIST, True),
    "left_shoulder_elevation": (L_ELBOW, L_SHOULDER, L_HIP, False),
    "right_shoulder_elevation": (R_ELBOW, R_SHOULDER, R_HIP, False),
    "left_knee_flexion": (L_HIP, L_KNEE, L_ANKLE, True),
    "right_knee_flexion": (R_HIP, R_KNEE, R_ANKLE, True),
    "left_hip_flexion": (L_SHOULDER, L_HIP, L_KNEE, True),
    "right_hip_flexion": (R_SHOULDER, R_HIP, R_KNEE, True),
}


def vector_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unsigned angle between vectors, ``atan2(‖a × b‖, a · b)`` in degrees; ``(..., 3)`` → ``(...)``."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


def body_angle(landmarks: np.ndarray, name: str) -> np.ndarray:
    """One body angle (see the module docstring), ``(..., 33, 3)`` → ``(...)`` degrees."""
    try:
        a, v, b, flexion = _DEFINITIONS[name]
    except KeyError:
        raise ValueError(f"unknown body angle {name!r}; known: {', '.join(ANGLE_NAMES)}") from None
    p = np.asarray(landmarks, dtype=float)
    ang = vector_angle(p[..., a, :] - p[..., v, :], p[..., b, :] - p[..., v, :])
    return 180.0 - ang if flexion else ang


def body_angles(landmarks: np.ndarray) -> dict[str, np.ndarray]:
    """All eight body angles, ``(..., 33, 3)`` → ``{name: (...) degrees}`` in :data:`ANGLE_NAMES` order."""
    return {name: body_angle(landmarks, name) for name in ANGLE_NAMES}
