"""Body angles: the paper's eight (elbow flexion, shoulder elevation, knee flexion, hip flexion; left and right).

All angles are in degrees, computed from 3D landmark positions ``(..., 33, 3)`` (any unit, any frame: they are
invariant to translation, rotation and scale). With ``∠(a, b) = atan2(‖a × b‖, a · b)`` the unsigned angle
between two vectors:

* **elbow flexion** = 180° − ∠(shoulder − elbow, wrist − elbow): 0° with the arm straight.
* **knee flexion** = 180° − ∠(hip − knee, ankle − knee): 0° with the leg straight.
* **shoulder elevation** (humerothoracic elevation) = ∠(elbow − shoulder, hip mid-point − shoulder mid-point):
  the upper arm against the trunk's long axis pointing down; 0° with the arm hanging parallel to the trunk, 90°
  horizontal, 180° overhead; the plane of elevation is ignored.
* **hip flexion** = ∠(knee − hip, hip mid-point − shoulder mid-point): the thigh against the trunk's long axis
  pointing down; 0° standing upright, 90° with the thigh perpendicular to the trunk. Unsigned: hyper-extension
  also gives a positive angle.

The trunk axis is the spine (shoulder mid-point → hip mid-point), not the same side's shoulder → hip line, which
leans inwards because the shoulders are wider than the hips.
"""

from __future__ import annotations

import numpy as np

from physiopose.skeleton import (
    L_ANKLE,
    L_ELBOW,
    L_HIP,
    L_KNEE,
    L_SHOULDER,
    L_WRIST,
    R_ANKLE,
    R_ELBOW,
    R_HIP,
    R_KNEE,
    R_SHOULDER,
    R_WRIST,
    hip_mid,
    shoulder_mid,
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

# name -> (a, vertex, b, kind): for kind "joint" the angle at `vertex` between (a − vertex) and (b − vertex),
# reported as 180° minus it (flexion); for kind "trunk" the angle between (a − vertex) and the trunk axis down.
_DEFINITIONS: dict[str, tuple[int, int, int, str]] = {
    "left_elbow_flexion": (L_SHOULDER, L_ELBOW, L_WRIST, "joint"),
    "right_elbow_flexion": (R_SHOULDER, R_ELBOW, R_WRIST, "joint"),
    "left_shoulder_elevation": (L_ELBOW, L_SHOULDER, -1, "trunk"),
    "right_shoulder_elevation": (R_ELBOW, R_SHOULDER, -1, "trunk"),
    "left_knee_flexion": (L_HIP, L_KNEE, L_ANKLE, "joint"),
    "right_knee_flexion": (R_HIP, R_KNEE, R_ANKLE, "joint"),
    "left_hip_flexion": (L_KNEE, L_HIP, -1, "trunk"),
    "right_hip_flexion": (R_KNEE, R_HIP, -1, "trunk"),
}


def vector_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unsigned angle between vectors, ``atan2(‖a × b‖, a · b)`` in degrees; ``(..., 3)`` → ``(...)``."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    cross = np.sqrt((a1 * b2 - a2 * b1) ** 2 + (a2 * b0 - a0 * b2) ** 2 + (a0 * b1 - a1 * b0) ** 2)
    return np.degrees(np.arctan2(cross, a0 * b0 + a1 * b1 + a2 * b2))


def body_angle(landmarks: np.ndarray, name: str) -> np.ndarray:
    """One body angle (see the module docstring), ``(..., 33, 3)`` → ``(...)`` degrees."""
    try:
        a, v, b, kind = _DEFINITIONS[name]
    except KeyError:
        raise ValueError(f"unknown body angle {name!r}; known: {', '.join(ANGLE_NAMES)}") from None
    p = np.asarray(landmarks, dtype=float)
    if kind == "joint":
        return 180.0 - vector_angle(p[..., a, :] - p[..., v, :], p[..., b, :] - p[..., v, :])
    return vector_angle(p[..., a, :] - p[..., v, :], trunk_axis_down(p))


def trunk_axis_down(landmarks: np.ndarray) -> np.ndarray:
    """Trunk long axis pointing down: hip mid-point − shoulder mid-point, ``(..., 33, 3)`` → ``(..., 3)``."""
    return hip_mid(landmarks) - shoulder_mid(landmarks)


_A = np.array([_DEFINITIONS[k][0] for k in ANGLE_NAMES])
_V = np.array([_DEFINITIONS[k][1] for k in ANGLE_NAMES])
_B = np.array([max(_DEFINITIONS[k][2], 0) for k in ANGLE_NAMES])
_JOINT = np.array([_DEFINITIONS[k][3] == "joint" for k in ANGLE_NAMES])


def body_angles(landmarks: np.ndarray) -> dict[str, np.ndarray]:
    """All eight body angles, ``(..., 33, 3)`` → ``{name: (...) degrees}`` in :data:`ANGLE_NAMES` order.

    The same values as :func:`body_angle` for each name, computed in one vectorised pass.
    """
    p = np.asarray(landmarks, dtype=float)
    u = p[..., _A, :] - p[..., _V, :]
    w = np.where(_JOINT[:, None], p[..., _B, :] - p[..., _V, :], trunk_axis_down(p)[..., None, :])
    ang = vector_angle(u, w)
    ang = np.where(_JOINT, 180.0 - ang, ang)
    return {name: ang[..., i] for i, name in enumerate(ANGLE_NAMES)}
