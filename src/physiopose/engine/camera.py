"""Pinhole camera model and lines of sight.

A BlazePose *normalized* landmark ``(x, y)`` is a fraction of the image width and height (top-left ``(0, 0)``,
bottom-right ``(1, 1)``). With intrinsics ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels its line of
sight, in the camera frame (x right, y down, z forward, origin at the camera centre), is

    u = x · width,  v = y · height,   r = ((u − cx) / fx, (v − cy) / fy, 1),   ray = r / ‖r‖.

Using ``x · width`` and ``y · height`` separately is what takes the image aspect ratio into account: normalized
coordinates are *not* isotropic for non-square images.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

DEFAULT_LONG_SIDE_FOV_DEG = 65.0
"""Field of view across the image's *longer* side assumed when the camera is unknown.

65° covers typical laptop webcams (60–70° horizontal) and phones' main cameras filming 16:9 video (about 66–70°
across the long side for a 26 mm-equivalent lens). It is the default of :meth:`Camera.from_fov` for portrait and
landscape videos alike; an error of ±10° here mostly rescales depth, which the solver's gauge absorbs.
"""


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels for an image of ``width`` × ``height`` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"Camera.{name} must be finite, got {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"Camera image size must be positive, got {self.width}x{self.height}")
        # finite but absurd intrinsics (fx = 1e-300, cx = 1e308) overflow the lines of sight and made the engine
        # divide by zero; a focal length of 1e-3 image sizes is a field of view of 179.9°
        size = max(int(self.width), int(self.height))
        if min(self.fx, self.fy) < 1e-3 * size or max(abs(self.cx), abs(self.cy)) > 1e3 * size:
            raise ValueError(
                f"Camera intrinsics out of range for a {self.width}x{self.height} image: focal lengths must be at "
                f"least {1e-3 * size:g} px and the principal point within {1e3 * size:g} px of the origin, got "
                f"fx={self.fx:g}, fy={self.fy:g}, cx={self.cx:g}, cy={self.cy:g}"
            )

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> Camera:
        """Camera from a 3×3 intrinsic matrix ``K`` (pixels) and the image size it belongs to."""
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise ValueError(f"intrinsic matrix K must be 3x3, got shape {K.shape}")
        if abs(K[0, 1]) > 1e-6 * abs(K[0, 0]) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
            raise ValueError("intrinsic matrix K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float | None = None) -> Camera:
        """Camera with square pixels, the principal point at the image centre and a horizontal field of view.

        Args:
            width, height: image size in pixels.
            hfov_deg: field of view across the image width, in degrees. ``None`` assumes
                :data:`DEFAULT_LONG_SIDE_FOV_DEG` across the longer image side.
        """
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        if hfov_deg is None:
            f = 0.5 * max(width, height) / math.tan(math.radians(DEFAULT_LONG_SIDE_FOV_DEG) / 2)
        else:
            if not (0.0 < hfov_deg < 180.0):
                raise ValueError(f"hfov_deg must be in (0, 180) degrees, got {hfov_deg}")
            f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(f, f, width / 2.0, height / 2.0, int(width), int(height))

    @property
    def K(self) -> np.ndarray:
        """The 3×3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.width / self.fx))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))

    def rays(self, normalized_xy: np.ndarray) -> np.ndarray:
        """Unit lines of sight through normalized image points.

        Args:
            normalized_xy: ``(..., 2)`` (extra trailing columns such as BlazePose's z are ignored).

        Returns:
            ``(..., 3)`` unit vectors in the camera frame (z > 0).
        """
        xy = np.asarray(normalized_xy, dtype=float)[..., :2]
        r = np.empty(xy.shape[:-1] + (3,))
        r[..., 0] = (xy[..., 0] * self.width - self.cx) / self.fx
        r[..., 1] = (xy[..., 1] * self.height - self.cy) / self.fy
        r[..., 2] = 1.0
        return r / np.linalg.norm(r, axis=-1, keepdims=True)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project camera-frame points to normalized image coordinates.

        Args:
            points: ``(..., 3)`` in the camera frame, z > 0.

        Returns:
            ``(..., 2)`` normalized ``(x, y)`` (fractions of width and height).
        """
        p = np.asarray(points, dtype=float)
        u = self.fx * p[..., 0] / p[..., 2] + self.cx
        v = self.fy * p[..., 1] / p[..., 2] + self.cy
        return np.stack([u / self.width, v / self.height], axis=-1)


COMMON_ASPECTS: tuple[float, ...] = (16 / 9, 4 / 3, 1.0, 3 / 4, 9 / 16)


def estimate_aspect_ratio(normalized: np.ndarray, world: np.ndarray) -> float:
    """Estimate an image's width/height ratio from BlazePose landmarks alone.

    Under (weak) perspective a limb's image extent is its metric extent times ``f / Z`` on both axes, so
    ``Δx_n·W / Δx_W ≈ Δy_n·H / Δy_W``. The ratio is the median over frames of the least-squares slopes, snapped to
    the nearest of :data:`COMMON_ASPECTS` when within 10 %.

    Args:
        normalized: ``(T, 33, 2|3)`` normalized landmarks (rows of NaN allowed).
        world: ``(T, 33, 3)`` world landmarks.

    Returns:
        The estimated width / height.
    """
    n = np.asarray(normalized, dtype=float)[..., :2]
    w = np.asarray(world, dtype=float)
    dn = n - np.nanmean(n, axis=-2, keepdims=True)
    dw = w[..., :2] - np.nanmean(w[..., :2], axis=-2, keepdims=True)
    # per frame: scale_x = Σ dn_x dw_x / Σ dw_x², same for y; aspect = W/H = scale_y / scale_x · ... (see above)
    sx = np.nansum(dn[..., 0] * dw[..., 0], axis=-1) / np.nansum(dw[..., 0] ** 2, axis=-1)
    sy = np.nansum(dn[..., 1] * dw[..., 1], axis=-1) / np.nansum(dw[..., 1] ** 2, axis=-1)
    ok = np.isfinite(sx) & np.isfinite(sy) & (sx > 0) & (sy > 0)
    if not ok.any():
        raise ValueError("cannot estimate the image aspect ratio: no frame with a person; pass a camera")
    # Δx_n = f/(Z·W)·Δx_W and Δy_n = f/(Z·H)·Δy_W  ⇒  W/H = sy / sx
    aspect = float(np.median(sy[ok] / sx[ok]))
    nearest = min(COMMON_ASPECTS, key=lambda a: abs(np.log(a / aspect)))
    return nearest if abs(nearest / aspect - 1) < 0.10 else aspect
