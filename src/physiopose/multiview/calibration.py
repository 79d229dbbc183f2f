"""Calibrated cameras and their calibration files (Qualisys ``.qca.txt``, OpenCV/Pose2Sim ``.toml``).

Conventions
-----------
* Pixel coordinates ``(u, v)``: origin at the top-left pixel corner of the image, u right, v down.
* ``R``, ``t`` map **world → camera**: ``X_cam = R @ X_world + t``; the camera frame has x right, y down and z
  forward (OpenCV), the same axes as BlazePose's world landmarks and :class:`physiopose.engine.camera.Camera`.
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

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.camera import Camera
from physiopose.io import camera_tables, read_toml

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
        """The intrinsics as a :class:`physiopose.engine.camera.Camera` (distortion is not modelled there)."""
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


def read_calibration(path: str | Path) -> dict[str, CalibratedCamera]:
    """A ``.toml`` (OpenCV/Pose2Sim, :func:`read_toml_calibration`) or Qualisys ``.qca.txt`` calibration
    (:func:`read_qualisys_calibration`), by suffix."""
    p = Path(path)
    return read_toml_calibration(p) if p.suffix.lower() == ".toml" else read_qualisys_calibration(p)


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
