"""Accuracy metrics of the paper's "Assessment Methodology", plus PA-MPJPE.

All functions take landmark arrays ``(T, 33, 3)`` in BlazePose indexing (any consistent unit; results in the
input unit unless stated, mm where the name says so) and ignore frames where either side is NaN.

* **MPJPE** over the 12 evaluation joints (shoulders, elbows, wrists, hips, knees, ankles): both skeletons are
  moved to the hip mid-point origin, the estimate is scaled per frame by the least-squares factor
  ``s = Σ e·g / Σ e·e``, and ``PE = ‖s·e − g‖`` (3D) or its x, y components only (XY / image plane).
* **PA-MPJPE** (the field's second convention): per-frame similarity Procrustes (rotation, scale, translation).
* **Angle error**: ``|θ − θ_GT|`` of the eight body angles of :mod:`physiopose.angles`.
* **Bone-length variance**: per bone, the variance over frames (mm²) after one scale per sequence that brings the
  sequence's mean summed fixed bone length to the reference's (or leaves it when there is no reference).
"""

from __future__ import annotations

import numpy as np

from physiopose.angles import ANGLE_NAMES, body_angles
from physiopose.skeleton import JOINTS, L_HIP, R_HIP, bone_lengths, fixed_bone_sum

EVAL_JOINTS = JOINTS
CLINICAL_THRESHOLD_DEG = 12.0


def _centre(x: np.ndarray) -> np.ndarray:
    return x - 0.5 * (x[..., L_HIP : L_HIP + 1, :] + x[..., R_HIP : R_HIP + 1, :])


def _check_pair(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    est = np.asarray(est, dtype=float)
    gt = np.asarray(gt, dtype=float)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (33, 3):
        raise ValueError(f"estimate and reference must both be (T, 33, 3), got {est.shape} and {gt.shape}")
    return est, gt


def joint_errors(est: np.ndarray, gt: np.ndarray, plane: str = "3d") -> np.ndarray:
    """Per-frame, per-joint position errors after hip-centring and least-squares scaling of the estimate.

    Args:
        est, gt: ``(T, 33, 3)``.
        plane: ``"3d"`` or ``"xy"`` (x, y components of the same aligned error).

    Returns:
        ``(T, 12)`` errors in the reference's unit (NaN rows for frames missing on either side).
    """
    est, gt = _check_pair(est, gt)
    if plane not in ("3d", "xy"):
        raise ValueError(f"plane must be '3d' or 'xy', got {plane!r}")
    e = _centre(est)[:, EVAL_JOINTS]
    g = _centre(gt)[:, EVAL_JOINTS]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.sum(e * g, axis=(1, 2)) / np.sum(e * e, axis=(1, 2))
    d = s[:, None, None] * e - g
    if plane == "xy":
        d = d[..., :2]
    return np.linalg.norm(d, axis=-1)


def mpjpe(est: np.ndarray, gt: np.ndarray, plane: str = "3d") -> float:
    """Mean per-joint position error (paper's eq. for MPJPE), over frames present in both."""
    return float(np.nanmean(joint_errors(est, gt, plane)))


def pa_joint_errors(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``(T, 12)`` errors after a per-frame similarity Procrustes alignment (Umeyama) of the estimate."""
    est, gt = _check_pair(est, gt)
    out = np.full((est.shape[0], len(EVAL_JOINTS)), np.nan)
    for t in range(est.shape[0]):
        a = est[t, EVAL_JOINTS]
        b = gt[t, EVAL_JOINTS]
        if not (np.isfinite(a).all() and np.isfinite(b).all()):
            continue
        a0, b0 = a - a.mean(0), b - b.mean(0)
        u, sv, vt = np.linalg.svd(a0.T @ b0)
        dfix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        r = u @ dfix @ vt
        scale = np.sum(sv * np.diag(dfix)) / np.sum(a0 * a0)
        out[t] = np.linalg.norm(scale * a0 @ r - b0, axis=-1)
    return out


def pa_mpjpe(est: np.ndarray, gt: np.ndarray) -> float:
    """Procrustes-aligned MPJPE (rotation, scale and translation per frame)."""
    return float(np.nanmean(pa_joint_errors(est, gt)))


def angle_errors(est: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """``|θ − θ_GT|`` per body angle, name → ``(T,)`` degrees."""
    est, gt = _check_pair(est, gt)
    a, b = body_angles(est), body_angles(gt)
    return {k: np.abs(a[k] - b[k]) for k in ANGLE_NAMES}


def mean_angle_error(est: np.ndarray, gt: np.ndarray) -> float:
    """Average of the eight body angles' mean absolute errors (degrees)."""
    errs = angle_errors(est, gt)
    return float(np.mean([np.nanmean(v) for v in errs.values()]))


def share_below(errors: dict[str, np.ndarray], threshold_deg: float = CLINICAL_THRESHOLD_DEG) -> float:
    """Share of (frame, angle) errors below the clinical threshold (12° by default)."""
    v = np.concatenate([np.asarray(e).ravel() for e in errors.values()])
    v = v[np.isfinite(v)]
    return float(np.mean(v < threshold_deg)) if v.size else float("nan")


def bone_length_variance(x: np.ndarray, reference: np.ndarray | None = None, to_mm: float = 1000.0) -> dict[str, float]:
    """Per-bone variance of bone length over frames, in mm² (inputs in metres by default).

    One scale per sequence: ``x`` is scaled so that its mean summed fixed bone length equals the reference's
    (when given), so that methods with different overall scale are comparable.

    Returns:
        bone name → variance (mm²), plus ``"mean"`` over bones.
    """
    x = np.asarray(x, dtype=float)
    if reference is not None:
        s = np.nanmean(fixed_bone_sum(np.asarray(reference, dtype=float))) / np.nanmean(fixed_bone_sum(x))
        x = x * s
    out = {k: float(np.nanvar(v * to_mm)) for k, v in bone_lengths(x).items()}
    out["mean"] = float(np.mean(list(out.values())))
    return out
