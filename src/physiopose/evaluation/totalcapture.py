"""TotalCapture with BlazePose landmarks (the layout of the public BlazeWild/Blaze2Cap repository).

The user's local copy, ``DIR``, holds::

    DIR/blazeposeall/<S>/<seq>/blaze_<S>_<seq>_cam<k>.npy        (T, 33, 10) float: BlazePose heavy, Tasks API
    DIR/totalcapture_dataset/positions/<S>/<seq>/gt_skel_gbl_pos.txt   Vicon joint positions, inches, lab frame
    DIR/totalcapture_dataset/calibration_params.json             per camera fx, fy, cx, cy, R, t (metres)

Channels of the landmark arrays: 0–2 world x, y, z (metres, hip-centred, MediaPipe axes: y down), 3 visibility,
4 tracking flag, 5–7 normalized x, y, z, 8 visibility, 9 copy of 4. All-zero rows mean "no person".

The ground truth: a header line of joint names, then one line per frame with x y z per joint (inches). The
camera frame of camera k is ``p_cam = R_k · p_lab + t_k`` (t in metres), images 1920 × 1080, 60 frames/s.
TotalCapture's ``LeftArm`` / ``LeftForeArm`` / ``LeftHand`` are the shoulder / elbow / wrist joint centres,
``LeftUpLeg`` / ``LeftLeg`` / ``LeftFoot`` hip / knee / ankle (:data:`JOINT_MAP`), the person's own left (BlazePose's
odd indices).

Two things do not come with the files and are estimated per camera-sequence (:func:`align`):

* **Lag.** BlazePose's frames lag the ground truth by a few frames (``blaze[t] ≈ gt[t − lag]``). The lag is the
  one in ``0…max_lag`` whose ground truth, projected with the calibration, lies closest (median pixel distance
  over the 12 joints and all frames) to BlazePose's raw 2D landmarks; every method is then scored with that lag.
* **Calibration fit.** The median reprojection distance at that lag is reported; a camera-sequence whose
  calibration does not fit its landmarks (above ``max_reprojection_px``, 40 px by default) is reported as
  rejected and not scored.
* **Frames off the subject.** A frame whose BlazePose joints lie, at their median, farther from the projected
  ground truth than the subject's own 2D size (the diagonal of its joints' bounding box, :func:`off_subject_frames`)
  shows something else than the subject: BlazePose has locked onto another object or the video is out of step with
  the motion capture (S1's freestyle1/cam5 from frame ~1400 on: its landmarks 2–4 body sizes away and nearly
  still while the subject walks). Such frames are counted and not scored, for every method alike; the refinement
  still runs on them, as it would live. On S1 the worst frame that is on the subject is at 0.51 of its size.

TotalCapture is licensed for research use without redistribution: physiopose reads a local copy and ships none
of it (the tests use a synthetic folder in the same layout).

The evaluation route built on this module is :func:`physiopose.evaluation.procedures.evaluate_totalcapture`
(``physiopose evaluate --totalcapture DIR``; ``docs/EVALUATION.md``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physiopose.engine.camera import Camera
from physiopose.engine.skeleton import (
    JOINTS,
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

INCH_M = 0.0254
FPS = 60.0
IMAGE_SIZE = (1920, 1080)
MAX_LAG = 10
MAX_REPROJECTION_PX = 40.0
MAX_OFF_SUBJECT = 1.0
"""A frame is off the subject when its median joint distance exceeds this many times the subject's 2D size."""

JOINT_MAP: dict[int, str] = {
    L_SHOULDER: "LeftArm",
    R_SHOULDER: "RightArm",
    L_ELBOW: "LeftForeArm",
    R_ELBOW: "RightForeArm",
    L_WRIST: "LeftHand",
    R_WRIST: "RightHand",
    L_HIP: "LeftUpLeg",
    R_HIP: "RightUpLeg",
    L_KNEE: "LeftLeg",
    R_KNEE: "RightLeg",
    L_ANKLE: "LeftFoot",
    R_ANKLE: "RightFoot",
}
"""BlazePose landmark index → TotalCapture joint name (the twelve modelled joints)."""

_LANDMARK_FILE = re.compile(r"^blaze_(?P<subject>[^_]+)_(?P<seq>.+)_cam(?P<cam>\d+)\.npy$")


@dataclass(frozen=True)
class CalibratedCamera:
    """One TotalCapture camera: intrinsics and the lab → camera transform ``p_cam = R · p_lab + t`` (metres)."""

    camera: Camera
    R: np.ndarray
    t: np.ndarray

    def to_camera_frame(self, points_lab: np.ndarray) -> np.ndarray:
        """``(..., 3)`` lab-frame metres → camera frame."""
        return np.asarray(points_lab, dtype=float) @ self.R.T + self.t


@dataclass
class CameraSequence:
    """One camera's view of one take: BlazePose's landmarks and the ground truth on BlazePose's frames."""

    subject: str
    sequence: str
    camera_id: int
    normalized: np.ndarray
    """(T, 33, 3) image fractions (NaN rows: no person)."""
    world: np.ndarray
    """(T, 33, 3) metres."""
    visibility: np.ndarray
    """(T, 33)."""
    reference: np.ndarray
    """(T, 33, 3) metres, camera frame; the 12 joints of :data:`JOINT_MAP`, NaN elsewhere and where the ground
    truth has no frame (after the lag)."""
    calibration: CalibratedCamera
    lag: int
    """Frames by which BlazePose lags the ground truth: ``reference[t] = gt[t − lag]``."""
    reprojection_px: float
    """Median distance (pixels) between the projected ground truth and BlazePose's 2D at that lag."""
    lag_errors_px: dict[int, float]
    """The same median for every lag tried."""
    off_subject: np.ndarray
    """(T,) frames whose landmarks are not on the subject (:func:`off_subject_frames`)."""

    def scored_reference(self) -> np.ndarray:
        """``reference`` with the frames off the subject NaN (not scored)."""
        ref = self.reference.copy()
        ref[self.off_subject] = np.nan
        return ref

    @property
    def name(self) -> str:
        return f"{self.subject}/{self.sequence}/cam{self.camera_id}"


# ---------------------------------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------------------------------
def read_positions(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """A ``gt_skel_gbl_pos.txt``: ``((T, J, 3) metres in the lab frame, J joint names)``."""
    p = Path(path)
    with p.open(encoding="utf-8") as fh:
        names = fh.readline().split()
        if not names:
            raise ValueError(f"{p}: empty file (expected a header line of joint names)")
        data = np.loadtxt(fh, dtype=float, ndmin=2)
    if data.size == 0:
        raise ValueError(f"{p}: no frames after the header")
    if data.shape[1] != 3 * len(names):
        raise ValueError(f"{p}: {data.shape[1]} values per line for {len(names)} joints (expected {3 * len(names)})")
    return data.reshape(len(data), len(names), 3) * INCH_M, names


def read_calibration(path: str | Path) -> dict[int, CalibratedCamera]:
    """``calibration_params.json`` → ``{camera id: CalibratedCamera}`` (images 1920 × 1080)."""
    p = Path(path)
    doc = json.loads(p.read_text(encoding="utf-8"))
    cams = doc.get("cameras") if isinstance(doc, dict) else None
    if not isinstance(cams, list) or not cams:
        raise ValueError(f"{p}: expected a JSON object with a non-empty 'cameras' list")
    out: dict[int, CalibratedCamera] = {}
    for c in cams:
        try:
            k = c["intrinsics"]
            bounds = c.get("image_bounds", {})
            width = int(round(bounds.get("max_col", IMAGE_SIZE[0] - 1) + 1))
            height = int(round(bounds.get("max_row", IMAGE_SIZE[1] - 1) + 1))
            cam = Camera(float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]), width, height)
            R = np.asarray(c["rotation_matrix"], dtype=float)
            t = np.asarray(c["translation_vector"], dtype=float).reshape(3)
            cid = int(c["camera_id"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"{p}: camera entry {c.get('camera_id', '?') if isinstance(c, dict) else c!r} is "
                f"incomplete or malformed ({exc})"
            ) from exc
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
            raise ValueError(f"{p}: camera {cid}: rotation_matrix is not a 3×3 rotation")
        out[cid] = CalibratedCamera(cam, R, t)
    return out


def read_landmarks(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``blaze_*.npy`` → ``(normalized (T,33,3), world (T,33,3), visibility (T,33))``; no-person rows are NaN."""
    p = Path(path)
    try:
        a = np.load(p, allow_pickle=False)
    except ValueError as exc:  # e.g. a Git LFS / annex pointer instead of the array
        raise ValueError(f"{p}: not a NumPy array file ({exc}); is it a Git LFS pointer?") from exc
    if a.ndim != 3 or a.shape[1:] != (N_LANDMARKS, 10):
        raise ValueError(f"{p}: expected shape (T, 33, 10), got {a.shape}")
    a = a.astype(float)
    empty = ~np.any(a != 0, axis=(1, 2)) | ~np.all(np.isfinite(a), axis=(1, 2))
    world = a[..., 0:3].copy()
    normalized = a[..., 5:8].copy()
    visibility = np.clip(a[..., 8], 0.0, 1.0)
    world[empty] = np.nan
    normalized[empty] = np.nan
    visibility[empty] = np.nan
    return normalized, world, visibility


def find_sequences(
    root: str | Path,
    subjects: Sequence[str] = ("S1",),
    sequences: Sequence[str] | None = None,
    cameras: Sequence[int] | None = None,
) -> list[tuple[str, str, int, Path, Path]]:
    """Camera-sequences present in ``root``: ``[(subject, sequence, camera, landmark file, ground-truth file)]``.

    Only files that exist and are not empty placeholders are listed; a landmark file without a ground-truth file
    is skipped. Sorted by subject, sequence, camera.
    """
    r = Path(root)
    if not (r / "blazeposeall").is_dir() or not (r / "totalcapture_dataset").is_dir():
        raise FileNotFoundError(
            f"{r}: expected the folders blazeposeall/ and totalcapture_dataset/ (the layout of "
            "the BlazeWild/Blaze2Cap repository)"
        )
    out = []
    for subject in subjects:
        sdir = r / "blazeposeall" / subject
        if not sdir.is_dir():
            raise FileNotFoundError(f"{sdir}: subject {subject!r} not found")
        for f in sorted(sdir.glob("*/blaze_*_cam*.npy")):
            m = _LANDMARK_FILE.match(f.name)
            if m is None or m["subject"] != subject or f.stat().st_size == 0:
                continue
            seq, cam = m["seq"], int(m["cam"])
            if sequences is not None and seq not in sequences:
                continue
            if cameras is not None and cam not in cameras:
                continue
            gt = r / "totalcapture_dataset" / "positions" / subject / seq / "gt_skel_gbl_pos.txt"
            if gt.is_file() and gt.stat().st_size > 0:
                out.append((subject, seq, cam, f, gt))
    out.sort(key=lambda x: (x[0], x[1], x[2]))
    return out


# ---------------------------------------------------------------------------------------------------------------
# alignment
# ---------------------------------------------------------------------------------------------------------------
def shifted(gt: np.ndarray, lag: int, n_frames: int) -> np.ndarray:
    """``out[t] = gt[t − lag]`` for ``t < n_frames`` (NaN where the ground truth has no such frame)."""
    out = np.full((n_frames,) + gt.shape[1:], np.nan)
    src = np.arange(n_frames) - lag
    ok = (src >= 0) & (src < len(gt))
    out[ok] = gt[src[ok]]
    return out


def reprojection_errors(reference_cam: np.ndarray, normalized: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixel distance between camera-frame joints ``(T, 33, 3)`` projected by ``camera`` and ``normalized``
    landmarks ``(T, 33, 2|3)``, on the twelve joints: ``(T, 12)`` (NaN where either is missing)."""
    ref = reference_cam[:, JOINTS]
    with np.errstate(invalid="ignore", divide="ignore"):
        proj = camera.project(ref)
        d = (proj - normalized[:, JOINTS, :2]) * np.array([camera.width, camera.height])
        return np.sqrt((d**2).sum(-1))


def off_subject_frames(
    reference_cam: np.ndarray, normalized: np.ndarray, camera: Camera, max_ratio: float = MAX_OFF_SUBJECT
) -> np.ndarray:
    """``(T,)`` True where BlazePose's landmarks are not on the subject: the median over the twelve joints of the
    pixel distance between the projected ground truth ``reference_cam`` ``(T, 33, 3)`` and ``normalized``
    ``(T, 33, 2|3)`` exceeds ``max_ratio`` × the diagonal of the projected ground truth's bounding box (its 2D size).
    Frames without the ground truth or the landmarks are False (they are not scored anyway)."""
    d = reprojection_errors(reference_cam, normalized, camera)
    with np.errstate(invalid="ignore", divide="ignore"):
        px = camera.project(reference_cam[:, JOINTS]) * np.array([camera.width, camera.height])
    out = np.zeros(len(d), dtype=bool)
    ok = np.isfinite(d).any(axis=1) & np.isfinite(px).all(axis=(1, 2))
    if ok.any():
        med = np.nanmedian(d[ok], axis=1)
        size = np.hypot(*(px[ok].max(axis=1) - px[ok].min(axis=1)).T)
        out[ok] = med > max_ratio * size
    return out


def align(
    gt_lab: np.ndarray,
    names: Sequence[str],
    normalized: np.ndarray,
    calibration: CalibratedCamera,
    max_lag: int = MAX_LAG,
) -> tuple[np.ndarray, int, dict[int, float]]:
    """Ground truth on BlazePose's frames, in the camera frame.

    Args:
        gt_lab: ``(T_gt, J, 3)`` lab-frame metres; names: the J joint names.
        normalized: ``(T, 33, 2|3)`` BlazePose's raw normalized landmarks.
        calibration: the camera.
        max_lag: lags ``0…max_lag`` are tried.

    Returns:
        ``(reference (T, 33, 3), lag, {lag: median reprojection px})``.
    """
    missing = [n for n in JOINT_MAP.values() if n not in names]
    if missing:
        raise ValueError(f"ground truth lacks the joints {missing}")
    idx = [list(names).index(JOINT_MAP[j]) for j in JOINTS]
    gt33 = np.full((len(gt_lab), N_LANDMARKS, 3), np.nan)
    gt33[:, JOINTS] = calibration.to_camera_frame(gt_lab[:, idx])
    T = len(normalized)
    errors: dict[int, float] = {}
    for lag in range(max_lag + 1):
        e = reprojection_errors(shifted(gt33, lag, T), normalized, calibration.camera)
        errors[lag] = float(np.nanmedian(e)) if np.isfinite(e).any() else float("inf")
    best = min(errors, key=lambda k: errors[k])
    return shifted(gt33, best, T), best, errors


def load_camera_sequence(
    landmark_file: str | Path,
    gt_file: str | Path,
    calibration: CalibratedCamera,
    subject: str,
    sequence: str,
    camera_id: int,
    max_lag: int = MAX_LAG,
) -> CameraSequence:
    """Read one camera-sequence, align its ground truth (:func:`align`) and find its frames off the subject
    (:func:`off_subject_frames`)."""
    normalized, world, visibility = read_landmarks(landmark_file)
    gt, names = read_positions(gt_file)
    ref, lag, errs = align(gt, names, normalized, calibration, max_lag)
    off = off_subject_frames(ref, normalized, calibration.camera)
    return CameraSequence(
        subject, sequence, camera_id, normalized, world, visibility, ref, calibration, lag, errs[lag], errs, off
    )
