"""The leave-one-out 3D reference of a calibrated multi-view recording, built from BlazePose 2D landmarks."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from physiopose.engine.camera import Camera
from physiopose.engine.skeleton import JOINTS, N_LANDMARKS
from physiopose.evaluation.accuracy import bone_length_stats
from physiopose.io._common import open_npz
from physiopose.multiview.calibration import CalibratedCamera, read_calibration
from physiopose.multiview.triangulation import triangulate


# ---------------------------------------------------------------------------------------------------------------
# multi-view reference
# ---------------------------------------------------------------------------------------------------------------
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
        landmarks: view name → the BlazePose :class:`physiopose.io.LandmarkSequence` used (not saved).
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
        """The view's intrinsics as a :class:`physiopose.engine.camera.Camera` (video image size)."""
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
        np.savez_compressed(path, **cast(dict[str, Any], arrays))  # NumPy 2's stubs: **kwds vs allow_pickle

    @classmethod
    def load(cls, path: str | Path) -> MultiviewReference:
        """Read a file written by :meth:`save`."""
        with open_npz(path, ("names", "world_all"), "reference file", "multi-view reference file") as z:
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


def find_calibration(recording_dir: str | Path) -> dict[str, CalibratedCamera]:
    """The calibration of a recording folder: its first ``*.qca.txt``, else its first ``*.toml``."""
    recording_dir = Path(recording_dir)
    for pattern in ("*.qca.txt", "*.toml"):
        found = sorted(recording_dir.glob(pattern))
        if found:
            return read_calibration(found[0])
    raise FileNotFoundError(f"no calibration (*.qca.txt or *.toml) in {recording_dir}")


def _load_views(
    names: Sequence[str], recording_dir: Path, landmarks_dir: Path | None, extract_missing: bool
) -> dict[str, Any]:
    """``{view: LandmarkSequence}`` from ``<landmarks_dir>/<view>.npz``, else BlazePose on the view's video."""
    from physiopose.capture import extract_landmarks
    from physiopose.io import LandmarkSequence

    captures: dict[str, Any] = {}
    for n in names:
        f = None if landmarks_dir is None else landmarks_dir / f"{n}.npz"
        if f is not None and f.is_file():
            captures[n] = LandmarkSequence.load_npz(f)
        elif extract_missing:
            captures[n] = extract_landmarks(recording_dir / f"{n}.mp4")
        elif f is None:
            raise ValueError(
                "build_reference: no landmarks_dir given and extract_missing=False: pass the folder of the "
                "<view>.npz landmark files (data/landmarks/<recording> in a source checkout)"
            )
        else:
            raise FileNotFoundError(f"landmark file missing: {f}")
    return captures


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
            :meth:`physiopose.io.LandmarkSequence.save_npz`); None: none (nothing is looked up in the source
            tree, so this works the same from an installed package). Missing files are extracted from the videos
            if ``extract_missing`` (not saved); otherwise a missing file (or no ``landmarks_dir``) is an error.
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
    recording_dir = Path(recording_dir)
    if not recording_dir.is_dir():
        raise FileNotFoundError(f"recording directory not found: {recording_dir}")
    if calibration is None:
        calib = find_calibration(recording_dir)
    elif isinstance(calibration, Mapping):
        calib = dict(calibration)
    else:
        calib = read_calibration(calibration)
    lm_dir = None if landmarks_dir is None else Path(landmarks_dir)

    names = [
        n
        for n in calib
        if (lm_dir is not None and (lm_dir / f"{n}.npz").is_file()) or (recording_dir / f"{n}.mp4").is_file()
    ]
    if len(names) < 2:
        raise ValueError(f"need at least two views with landmarks or videos in {recording_dir}, found {names}")
    captures = _load_views(names, recording_dir, lm_dir, extract_missing)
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
