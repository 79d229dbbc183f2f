"""Robust visibility-weighted triangulation of BlazePose landmarks seen by calibrated cameras."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from physiopose.engine.skeleton import LOWER_BODY, MIRROR, N_LANDMARKS, UPPER_BODY, swap_labels
from physiopose.multiview.calibration import CalibratedCamera


# ---------------------------------------------------------------------------------------------------------------
# triangulation
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class TriangulationResult:
    """Output of :func:`triangulate` for ``V`` views, ``T`` frames and ``J`` landmarks.

    Attributes:
        points: ``(T, J, 3)`` world coordinates (NaN where fewer than two views were usable).
        reproj_px: ``(V, T, J)`` distance in pixels between each view's (relabelled) observation and the
            reprojection of ``points`` (with distortion); NaN where the view had no observation.
        used: ``(V, T, J)`` bool, observation used in the final estimate (False: missing, invisible or outlier).
        swaps: ``(V, T, 2)`` bool, upper/lower-body left-right relabelling applied to each view's input.
        points2d: ``(V, T, J, 2)`` the relabelled input pixels.
        visibility: ``(V, T, J)`` the relabelled input visibilities.
    """

    points: np.ndarray
    reproj_px: np.ndarray
    used: np.ndarray
    swaps: np.ndarray
    points2d: np.ndarray
    visibility: np.ndarray


def _dlt(xn: np.ndarray, w: np.ndarray, Rt: np.ndarray) -> np.ndarray:
    """Weighted linear triangulation in normalized coordinates.

    Args:
        xn: ``(N, V, 2)`` normalized image coordinates (NaN where missing).
        w: ``(N, V)`` weights (0 = unused).
        Rt: ``(V, 3, 4)`` ``[R | t]`` per view.

    Returns:
        ``(N, 3)``; NaN where fewer than two views have positive weight.
    """
    w = np.where(np.all(np.isfinite(xn), axis=-1), w, 0.0)
    x = np.nan_to_num(xn)
    rows_u = x[..., 0:1] * Rt[None, :, 2, :] - Rt[None, :, 0, :]  # (N, V, 4)
    rows_v = x[..., 1:2] * Rt[None, :, 2, :] - Rt[None, :, 1, :]
    A = np.concatenate([rows_u * w[..., None], rows_v * w[..., None]], axis=1)  # (N, 2V, 4)
    out = np.full((xn.shape[0], 3), np.nan)
    ok = (w > 0).sum(axis=1) >= 2
    if ok.any():
        _, _, vt = np.linalg.svd(A[ok])
        h = vt[:, -1, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            X = h[:, :3] / h[:, 3:4]
        out[ok] = X
    return out


def _refine_points(
    X: np.ndarray, xn: np.ndarray, w: np.ndarray, Rt: np.ndarray, f: np.ndarray, iterations: int = 8
) -> np.ndarray:
    """Batched Gauss–Newton on the weighted reprojection error (in approx. pixels: normalized error × focal).

    Args:
        X: ``(N, 3)`` initial points; xn ``(N, V, 2)``; w ``(N, V)``; Rt ``(V, 3, 4)``; f ``(V,)`` focal lengths.

    Returns:
        ``(N, 3)`` refined points (unchanged where the system is degenerate).
    """
    w = np.where(np.all(np.isfinite(xn), axis=-1), w, 0.0) * (f[None, :] ** 2)
    x = np.nan_to_num(xn)
    R, t = Rt[:, :, :3], Rt[:, :, 3]
    X = X.copy()
    good = np.all(np.isfinite(X), axis=1) & ((w > 0).sum(axis=1) >= 2)
    for _ in range(iterations):
        Xc = np.einsum("vij,nj->nvi", R, np.nan_to_num(X)) + t[None]  # (N, V, 3)
        z = Xc[..., 2]
        wz = np.where(z > 1e-6, w, 0.0)
        zs = np.where(z > 1e-6, z, 1.0)
        p = Xc[..., :2] / zs[..., None]
        r = p - x  # (N, V, 2)
        # d p / d Xc = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]
        dp = np.zeros(Xc.shape[:2] + (2, 3))
        dp[..., 0, 0] = 1.0 / zs
        dp[..., 1, 1] = 1.0 / zs
        dp[..., 0, 2] = -p[..., 0] / zs
        dp[..., 1, 2] = -p[..., 1] / zs
        J = np.einsum("nvab,vbc->nvac", dp, R)  # (N, V, 2, 3)
        H = np.einsum("nv,nvai,nvaj->nij", wz, J, J) + 1e-12 * np.eye(3)
        g = np.einsum("nv,nvai,nva->ni", wz, J, r)
        ok = good & (np.linalg.cond(H) < 1e12)
        if not ok.any():
            break
        step = np.zeros_like(X)
        step[ok] = np.linalg.solve(H[ok], -g[ok][..., None])[..., 0]
        X = np.where(ok[:, None], X + step, X)
        if np.nanmax(np.abs(step)) < 1e-7:
            break
    return X


def _reproj_px(X: np.ndarray, pixels: np.ndarray, cameras: Sequence[CalibratedCamera]) -> np.ndarray:
    """``(N, 3)`` world points and ``(N, V, 2)`` pixels → ``(N, V)`` reprojection distances (distorted pixels)."""
    out = np.empty(pixels.shape[:2])
    for v, cam in enumerate(cameras):
        out[:, v] = np.linalg.norm(cam.project(X) - pixels[:, v], axis=-1)
    return out


def _normalized_reproj(X: np.ndarray, xn: np.ndarray, Rt: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Fast reprojection distance in undistorted 'pixels' (normalized error × focal): ``(N, V)``."""
    Xc = np.einsum("vij,nj->nvi", Rt[:, :, :3], X) + Rt[None, :, :, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = Xc[..., :2] / Xc[..., 2:3]
    e = np.linalg.norm(p - xn, axis=-1) * f[None, :]
    return np.where(Xc[..., 2] > 0, e, np.inf)


def _resolve_swaps(xn: np.ndarray, w: np.ndarray, Rt: np.ndarray, f: np.ndarray, cap_px: float) -> np.ndarray:
    """Choose, per frame, the upper/lower-body relabelling of every view that makes the views agree best.

    For each body part separately, all ``2**V`` combinations of "swap this view or not" are triangulated (DLT)
    and scored by the visibility-weighted, capped reprojection error. A combination and its complement (all
    views flipped) are equally consistent; the one swapping fewer views wins (left/right defined by the
    majority of views), ties broken towards not swapping lower-numbered views.

    Args:
        xn: ``(T, 33, V, 2)`` normalized coordinates; w ``(T, 33, V)``; Rt ``(V, 3, 4)``; f ``(V,)``.

    Returns:
        ``(V, T, 2)`` bool swaps (upper, lower).
    """
    T, _, V, _ = xn.shape
    swaps = np.zeros((V, T, 2), dtype=bool)
    combos = np.array(list(itertools.product([False, True], repeat=V)), dtype=bool)  # (C, V)
    # prefer fewer swaps; among equal counts, prefer leaving earlier views unswapped
    penalty = combos.sum(axis=1) * 1e-6 + (combos * (2.0 ** -np.arange(1, V + 1))).sum(axis=1) * 1e-9
    for part_i, part in enumerate((UPPER_BODY, LOWER_BODY)):
        mirrored = MIRROR[part]
        costs = np.empty((len(combos), T))
        for c, combo in enumerate(combos):
            xs = np.where(combo[None, None, :, None], xn[:, mirrored], xn[:, part])  # (T, P, V, 2)
            ws = np.where(combo[None, None, :], w[:, mirrored], w[:, part])
            N = T * len(part)
            X = _dlt(xs.reshape(N, V, 2), ws.reshape(N, V), Rt)
            e = _normalized_reproj(np.nan_to_num(X), xs.reshape(N, V, 2), Rt, f)
            e = np.where(np.isfinite(X[:, :1]) & np.isfinite(e), np.minimum(e, cap_px), cap_px)
            e = np.where(ws.reshape(N, V) > 0, e, 0.0)
            # normalise by the total weight so that a combination can't win by dropping observations
            cost = (ws.reshape(N, V) * e).reshape(T, len(part), V).sum(axis=(1, 2))
            costs[c] = cost / np.maximum(ws.reshape(T, -1).sum(axis=1), 1e-9)
        scale = np.maximum(costs.min(axis=0, keepdims=True), 1e-3)
        best = np.argmin(costs / scale + penalty[:, None], axis=0)  # (T,)
        swaps[:, :, part_i] = combos[best].T
    return swaps


def _apply_swaps(swaps: np.ndarray, pts: np.ndarray, xn: np.ndarray, w: np.ndarray, vis: np.ndarray) -> None:
    """Relabel, in place, each view's frames by its ``(V, T, 2)`` upper/lower swaps (all four inputs)."""
    for v in range(swaps.shape[0]):
        for up, lo in ((True, False), (False, True), (True, True)):
            m = (swaps[v, :, 0] == up) & (swaps[v, :, 1] == lo)
            if m.any():
                pts[v, m] = swap_labels(pts[v, m], up, lo)
                xn[v, m] = swap_labels(xn[v, m], up, lo)
                w[v, m] = swap_labels(w[v, m], up, lo, axis=-1)
                vis[v, m] = swap_labels(vis[v, m], up, lo, axis=-1)


def _drop_outliers(
    X: np.ndarray,
    xn_f: np.ndarray,
    w_f: np.ndarray,
    Rt: np.ndarray,
    f: np.ndarray,
    outlier_factor: float,
    outlier_min_px: float,
) -> np.ndarray:
    """Drop (weight 0, in ``w_f``) the worst view of a point while its error exceeds ``max(outlier_min_px,
    outlier_factor × median)`` and three views remain, re-triangulating the points changed; returns the points."""
    N, V = w_f.shape
    for _ in range(V - 2):
        e = _normalized_reproj(np.nan_to_num(X), xn_f, Rt, f)
        e = np.where(w_f > 0, e, np.nan)
        if not np.isfinite(e).any():
            break
        thresh = max(outlier_min_px, outlier_factor * float(np.nanmedian(e)))
        n_used = (w_f > 0).sum(axis=1)
        worst = np.nanargmax(np.where(np.isfinite(e), e, -1.0), axis=1)
        worst_e = e[np.arange(N), worst]
        drop = np.isfinite(X[:, 0]) & (n_used >= 3) & (worst_e > thresh)
        if not drop.any():
            break
        w_f[np.where(drop)[0], worst[drop]] = 0.0
        X[drop] = _dlt(xn_f[drop], w_f[drop], Rt)
    return X


def triangulate(
    points2d_per_view: np.ndarray | Sequence[np.ndarray],
    visibility_per_view: np.ndarray | Sequence[np.ndarray] | None,
    cameras: Sequence[CalibratedCamera],
    *,
    min_visibility: float = 0.05,
    resolve_swaps: bool = True,
    refine: bool = True,
    outlier_factor: float = 4.0,
    outlier_min_px: float = 40.0,
    min_views: int = 2,
    swap_cap_px: float = 150.0,
) -> TriangulationResult:
    """Robust visibility-weighted triangulation of BlazePose landmarks seen by calibrated cameras.

    Steps: undistort every observation (``cv2.undistortPoints``); optionally undo left/right label swaps per
    view, frame and body part (:func:`physiopose.engine.skeleton.swap_labels` relabelling: none / upper / lower / both,
    keeping the labelling most consistent with the other views); weighted linear DLT; iteratively drop the worst
    view of a landmark while its reprojection error exceeds ``max(outlier_min_px, outlier_factor × median)``
    (median over all used observations) and at least three views remain; optional Gauss–Newton refinement of
    the weighted reprojection error.

    Args:
        points2d_per_view: ``(V, T, J, 2)`` pixel coordinates in each camera's calibrated pixel frame (NaN =
            missing). ``J`` must be 33 when ``resolve_swaps`` is True.
        visibility_per_view: ``(V, T, J)`` weights in [0, 1] (None = all 1). Observations below
            ``min_visibility`` are ignored.
        cameras: ``V`` calibrated cameras, in the order of the views.
        min_visibility: minimum visibility for an observation to be used.
        resolve_swaps: detect and undo left/right relabelling per view.
        refine: nonlinear refinement after the DLT.
        outlier_factor, outlier_min_px: outlier threshold (see above); ``outlier_factor <= 0`` disables it.
        min_views: landmarks seen by fewer usable views are NaN.
        swap_cap_px: per-observation error cap in the swap score (robustness to single gross errors).

    Returns:
        :class:`TriangulationResult`.
    """
    pts = np.array(points2d_per_view, dtype=float)  # a copy: relabelled in place below
    if pts.ndim != 4 or pts.shape[-1] != 2:
        raise ValueError(f"points2d_per_view must be (V, T, J, 2), got shape {pts.shape}")
    V, T, J, _ = pts.shape
    if len(cameras) != V:
        raise ValueError(f"got {len(cameras)} cameras for {V} views")
    if V < 2:
        raise ValueError("triangulation needs at least two views")
    if min_views < 2:
        raise ValueError(f"min_views must be >= 2, got {min_views}")
    if visibility_per_view is None:
        vis = np.ones((V, T, J))
    else:
        vis = np.array(visibility_per_view, dtype=float)
        if vis.shape != (V, T, J):
            raise ValueError(f"visibility_per_view must be {(V, T, J)}, got {vis.shape}")
    if resolve_swaps and J != N_LANDMARKS:
        raise ValueError(f"resolve_swaps needs the {N_LANDMARKS} BlazePose landmarks, got J={J}")

    Rt = np.stack([np.c_[c.R, c.t] for c in cameras])  # (V, 3, 4)
    f = np.array([0.5 * (c.K[0, 0] + c.K[1, 1]) for c in cameras])
    w = np.where(np.isfinite(vis) & (vis >= min_visibility), np.clip(np.nan_to_num(vis), 0.0, 1.0), 0.0)
    w = np.where(np.all(np.isfinite(pts), axis=-1), w, 0.0)
    xn = np.stack([cam.undistort(pts[v]) for v, cam in enumerate(cameras)])  # (V, T, J, 2)

    if resolve_swaps:
        swaps = _resolve_swaps(xn.transpose(1, 2, 0, 3), w.transpose(1, 2, 0), Rt, f, swap_cap_px)
        _apply_swaps(swaps, pts, xn, w, vis)
    else:
        swaps = np.zeros((V, T, 2), dtype=bool)

    N = T * J
    xn_f = xn.transpose(1, 2, 0, 3).reshape(N, V, 2)
    w_f = w.transpose(1, 2, 0).reshape(N, V).copy()
    X = _dlt(xn_f, w_f, Rt)
    if outlier_factor > 0:
        X = _drop_outliers(X, xn_f, w_f, Rt, f, outlier_factor, outlier_min_px)
    if refine:
        X = _refine_points(X, xn_f, w_f, Rt, f)
    n_used = (w_f > 0).sum(axis=1)
    X[n_used < min_views] = np.nan

    pts_f = pts.transpose(1, 2, 0, 3).reshape(N, V, 2)
    reproj = _reproj_px(X, pts_f, cameras)
    used = (w_f > 0) & np.isfinite(X[:, :1])
    return TriangulationResult(
        points=X.reshape(T, J, 3),
        reproj_px=reproj.reshape(T, J, V).transpose(2, 0, 1),
        used=used.reshape(T, J, V).transpose(2, 0, 1),
        swaps=swaps,
        points2d=pts,
        visibility=vis,
    )
