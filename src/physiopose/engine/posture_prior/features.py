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

**Mirror image.** The engine reads the network twice per frame (``RefinementConfig.prior_mirror``): on the taps
and on their mirror image about the optical axis (:func:`mirror_taps`), whose limb ``MIRROR_LIMBS[l]`` has limb
``l``'s inclination; :func:`combine_mirrored` makes one (μ, σ) of the two readings.
"""

from __future__ import annotations

import numba
import numpy as np

from physiopose.engine.skeleton import J_L_HIP, J_R_HIP, JOINTS, LANDMARK_NAMES, LIMB_PAIRS, N_JOINTS, N_LIMBS

TAPS_S: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4)
"""Delays (seconds) of the frames the prior sees: the current one and four before it (0.4 s of context)."""

LIMB_A = np.ascontiguousarray(LIMB_PAIRS[:, 0])
LIMB_B = np.ascontiguousarray(LIMB_PAIRS[:, 1])
LOGVAR_MIN, LOGVAR_MAX = -12.0, 4.0
AFFINE_BLOCK = 8
"""Rows :func:`affine` takes together: their outputs stay in the first-level cache while the weights stream past."""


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


@numba.njit(cache=True, fastmath=True)
def affine(h: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``h @ w + b`` for ``(N, in)`` float32 rows, ``(in, out)`` weights and ``(out,)`` biases, as a sum of the
    weight rows that ``h`` does not zero (after a ReLU about half are zero, and their rows are skipped), in blocks
    of :data:`AFFINE_BLOCK` rows that read each weight row once. For the one or two rows of the per-frame step this
    is faster than BLAS (1 row 19 µs against 43 µs, 2 rows 30 µs against 322 µs, the shipped four-layer prior on
    one core), whose matrix product has a large fixed cost for a few rows."""
    n, n_in = h.shape
    n_out = w.shape[1]
    out = np.empty((n, n_out), dtype=np.float32)
    for i in range(n):
        out[i, :] = b
    for start in range(0, n, AFFINE_BLOCK):
        stop = min(start + AFFINE_BLOCK, n)
        for k in range(n_in):
            for i in range(start, stop):
                hk = h[i, k]
                if hk != 0.0:
                    for j in range(n_out):  # an explicit loop: no temporary array, vectorised by LLVM
                        out[i, j] += hk * w[k, j]
    return out


@numba.njit(cache=True)
def mlp_forward(x: np.ndarray, weights, biases, mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N, F)`` features → (μ ``(N, 13)``, σ ``(N, 13)``): standardise, affine (:func:`affine`) + ReLU layers, the
    heads of the module docstring. ``weights``/``biases`` are tuples of ``(in, out)`` float32 matrices and
    ``(out,)`` vectors."""
    h = ((x - mean) / std).astype(np.float32)
    n_layers = len(weights)
    for li in range(n_layers):
        h = affine(h, weights[li], biases[li])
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


def _mirror_name(name: str) -> str:
    return name.replace("left", "\0").replace("right", "left").replace("\0", "right")


MIRROR_JOINTS = np.array(
    [[LANDMARK_NAMES[j] for j in JOINTS].index(_mirror_name(LANDMARK_NAMES[j])) for j in JOINTS], dtype=np.int64
)
"""(12,) the joint that is each joint's mirror image (left ↔ right)."""


def _mirror_point(p: int) -> int:
    return int(MIRROR_JOINTS[p]) if p < N_JOINTS else p  # the shoulder and hip mid-points are their own images


_PAIRS = [(int(a), int(b)) for a, b in LIMB_PAIRS]
MIRROR_LIMBS = np.array(
    [_PAIRS.index(m) if (m := (_mirror_point(a), _mirror_point(b))) in _PAIRS else -1 for a, b in _PAIRS],
    dtype=np.int64,
)
"""(13,) the limb that is each limb's mirror image, −1 where it is not a limb of :data:`LIMBS` (the pelvis and the
shoulder girdle, right → left, mirror to left → right: their inclination is taken at the other end's line of
sight)."""


@numba.njit(cache=True)
def mirror_taps(taps: np.ndarray) -> np.ndarray:
    """``(N, K, 12, 2)`` focal-plane joints → their mirror image ``(N, K, 12, 2)``: ``x → −x`` (a mirror about the
    optical axis, which a pinhole camera maps to the same image mirrored) with left and right joints exchanged."""
    out = np.empty_like(taps)
    for i in range(taps.shape[0]):
        for k in range(taps.shape[1]):
            for j in range(N_JOINTS):
                out[i, k, MIRROR_JOINTS[j], 0] = -taps[i, k, j, 0]
                out[i, k, MIRROR_JOINTS[j], 1] = taps[i, k, j, 1]
    return out


@numba.njit(cache=True)
def combine_mirrored(
    mu: np.ndarray, sigma: np.ndarray, mu_m: np.ndarray, sigma_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    r"""The prior's two readings of frames, as seen (μ, σ ``(N, 13)``) and mirrored (μ', σ' ``(N, 13)``, the
    network's outputs for :func:`mirror_taps` of the same taps), → one (μ, σ) ``(N, 13)``.

    A mirror about the optical axis keeps every dot product, so limb ``MIRROR_LIMBS[l]`` of the mirrored body has
    limb ``l``'s inclination ``w_z``. The two readings of a limb are combined by precision (inverse variance), and
    their disagreement is added to the uncertainty::

        μ̄ = (μ/σ² + μ'/σ'²) / (1/σ² + 1/σ'²),    σ̄² = 2 / (1/σ² + 1/σ'²) + ((μ − μ') / 2)²

    (``μ'``, ``σ'`` those of limb ``MIRROR_LIMBS[l]``). Limbs without a mirror image (−1) keep the first reading.
    """
    out_mu = mu.copy()
    out_sigma = sigma.copy()
    for i in range(mu.shape[0]):
        for li in range(N_LIMBS):
            m = MIRROR_LIMBS[li]
            if m < 0:
                continue
            p1, p2 = 1.0 / sigma[i, li] ** 2, 1.0 / sigma_m[i, m] ** 2
            out_mu[i, li] = (mu[i, li] * p1 + mu_m[i, m] * p2) / (p1 + p2)
            out_sigma[i, li] = np.sqrt(2.0 / (p1 + p2) + (0.5 * (mu[i, li] - mu_m[i, m])) ** 2)
    return out_mu, out_sigma


@numba.njit(cache=True)
def read_prior(
    taps: np.ndarray, weights, biases, mean: np.ndarray, std: np.ndarray, mirror: bool
) -> tuple[np.ndarray, np.ndarray]:
    """``(N, K, 12, 2)`` focal-plane taps → (μ, σ) ``(N, 13)``: the network on :func:`prior_features`, and with
    ``mirror`` also on the mirror image (:func:`mirror_taps`, in the same pass over the weights), the two readings
    combined by :func:`combine_mirrored`. What the compiled step and
    :meth:`physiopose.engine.posture_prior.model.PosturePrior.predict` both run."""
    if not mirror:
        return mlp_forward(prior_features(taps), weights, biases, mean, std)
    n = taps.shape[0]
    mu, sigma = mlp_forward(prior_features(np.concatenate((taps, mirror_taps(taps)))), weights, biases, mean, std)
    return combine_mirrored(mu[:n], sigma[:n], mu[n:], sigma[n:])


__all__ = [
    "MIRROR_JOINTS",
    "MIRROR_LIMBS",
    "TAPS_S",
    "affine",
    "combine_mirrored",
    "limb_inclinations",
    "mirror_taps",
    "mlp_forward",
    "n_features",
    "prior_features",
    "read_prior",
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
