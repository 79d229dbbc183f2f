r"""The posture prior's input features and its network, in NumPy/numba (the runtime needs no PyTorch).

**Input.** The 12 modelled joints' 2D positions of the current frame and of the frames ``τ_1 … τ_{K−1}`` seconds
before it (:data:`TAPS_S`, causal), as focal-plane coordinates ``p = ((x·W − c_x)/f_x, (y·H − c_y)/f_y)`` (the line
of sight's ``r_xy / r_z``). With ``h_k`` the hip mid-point of tap ``k`` and the current frame's 2D size
``s = √(mean_j ‖p_0j − h_0‖²)``, the feature vector is::

    φ = [ (p_kj − h_k) / s   for k < K, j < 12 ;   (h_k − h_0) / s   for 0 < k < K ;   h_0 ]      (K·24 + 2(K−1) + 2)

so it is invariant to the person's image scale and position, and keeps where in the image the person is (``h_0``:
perspective) and how the body moved over the last ``τ_{K−1}`` seconds.

**Output.** For each of the 13 limbs of :data:`physiopose.engine.skeleton.LIMBS` (``a → b``), its *inclination out of
the image plane* ``w_z = û · r_a`` (the limb's unit direction along the unit line of sight of its start point, ∈ [−1,
1]; the same quantity the world landmarks contribute, :func:`physiopose.engine.step.inclination_dirs`) and the standard
deviation ``σ`` of that prediction::

    z = MLP(φ),   μ = tanh(z[:13]),   σ = exp(½·clip(z[13:], −12, 4))

with ``MLP`` = affine layers with ReLU between them, inputs standardised by the training set's mean and standard
deviation. Trained by :mod:`physiopose.prior.training` with the Gaussian negative log-likelihood, so ``σ`` is large
where the 2D does not tell the depth (a limb across the line of sight's two branches) and small where it does.
"""

from __future__ import annotations

import numba
import numpy as np

from physiopose.engine.skeleton import J_L_HIP, J_R_HIP, LIMB_PAIRS, N_JOINTS, N_LIMBS

TAPS_S: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4)
"""Delays (seconds) of the frames the prior sees: the current one and four before it (0.4 s of context)."""

LIMB_A = np.ascontiguousarray(LIMB_PAIRS[:, 0])
LIMB_B = np.ascontiguousarray(LIMB_PAIRS[:, 1])
LOGVAR_MIN, LOGVAR_MAX = -12.0, 4.0


def n_features(n_taps: int) -> int:
    """Length of φ for ``n_taps`` taps."""
    return n_taps * 2 * N_JOINTS + 2 * (n_taps - 1) + 2


@numba.njit(cache=True)
def prior_features(taps: np.ndarray) -> np.ndarray:
    """``(N, K, 12, 2)`` focal-plane joints (tap 0 = the current frame) → ``(N, F)`` features φ (module docstring).

    A degenerate frame (all joints at one point) gives ``s`` = 1e-9 rather than a division by zero.
    """
    n, k_taps = taps.shape[0], taps.shape[1]
    nf = k_taps * 2 * N_JOINTS + 2 * (k_taps - 1) + 2
    out = np.empty((n, nf))
    for i in range(n):
        h = np.empty((k_taps, 2))
        for k in range(k_taps):
            for d in range(2):
                h[k, d] = 0.5 * (taps[i, k, J_L_HIP, d] + taps[i, k, J_R_HIP, d])
        s2 = 0.0
        for j in range(N_JOINTS):
            s2 += (taps[i, 0, j, 0] - h[0, 0]) ** 2 + (taps[i, 0, j, 1] - h[0, 1]) ** 2
        s = max(np.sqrt(s2 / N_JOINTS), 1e-9)
        c = 0
        for k in range(k_taps):
            for j in range(N_JOINTS):
                for d in range(2):
                    out[i, c] = (taps[i, k, j, d] - h[k, d]) / s
                    c += 1
        for k in range(1, k_taps):
            for d in range(2):
                out[i, c] = (h[k, d] - h[0, d]) / s
                c += 1
        out[i, c] = h[0, 0]
        out[i, c + 1] = h[0, 1]
    return out


@numba.njit(cache=True)
def limb_inclinations(points_cam: np.ndarray) -> np.ndarray:
    """``(N, 14, 3)`` camera-frame points (12 joints + shoulder and hip mid-points) → ``(N, 13)`` inclinations
    ``w_z = û · r_a`` of the limbs (the prior's training target; ``r_a`` the unit line of sight of the start point)."""
    n = points_cam.shape[0]
    out = np.empty((n, N_LIMBS))
    for i in range(n):
        for li in range(N_LIMBS):
            a, b = LIMB_A[li], LIMB_B[li]
            ra = points_cam[i, a]
            rn = np.sqrt(ra[0] ** 2 + ra[1] ** 2 + ra[2] ** 2)
            u = points_cam[i, b] - points_cam[i, a]
            un = np.sqrt(u[0] ** 2 + u[1] ** 2 + u[2] ** 2)
            out[i, li] = (u[0] * ra[0] + u[1] * ra[1] + u[2] * ra[2]) / (un * rn)
    return out


@numba.njit(cache=True)
def mlp_forward(x: np.ndarray, weights, biases, mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N, F)`` features → (μ ``(N, 13)``, σ ``(N, 13)``): standardise, affine + ReLU layers, the heads of the
    module docstring. ``weights``/``biases`` are tuples of ``(in, out)`` float32 matrices and ``(out,)`` vectors."""
    h = ((x - mean) / std).astype(np.float32)
    n_layers = len(weights)
    for li in range(n_layers):
        h = h @ weights[li] + biases[li]
        if li < n_layers - 1:
            h = np.maximum(h, np.float32(0.0))
    n = h.shape[0]
    mu = np.empty((n, N_LIMBS))
    sigma = np.empty((n, N_LIMBS))
    for i in range(n):
        for li in range(N_LIMBS):
            mu[i, li] = np.tanh(np.float64(h[i, li]))
            lv = min(max(float(h[i, N_LIMBS + li]), LOGVAR_MIN), LOGVAR_MAX)
            sigma[i, li] = np.exp(0.5 * lv)
    return mu, sigma


__all__ = [
    "TAPS_S",
    "limb_inclinations",
    "mlp_forward",
    "n_features",
    "prior_features",
]


def tap_offsets(taps_s: tuple[float, ...], fps: float) -> np.ndarray:
    """``(K,)`` frame offsets of the taps at ``fps`` (``round(τ·fps)``, so 0.1 s is 3 frames at 30 frames/s)."""
    return np.array([int(round(t * fps)) for t in taps_s], dtype=np.int64)


def sequence_taps(focal_2d: np.ndarray, valid: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Causal taps of a recording: ``(T, 12, 2)`` focal-plane joints with ``valid`` ``(T,)`` → ``(T, K, 12, 2)``.

    Tap ``k`` of frame ``t`` is frame ``t − offsets[k]``, or the first valid frame of ``t``'s run of valid frames
    where that lies before it (the runtime's ring buffer does the same after a gap). Invalid frames' taps are NaN.
    """
    t_total = focal_2d.shape[0]
    start = np.zeros(t_total, dtype=np.int64)
    run = -1
    for t in range(t_total):
        if valid[t]:
            if run < 0:
                run = t
            start[t] = run
        else:
            run = -1
    idx = np.maximum(np.arange(t_total)[:, None] - offsets[None, :], start[:, None])
    out = focal_2d[idx]
    out[~np.asarray(valid, dtype=bool)] = np.nan
    return out
