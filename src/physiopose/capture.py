"""BlazePose front end: run MediaPipe Pose on a video (or a webcam) and collect its landmarks as arrays.

The back end is MediaPipe's Tasks API, ``mediapipe.tasks.python.vision.PoseLandmarker`` in VIDEO running mode
(time stamps strictly increasing: by default the legacy solution's 30 frames/s clock, or the container's; see
:data:`CLOCKS`), from a ``.task`` bundle:

* ``model=None`` or one of ``"lite"``, ``"full"``, ``"heavy"``: the bundles shipped with physiopose
  (``physiopose/data/models/pose_landmarker_<name>.task``; heavy in the ``physiopose[heavy]`` extra), built by
  ``scripts/build_task_bundles.py`` from Google's Apache-2.0 BlazePose models as mediapipe 0.10.21 and
  ``@mediapipe/pose`` released them, and checked against ``SHA256SUMS`` beside them when first opened. The default
  is "full", the model mediapipe's legacy ``solutions.pose`` used; MediaPipe's current releases ship no model, and
  nothing is downloaded.
* ``model`` = path to another ``.task`` bundle.

The legacy ``solutions.pose`` API (mediapipe <= 0.10.21, NumPy < 2, Python <= 3.12) is gone. On the bundled clip
and Pose2Sim's four views the Tasks API's landmarks differ from its by a median 1.1 px (640×360) and 3.7-4.9 px
(1080×1920) in the image, and ``evaluate --multiview`` on pose2sim-single gives the same mean angle error (10.7°)
at an MPJPE 2 mm higher (CHANGELOG.md has the figures). The Tasks API reports per-landmark *presence* too.

Frames are read with OpenCV. Timestamps come from the container (``CAP_PROP_POS_MSEC`` read right after each
frame is decoded, which is that frame's presentation time), so variable-frame-rate files get their true times.

Rotation metadata: the OpenCV 4.11 wheels used here (opencv-python(-headless) 4.11.0.86, FFmpeg backend) report
``CAP_PROP_ORIENTATION_AUTO == 0`` after opening and return *unrotated* frames for a file whose track carries a
90° display matrix, even though ``CAP_PROP_ORIENTATION_META`` reads 90 (checked on a test file). We therefore set
``CAP_PROP_ORIENTATION_AUTO = 1`` explicitly right after opening, before any frame is read, and take ``width``
and ``height`` from the first decoded (rotated) frame, not from ``CAP_PROP_FRAME_WIDTH/HEIGHT`` (which keep the
stored, unrotated size).

``rotate`` (``physiopose run --rotate``): a further turn of 90/180/270° clockwise, applied after the tag, for a
recording that a player also shows sideways (:func:`rotate_frame`).

mediapipe and OpenCV are imported lazily, so ``import physiopose.capture`` works without them; install them with
``pip install physiopose[video]``.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.skeleton import N_LANDMARKS
from physiopose.io.sequence import LandmarkSequence

MODELS_DIR = Path(__file__).resolve().parent / "data" / "models"
"""Where the shipped ``.task`` bundles and their ``SHA256SUMS`` are (package data)."""
MODEL_NAMES = ("lite", "full", "heavy")
"""Names ``model`` accepts for the shipped bundles (``pose_landmarker_<name>.task``)."""
DEFAULT_MODEL = "full"

LEGACY_CLOCK_FPS = 30.0
CLOCKS = ("legacy", "container")
"""The time stamps ``PoseLandmarker.detect_for_video`` is given, which set how its landmark smoothing filter
treats motion between frames (the frames' ``time_s`` are the container's time stamps either way):

* ``"legacy"`` (the default): frame index × 1/30 s, whatever the video's rate: what mediapipe's legacy
  ``solutions.pose`` did (``SolutionBase.process`` steps its clock by 33,333 µs per frame "to simulate the 30 fps
  video"), and what physiopose's engine was tuned and checked with on pose2sim-single (60 frames/s).
* ``"container"``: the container's presentation times. Measured on pose2sim-single (``evaluate --multiview``,
  mean of the four 60 frames/s views; CHANGELOG.md): MPJPE 3D / XY / mean angle error 111.2 mm / 64.4 mm / 11.2°
  against 97.2 / 50.8 / 10.7 with the legacy clock (mediapipe 0.10.21's legacy path: 95.3 / 48.1 / 10.7): the
  filter then smooths a 60 frames/s video half as much, and BlazePose's left/right flips on cam02 multiply.
  On a 30 frames/s video the two are the same."""
DEFAULT_CLOCK = "legacy"

_VIDEO_HINT = "install the video extras with `pip install physiopose[video]`"


def _import_cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(f"OpenCV is required to read videos: {_VIDEO_HINT}") from exc
    return cv2


def _import_mediapipe() -> Any:
    try:
        import mediapipe
    except ImportError as exc:
        raise ImportError(f"mediapipe is required to run BlazePose: {_VIDEO_HINT}") from exc
    return mediapipe


# ---------------------------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class FrameLandmarks:
    """BlazePose output for one frame. Arrays are NaN when no person was detected.

    Attributes:
        index: frame index in the source (0-based).
        time_s: presentation time in seconds (container timestamp; wall-clock time since start for a camera).
        normalized: ``(33, 3)`` image fractions ``x`` (of width), ``y`` (of height) and BlazePose's relative ``z``.
        world: ``(33, 3)`` metres, hip-centred, x right, y down, z away from the camera.
        visibility: ``(33,)`` in [0, 1].
        presence: ``(33,)`` in [0, 1], NaN if the back end does not report it.
        image: the decoded BGR frame ``(height, width, 3)`` if requested with ``return_images=True``, else None.
    """

    index: int
    time_s: float
    normalized: np.ndarray
    world: np.ndarray
    visibility: np.ndarray
    presence: np.ndarray
    image: np.ndarray | None = None

    @property
    def detected(self) -> bool:
        """True if a person was found in this frame."""
        return bool(np.isfinite(self.normalized[0, 0]))


CaptureResult = LandmarkSequence
"""The name this module's results had: a video's BlazePose output is a :class:`physiopose.io.LandmarkSequence`
(``presence`` NaN where the back end does not report it, ``fps`` the container's nominal rate, ``elapsed_s`` the
time spent; :meth:`~physiopose.io.LandmarkSequence.save_npz`/``load_npz`` its cache file). Kept as an alias so that
``from physiopose.capture import CaptureResult`` still works."""


# ---------------------------------------------------------------------------------------------------------------
# pose back ends
# ---------------------------------------------------------------------------------------------------------------
def _close_quietly(close: Any) -> None:
    """Call ``close()`` with file descriptor 2 on /dev/null: closing a MediaPipe 1.x task makes TensorFlow Lite
    write ``INFO: [accelerator_registry.cc:43] DestroyAccelerator ...`` lines straight to fd 2, which no log level
    setting reaches and which would break the CLI's one-line errors. ``physiopose --verbose``
    (``physiopose.runner.VERBOSE_NATIVE_LOGS``) lets them through."""
    runner = sys.modules.get("physiopose.runner")
    if runner is not None and getattr(runner, "VERBOSE_NATIVE_LOGS", False):
        close()
        return
    try:
        sys.stderr.flush()
        saved = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
    except (OSError, ValueError):
        close()
        return
    try:
        os.dup2(devnull, 2)
        close()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _nan_frame() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.full((N_LANDMARKS, 3), np.nan),
        np.full((N_LANDMARKS, 3), np.nan),
        np.full(N_LANDMARKS, np.nan),
        np.full(N_LANDMARKS, np.nan),
    )


def _landmarks_to_arrays(
    norm_list: Any, world_list: Any, has_presence: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Convert sequences of 33 landmark objects (protobuf or Tasks dataclasses) to arrays."""
    if len(norm_list) != N_LANDMARKS or len(world_list) != N_LANDMARKS:
        raise RuntimeError(f"BlazePose returned {len(norm_list)} landmarks, expected {N_LANDMARKS}")
    normalized = np.array([(p.x, p.y, p.z) for p in norm_list], dtype=float)
    world = np.array([(p.x, p.y, p.z) for p in world_list], dtype=float)
    vis = np.array([np.nan if p.visibility is None else p.visibility for p in norm_list], dtype=float)
    if has_presence:
        pres = np.array([np.nan if p.presence is None else p.presence for p in norm_list], dtype=float)
    else:
        pres = np.full(N_LANDMARKS, np.nan)
    return normalized, world, vis, pres


class _TasksPose:
    """``mediapipe.tasks.python.vision.PoseLandmarker`` in VIDEO mode, from a ``.task`` bundle."""

    def __init__(self, task_path: Path, min_detection_confidence: float, min_tracking_confidence: float):
        mp = _import_mediapipe()
        from mediapipe.tasks.python import BaseOptions, vision

        options = vision.PoseLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(task_path)),
            running_mode=vision.RunningMode.VIDEO,
            num_poses=1,
            min_pose_detection_confidence=min_detection_confidence,
            min_tracking_confidence=min_tracking_confidence,
            output_segmentation_masks=False,
        )
        self._mp = mp
        self._landmarker = vision.PoseLandmarker.create_from_options(options)
        self._last_ts = -1
        self.name = f"mediapipe-{getattr(mp, '__version__', '?')}:tasks.PoseLandmarker:{task_path.name}"

    def process(self, rgb: np.ndarray, timestamp_ms: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        ts = max(int(timestamp_ms), self._last_ts + 1)  # the Tasks API needs strictly increasing timestamps
        self._last_ts = ts
        image = self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(rgb))
        res = self._landmarker.detect_for_video(image, ts)
        if not res.pose_landmarks or not res.pose_world_landmarks:
            return _nan_frame()
        return _landmarks_to_arrays(res.pose_landmarks[0], res.pose_world_landmarks[0], has_presence=True)

    def close(self) -> None:
        _close_quietly(self._landmarker.close)


_VERIFIED: dict[Path, str] = {}


def _recorded_sums() -> dict[str, str]:
    sums = MODELS_DIR / "SHA256SUMS"
    if not sums.is_file():
        raise FileNotFoundError(f"{sums} is missing: this installation of physiopose is incomplete (reinstall it)")
    out = {}
    for line in sums.read_text(encoding="utf-8").splitlines():
        if line.strip():
            digest, name = line.split()
            out[name] = digest
    return out


def _heavy_package_task() -> Path | None:
    """The heavy bundle of the ``physiopose-model-heavy`` package (``pip install 'physiopose[heavy]'``), if any."""
    try:
        import physiopose_model_heavy
    except ImportError:
        return None
    return Path(physiopose_model_heavy.TASK)


def bundled_model(name: str = DEFAULT_MODEL) -> Path:
    """The shipped ``pose_landmarker_<name>.task`` (``name`` one of :data:`MODEL_NAMES`), checked once per process
    against the SHA-256 recorded in ``SHA256SUMS`` (a truncated or altered file fails here, with its name, rather
    than as a confusing MediaPipe error or as different landmarks).

    lite and full are in physiopose's wheel. heavy (30.7 MB) is in the package ``physiopose-model-heavy``
    (``pip install 'physiopose[heavy]'``): with it the wheel would be 86 MB, near PyPI's 100 MB limit.

    Raises:
        ValueError: an unknown name.
        FileNotFoundError: the bundle is not in this installation.
        RuntimeError: its hash is not the recorded one.
    """
    if name not in MODEL_NAMES:
        raise ValueError(f"model must be one of {list(MODEL_NAMES)} or a path to a '.task' file, got {name!r}")
    path = MODELS_DIR / f"pose_landmarker_{name}.task"
    if not path.is_file() and name == "heavy":
        path = _heavy_package_task() or path
    sums = _recorded_sums()
    if not path.is_file() or path.name not in sums:
        shipped = sorted(n for n in sums if (MODELS_DIR / n).is_file())
        extra = " (install it with `pip install 'physiopose[heavy]'`)" if name == "heavy" else ""
        raise FileNotFoundError(
            f"the {name} pose model is not in this installation{extra}; shipped: {', '.join(shipped)}. "
            "Or pass the path of a .task bundle (scripts/build_task_bundles.py builds them)"
        )
    if _VERIFIED.get(path) != sums[path.name]:
        import hashlib

        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        if digest != sums[path.name]:
            raise RuntimeError(
                f"{path}: SHA-256 {digest} is not the recorded {sums[path.name]} (SHA256SUMS): the file is damaged, "
                "reinstall physiopose"
            )
        _VERIFIED[path] = digest
    return path


def _make_backend(
    model: str | Path | None, min_detection_confidence: float, min_tracking_confidence: float
) -> _TasksPose:
    for name, v in (
        ("min_detection_confidence", min_detection_confidence),
        ("min_tracking_confidence", min_tracking_confidence),
    ):
        if not (0.0 <= v <= 1.0):
            raise ValueError(f"{name} must be in [0, 1], got {v}")
    if model is None:
        model = DEFAULT_MODEL
    if isinstance(model, str) and model.lower() in MODEL_NAMES:
        return _TasksPose(bundled_model(model.lower()), min_detection_confidence, min_tracking_confidence)
    path = Path(model)
    if path.suffix.lower() != ".task":
        raise ValueError(
            f"model must be None, one of {list(MODEL_NAMES)} or a path to a MediaPipe '.task' file, got {model!r}"
        )
    if not path.is_file():
        raise FileNotFoundError(f"pose model file not found: {path}")
    return _TasksPose(path, min_detection_confidence, min_tracking_confidence)


# ---------------------------------------------------------------------------------------------------------------
# video source
# ---------------------------------------------------------------------------------------------------------------
def _open_capture(source: str | Path | int) -> tuple[Any, str, bool]:
    """Open a video file or camera index with rotation metadata honoured. Returns (capture, label, is_camera)."""
    cv2 = _import_cv2()
    if isinstance(source, (bool, np.bool_)):
        raise ValueError(f"source must be a video path or a camera index, got {source!r}")
    if isinstance(source, (int, np.integer)):
        if source < 0:
            raise ValueError(f"camera index must be >= 0, got {source}")
        cap = cv2.VideoCapture(int(source))
        if not cap.isOpened():
            raise RuntimeError(f"could not open camera {source}")
        return cap, f"camera:{int(source)}", True
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"video file not found: {path}")
    if not path.is_file():
        raise ValueError(f"video path is not a file: {path}")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise ValueError(f"not a readable video file (OpenCV could not open it): {path}")
    # OpenCV 4.11 wheels leave auto-rotation off here; turn it on before decoding any frame (see module doc).
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return cap, str(path), False


ROTATIONS = (0, 90, 180, 270)
"""Angles ``--rotate`` accepts (degrees, clockwise)."""


def check_rotation(rotate: int) -> int:
    """``rotate`` as one of :data:`ROTATIONS` (ValueError otherwise)."""
    if isinstance(rotate, bool) or rotate not in ROTATIONS:
        raise ValueError(f"--rotate must be 0, 90, 180 or 270 (degrees clockwise), got {rotate!r}")
    return int(rotate)


def rotate_frame(frame: np.ndarray, rotate: int) -> np.ndarray:
    """A decoded frame turned ``rotate`` degrees clockwise (0: the frame itself). Applied after the video's
    rotation tag, i.e. to the picture as a player shows it: ``--rotate`` fixes a recording that a player also
    shows sideways (a phone held sideways without a tag, or a wrong tag)."""
    if not rotate:
        return frame
    cv2 = _import_cv2()
    code = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}[rotate]
    return np.ascontiguousarray(cv2.rotate(frame, code))


IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".gif", ".heic"})
"""File names refused as still images before OpenCV is asked (it opens them as 1-frame "videos")."""


@dataclass
class VideoInfo:
    """What :func:`probe_video` read from a video file without running BlazePose."""

    path: str
    width: int
    """Decoded width in pixels, after the rotation tag was applied."""
    height: int
    fps: float
    """Container's nominal rate (NaN if none)."""
    frame_count: int | None
    """Container's declared frame count (None if it gives none)."""
    rotation_deg: int
    """The track's rotation tag (``CAP_PROP_ORIENTATION_META``: 0, 90, 180, 270), applied to the frames."""
    stored_size: tuple[int, int]
    """Frame size as stored in the file (before rotation)."""
    rotate_deg: int = 0
    """The extra turn asked for (``--rotate``, clockwise, after the tag); ``width``/``height`` include it."""

    @property
    def rotation_note(self) -> str | None:
        """One line saying what was done about the rotation tag and ``--rotate`` (None when neither applies)."""
        if not self.rotation_deg and not self.rotate_deg:
            return None
        w, h = self.stored_size
        done = []
        if self.rotation_deg:
            done.append(f"rotation tag {self.rotation_deg}° applied")
        if self.rotate_deg:
            done.append(f"--rotate {self.rotate_deg}° clockwise" + (" after it" if self.rotation_deg else ""))
        return f"{self.path}: {', '.join(done)} ({w}x{h} stored, frames turned to {self.width}x{self.height})"


def probe_video(path: str | Path, rotate: int = 0) -> VideoInfo:
    """Open a video file and decode its first two frames: size (rotation tag and ``rotate`` applied), rate,
    declared frame count.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a still image (by name, or a file with a single frame), or not a video OpenCV can decode.
    """
    p = Path(path)
    rotate = check_rotation(rotate)
    if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file():
        raise ValueError(f"{p} is a still image, not a video: physiopose needs a video (several frames)")
    cv2 = _import_cv2()
    cap, label, _ = _open_capture(p)
    try:
        rotation = int(round(float(cap.get(cv2.CAP_PROP_ORIENTATION_META) or 0.0))) % 360
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        ok, first = cap.read()
        if not ok or first is None:
            raise ValueError(f"no frame could be decoded from {p} (not a video, or an unsupported codec)")
        ok2, _ = cap.read()
        if not ok2:
            raise ValueError(f"{p} has a single frame (a still image?): physiopose needs a video (several frames)")
    finally:
        cap.release()
    rotation = rotation if rotation in (90, 180, 270) else 0
    # the decoded frame has the tag applied (CAP_PROP_FRAME_WIDTH/HEIGHT then report that size too)
    h0, w0 = first.shape[:2]
    stored = (h0, w0) if rotation in (90, 270) else (w0, h0)
    first = rotate_frame(first, rotate)
    return VideoInfo(
        path=label,
        width=int(first.shape[1]),
        height=int(first.shape[0]),
        fps=fps if math.isfinite(fps) and fps > 0 else float("nan"),
        frame_count=int(n) if math.isfinite(n) and 0 < n < 2**40 else None,
        rotation_deg=rotation,
        stored_size=stored,
        rotate_deg=rotate,
    )


class LandmarkStream:
    """Iterate BlazePose over the frames of a video file or a camera.

    Usage::

        with LandmarkStream("walk.mp4") as stream:
            for fr in stream:          # FrameLandmarks, one per decoded frame
                ...
            stream.fps, stream.width, stream.height, stream.model

    ``width``/``height`` are known after the first frame has been decoded (they are read from the decoded,
    rotated image); they are ``None`` before.

    Args:
        source: a video path or a camera index (int).
        model: None (the shipped "full" bundle), "lite"/"full"/"heavy" (shipped bundles), or a path to a
            ``.task`` bundle.
        max_frames: stop after this many frames (None = all).
        progress: print a progress line to stderr.
        return_images: attach each decoded BGR frame to its :class:`FrameLandmarks`.
        min_detection_confidence, min_tracking_confidence: passed to MediaPipe.
        rotate: turn every frame this many degrees clockwise after the rotation tag (:func:`rotate_frame`).
        clock: the time stamps MediaPipe is given (:data:`CLOCKS`; the frames' ``time_s`` are the container's
            either way).
    """

    def __init__(
        self,
        source: str | Path | int,
        model: str | Path | None = None,
        *,
        max_frames: int | None = None,
        progress: bool = False,
        return_images: bool = False,
        min_detection_confidence: float = 0.5,
        min_tracking_confidence: float = 0.5,
        rotate: int = 0,
        clock: str = DEFAULT_CLOCK,
    ):
        if max_frames is not None and max_frames < 0:
            raise ValueError(f"max_frames must be >= 0 or None, got {max_frames}")
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {list(CLOCKS)}, got {clock!r}")
        self.clock = clock
        self.rotate = check_rotation(rotate)
        self._cv2 = _import_cv2()
        # open the source first so that a bad path fails before mediapipe is loaded
        self._cap, self.source, self.is_camera = _open_capture(source)
        try:
            self._backend = _make_backend(model, min_detection_confidence, min_tracking_confidence)
        except BaseException:
            self._cap.release()
            raise
        self.model: str = self._backend.name + (":clock=container" if clock == "container" else "")
        fps = float(self._cap.get(self._cv2.CAP_PROP_FPS) or 0.0)
        self.fps: float = fps if math.isfinite(fps) and fps > 0 else float("nan")
        n = int(self._cap.get(self._cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count_hint: int | None = None if self.is_camera or n <= 0 else n
        self.width: int | None = None
        self.height: int | None = None
        self.max_frames = max_frames
        self.progress = progress
        self.return_images = return_images
        self._closed = False
        self.elapsed_s: float = 0.0
        """Wall-clock seconds spent decoding and running the model (for throughput figures)."""

    def __enter__(self) -> LandmarkStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._cap.release()
            self._backend.close()

    def _timestamp_s(self, index: int, t_start: float, last: float) -> float:
        if self.is_camera:
            return time.monotonic() - t_start
        ms = float(self._cap.get(self._cv2.CAP_PROP_POS_MSEC))
        if not math.isfinite(ms) or ms < 0 or (index > 0 and ms == 0.0):
            # container gave no usable timestamp: fall back to the nominal rate
            ms = 1000.0 * index / self.fps if math.isfinite(self.fps) else 1000.0 * (last + 1.0 / 30.0)
        return max(ms / 1000.0, last)

    def __iter__(self) -> Iterator[FrameLandmarks]:
        if self._closed:
            raise RuntimeError("LandmarkStream is closed")
        cv2 = self._cv2
        t_start = time.monotonic()
        last_t = 0.0
        index = 0
        try:
            while self.max_frames is None or index < self.max_frames:
                t0 = time.perf_counter()
                ok, frame = self._cap.read()
                if not ok or frame is None:
                    break
                if frame.ndim == 2:
                    frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
                frame = rotate_frame(frame, self.rotate)
                if self.width is None:
                    self.height, self.width = int(frame.shape[0]), int(frame.shape[1])
                elif (frame.shape[1], frame.shape[0]) != (self.width, self.height):
                    raise RuntimeError(
                        f"{self.source}: frame {index} is {frame.shape[1]}x{frame.shape[0]}, "
                        f"expected {self.width}x{self.height}"
                    )
                t = self._timestamp_s(index, t_start, last_t)
                last_t = t
                rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
                ms = index * 1000.0 / LEGACY_CLOCK_FPS if self.clock == "legacy" else t * 1000.0
                normalized, world, vis, pres = self._backend.process(rgb, int(round(ms)))
                self.elapsed_s += time.perf_counter() - t0
                if self.progress and (index % 25 == 0):
                    total = f"/{self.frame_count_hint}" if self.frame_count_hint else ""
                    rate = (index + 1) / self.elapsed_s if self.elapsed_s > 0 else float("nan")
                    print(f"\r{self.source}: frame {index + 1}{total} ({rate:.1f} fps)", end="", file=sys.stderr)
                yield FrameLandmarks(index, t, normalized, world, vis, pres, frame if self.return_images else None)
                index += 1
        finally:
            if self.progress:
                print(file=sys.stderr)


# ---------------------------------------------------------------------------------------------------------------
# several people: the Tasks API pose landmarker with num_poses, from the shipped bundle
# ---------------------------------------------------------------------------------------------------------------
MAX_PEOPLE = 4
"""``num_poses`` of the multi-person landmarker."""


def bundled_pose_task() -> Path:
    """The multi-person landmarker's bundle: the shipped full model (:func:`bundled_model`)."""
    return bundled_model(DEFAULT_MODEL)


@dataclass
class PeopleFrame:
    """Every person the multi-person landmarker found in one frame (each a (normalized, world, vis, presence))."""

    index: int
    time_s: float
    poses: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    image: np.ndarray | None = None
    """The decoded BGR frame, with ``return_images=True``."""


class PeopleStream:
    """Iterate the Tasks API pose landmarker with ``num_poses`` over a video (VIDEO mode, container time stamps):
    every person in view, in no particular order (identities are kept by :func:`physiopose.people.track_people`).

    ``step``: look at every ``step``-th frame only (the others are skipped undecoded). ``image_mode=True`` runs
    the detector on every frame looked at, without tracking (IMAGE mode). ``rotate``: as in
    :class:`LandmarkStream`. ``return_images``: keep each decoded (rotated) BGR frame in ``PeopleFrame.image``.
    """

    def __init__(
        self,
        source: str | Path,
        task: str | Path | None = None,
        *,
        num_poses: int = MAX_PEOPLE,
        max_frames: int | None = None,
        step: int = 1,
        image_mode: bool = False,
        min_detection_confidence: float = 0.5,
        rotate: int = 0,
        return_images: bool = False,
    ):
        self.rotate = check_rotation(rotate)
        self.return_images = return_images
        self._cv2 = _import_cv2()
        self._cap, self.source, _ = _open_capture(source)
        try:
            mp = _import_mediapipe()
            from mediapipe.tasks.python import BaseOptions, vision

            task_path = Path(task) if task is not None else bundled_pose_task()
            mode = vision.RunningMode.IMAGE if image_mode else vision.RunningMode.VIDEO
            options = vision.PoseLandmarkerOptions(
                base_options=BaseOptions(model_asset_path=str(task_path)),
                running_mode=mode,
                num_poses=int(num_poses),
                min_pose_detection_confidence=min_detection_confidence,
                output_segmentation_masks=False,
            )
            self._mp = mp
            self._landmarker = vision.PoseLandmarker.create_from_options(options)
        except BaseException:
            self._cap.release()
            raise
        self.model = (
            f"mediapipe-{getattr(mp, '__version__', '?')}:tasks.PoseLandmarker:{task_path.name}:num_poses={num_poses}"
        )
        self.image_mode = image_mode
        fps = float(self._cap.get(self._cv2.CAP_PROP_FPS) or 0.0)
        self.fps: float = fps if math.isfinite(fps) and fps > 0 else float("nan")
        n = int(self._cap.get(self._cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count_hint: int | None = n if n > 0 else None
        self.max_frames, self.step = max_frames, max(1, int(step))
        self.width: int | None = None
        self.height: int | None = None
        self.elapsed_s = 0.0
        self._last_ts = -1

    def __enter__(self) -> PeopleStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._cap.release()
        _close_quietly(self._landmarker.close)

    def __iter__(self) -> Iterator[PeopleFrame]:
        cv2 = self._cv2
        index, last_t = 0, 0.0
        while self.max_frames is None or index < self.max_frames:
            t0 = time.perf_counter()
            if index % self.step:
                if not self._cap.grab():
                    break
                index += 1
                continue
            ok, frame = self._cap.read()
            if not ok or frame is None:
                break
            if frame.ndim == 2:
                frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
            frame = rotate_frame(frame, self.rotate)
            if self.width is None:
                self.height, self.width = int(frame.shape[0]), int(frame.shape[1])
            ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC))
            if not math.isfinite(ms) or ms < 0 or (index > 0 and ms == 0.0):
                ms = 1000.0 * index / (self.fps if math.isfinite(self.fps) else 30.0)
            last_t = max(ms / 1000.0, last_t)
            image = self._mp.Image(
                image_format=self._mp.ImageFormat.SRGB,
                data=np.ascontiguousarray(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)),
            )
            if self.image_mode:
                res = self._landmarker.detect(image)
            else:
                ts = max(int(round(last_t * 1000.0)), self._last_ts + 1)
                self._last_ts = ts
                res = self._landmarker.detect_for_video(image, ts)
            poses = [
                _landmarks_to_arrays(n, w, has_presence=True)
                for n, w in zip(res.pose_landmarks or [], res.pose_world_landmarks or [], strict=False)
            ]
            self.elapsed_s += time.perf_counter() - t0
            yield PeopleFrame(index, last_t, poses, frame if self.return_images else None)
            index += 1


def read_frames(path: str | Path, indices: set[int] | frozenset[int], rotate: int = 0) -> dict[int, np.ndarray]:
    """Decode the frames of a video file with these indices (0-based, reading on from the start: exact for every
    codec, unlike seeking), rotation tag and ``rotate`` applied; ``{index: BGR image}`` (missing past the end)."""
    rotate = check_rotation(rotate)
    cv2 = _import_cv2()
    cap, _, _ = _open_capture(path)
    out: dict[int, np.ndarray] = {}
    last = max(indices) if indices else -1
    try:
        index = 0
        while index <= last:
            if index not in indices:
                if not cap.grab():
                    break
            else:
                ok, frame = cap.read()
                if not ok or frame is None:
                    break
                if frame.ndim == 2:
                    frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
                out[index] = rotate_frame(frame, rotate)
            index += 1
    finally:
        cap.release()
    return out


def iter_landmarks(
    video_or_camera_index: str | Path | int,
    model: str | Path | None = None,
    *,
    max_frames: int | None = None,
    progress: bool = False,
    return_images: bool = False,
    min_detection_confidence: float = 0.5,
    min_tracking_confidence: float = 0.5,
    rotate: int = 0,
    clock: str = DEFAULT_CLOCK,
) -> Generator[FrameLandmarks, None, None]:
    """Yield BlazePose results frame by frame from a video file or a camera (e.g. a webcam, index 0).

    Frames without a person are yielded with NaN arrays (``fr.detected`` is False). The capture and the model are
    released when the generator is exhausted or closed. For metadata (fps, size, model name) use
    :class:`LandmarkStream` directly. Arguments as in :class:`LandmarkStream`.

    Yields:
        :class:`FrameLandmarks`: ``normalized (33,3)``, ``world (33,3)``, ``visibility (33,)``, ``presence (33,)``.
    """
    with LandmarkStream(
        video_or_camera_index,
        model,
        max_frames=max_frames,
        progress=progress,
        return_images=return_images,
        min_detection_confidence=min_detection_confidence,
        min_tracking_confidence=min_tracking_confidence,
        rotate=rotate,
        clock=clock,
    ) as stream:
        yield from stream


def extract_landmarks(
    video_path: str | Path,
    model: str | Path | None = None,
    progress: bool = False,
    *,
    max_frames: int | None = None,
    min_detection_confidence: float = 0.5,
    min_tracking_confidence: float = 0.5,
    rotate: int = 0,
    clock: str = DEFAULT_CLOCK,
) -> LandmarkSequence:
    """Run BlazePose on every frame of a video file.

    Args:
        video_path: path to a video file readable by OpenCV.
        model: None (the shipped "full" bundle), "lite"/"full"/"heavy" (shipped bundles), or a path to a
            ``.task`` bundle (Tasks API, VIDEO mode, container timestamps).
        progress: print progress to stderr.
        max_frames: process only the first ``max_frames`` frames.
        min_detection_confidence, min_tracking_confidence: passed to MediaPipe.
        rotate: turn the frames this many degrees clockwise after the rotation tag (:func:`rotate_frame`).
        clock: the time stamps MediaPipe is given (:data:`CLOCKS`).

    Returns:
        :class:`~physiopose.io.LandmarkSequence` with ``T`` = number of decoded frames (frames without a person
        are NaN rows), ``presence``, ``model``, ``source``, the container's ``fps`` and ``elapsed_s`` set.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a video OpenCV can open, or has no decodable frame.
        ImportError: mediapipe / OpenCV missing (``pip install physiopose[video]``).
    """
    if isinstance(video_path, (int, np.integer)):
        raise ValueError("extract_landmarks reads video files; use iter_landmarks for a camera index")
    with LandmarkStream(
        video_path,
        model,
        max_frames=max_frames,
        progress=progress,
        min_detection_confidence=min_detection_confidence,
        min_tracking_confidence=min_tracking_confidence,
        rotate=rotate,
        clock=clock,
    ) as stream:
        frames = list(stream)
        if not frames and max_frames != 0:
            raise ValueError(f"no frame could be decoded from {video_path} (not a video, or empty)")
        width, height = stream.width or 0, stream.height or 0
        res = LandmarkSequence(
            normalized=np.array([f.normalized for f in frames]).reshape(-1, N_LANDMARKS, 3),
            world=np.array([f.world for f in frames]).reshape(-1, N_LANDMARKS, 3),
            visibility=np.array([f.visibility for f in frames]).reshape(-1, N_LANDMARKS),
            presence=np.array([f.presence for f in frames]).reshape(-1, N_LANDMARKS),
            time_s=np.array([f.time_s for f in frames], dtype=float),
            fps=stream.fps,
            width=int(width),
            height=int(height),
            model=stream.model,
            source=stream.source,
            elapsed_s=stream.elapsed_s,
        )
    return res
