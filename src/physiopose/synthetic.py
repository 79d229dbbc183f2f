"""Synthetic people for tests, tuning and benchmarks: known bone lengths, known camera, BlazePose-like noise.

:func:`synthetic_recording` builds a skeleton with exactly known bone lengths (the paper's initial ratios with a
per-person deviation), moves it through a physiotherapy-like routine (squat, arm abduction, elbow flexion, trunk
turn), projects it with a known pinhole camera, and corrupts it the way BlazePose is wrong:

* world landmarks: a per-frame, per-limb length jitter (bone lengths that change from frame to frame), a
  temporally correlated depth error much larger than the in-plane error, and a global scale error;
* normalized landmarks: small, temporally correlated 2D noise (BlazePose's 2D is good);
* visibilities high, lower for the side turned away from the camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physiopose.engine.camera import Camera
from physiopose.engine.skeleton import (
    INITIAL_RATIOS,
    L_HIP,
    L_SHOULDER,
    LANDMARK_INDEX,
    N_LANDMARKS,
    R_HIP,
    R_SHOULDER,
    hip_centred,
    hip_mid,
)
from physiopose.io import LandmarkSequence


@dataclass(kw_only=True)
class SyntheticRecording(LandmarkSequence):
    """A :class:`physiopose.io.LandmarkSequence` (the noisy BlazePose-like input, ``time_s = arange(T) / fps``)
    with the ground truth it was made from.

    Attributes (beyond the sequence's):
        true_camera: ``(T, 33, 3)`` ground truth in the camera frame, metres.
        true_world: ``(T, 33, 3)`` ground truth, hip-centred, metres.
        camera: the pinhole camera the person was projected with (``width``/``height`` are its image size).
        height_m: the person's stature.
        ratios: the person's true bone ratios.
    """

    fps: float = 30.0
    true_camera: np.ndarray
    true_world: np.ndarray
    camera: Camera
    height_m: float
    ratios: dict[str, float]


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _ar1(rng: np.random.Generator, shape: tuple, std: float, rho: float) -> np.ndarray:
    """Temporally correlated Gaussian noise along axis 0 with marginal std ``std``."""
    e = rng.normal(0.0, std * np.sqrt(1 - rho**2), size=shape)
    out = np.empty(shape)
    out[0] = rng.normal(0.0, std, size=shape[1:])
    for t in range(1, shape[0]):
        out[t] = rho * out[t - 1] + e[t]
    return out


def synthetic_pose(t: np.ndarray, ratios: dict[str, float], height_m: float) -> np.ndarray:
    """Ground-truth 33 landmarks (body frame: x right, y down, z forward away from the viewer, hip mid at 0).

    Args:
        t: ``(T,)`` times in seconds.
        ratios: bone ratios (fixed bones and rest torso segments).
        height_m: stature; lengths are ``ratio · 1.775 · height``.

    Returns:
        ``(T, 33, 3)`` metres.
    """
    s = 1.775 * height_m
    L = {k: v * s for k, v in ratios.items()}  # so the summed fixed bones are 1.775·height
    T = t.shape[0]
    phase = 2 * np.pi * t / 4.0  # a 4-second repetition
    squat = 0.5 * (1 - np.cos(phase))  # 0..1
    abduct = 0.5 * (1 - np.cos(phase + 0.6))
    elbow = 0.5 * (1 - np.cos(2 * phase))
    P = np.zeros((T, N_LANDMARKS, 3))
    up = np.array([0.0, -1.0, 0.0])
    half_pelvis = 0.5 * L["pelvis"]
    half_sw = 0.5 * L["shoulder_width"]
    # trunk leans forward with the squat
    lean = np.radians(35.0) * squat
    trunk = np.stack([np.zeros(T), -np.cos(lean), np.sin(lean)], -1)
    hip_c = np.zeros((T, 3))
    P[:, L_HIP] = hip_c + [half_pelvis, 0, 0]
    P[:, R_HIP] = hip_c + [-half_pelvis, 0, 0]
    sh_c = hip_c + L["spine"] * trunk
    P[:, L_SHOULDER] = sh_c + [half_sw, 0, 0]
    P[:, R_SHOULDER] = sh_c + [-half_sw, 0, 0]
    # legs: hip flexion / knee flexion in the sagittal plane
    hip_flex = np.radians(80.0) * squat
    knee_flex = np.radians(110.0) * squat
    for side in ("left", "right"):
        h, k, a, heel, toe = (LANDMARK_INDEX[f"{side}_{n}"] for n in ("hip", "knee", "ankle", "heel", "foot_index"))
        thigh = np.stack([np.zeros(T), np.cos(hip_flex), -np.sin(hip_flex)], -1)
        P[:, k] = P[:, h] + L["femur"] * thigh
        shank_a = hip_flex - knee_flex
        shank = np.stack([np.zeros(T), np.cos(shank_a), -np.sin(shank_a)], -1)
        P[:, a] = P[:, k] + L["tibia"] * shank
        P[:, heel] = P[:, a] + [0, 0.05 * s / 3.1, 0.05 * s / 3.1]
        P[:, toe] = P[:, a] + [0, 0.07 * s / 3.1, -0.15 * s / 3.1]
    # arms: abduction in the frontal plane, elbow flexion forward
    for sign, side in ((1, "left"), (-1, "right")):
        names = ("shoulder", "elbow", "wrist", "pinky", "index", "thumb")
        sh, el, wr, pk, ix, th = (LANDMARK_INDEX[f"{side}_{n}"] for n in names)
        ab = np.radians(10.0 + 120.0 * abduct)
        upper = np.stack([sign * np.sin(ab), np.cos(ab), np.zeros(T)], -1)
        P[:, el] = P[:, sh] + L["humerus"] * upper
        fl = np.radians(100.0) * elbow
        fore = np.cos(fl)[:, None] * upper + np.sin(fl)[:, None] * np.array([0, 0, -1.0])
        P[:, wr] = P[:, el] + L["ulna"] * fore
        for j, off in ((pk, 0.08), (ix, 0.09), (th, 0.06)):
            P[:, j] = P[:, wr] + off * s / 3.1 * fore
    # face: above the shoulder mid-point
    head = sh_c + 0.25 * s / 3.1 * trunk
    face = {
        0: (0, 0, -0.09),
        1: (0.015, -0.03, -0.08),
        2: (0.03, -0.03, -0.08),
        3: (0.045, -0.03, -0.07),
        4: (-0.015, -0.03, -0.08),
        5: (-0.03, -0.03, -0.08),
        6: (-0.045, -0.03, -0.07),
        7: (0.075, -0.01, 0.0),
        8: (-0.075, -0.01, 0.0),
        9: (0.02, 0.03, -0.08),
        10: (-0.02, 0.03, -0.08),
    }
    for j, face_off in face.items():
        P[:, j] = head + np.array(face_off) * s / 3.1
    # the whole body turns slowly about the vertical axis
    yaw = np.radians(25.0) * np.sin(phase / 2)
    P = np.einsum("tij,tkj->tki", _rot_y(yaw), P)
    del up
    return P


def synthetic_recording(
    n_frames: int = 300,
    fps: float = 30.0,
    seed: int = 0,
    height_m: float = 1.75,
    distance_m: float = 3.5,
    ratio_deviation: float = 0.06,
    world_length_jitter: float = 0.04,
    world_depth_std: float = 0.08,
    world_xy_std: float = 0.03,
    image_std_px: float = 6.0,
) -> SyntheticRecording:
    """A synthetic recording with ground truth (see the module docstring).

    The default noise levels mimic what was measured on BlazePose against a multi-camera reference: world
    landmarks ~3 cm off in the image plane and ~8 cm in depth, bone lengths jittering by ~4 %, and 2D
    landmarks a few pixels (≈ 2–3 cm at 3.5 m) off.
    """
    rng = np.random.default_rng(seed)
    ratios = {k: v * (1 + rng.uniform(-ratio_deviation, ratio_deviation)) for k, v in INITIAL_RATIOS.items()}
    # keep lateral trunk consistent with shoulder width, pelvis and spine (it is not independent)
    ratios["lateral_trunk"] = float(np.hypot(0.5 * (ratios["shoulder_width"] - ratios["pelvis"]), ratios["spine"]))
    # ratios are relative to the summed fixed bones: renormalise so that they sum to 1 by definition
    total = ratios["pelvis"] + 2 * (ratios["ulna"] + ratios["humerus"] + ratios["femur"] + ratios["tibia"])
    ratios = {k: v / total for k, v in ratios.items()}
    t = np.arange(n_frames) / fps
    body = synthetic_pose(t, ratios, height_m)
    camera = Camera.from_fov(1280, 720, 60.0)
    # place the person: hips at distance_m, slightly below the optical axis; true camera frame
    offset = np.array([0.1, 0.15, distance_m])
    true_cam = body + offset
    true_world = hip_centred(body)
    T = n_frames
    # normalized: projection + correlated 2D noise
    proj = camera.project(true_cam)
    noise_px = _ar1(rng, (T, N_LANDMARKS, 2), image_std_px, 0.7)
    normalized = np.empty((T, N_LANDMARKS, 3))
    normalized[..., 0] = proj[..., 0] + noise_px[..., 0] / camera.width
    normalized[..., 1] = proj[..., 1] + noise_px[..., 1] / camera.height
    normalized[..., 2] = (true_cam[..., 2] - true_cam[:, L_HIP, None, 2]) / camera.width * camera.fx * 0.001
    # world: scale error, per-limb length jitter (radial from hip mid), depth error >> xy error
    scale = 0.95
    jitter = 1.0 + _ar1(rng, (T, N_LANDMARKS, 1), world_length_jitter, 0.8)
    world = true_world * scale * jitter
    world += _ar1(rng, (T, N_LANDMARKS, 3), 1.0, 0.85) * np.array([world_xy_std, world_xy_std, world_depth_std])
    world = hip_centred(world)
    # visibility: high, a little lower for landmarks farther from the camera than the hip mid-point
    depth_rel = true_cam[..., 2] - hip_mid(true_cam)[:, None, 2]
    visibility = np.clip(0.97 - 0.8 * np.maximum(depth_rel, 0) + rng.normal(0, 0.02, (T, N_LANDMARKS)), 0.3, 1.0)
    return SyntheticRecording(
        time_s=t,
        normalized=normalized,
        world=world,
        visibility=visibility,
        fps=fps,
        width=camera.width,
        height=camera.height,
        model="synthetic",
        source=f"synthetic_recording(seed={seed})",
        true_camera=true_cam,
        true_world=true_world,
        camera=camera,
        height_m=height_m,
        ratios=ratios,
    )
