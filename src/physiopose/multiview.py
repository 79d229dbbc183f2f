"""Calibrated multi-view geometry: calibration readers, robust triangulation and a leave-one-out 3D reference.

Conventions
-----------
* Pixel coordinates ``(u, v)``: origin at the top-left pixel corner of the image, u right, v down.
* ``R``, ``t`` map **world → camera**: ``X_cam = R @ X_world + t``; the camera frame has x right, y down and z
  forward (OpenCV), the same axes as BlazePose's world landmarks and :class:`physiopose.camera.Camera`.
* Distortion coefficients follow OpenCV's order ``(k1, k2, p1, p2[, k3])``.

Qualisys ``.qca.txt`` files (as shipped with Pose2Sim) store, per camera, the focal length and principal point in
1/64 pixel (the principal point also relative to the ``fov_video`` origin), the camera centre in millimetres
and a rotation matrix ``M`` whose rows are read in file order (r11 r12 r13 / r21 … / r31 …). Checked on
Pose2Sim's demo calibration: ``R_world→camera = diag(1, −1, −1) @ M`` and ``t = −R @ C`` with ``C = (x, y, z)/1000``
give 2D BlazePose landmarks that triangulate consistently across the four views (median joint reprojection
≈ 9–18 px per view), with ``det R = +1``.

Pose2Sim's own converter (``calib_qca_to_toml.py``) divides the translation by 1000 twice; we do not.
"""

from __future__ import annotations

import itertools
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.camera import Camera
from physiopose.io import camera_tables, read_toml
from physiopose.metrics import bone_length_stats, mpjpe
from physiopose.skeleton import JOINTS, LOWER_BODY, MIRROR, N_LANDMARKS, UPPER_BODY, swap_labels

QUALISYS_SUBPIXEL = 64.0
"""Qualisys stores focal lengths and principal points in 1/64 pixel."""


def _import_cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("OpenCV is required for undistortion: `pip install physiopose[video]`") from exc
    return cv2


# ---------------------------------------------------------------------------------------------------------------
# calibrated cameras
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CalibratedCamera:
    """A calibrated pinhole camera with lens distortion and a pose in a shared (lab) frame.

    Attributes:
        name: camera name (e.g. ``"cam01"``).
        K: ``(3, 3)`` intrinsic matrix in pixels.
        dist: ``(4,)`` or ``(5,)`` OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3])``.
        R: ``(3, 3)`` rotation world → camera.
        t: ``(3,)`` translation world → camera, metres.
        width, height: image size in pixels the intrinsics refer to.
        fisheye: True for OpenCV's fisheye model (``dist`` = ``(k1, k2, k3, k4)``).
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    fisheye: bool = False

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        R = np.asarray(self.R, dtype=float)
        t = np.asarray(self.t, dtype=float).reshape(-1)
        dist = np.asarray(self.dist, dtype=float).reshape(-1)
        if K.shape != (3, 3):
            raise ValueError(f"camera {self.name!r}: K must be 3x3, got {K.shape}")
        if R.shape != (3, 3):
            raise ValueError(f"camera {self.name!r}: R must be 3x3, got {R.shape}")
        if t.shape != (3,):
            raise ValueError(f"camera {self.name!r}: t must have 3 values, got {t.shape}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise ValueError(f"camera {self.name!r}: K, R and t must be finite")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise ValueError(f"camera {self.name!r}: R must be a rotation matrix (orthonormal, det +1)")
        if dist.size not in (0, 4, 5, 8, 12, 14):
            raise ValueError(
                f"camera {self.name!r}: expected 4, 5, 8, 12 or 14 distortion coefficients, got {dist.size}"
            )
        if self.fisheye and dist.size not in (0, 4):
            raise ValueError(f"camera {self.name!r}: fisheye distortion needs 4 coefficients, got {dist.size}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera {self.name!r}: image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "dist", dist if dist.size else np.zeros(4))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- conversions ---------------------------------------------------------------------------------------
    def to_camera(self) -> Camera:
        """The intrinsics as a :class:`physiopose.camera.Camera` (distortion is not modelled there)."""
        return Camera.from_matrix(self.K, self.width, self.height)

    def with_image_size(self, width: int, height: int) -> CalibratedCamera:
        """Same intrinsics for an image of another size whose pixel grid starts at the same origin.

        Used when a video was cropped at its right/bottom edge relative to the calibrated sensor window
        (Pose2Sim's cam01/cam02 videos are 1080 px wide for a 1088 px calibration; keeping K unchanged gave the
        most consistent triangulation, compared with a centred crop or a rescale).
        """
        return CalibratedCamera(self.name, self.K, self.dist, self.R, self.t, int(width), int(height), self.fisheye)

    @property
    def center(self) -> np.ndarray:
        """``(3,)`` camera centre in world coordinates (metres)."""
        return -self.R.T @ self.t

    @property
    def rvec(self) -> np.ndarray:
        """``(3,)`` Rodrigues vector of ``R``."""
        cv2 = _import_cv2()
        return cv2.Rodrigues(self.R)[0].reshape(3)

    @property
    def P(self) -> np.ndarray:
        """``(3, 4)`` projection matrix ``K [R | t]`` (undistorted pixels)."""
        return self.K @ np.c_[self.R, self.t]

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        """``(..., 3)`` world points → ``(..., 3)`` camera-frame points."""
        p = np.asarray(points, dtype=float)
        return p @ self.R.T + self.t

    def camera_to_world(self, points: np.ndarray) -> np.ndarray:
        """``(..., 3)`` camera-frame points → ``(..., 3)`` world points."""
        p = np.asarray(points, dtype=float)
        return (p - self.t) @ self.R

    def project(self, points: np.ndarray, distort: bool = True) -> np.ndarray:
        """Project world points to pixels.

        Args:
            points: ``(..., 3)`` world coordinates (NaN allowed → NaN out).
            distort: apply lens distortion (else ideal pinhole pixels).

        Returns:
            ``(..., 2)`` pixel coordinates.
        """
        p = np.asarray(points, dtype=float)
        shape = p.shape[:-1]
        flat = p.reshape(-1, 3)
        out = np.full((flat.shape[0], 2), np.nan)
        ok = np.all(np.isfinite(flat), axis=1)
        if ok.any():
            if distort:
                cv2 = _import_cv2()
                rvec = self.rvec.reshape(3, 1)
                if self.fisheye:
                    uv, _ = cv2.fisheye.projectPoints(
                        flat[ok].reshape(-1, 1, 3), rvec, self.t.reshape(3, 1), self.K, self.dist
                    )
                else:
                    uv, _ = cv2.projectPoints(flat[ok], rvec, self.t, self.K, self.dist)
                out[ok] = uv.reshape(-1, 2)
            else:
                c = self.world_to_camera(flat[ok])
                out[ok] = (c[:, :2] / c[:, 2:3]) @ self.K[:2, :2].T + self.K[:2, 2]
        return out.reshape(shape + (2,))

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Remove lens distortion: distorted pixels → *normalized* image coordinates ``((u−cx)/fx, (v−cy)/fy)``.

        Args:
            pixels: ``(..., 2)`` (NaN allowed → NaN out).

        Returns:
            ``(..., 2)`` ideal normalized coordinates (z = 1 plane of the camera frame).
        """
        cv2 = _import_cv2()
        uv = np.asarray(pixels, dtype=float)
        if uv.shape[-1] != 2:
            raise ValueError(f"pixels must have a trailing axis of 2, got shape {uv.shape}")
        flat = uv.reshape(-1, 2)
        out = np.full_like(flat, np.nan)
        ok = np.all(np.isfinite(flat), axis=1)
        if ok.any():
            src = flat[ok].reshape(-1, 1, 2)
            if self.fisheye:
                und = cv2.fisheye.undistortPoints(src, self.K, self.dist)
            else:
                und = cv2.undistortPoints(src, self.K, self.dist)
            out[ok] = und.reshape(-1, 2)
        return out.reshape(uv.shape)


# ---------------------------------------------------------------------------------------------------------------
# calibration readers / writers
# ---------------------------------------------------------------------------------------------------------------
def _attr_float(elem: ET.Element, key: str, where: str) -> float:
    value = elem.get(key)
    if value is None:
        raise ValueError(f"{where}: missing attribute {key!r}")
    try:
        return float(value)
    except ValueError as exc:
        raise ValueError(f"{where}: attribute {key!r}={value!r} is not a number") from exc


def read_qualisys_calibration(path: str | Path) -> dict[str, CalibratedCamera]:
    """Read a Qualisys calibration (``.qca.txt`` XML, as used by Pose2Sim).

    Args:
        path: the ``.qca.txt`` file.

    Returns:
        ``{serial: CalibratedCamera}`` in file order, with ``width``/``height`` from the ``fov_video`` window.

    Raises:
        FileNotFoundError, ValueError (not a Qualisys calibration, missing fields).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"{path} is not a Qualisys XML calibration: {exc}") from exc
    cameras: dict[str, CalibratedCamera] = {}
    for i, cam in enumerate(root.iter("camera")):
        name = cam.get("serial") or f"cam{i + 1:02d}"
        where = f"{path.name}, camera {name!r}"
        transform, intrinsic, fov = cam.find("transform"), cam.find("intrinsic"), cam.find("fov_video")
        if transform is None or intrinsic is None or fov is None:
            raise ValueError(f"{where}: needs <transform>, <intrinsic> and <fov_video> elements")
        M = np.array([[_attr_float(transform, f"r{r}{c}", where) for c in (1, 2, 3)] for r in (1, 2, 3)])
        C = np.array([_attr_float(transform, k, where) for k in ("x", "y", "z")]) / 1000.0
        R = np.diag([1.0, -1.0, -1.0]) @ M
        t = -R @ C
        left, top = _attr_float(fov, "left", where), _attr_float(fov, "top", where)
        width = int(round(_attr_float(fov, "right", where) - left + 1))
        height = int(round(_attr_float(fov, "bottom", where) - top + 1))
        fx = _attr_float(intrinsic, "focalLengthU", where) / QUALISYS_SUBPIXEL
        fy = _attr_float(intrinsic, "focalLengthV", where) / QUALISYS_SUBPIXEL
        cx = _attr_float(intrinsic, "centerPointU", where) / QUALISYS_SUBPIXEL - left
        cy = _attr_float(intrinsic, "centerPointV", where) / QUALISYS_SUBPIXEL - top
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        dist = np.array(
            [
                _attr_float(intrinsic, k, where)
                for k in (
                    "radialDistortion1",
                    "radialDistortion2",
                    "tangentalDistortion1",
                    "tangentalDistortion2",
                    "radialDistortion3",
                )
            ]
        )
        cameras[name] = CalibratedCamera(name, K, dist, R, t, width, height)
    if not cameras:
        raise ValueError(f"{path}: no <camera> element found (not a Qualisys calibration?)")
    return cameras


def read_toml_calibration(path: str | Path) -> dict[str, CalibratedCamera]:
    """Read an OpenCV/Pose2Sim TOML calibration.

    Each camera is a table with ``name``, ``size = [width, height]``, ``matrix`` (3×3), ``distortions``
    (``k1 k2 p1 p2``), ``rotation`` (Rodrigues vector, world → camera), ``translation`` (metres, world → camera)
    and optionally ``fisheye``. Tables without a ``matrix`` (e.g. ``[metadata]``) are ignored.

    Returns:
        ``{name: CalibratedCamera}`` in file order.
    """
    cv2 = _import_cv2()
    path = Path(path)
    cameras: dict[str, CalibratedCamera] = {}
    for key, sec in camera_tables(read_toml(path, "calibration")).items():
        if "matrix" not in sec:
            continue
        where = f"{path.name} [{key}]"
        missing = {"size", "matrix", "rotation", "translation"} - set(sec)
        if missing:
            raise ValueError(f"{where}: missing keys {sorted(missing)}")
        name = str(sec.get("name", key))
        try:
            size = np.asarray(sec["size"], dtype=float).reshape(2)
            K = np.asarray(sec["matrix"], dtype=float).reshape(3, 3)
            rvec = np.asarray(sec["rotation"], dtype=float).reshape(3)
            t = np.asarray(sec["translation"], dtype=float).reshape(3)
            dist = np.asarray(sec.get("distortions", [0.0, 0.0, 0.0, 0.0]), dtype=float).reshape(-1)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{where}: malformed array ({exc})") from exc
        R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        cameras[name] = CalibratedCamera(
            name, K, dist, R, t, int(round(size[0])), int(round(size[1])), bool(sec.get("fisheye", False))
        )
    if not cameras:
        raise ValueError(f"{path}: no camera table (with a 'matrix' key) found")
    return cameras


def write_toml_calibration(
    path: str | Path, cameras: Mapping[str, CalibratedCamera] | Sequence[CalibratedCamera]
) -> None:
    """Write cameras in Pose2Sim's TOML calibration format (readable by :func:`read_toml_calibration`)."""
    cams = list(cameras.values()) if isinstance(cameras, Mapping) else list(cameras)
    if not cams:
        raise ValueError("no camera to write")

    def arr(a: np.ndarray) -> str:
        a = np.asarray(a, dtype=float)
        if a.ndim == 1:
            return "[ " + ", ".join(repr(float(x)) for x in a) + "]"
        return "[ " + ", ".join(arr(row) for row in a) + "]"

    lines: list[str] = []
    for cam in cams:
        lines += [
            f"[{cam.name}]",
            f'name = "{cam.name}"',
            f"size = {arr(np.array([cam.width, cam.height]))}",
            f"matrix = {arr(cam.K)}",
            f"distortions = {arr(cam.dist)}",
            f"rotation = {arr(cam.rvec)}",
            f"translation = {arr(cam.t)}",
            f"fisheye = {'true' if cam.fisheye else 'false'}",
            "",
        ]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    Path(path).write_text("\n".join(lines))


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


def triangulate(  # noqa: C901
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
    view, frame and body part (:func:`physiopose.skeleton.swap_labels` relabelling: none / upper / lower / both,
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
        for v in range(V):
            for up, lo in ((True, False), (False, True), (True, True)):
                m = (swaps[v, :, 0] == up) & (swaps[v, :, 1] == lo)
                if m.any():
                    pts[v, m] = swap_labels(pts[v, m], up, lo)
                    xn[v, m] = swap_labels(xn[v, m], up, lo)
                    w[v, m] = swap_labels(w[v, m], up, lo, axis=-1)
                    vis[v, m] = swap_labels(vis[v, m], up, lo, axis=-1)
    else:
        swaps = np.zeros((V, T, 2), dtype=bool)

    N = T * J
    xn_f = xn.transpose(1, 2, 0, 3).reshape(N, V, 2)
    w_f = w.transpose(1, 2, 0).reshape(N, V).copy()
    X = _dlt(xn_f, w_f, Rt)
    if outlier_factor > 0:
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


# ---------------------------------------------------------------------------------------------------------------
# multi-view reference
# ---------------------------------------------------------------------------------------------------------------
_REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_LANDMARKS_ROOT = _REPO_ROOT / "data" / "landmarks"


@dataclass
class MultiviewReference:
    """3D reference of a calibrated multi-view recording, built from BlazePose 2D landmarks.

    Attributes:
        names: the ``V`` view names (e.g. ``["cam01", …]``).
        cameras: view name → :class:`CalibratedCamera` with the *video's* image size.
        time_s: ``(T,)`` timestamps of the first view; fps: nominal frame rate.
        world_all: ``(T, 33, 3)`` all-view triangulation in the lab frame (metres).
        loo: view name → ``(T, 33, 3)`` triangulation from the *other* views, in that view's camera frame
            (metres; x right, y down, z forward): the reference for single-view estimates of the view.
        reproj_px: ``(V, T, 33)`` reprojection error of each view's (relabelled) BlazePose 2D landmarks
            against ``world_all`` (pixels).
        used: ``(V, T, 33)`` observations used in ``world_all``.
        swaps: ``(V, T, 2)`` detected upper/lower-body left-right swaps of BlazePose in each view.
        loo_reproj_px: ``(V, T, 33)`` distance between view k's relabelled 2D landmarks and the reprojection of
            its leave-one-out reference (how far BlazePose in view k is from the others' consensus).
        landmarks: view name → the BlazePose :class:`physiopose.capture.CaptureResult` used (not saved).
    """

    names: list[str]
    cameras: dict[str, CalibratedCamera]
    time_s: np.ndarray
    fps: float
    world_all: np.ndarray
    loo: dict[str, np.ndarray]
    reproj_px: np.ndarray
    used: np.ndarray
    swaps: np.ndarray
    loo_reproj_px: np.ndarray
    landmarks: dict[str, Any] = field(default_factory=dict, repr=False)

    def camera(self, name: str) -> Camera:
        """The view's intrinsics as a :class:`physiopose.camera.Camera` (video image size)."""
        return self.cameras[name].to_camera()

    def stats(self, joints_only: bool = True) -> dict[str, Any]:
        """Noise figures of the reference.

        Returns:
            dict with ``median_reproj_px`` / ``mean_reproj_px`` (per view, used observations; 12 joints if
            ``joints_only``), ``median_loo_reproj_px`` (per view), ``swaps`` (per view: frames with upper / lower
            swap), ``outliers`` (per view: dropped observations), and ``bones`` ``{bone: (mean_m, std_m)}`` of
            ``world_all`` over frames.
        """
        sel = JOINTS if joints_only else np.arange(N_LANDMARKS)
        out: dict[str, Any] = {
            "median_reproj_px": {},
            "mean_reproj_px": {},
            "median_loo_reproj_px": {},
            "swaps": {},
            "outliers": {},
        }
        for v, n in enumerate(self.names):
            e = self.reproj_px[v][:, sel]
            u = self.used[v][:, sel]
            out["median_reproj_px"][n] = float(np.median(e[u])) if u.any() else float("nan")
            out["mean_reproj_px"][n] = float(np.mean(e[u])) if u.any() else float("nan")
            el = self.loo_reproj_px[v][:, sel]
            out["median_loo_reproj_px"][n] = float(np.nanmedian(el)) if np.isfinite(el).any() else float("nan")
            out["swaps"][n] = {"upper": int(self.swaps[v, :, 0].sum()), "lower": int(self.swaps[v, :, 1].sum())}
            out["outliers"][n] = int((~u & np.isfinite(e)).sum())
        out["bones"] = bone_length_stats(self.world_all)
        return out

    def save(self, path: str | Path) -> None:
        """Write a compressed ``.npz`` (see :meth:`load`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray | np.generic] = {
            "names": np.array(self.names),
            "time_s": self.time_s.astype(np.float64),
            "fps": np.float64(self.fps),
            "world_all": self.world_all.astype(np.float32),
        }
        bones = bone_length_stats(self.world_all)
        arrays["bone_names"] = np.array(list(bones))
        arrays["bone_mean_m"] = np.array([m for m, _ in bones.values()])
        arrays["bone_std_m"] = np.array([s for _, s in bones.values()])
        for v, n in enumerate(self.names):
            cam = self.cameras[n]
            arrays[f"loo_{n}"] = self.loo[n].astype(np.float32)
            arrays[f"reproj_px_{n}"] = self.reproj_px[v].astype(np.float32)
            arrays[f"loo_reproj_px_{n}"] = self.loo_reproj_px[v].astype(np.float32)
            arrays[f"used_{n}"] = self.used[v]
            arrays[f"swaps_{n}"] = self.swaps[v]
            arrays[f"K_{n}"] = cam.K
            arrays[f"dist_{n}"] = cam.dist
            arrays[f"R_{n}"] = cam.R
            arrays[f"t_{n}"] = cam.t
            arrays[f"width_{n}"] = np.int64(cam.width)
            arrays[f"height_{n}"] = np.int64(cam.height)
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> MultiviewReference:
        """Read a file written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"reference file not found: {path}")
        with np.load(path, allow_pickle=False) as z:
            if "names" not in z.files or "world_all" not in z.files:
                raise ValueError(f"{path} is not a multi-view reference file")
            names = [str(n) for n in z["names"]]
            cameras = {
                n: CalibratedCamera(
                    n,
                    z[f"K_{n}"],
                    z[f"dist_{n}"],
                    z[f"R_{n}"],
                    z[f"t_{n}"],
                    int(z[f"width_{n}"]),
                    int(z[f"height_{n}"]),
                )
                for n in names
            }
            return cls(
                names=names,
                cameras=cameras,
                time_s=z["time_s"].astype(float),
                fps=float(z["fps"]),
                world_all=z["world_all"].astype(float),
                loo={n: z[f"loo_{n}"].astype(float) for n in names},
                reproj_px=np.stack([z[f"reproj_px_{n}"] for n in names]).astype(float),
                used=np.stack([z[f"used_{n}"] for n in names]),
                swaps=np.stack([z[f"swaps_{n}"] for n in names]),
                loo_reproj_px=np.stack([z[f"loo_reproj_px_{n}"] for n in names]).astype(float),
            )


def _find_calibration(recording_dir: Path) -> dict[str, CalibratedCamera]:
    qca = sorted(recording_dir.glob("*.qca.txt"))
    if qca:
        return read_qualisys_calibration(qca[0])
    toml = sorted(recording_dir.glob("*.toml"))
    if toml:
        return read_toml_calibration(toml[0])
    raise FileNotFoundError(f"no calibration (*.qca.txt or *.toml) in {recording_dir}")


def build_reference(
    recording_dir: str | Path,
    landmarks_dir: str | Path | None = None,
    calibration: str | Path | Mapping[str, CalibratedCamera] | None = None,
    *,
    extract_missing: bool = True,
    **triangulate_kwargs: Any,
) -> MultiviewReference:
    """Triangulate BlazePose landmarks of a synchronized, calibrated multi-view recording.

    Args:
        recording_dir: directory with ``<camera name>.mp4`` videos and a calibration file.
        landmarks_dir: directory with ``<camera name>.npz`` BlazePose files (see
            :meth:`physiopose.capture.CaptureResult.save_npz`); default ``data/landmarks/<recording name>`` of the
            repository. Missing files are extracted from the videos if ``extract_missing`` (not saved).
        calibration: calibration file or ``{name: CalibratedCamera}``; default: the ``*.qca.txt`` / ``*.toml``
            found in ``recording_dir``.
        triangulate_kwargs: passed to :func:`triangulate` (e.g. ``outlier_factor``).

    Returns:
        :class:`MultiviewReference`: all-view lab-frame triangulation, leave-one-out references in each camera's
        frame, reprojection errors and detected swaps.

    Notes:
        BlazePose's normalized ``x`` is a fraction of the *video* width. Videos narrower than the calibrated
        window (Pose2Sim cam01/02: 1080 vs 1088 px) are taken as cropped at the right edge: pixel coordinates and
        K are kept (this gave lower reprojection errors than a centred crop or a rescale).
    """
    from physiopose.capture import CaptureResult, extract_landmarks

    recording_dir = Path(recording_dir)
    if not recording_dir.is_dir():
        raise FileNotFoundError(f"recording directory not found: {recording_dir}")
    if calibration is None:
        calib = _find_calibration(recording_dir)
    elif isinstance(calibration, Mapping):
        calib = dict(calibration)
    else:
        cpath = Path(calibration)
        calib = read_toml_calibration(cpath) if cpath.suffix == ".toml" else read_qualisys_calibration(cpath)
    lm_dir = Path(landmarks_dir) if landmarks_dir is not None else DEFAULT_LANDMARKS_ROOT / recording_dir.name

    names = [n for n in calib if (lm_dir / f"{n}.npz").is_file() or (recording_dir / f"{n}.mp4").is_file()]
    if len(names) < 2:
        raise ValueError(f"need at least two views with landmarks or videos in {recording_dir}, found {names}")
    captures: dict[str, CaptureResult] = {}
    for n in names:
        f = lm_dir / f"{n}.npz"
        if f.is_file():
            captures[n] = CaptureResult.load_npz(f)
        elif extract_missing:
            captures[n] = extract_landmarks(recording_dir / f"{n}.mp4")
        else:
            raise FileNotFoundError(f"landmark file missing: {f}")
    fps = {round(c.fps, 3) for c in captures.values()}
    if len(fps) != 1:
        raise ValueError(f"views have different frame rates {sorted(fps)}: not synchronized")
    T = min(c.n_frames for c in captures.values())
    cams = [calib[n].with_image_size(captures[n].width, captures[n].height) for n in names]
    pix = np.stack(
        [captures[n].normalized[:T, :, :2] * np.array([captures[n].width, captures[n].height]) for n in names]
    )
    vis = np.stack([captures[n].visibility[:T] for n in names])

    tri = triangulate(pix, vis, cams, **triangulate_kwargs)
    V = len(names)
    loo: dict[str, np.ndarray] = {}
    loo_reproj = np.full((V, T, N_LANDMARKS), np.nan)
    kw = dict(triangulate_kwargs)
    kw["resolve_swaps"] = False  # the others' labels were fixed with all views (majority defines left/right)
    for k, n in enumerate(names):
        others = [v for v in range(V) if v != k]
        sub = triangulate(tri.points2d[others], tri.visibility[others], [cams[v] for v in others], **kw)
        loo[n] = cams[k].world_to_camera(sub.points)
        loo_reproj[k] = np.linalg.norm(cams[k].project(sub.points) - tri.points2d[k], axis=-1)
    return MultiviewReference(
        names=names,
        cameras={n: c for n, c in zip(names, cams, strict=True)},
        time_s=captures[names[0]].time_s[:T].copy(),
        fps=float(captures[names[0]].fps),
        world_all=tri.points,
        loo=loo,
        reproj_px=tri.reproj_px,
        used=tri.used,
        swaps=tri.swaps,
        loo_reproj_px=loo_reproj,
        landmarks=captures,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m physiopose.multiview RECORDING_DIR [OUT.npz]``: build, summarise and save a reference."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Build a multi-view BlazePose reference (see build_reference).")
    ap.add_argument("recording_dir", type=Path)
    ap.add_argument(
        "out",
        type=Path,
        nargs="?",
        default=None,
        help="output .npz (default data/reference/<recording>/reference.npz in the repository)",
    )
    ap.add_argument("--landmarks", type=Path, default=None, help="directory of <cam>.npz landmark files")
    args = ap.parse_args(argv)
    ref = build_reference(args.recording_dir, args.landmarks)
    out = args.out or _REPO_ROOT / "data" / "reference" / args.recording_dir.name / "reference.npz"
    ref.save(out)
    stats = ref.stats()
    for n in ref.names:
        w = ref.landmarks[n].world[: len(ref.time_s)]
        stats.setdefault("blazepose_world_mpjpe_mm", {})[n] = {
            "3d": mpjpe(w, ref.loo[n]) * 1000,
            "xy": mpjpe(w, ref.loo[n], plane="xy") * 1000,
        }
    print(json.dumps(stats, indent=1, default=lambda x: round(float(x), 4)))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
