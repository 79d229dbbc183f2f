"""Accuracy metrics of the paper's "Assessment Methodology", plus PA-MPJPE.

All functions take landmark arrays ``(T, 33, 3)`` in BlazePose indexing (any consistent unit; results in the
input unit unless stated, mm where the name says so) and ignore frames where either side is NaN.

* **MPJPE** over the 12 evaluation joints (shoulders, elbows, wrists, hips, knees, ankles): both skeletons are
  moved to the hip mid-point origin, the estimate is scaled per frame by the least-squares factor
  ``s = Σ e·g / Σ e·e``, and ``PE = ‖s·e − g‖`` (3D) or its x, y components only (XY / image plane).
* **PA-MPJPE** (the field's second convention): per-frame similarity Procrustes (rotation, scale, translation).
* **Angle error**: ``|θ − θ_GT|`` of the eight body angles of :mod:`physiopose.engine.angles`; summarised by its mean,
  its share under the 12° clinical threshold (:func:`share_below`) and its 95th percentile over all (frame, angle)
  pairs (:func:`angle_error_percentile`).
* **Spikes** (:func:`spike_frames`, :func:`angle_spikes`): frames where an estimated angle jumps by more than 40°
  and back within at most three frames while the reference does not (a false peak for whoever reads the maximum
  of an angle column).
* **Bone-length variance**: per bone, the variance over frames (mm²) after one scale per sequence that brings the
  sequence's mean summed fixed bone length to the reference's (or leaves it when there is no reference).
"""

from __future__ import annotations

import numpy as np

from physiopose.engine.angles import ANGLE_NAMES, body_angles
from physiopose.engine.skeleton import JOINTS, bone_lengths, fixed_bone_sum, hip_centred

EVAL_JOINTS = JOINTS
CLINICAL_THRESHOLD_DEG = 12.0
SPIKE_THRESHOLD_DEG = 40.0
SPIKE_MAX_FRAMES = 3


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
    e = hip_centred(est)[:, EVAL_JOINTS]
    g = hip_centred(gt)[:, EVAL_JOINTS]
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


def angle_error_percentile(errors: dict[str, np.ndarray], q: float = 95.0) -> float:
    """The ``q``-th percentile (95th by default) of all (frame, angle) errors pooled over the angles given.

    ``errors``: name → ``(T,)`` degrees (e.g. :func:`angle_errors`, or several sequences' errors concatenated);
    NaN entries are ignored; NaN when nothing is left. Linear interpolation between order statistics
    (:func:`numpy.percentile`'s default).
    """
    v = np.concatenate([np.asarray(e, dtype=float).ravel() for e in errors.values()])
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else float("nan")


def _runs_beyond(x: np.ndarray, threshold: float, max_run: int) -> list[tuple[int, int, int]]:
    """Candidate spike runs of a series: ``[(start, length, sign)]`` (see :func:`spike_frames`)."""
    out = []
    T = x.shape[0]
    with np.errstate(invalid="ignore"):
        for n in range(1, max_run + 1):
            if T < n + 2:
                break
            m = T - n - 1  # runs start at 1 … T − n − 1
            run = np.stack([x[1 + k : 1 + k + m] for k in range(n)])  # (n, m)
            before, after = x[:m], x[n + 1 : n + 1 + m]
            lo, hi = run.min(axis=0), run.max(axis=0)  # NaN propagates: such runs never qualify
            up = lo - np.maximum(before, after) > threshold
            down = np.minimum(before, after) - hi > threshold
            for i in np.flatnonzero(up):
                out.append((int(i + 1), n, 1))
            for i in np.flatnonzero(down):
                out.append((int(i + 1), n, -1))
    return out


def spike_frames(
    angle: np.ndarray,
    reference: np.ndarray | None = None,
    threshold_deg: float = SPIKE_THRESHOLD_DEG,
    max_frames: int = SPIKE_MAX_FRAMES,
) -> np.ndarray:
    """Frames of an angle series that belong to a spike: ``(T,)`` bool.

    A **spike** is a run of ``n`` consecutive frames ``t0 … t0+n−1`` with ``1 ≤ n ≤ max_frames`` (3) such that
    the frames just before (``t0−1``) and just after (``t0+n``) the run exist and *every* frame of the run differs
    from *both* of them by more than ``threshold_deg`` (40°) *with the same sign* (all higher, or all lower):
    ``min(run) − max(x[t0−1], x[t0+n]) > threshold`` or ``min(x[t0−1], x[t0+n]) − max(run) > threshold``.
    A run with a NaN in it or at either end never qualifies.

    With ``reference`` (the ground truth's angle on the same frames), a run is **not** a spike when the reference
    is finite on ``t0−1 … t0+n`` and forms a spike by the same rule over the same frames with the same sign (the
    motion itself jumped), nor when the reference has a NaN there (nothing to judge against).

    A frame is a spike frame when it belongs to at least one spike run (overlapping runs, e.g. a one-frame peak
    inside a three-frame one, count their frames once). Counting spikes = counting spike frames.
    """
    x = np.asarray(angle, dtype=float).ravel()
    r = None if reference is None else np.asarray(reference, dtype=float).ravel()
    if r is not None and r.shape != x.shape:
        raise ValueError(f"angle and reference must have the same length, got {x.shape} and {r.shape}")
    if threshold_deg <= 0 or max_frames < 1:
        raise ValueError("threshold_deg must be > 0 and max_frames ≥ 1")
    out = np.zeros(x.shape, dtype=bool)
    ref_runs = set() if r is None else set(_runs_beyond(r, threshold_deg, max_frames))
    for t0, n, sign in _runs_beyond(x, threshold_deg, max_frames):
        if r is not None:
            if not np.all(np.isfinite(r[t0 - 1 : t0 + n + 1])) or (t0, n, sign) in ref_runs:
                continue
        out[t0 : t0 + n] = True
    return out


def angle_spikes(
    est: np.ndarray,
    gt: np.ndarray | None = None,
    threshold_deg: float = SPIKE_THRESHOLD_DEG,
    max_frames: int = SPIKE_MAX_FRAMES,
) -> dict[str, np.ndarray]:
    """:func:`spike_frames` of each of the eight body angles of ``est`` (against ``gt``'s angles when given).

    Returns:
        name → ``(T,)`` bool; ``sum()`` of an entry is that angle's spike count (frames).
    """
    est = np.asarray(est, dtype=float)
    if gt is not None:
        est, gt = _check_pair(est, gt)
    a = body_angles(est)
    b = None if gt is None else body_angles(gt)
    return {k: spike_frames(a[k], None if b is None else b[k], threshold_deg, max_frames) for k in ANGLE_NAMES}


def bone_length_stats(x: np.ndarray) -> dict[str, tuple[float, float]]:
    """Per-bone ``(mean, standard deviation)`` of the length over frames, in the input unit (no scaling).

    ``x``: ``(T, 33, 3)``; NaN frames are ignored. The bones are :func:`physiopose.engine.skeleton.bone_lengths`'s.
    """
    lengths = bone_lengths(np.asarray(x, dtype=float))
    return {k: (float(np.nanmean(v)), float(np.nanstd(v))) for k, v in lengths.items()}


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
