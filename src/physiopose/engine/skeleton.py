"""Skeleton topology: BlazePose's 33 landmarks, the modelled joints, bones and limbs.

Conventions follow MediaPipe BlazePose: landmark ``i`` has the index MediaPipe gives it, odd indices are the
person's **left** side, even indices the right (nose = 0). World coordinates are metres, hip-centred, with x to
the image's right, y down and z away from the camera; the camera frame used by the solver has the same axes
with its origin at the camera centre.

The refinement models twelve *joints* (shoulders, elbows, wrists, hips, knees, ankles). Every other landmark
(face, hands, feet) is *carried*: it keeps its input offset from a parent joint (see :data:`CARRIED_PARENT`).
"""

from __future__ import annotations

import numba
import numpy as np

N_LANDMARKS = 33

LANDMARK_NAMES: tuple[str, ...] = (
    "nose",
    "left_eye_inner",
    "left_eye",
    "left_eye_outer",
    "right_eye_inner",
    "right_eye",
    "right_eye_outer",
    "left_ear",
    "right_ear",
    "mouth_left",
    "mouth_right",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_pinky",
    "right_pinky",
    "left_index",
    "right_index",
    "left_thumb",
    "right_thumb",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
)
LANDMARK_INDEX: dict[str, int] = {name: i for i, name in enumerate(LANDMARK_NAMES)}

# --- the twelve modelled joints, as BlazePose landmark indices -------------------------------------------
L_SHOULDER, R_SHOULDER = 11, 12
L_ELBOW, R_ELBOW = 13, 14
L_WRIST, R_WRIST = 15, 16
L_HIP, R_HIP = 23, 24
L_KNEE, R_KNEE = 25, 26
L_ANKLE, R_ANKLE = 27, 28

JOINTS: np.ndarray = np.array(
    [L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW, L_WRIST, R_WRIST, L_HIP, R_HIP, L_KNEE, R_KNEE, L_ANKLE, R_ANKLE],
    dtype=np.int64,
)
"""Landmark indices of the modelled joints; the solver's variable ``X`` is ``(len(JOINTS), 3)`` in this order."""
N_JOINTS = len(JOINTS)
JOINT_OF_LANDMARK: dict[int, int] = {int(lm): j for j, lm in enumerate(JOINTS)}


def _j(landmark: int) -> int:
    return JOINT_OF_LANDMARK[landmark]


# the joints that define the shoulder and hip mid-points, in the solver's joint order
J_L_SHOULDER, J_R_SHOULDER = JOINT_OF_LANDMARK[L_SHOULDER], JOINT_OF_LANDMARK[R_SHOULDER]
J_L_HIP, J_R_HIP = JOINT_OF_LANDMARK[L_HIP], JOINT_OF_LANDMARK[R_HIP]


# --- bones (pairs of joints, in joint indices) ------------------------------------------------------------
# Rigid ("fixed") bones: their ratios are constant. Names match the paper's Table 1.
FIXED_BONES: tuple[tuple[str, str, int, int], ...] = (
    # (bone type, side, proximal joint, distal joint)
    ("ulna", "left", _j(L_ELBOW), _j(L_WRIST)),
    ("ulna", "right", _j(R_ELBOW), _j(R_WRIST)),
    ("humerus", "left", _j(L_SHOULDER), _j(L_ELBOW)),
    ("humerus", "right", _j(R_SHOULDER), _j(R_ELBOW)),
    ("femur", "left", _j(L_HIP), _j(L_KNEE)),
    ("femur", "right", _j(R_HIP), _j(R_KNEE)),
    ("tibia", "left", _j(L_KNEE), _j(L_ANKLE)),
    ("tibia", "right", _j(R_KNEE), _j(R_ANKLE)),
    ("pelvis", "both", _j(L_HIP), _j(R_HIP)),
)

BONE_TYPES: tuple[str, ...] = (
    "ulna",
    "humerus",
    "femur",
    "tibia",
    "pelvis",
    "shoulder_width",
    "spine",
    "lateral_trunk",
)
"""The eight bone ratios the Kalman filter tracks (paper, Table 1), in state order."""

INITIAL_RATIOS: dict[str, float] = {
    "ulna": 0.0862,
    "humerus": 0.1015,
    "femur": 0.1462,
    "tibia": 0.1297,
    "pelvis": 0.0728,
    "shoulder_width": 0.1260,
    "spine": 0.1859,
    "lateral_trunk": 0.1878,
}
"""The paper's "Initial" column (Table 1): bone length / summed fixed bone length, where the summed fixed bones are
pelvis + both sides' ulna (elbow–wrist), humerus, femur and tibia. These fixed ratios sum to exactly 1:
0.0728 + 2·(0.0862 + 0.1015 + 0.1462 + 0.1297) = 1.0000."""

FIXED_BONE_TYPE_INDEX: np.ndarray = np.array([BONE_TYPES.index(t) for t, _, _, _ in FIXED_BONES], dtype=np.int64)
FIXED_BONE_PAIRS: np.ndarray = np.array([(a, b) for _, _, a, b in FIXED_BONES], dtype=np.int64)

# --- limbs: segment vectors used by the world-likeness cost J_W --------------------------------------------
# Each limb is a vector between two "points"; a point is either a joint or the mid-point of two joints.
# Points 0..11 are the joints; 12 = shoulder mid-point, 13 = hip mid-point.
P_SHOULDER_MID = N_JOINTS
P_HIP_MID = N_JOINTS + 1
N_POINTS = N_JOINTS + 2
"""Number of points (joints and the two mid-points) the limbs are drawn between."""
LIMBS: tuple[tuple[str, int, int], ...] = (
    ("left_forearm", _j(L_ELBOW), _j(L_WRIST)),
    ("right_forearm", _j(R_ELBOW), _j(R_WRIST)),
    ("left_upper_arm", _j(L_SHOULDER), _j(L_ELBOW)),
    ("right_upper_arm", _j(R_SHOULDER), _j(R_ELBOW)),
    ("left_thigh", _j(L_HIP), _j(L_KNEE)),
    ("right_thigh", _j(R_HIP), _j(R_KNEE)),
    ("left_shank", _j(L_KNEE), _j(L_ANKLE)),
    ("right_shank", _j(R_KNEE), _j(R_ANKLE)),
    ("pelvis", _j(R_HIP), _j(L_HIP)),
    ("shoulder_girdle", _j(R_SHOULDER), _j(L_SHOULDER)),
    ("spine", P_HIP_MID, P_SHOULDER_MID),
    ("left_lateral_trunk", _j(L_HIP), _j(L_SHOULDER)),
    ("right_lateral_trunk", _j(R_HIP), _j(R_SHOULDER)),
)
LIMB_PAIRS: np.ndarray = np.array([(a, b) for _, a, b in LIMBS], dtype=np.int64)
N_LIMBS = len(LIMBS)

# Torso segments whose expected ratio follows arm elevation (J_M); as limb indices into LIMBS.
TORSO_LIMB: dict[str, tuple[int, ...]] = {
    "shoulder_width": (9,),
    "spine": (10,),
    "lateral_trunk": (11, 12),  # left, right
}

# --- landmarks carried along with a parent joint (not modelled by the cost) --------------------------------
CARRIED_PARENT: dict[int, int] = {
    **{i: P_SHOULDER_MID for i in range(0, 11)},  # face follows the shoulder mid-point (neck)
    17: _j(L_WRIST),
    19: _j(L_WRIST),
    21: _j(L_WRIST),
    18: _j(R_WRIST),
    20: _j(R_WRIST),
    22: _j(R_WRIST),
    29: _j(L_ANKLE),
    31: _j(L_ANKLE),
    30: _j(R_ANKLE),
    32: _j(R_ANKLE),
}
"""Each non-modelled landmark → the solver point (joint or shoulder mid-point) it is rigidly attached to."""
CARRIED: np.ndarray = np.array(sorted(CARRIED_PARENT), dtype=np.int64)
CARRIED_PARENTS: np.ndarray = np.array([CARRIED_PARENT[i] for i in sorted(CARRIED_PARENT)], dtype=np.int64)

# --- left/right mirror ------------------------------------------------------------------------------------
MIRROR: np.ndarray = np.arange(N_LANDMARKS)
_PAIRS_LR = [(1, 4), (2, 5), (3, 6), (7, 8), (9, 10)] + [(i, i + 1) for i in range(11, 33, 2)]
for _a, _b in _PAIRS_LR:
    MIRROR[_a], MIRROR[_b] = _b, _a
UPPER_BODY: np.ndarray = np.arange(0, 23)
"""Landmarks 0–22 (face, arms, hands): BlazePose swaps their left/right labels independently of the legs."""
LOWER_BODY: np.ndarray = np.arange(23, 33)


def swap_labels(landmarks: np.ndarray, upper: bool, lower: bool, axis: int = -2) -> np.ndarray:
    """Exchange left and right labels of the upper and/or lower body.

    Args:
        landmarks: array with a landmark axis of length 33, e.g. ``(..., 33, C)`` (``axis=-2``) or visibility
            ``(..., 33)`` (``axis=-1``).
        upper: swap landmarks 0–22 (face, arms, hands).
        lower: swap landmarks 23–32 (hips, legs, feet).
        axis: the landmark axis.

    Returns:
        A new array with ``out[..., i] = landmarks[..., MIRROR[i]]`` for the swapped parts.
    """
    perm = np.arange(N_LANDMARKS)
    if upper:
        perm[UPPER_BODY] = MIRROR[UPPER_BODY]
    if lower:
        perm[LOWER_BODY] = MIRROR[LOWER_BODY]
    return np.take(landmarks, perm, axis=axis)


def hip_mid(landmarks: np.ndarray) -> np.ndarray:
    """``(..., 33, C)`` landmarks → ``(..., C)`` their hip mid-point (the origin of BlazePose's world landmarks)."""
    return 0.5 * (landmarks[..., L_HIP, :] + landmarks[..., R_HIP, :])


def shoulder_mid(landmarks: np.ndarray) -> np.ndarray:
    """``(..., 33, C)`` landmarks → ``(..., C)`` their shoulder mid-point."""
    return 0.5 * (landmarks[..., L_SHOULDER, :] + landmarks[..., R_SHOULDER, :])


def hip_centred(landmarks: np.ndarray) -> np.ndarray:
    """``(..., 33, 3)`` landmarks moved so that their hip mid-point is at the origin (frame by frame)."""
    return landmarks - hip_mid(landmarks)[..., None, :]


def points_from_joints(joints: np.ndarray) -> np.ndarray:
    """Append the shoulder and hip mid-points to joint positions.

    Args:
        joints: ``(..., 12, 3)`` joint positions in :data:`JOINTS` order.

    Returns:
        ``(..., 14, 3)``: the joints, then the shoulder mid-point, then the hip mid-point.
    """
    sh = 0.5 * (joints[..., _j(L_SHOULDER), :] + joints[..., _j(R_SHOULDER), :])
    hip = 0.5 * (joints[..., _j(L_HIP), :] + joints[..., _j(R_HIP), :])
    return np.concatenate([joints, sh[..., None, :], hip[..., None, :]], axis=-2)


@numba.njit(cache=True, inline="always")
def fill_mid_points(points: np.ndarray) -> None:
    """Compiled code's :func:`points_from_joints`: rows ``P_SHOULDER_MID`` and ``P_HIP_MID`` of ``(14, C)`` points
    set, in place, to the mid-points of their joints' rows."""
    for d in range(points.shape[1]):
        points[P_SHOULDER_MID, d] = 0.5 * (points[J_L_SHOULDER, d] + points[J_R_SHOULDER, d])
        points[P_HIP_MID, d] = 0.5 * (points[J_L_HIP, d] + points[J_R_HIP, d])


def bone_lengths(landmarks: np.ndarray) -> dict[str, np.ndarray]:
    """Lengths of the nine fixed bones and the four torso segments.

    Args:
        landmarks: ``(..., 33, 3)`` landmark positions (any unit).

    Returns:
        Mapping ``"<side>_<bone>"`` (e.g. ``"left_femur"``, ``"pelvis"``, ``"spine"``) → ``(...)`` lengths.
    """
    joints = landmarks[..., JOINTS, :]
    pts = points_from_joints(joints)
    out: dict[str, np.ndarray] = {}
    for bone, side, a, b in FIXED_BONES:
        key = bone if side == "both" else f"{side}_{bone}"
        out[key] = np.linalg.norm(pts[..., b, :] - pts[..., a, :], axis=-1)
    for name, idx in (("shoulder_width", 9), ("spine", 10), ("left_lateral_trunk", 11), ("right_lateral_trunk", 12)):
        a, b = LIMB_PAIRS[idx]
        out[name] = np.linalg.norm(pts[..., b, :] - pts[..., a, :], axis=-1)
    return out


def fixed_bone_sum(landmarks: np.ndarray) -> np.ndarray:
    """Summed fixed bone length (pelvis + both sides' ulna, humerus, femur, tibia): the ratios' denominator.

    Args:
        landmarks: ``(..., 33, 3)``.

    Returns:
        ``(...)`` sums, in the unit of ``landmarks``.
    """
    joints = landmarks[..., JOINTS, :]
    d = joints[..., FIXED_BONE_PAIRS[:, 1], :] - joints[..., FIXED_BONE_PAIRS[:, 0], :]
    return np.linalg.norm(d, axis=-1).sum(axis=-1)
