"""How well a posture prior predicts limb inclinations on real BlazePose output with motion-capture ground truth.

:func:`validate` runs the prior on BlazePose's own 2D of TotalCapture camera-sequences and compares its limb
inclinations ``w_z`` (:mod:`physiopose.engine.posture_prior.features`) with the ground truth's, beside those of
BlazePose's world landmarks as the engine uses them (turned to face the hip mid-point's line of sight). Errors are
reported as the inclination angle ``asin(w_z)`` in degrees.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from physiopose.engine.posture_prior.features import limb_inclinations, sequence_taps, tap_offsets
from physiopose.engine.posture_prior.model import PosturePrior
from physiopose.engine.skeleton import JOINTS, points_from_joints


def focal_of(camera, normalized: np.ndarray) -> np.ndarray:
    """``(..., 2)`` normalized image fractions → focal-plane coordinates ``((x·W − c_x)/f_x, (y·H − c_y)/f_y)``."""
    return np.stack(
        [
            (normalized[..., 0] * camera.width - camera.cx) / camera.fx,
            (normalized[..., 1] * camera.height - camera.cy) / camera.fy,
        ],
        axis=-1,
    )


def blazepose_pairs(camera_sequences: Sequence) -> list[tuple[np.ndarray, np.ndarray]]:
    """TotalCapture :class:`~physiopose.evaluation.totalcapture.CameraSequence` s → ``[(BlazePose focal (T, 12, 2),
    ground truth camera frame (T, 12, 3))]`` for :func:`physiopose.prior.synthesis.fit_error_model`; frames whose
    landmarks are not on the subject have no ground truth (NaN: their "errors" are another object's, not
    BlazePose's on the subject)."""
    return [
        (focal_of(cs.calibration.camera, cs.normalized[:, JOINTS, :2]), cs.scored_reference()[:, JOINTS])
        for cs in camera_sequences
    ]


def _world_inclinations(world: np.ndarray, focal_2d: np.ndarray) -> np.ndarray:
    """The world landmarks' limb inclinations as the engine takes them: the world skeleton turned so that its
    optical axis is the hip mid-point's line of sight, ``w_z = ŵ · r_a``."""
    from physiopose.engine.step import look_at

    rays = np.concatenate([focal_2d, np.ones(focal_2d.shape[:-1] + (1,))], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    out = np.full(world.shape[:1] + (13,), np.nan)
    for t in range(len(world)):
        if not (np.isfinite(world[t]).all() and np.isfinite(rays[t]).all()):
            continue
        rot = look_at(np.ascontiguousarray(0.5 * (rays[t, 6] + rays[t, 7])))
        w = world[t] @ rot.T
        # direction from the turned world limbs, reference ray from the 2D (as inclination_dirs does)
        pts_w = points_from_joints(w)
        pts_r = points_from_joints(rays[t])
        pts_r /= np.linalg.norm(pts_r, axis=-1, keepdims=True)
        from physiopose.engine.posture_prior.features import LIMB_A, LIMB_B

        k = pts_w[LIMB_B] - pts_w[LIMB_A]
        k /= np.linalg.norm(k, axis=-1, keepdims=True)
        out[t] = np.sum(k * pts_r[LIMB_A], axis=-1)
    return out


def validate(prior: PosturePrior, camera_sequences: Sequence, fps: float = 60.0, mirror: bool = True) -> dict:
    """Mean absolute inclination error (degrees) of the prior and of the world landmarks, pooled over frames and
    limbs, and the share of limbs whose true ``w_z`` lies within the prior's ±σ; per limb as well. ``mirror``: the
    prior read as the engine reads it by default (``RefinementConfig.prior_mirror``), else one reading per frame."""
    err_p, err_w, within, sig = [], [], [], []
    for cs in camera_sequences:
        f2 = focal_of(cs.calibration.camera, cs.normalized[:, JOINTS, :2])
        ref = cs.scored_reference()[:, JOINTS]  # not the frames off the subject
        valid = np.isfinite(f2).all(axis=(1, 2)) & np.isfinite(ref).all(axis=(1, 2))
        taps = sequence_taps(f2, valid, tap_offsets(prior.taps_s, fps))
        mu, sigma = prior.predict(np.ascontiguousarray(np.nan_to_num(taps[valid])), mirror)
        truth = limb_inclinations(np.ascontiguousarray(points_from_joints(ref[valid])))
        world = _world_inclinations(cs.world[valid][:, JOINTS], f2[valid])
        deg = np.degrees
        err_p.append(np.abs(deg(np.arcsin(np.clip(mu, -1, 1))) - deg(np.arcsin(truth))))
        err_w.append(np.abs(deg(np.arcsin(np.clip(world, -1, 1))) - deg(np.arcsin(truth))))
        within.append(np.abs(mu - truth) <= sigma)
        sig.append(sigma)
    ep, ew = np.concatenate(err_p), np.concatenate(err_w)
    return {
        "camera_sequences": len(camera_sequences),
        "mirror": mirror,
        "frames": int(len(ep)),
        "prior_inclination_error_deg": round(float(np.nanmean(ep)), 2),
        "world_inclination_error_deg": round(float(np.nanmean(ew)), 2),
        "prior_per_limb_deg": [round(float(v), 1) for v in np.nanmean(ep, axis=0)],
        "world_per_limb_deg": [round(float(v), 1) for v in np.nanmean(ew, axis=0)],
        "within_one_sigma": round(float(np.mean(np.concatenate(within))), 3),
        "median_sigma": round(float(np.median(np.concatenate(sig))), 3),
    }
