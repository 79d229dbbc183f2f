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

import numba
import numpy as np

from physiopose.engine.skeleton import (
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


@numba.njit(cache=True)
def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Unsigned angle between two 3-vectors in **radians**, ``atan2(‖a × b‖, a · b)`` (compiled; also used by the
    per-frame step for the scapulohumeral rhythm)."""
    cx = a[1] * b[2] - a[2] * b[1]
    cy = a[2] * b[0] - a[0] * b[2]
    cz = a[0] * b[1] - a[1] * b[0]
    return np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


@numba.njit(cache=True)
def _angles_kernel(p: np.ndarray) -> np.ndarray:
    """``(K, 33, 3)`` landmarks → ``(K, 8)`` degrees in :data:`ANGLE_NAMES` order (the definitions of the module
    docstring, one frame at a time: no temporaries of the recording's size)."""
    k = p.shape[0]
    out = np.empty((k, _A.shape[0]))
    down = np.empty(3)
    for t in range(k):
        for d in range(3):
            down[d] = 0.5 * (p[t, L_HIP, d] + p[t, R_HIP, d]) - 0.5 * (p[t, L_SHOULDER, d] + p[t, R_SHOULDER, d])
        for i in range(_A.shape[0]):
            u = p[t, _A[i]] - p[t, _V[i]]
            if _JOINT[i]:
                out[t, i] = 180.0 - np.degrees(angle_between(u, p[t, _B[i]] - p[t, _V[i]]))
            else:
                out[t, i] = np.degrees(angle_between(u, down))
    return out


def frame_angles(landmarks: np.ndarray) -> np.ndarray:
    """The eight body angles of one frame, ``(33, 3)`` → ``(8,)`` degrees in :data:`ANGLE_NAMES` order (what
    :func:`body_angles` gives, as one array: a live stream's per-frame call)."""
    return _angles_kernel(np.ascontiguousarray(landmarks, dtype=float).reshape(1, 33, 3))[0]


def body_angles(landmarks: np.ndarray) -> dict[str, np.ndarray]:
    """All eight body angles, ``(..., 33, 3)`` → ``{name: (...) degrees}`` in :data:`ANGLE_NAMES` order.

    The same values as :func:`body_angle` for each name, computed in one compiled pass.
    """
    p = np.asarray(landmarks, dtype=float)
    if p.ndim < 2 or p.shape[-2:] != (33, 3):
        raise ValueError(f"landmarks must have shape (..., 33, 3), got {p.shape}")
    lead = p.shape[:-2]
    ang = _angles_kernel(np.ascontiguousarray(p.reshape(-1, 33, 3)))
    return {name: ang[:, i].reshape(lead) for i, name in enumerate(ANGLE_NAMES)}


ANGLE_DEFINITIONS: dict[str, str] = {
    "elbow_flexion": "180° minus the angle at the elbow between upper arm and forearm: 0° with the arm straight, "
    "about 145° fully bent. In 3D, any plane.",
    "shoulder_elevation": "Humerothoracic elevation: the upper arm against the trunk's long axis (shoulder mid-point "
    "to hip mid-point) pointing down. 0° arm hanging by the trunk, 90° horizontal, 180° overhead; flexion, "
    "abduction and any plane between give the same value (the plane of elevation is not measured).",
    "hip_flexion": "The thigh against the trunk's long axis pointing down (not against the pelvis): 0° standing "
    "upright, 90° thigh perpendicular to the trunk (sitting). Unsigned: hip extension behind the trunk is also "
    "positive.",
    "knee_flexion": "180° minus the angle at the knee between thigh and shank: 0° with the leg straight, 90° at a "
    "right angle. In 3D, any plane.",
}
"""One short definition per joint (the same for left and right), what the report, the PDF, angles.csv's sidecar
and the device page show next to the values; the module docstring has the formulas."""


def angle_definition(name: str) -> str:
    """The definition of an angle of :data:`ANGLE_NAMES` (``left_knee_flexion`` → the knee's)."""
    joint = name.split("_", 1)[1] if name.startswith(("left_", "right_")) else name
    try:
        return ANGLE_DEFINITIONS[joint]
    except KeyError:
        raise ValueError(f"unknown body angle {name!r}; known: {', '.join(ANGLE_NAMES)}") from None
