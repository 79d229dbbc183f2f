"""Baselines the refinement is compared with, each on BlazePose's world landmarks ``(T, 33, 3)`` alone (no 2D).

* :func:`blazepose_world`: the world landmarks as they come.
* :func:`butterworth`: the paper's causal 4th-order 10 Hz Butterworth (the engine's filter without the prior)
  (:class:`physiopose.engine.filtering.StreamingLowpass`, the same filter and start-up the pipeline uses), per
  coordinate.
* :func:`one_euro`: the 1€ filter (Casiez, Roussel & Vogel, CHI 2012), vectorised over coordinates, with MediaPipe's
  parameters for *world* landmarks by default (``pose_landmark_filtering.pbtxt``: ``min_cutoff 0.1``, ``beta 40``,
  ``derivate_cutoff 1.0``, no value scaling) and MediaPipe's speed estimate (difference to the previous *raw*
  value). ``derivative="filtered"`` uses the difference to the previous *filtered* value instead, as the authors'
  Python package ``OneEuroFilter`` does. Note that MediaPipe's legacy solution (``smooth_landmarks=True``, used
  by :mod:`physiopose.capture`) already applies this filter inside its graph: this baseline is a second pass.
* :func:`bone_length_only`: the world landmarks projected onto constant bone lengths, no 2D fusion. The fixed
  bones (pelvis, humerus, ulna, femur, tibia) get one length per sequence (median over frames; by default shared
  by left and right, like the engine's bone types) and each joint is re-placed along its input bone direction from
  the hips outwards: hips symmetric about the hip mid-point, knee = hip + femur·û, ankle = knee + tibia·û,
  elbow = shoulder + humerus·û, wrist = elbow + ulna·û. The shoulders keep their input positions (the torso is not
  a fixed bone: the paper's torso ratios follow arm elevation). Face, hands and feet keep their input offset from
  the joint they hang on (as in the pipeline).

Rows of NaN (no person) stay NaN; the temporal filters restart after them.
"""

from __future__ import annotations

import math

import numpy as np

from physiopose.engine.filtering import DEFAULT_CUTOFF_HZ, DEFAULT_ORDER, StreamingLowpass
from physiopose.engine.skeleton import (
    L_ANKLE,
    L_ELBOW,
    L_HIP,
    L_KNEE,
    L_SHOULDER,
    L_WRIST,
    N_LANDMARKS,
    R_ANKLE,
    R_ELBOW,
    R_HIP,
    R_KNEE,
    R_SHOULDER,
    R_WRIST,
)
from physiopose.engine.skeleton import hip_mid as skeleton_hip_mid

MEDIAPIPE_WORLD_ONE_EURO = {"min_cutoff": 0.1, "beta": 40.0, "d_cutoff": 1.0}
"""MediaPipe Pose's one-euro parameters for world landmarks (``pose_landmark_filtering.pbtxt``)."""

# (parent, child, bone type) along the kinematic tree, hips outwards; shoulders are roots of the arms
LIMB_CHAINS: tuple[tuple[int, int, str], ...] = (
    (L_HIP, L_KNEE, "femur"),
    (L_KNEE, L_ANKLE, "tibia"),
    (R_HIP, R_KNEE, "femur"),
    (R_KNEE, R_ANKLE, "tibia"),
    (L_SHOULDER, L_ELBOW, "humerus"),
    (L_ELBOW, L_WRIST, "ulna"),
    (R_SHOULDER, R_ELBOW, "humerus"),
    (R_ELBOW, R_WRIST, "ulna"),
)
# carried landmarks → the joint they follow (face follows the shoulder mid-point: handled separately)
_CARRIED = {
    17: L_WRIST,
    19: L_WRIST,
    21: L_WRIST,
    18: R_WRIST,
    20: R_WRIST,
    22: R_WRIST,
    29: L_ANKLE,
    31: L_ANKLE,
    30: R_ANKLE,
    32: R_ANKLE,
}


def _detected(x: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(x.reshape(x.shape[0], -1)), axis=1)


def _check(world: np.ndarray) -> np.ndarray:
    w = np.asarray(world, dtype=float)
    if w.ndim != 3 or w.shape[1:] != (N_LANDMARKS, 3):
        raise ValueError(f"world landmarks must be (T, 33, 3), got {w.shape}")
    return w


def blazepose_world(world: np.ndarray) -> np.ndarray:
    """BlazePose world landmarks as they come (a copy)."""
    return _check(world).copy()


def butterworth(
    world: np.ndarray, fps: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ, order: int = DEFAULT_ORDER
) -> np.ndarray:
    """Causal Butterworth low-pass of every coordinate (the pipeline's filter), restarted after gaps.

    A frame with any non-finite value counts as a gap (NaN out).
    """
    w = _check(world)
    out = np.full_like(w, np.nan)
    f = StreamingLowpass(fps, N_LANDMARKS * 3, cutoff_hz, order)
    for t, ok in enumerate(_detected(w)):
        if not ok:
            f.reset()
            continue
        out[t] = f.step(w[t].reshape(-1)).reshape(N_LANDMARKS, 3)
    return out


def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray | float:
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


def one_euro(
    world: np.ndarray,
    fps: float,
    min_cutoff: float = MEDIAPIPE_WORLD_ONE_EURO["min_cutoff"],
    beta: float = MEDIAPIPE_WORLD_ONE_EURO["beta"],
    d_cutoff: float = MEDIAPIPE_WORLD_ONE_EURO["d_cutoff"],
    *,
    derivative: str = "raw",
    time_s: np.ndarray | None = None,
) -> np.ndarray:
    """1€ filter of every coordinate (see the module docstring).

    Per channel, with ``α(fc) = 1 / (1 + 1/(2π fc Δt))``::

        dx  = (x − x_prev) / Δt        (x_prev: previous raw value, or previous output if derivative="filtered";
                                         0 at the first sample)
        edx = edx_prev + α(d_cutoff)·(dx − edx_prev)        (edx starts at the first dx)
        fc  = min_cutoff + beta·|edx|
        y   = y_prev + α(fc)·(x − y_prev)                   (y starts at x)

    Args:
        world: ``(T, 33, 3)``.
        fps: frame rate, used when ``time_s`` is None (``Δt = 1/fps``).
        min_cutoff, beta, d_cutoff: filter parameters (Hz, s/m·Hz, Hz).
        derivative: ``"raw"`` (MediaPipe) or ``"filtered"`` (the ``OneEuroFilter`` package).
        time_s: ``(T,)`` time stamps for variable frame intervals.
    """
    if derivative not in ("raw", "filtered"):
        raise ValueError(f"derivative must be 'raw' or 'filtered', got {derivative!r}")
    if not (min_cutoff > 0 and d_cutoff > 0 and fps > 0):
        raise ValueError("fps, min_cutoff and d_cutoff must be positive")
    w = _check(world)
    T = w.shape[0]
    flat = w.reshape(T, -1)
    out = np.full_like(flat, np.nan)
    ts = None if time_s is None else np.asarray(time_s, dtype=float)
    det = _detected(w)
    started = False
    x_prev = y_prev = edx = None
    t_prev = None
    for t in range(T):
        if not det[t]:
            started = False
            continue
        x = flat[t]
        if not started:
            y = x.copy()
            edx = np.zeros_like(x)
            started = True
        else:
            dt = 1.0 / fps if ts is None else float(ts[t] - t_prev)
            if not dt > 0:
                dt = 1.0 / fps
            dx = (x - (x_prev if derivative == "raw" else y_prev)) / dt
            edx = edx + _alpha(d_cutoff, dt) * (dx - edx)
            fc = min_cutoff + beta * np.abs(edx)
            y = y_prev + _alpha(fc, dt) * (x - y_prev)
        out[t] = y
        x_prev, y_prev = x, y
        t_prev = None if ts is None else ts[t]
    return out.reshape(w.shape)


def sequence_bone_lengths(world: np.ndarray, symmetric: bool = True) -> dict[tuple[int, int], float]:
    """Median length over frames of each fixed bone, ``(parent, child) → metres`` (+ ``(L_HIP, R_HIP)`` pelvis).

    With ``symmetric`` the left and right bones of a type share the median of both sides' lengths.
    """
    w = _check(world)
    lengths: dict[tuple[int, int], float] = {}
    by_type: dict[str, list[np.ndarray]] = {}
    per_bone: dict[tuple[int, int], np.ndarray] = {}
    for a, b, kind in LIMB_CHAINS:
        d = np.linalg.norm(w[:, b] - w[:, a], axis=-1)
        per_bone[(a, b)] = d
        by_type.setdefault(kind, []).append(d)
    for a, b, kind in LIMB_CHAINS:
        v = np.concatenate(by_type[kind]) if symmetric else per_bone[(a, b)]
        lengths[(a, b)] = float(np.nanmedian(v))
    lengths[(L_HIP, R_HIP)] = float(np.nanmedian(np.linalg.norm(w[:, R_HIP] - w[:, L_HIP], axis=-1)))
    return lengths


def bone_length_only(
    world: np.ndarray, lengths: dict[tuple[int, int], float] | None = None, symmetric: bool = True
) -> np.ndarray:
    """World landmarks with constant fixed bone lengths (see the module docstring).

    Args:
        world: ``(T, 33, 3)`` BlazePose world landmarks.
        lengths: ``(parent, child) → length`` as :func:`sequence_bone_lengths` returns (default: computed from
            ``world``).
        symmetric: left and right share one length per bone type (when ``lengths`` is None).

    Returns:
        ``(T, 33, 3)``: same hip mid-point, same bone directions, constant fixed bone lengths.
    """
    w = _check(world)
    if lengths is None:
        lengths = sequence_bone_lengths(w, symmetric)
    out = w.copy()
    hip_mid = skeleton_hip_mid(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = w[:, L_HIP] - w[:, R_HIP]
        u = d / np.linalg.norm(d, axis=-1, keepdims=True)
        half = 0.5 * lengths[(L_HIP, R_HIP)]
        out[:, L_HIP] = hip_mid + half * u
        out[:, R_HIP] = hip_mid - half * u
        for a, b, _ in LIMB_CHAINS:  # parents come before children in LIMB_CHAINS
            d = w[:, b] - w[:, a]
            u = d / np.linalg.norm(d, axis=-1, keepdims=True)
            out[:, b] = out[:, a] + lengths[(a, b)] * u
    for i, parent in _CARRIED.items():
        out[:, i] = out[:, parent] + (w[:, i] - w[:, parent])
    # the face follows the shoulder mid-point, which the shoulders (kept as input) already define
    return out
