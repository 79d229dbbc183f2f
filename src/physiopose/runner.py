"""Orchestration behind the ``physiopose`` command: video → BlazePose landmarks → refinement → files and pictures.

The CLI (:mod:`physiopose.cli`) only parses options and prints; everything else is here so that it can be used
from Python too. A run is one :class:`RunOptions` (checked when made) given to :func:`run_video` (``physiopose
run``) or :func:`refine_file` (``physiopose refine``); ``physiopose batch`` gives each input's to the same
functions. The landmarks then flow down once: checked before any work (the options, the files and folder, the
video's size and the camera), read (BlazePose, or the file), refined (:func:`refine_and_write`: ``--frames`` and
``--person``, then :func:`refine_landmarks`), collected (:class:`RunData`) and written (:func:`write_outputs`) into
a staging folder moved into place at the end (:func:`staged_outdir`)::

    from physiopose import runner
    outcome = runner.run_video(runner.RunOptions(video="squat.mp4", outdir="runs/squat"))

The steps, one by one::

    data = runner.extract_video("squat.mp4")                 # BlazePose (physiopose.capture)
    cam, cam_info = runner.make_camera(data.width, data.height)
    run = runner.refine_landmarks(data, cam)                 # physiopose.refine_sequence, with a progress bar
    runner.write_outputs("runs/squat", run, video="squat.mp4")

Frame rate: the engine filters with one rate. It is ``1 / median(diff(time_s))`` of the container time stamps
(robust for variable-frame-rate phone videos), else the container's nominal rate, else 30 frames/s; the files
keep the container's own time stamps (``time_s``). Below 20 frames/s the 10 Hz low-pass cutoff is lowered to
0.4 × fps (recorded in ``summary.json``, ``parameters.cutoff_hz``).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

import physiopose
from physiopose import io as pio
from physiopose.engine.angles import ANGLE_NAMES, body_angles
from physiopose.engine.bones import BoneRatioState
from physiopose.engine.camera import Camera, estimate_aspect_ratio
from physiopose.engine.config import DEFAULT_CONFIG, RefinementConfig
from physiopose.engine.pipeline import RefinementResult, Refiner, refine_sequence
from physiopose.engine.skeleton import BONE_TYPES, LANDMARK_NAMES, bone_lengths
from physiopose.evaluation.accuracy import bone_length_variance
from physiopose.motion import motion_summary
from physiopose.people import Segment, changes_text, check_person_arg, choose_segment, parse_frames, person_segments

DEMO_VIDEO_NAME = "demo.mp4"
DEFAULT_FPS = 30.0

OUTPUT_FILES: tuple[str, ...] = (
    "landmarks.parquet",
    "landmarks.csv",
    "landmarks.csv.meta.json",
    "angles.csv",
    "angles.csv.meta.json",
    "bones.csv",
    "refined.trc",
    "angles.mot",
    "bone_ratios.json",
    "summary.json",
    "overlay.mp4",
    "report.html",
)
"""Files :func:`write_outputs` writes (``overlay.mp4`` only when a video is given)."""


class NoPersonError(ValueError):
    """No frame of the input contains a person."""


# ---------------------------------------------------------------------------------------------------------------
# progress
# ---------------------------------------------------------------------------------------------------------------
class _NullProgress:
    def advance(self, n: int = 1) -> None:
        pass

    def set_total(self, total: int | None) -> None:
        pass


class _RichProgress:
    def __init__(self, progress: Any, task: Any):
        self._p, self._task = progress, task

    def advance(self, n: int = 1) -> None:
        self._p.advance(self._task, n)

    def set_total(self, total: int | None) -> None:
        self._p.update(self._task, total=total)


class _ListenerProgress:
    """Progress told to a listener (``physiopose batch``'s workers: an event per quarter of the frames)."""

    def __init__(self, listener: Any, description: str, total: int | None):
        self._listen, self._what, self._total, self._done, self._next = listener, description, total, 0, 0.25
        self._tell()

    def _tell(self) -> None:
        try:
            self._listen(self._what, self._done, self._total)
        except Exception:  # noqa: BLE001 - progress is best effort, never the end of a run
            pass

    def advance(self, n: int = 1) -> None:
        self._done += n
        if self._total and self._done >= self._next * self._total:
            self._tell()
            self._next = math.floor(4 * self._done / self._total) / 4 + 0.25

    def set_total(self, total: int | None) -> None:
        self._total = total


PROGRESS_LISTENER: contextvars.ContextVar[Any] = contextvars.ContextVar("physiopose_progress_listener", default=None)
"""``listener(description, frames done, total or None)``, told at the start and each quarter of every progress bar
that is not shown (no terminal): how ``physiopose batch`` reports its workers' progress."""


def progress_enabled() -> bool:
    """Progress bars are shown only when stderr is an interactive terminal."""
    try:
        return console_stderr().isatty()
    except (AttributeError, ValueError):
        return False


@contextlib.contextmanager
def progress_bar(description: str, total: int | None, enabled: bool | None = None) -> Iterator[Any]:
    """A rich progress bar on stderr (frames done/total, frames/s, time left); silent when not a TTY."""
    if enabled is None:
        enabled = progress_enabled()
    if not enabled:
        listener = PROGRESS_LISTENER.get()
        yield _NullProgress() if listener is None else _ListenerProgress(listener, description, total)
        return
    try:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TaskProgressColumn,
            TextColumn,
            TimeRemainingColumn,
        )
    except ImportError:  # pragma: no cover - rich is in the cli extra
        yield _NullProgress()
        return

    class _Rate(TextColumn):
        def __init__(self) -> None:
            super().__init__("")

        def render(self, task: Any) -> Any:
            from rich.text import Text

            speed = task.finished_speed or task.speed
            return Text(f"{speed:6.1f} fps" if speed else "     - fps", style="progress.data.speed")

    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        _Rate(),
        TimeRemainingColumn(),
        console=Console(file=console_stderr()),
        transient=False,
    )
    with progress:
        task = progress.add_task(description, total=total)
        yield _RichProgress(progress, task)


# ---------------------------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class LandmarkData(pio.LandmarkSequence):
    """BlazePose landmarks of a recording, from a video, a camera or a landmark file: a
    :class:`physiopose.io.LandmarkSequence` (``fps``: the container's nominal rate, or the file's; ``elapsed_s``:
    the time BlazePose took, NaN for a file) with the three things the runner records about how it got them and
    that a sequence does not carry.
    """

    kind: str = "landmarks"
    """Which input it was: ``"video"``, ``"landmarks"`` or ``"webcam"`` (summary.json's ``input.kind``; it picks
    how :func:`input_identity` resolves ``source``)."""
    rotation_deg: int = 0
    """The video's rotation tag, applied to the frames before BlazePose (:func:`probe_video`); the overlay and
    summary.json need it, and a landmark file cannot record it."""
    rotate_deg: int = 0
    """The extra clockwise turn asked for (``--rotate``), applied after the tag, before BlazePose; the overlay
    re-reads the frames with it."""
    declared_frames: int | None = None
    """The frame count the video's container declares (None: not a video, or none declared); compared with the
    frames that decoded by :func:`truncation_message`."""


def bundled_demo() -> Path:
    """Path of the bundled demo clip (first 4 s of Sports2D's demo, 640×360)."""
    path = Path(str(resources.files("physiopose").joinpath("data", DEMO_VIDEO_NAME)))
    if not path.is_file():  # pragma: no cover - packaging error
        raise FileNotFoundError(f"bundled demo video missing from the installation: {path}")
    return path


def quiet_native_logs() -> None:
    """Ask MediaPipe / TensorFlow Lite / glog / OpenCV to keep their INFO and WARNING lines off stderr (the
    environment variables only help for libraries not loaded yet; see :func:`silenced_native_stderr`)."""
    os.environ.setdefault("GLOG_minloglevel", "2")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")


VERBOSE_NATIVE_LOGS = False
"""Set True (``physiopose --verbose``) to let MediaPipe's and OpenCV's native log lines through."""

_console_stderr: Any = None


def console_stderr() -> Any:
    """A text stream on a duplicate of the original stderr, unaffected by :func:`silenced_native_stderr`."""
    global _console_stderr
    if _console_stderr is None:
        try:
            sys.stderr.flush()
            _console_stderr = os.fdopen(
                os.dup(sys.stderr.fileno()), "w", buffering=1, encoding=getattr(sys.stderr, "encoding", None) or "utf-8"
            )
        except (AttributeError, OSError, ValueError):  # stderr replaced (e.g. by a test runner): no cache
            return sys.stderr
    return _console_stderr


@contextlib.contextmanager
def silenced_native_stderr() -> Iterator[None]:
    """Point file descriptor 2 at /dev/null for a moment: MediaPipe (absl/glog, TensorFlow Lite) and OpenCV's
    videoio write their start-up INFO/WARNING lines straight to fd 2, which no Python setting reaches."""
    if VERBOSE_NATIVE_LOGS:
        yield
        return
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        fd = 2
    console_stderr()
    try:
        sys.stderr.flush()
        saved = os.dup(fd)
        devnull = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        yield
        return
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def strictly_increasing(time_s: np.ndarray, fps: float | None) -> np.ndarray:
    """Container time stamps made strictly increasing (a repeated stamp moves on by a small step)."""
    t = np.asarray(time_s, dtype=float).copy()
    step = 1.0 / fps if fps and math.isfinite(fps) and fps > 0 else 1.0 / DEFAULT_FPS
    for i in range(1, t.size):
        if not t[i] > t[i - 1]:
            t[i] = t[i - 1] + min(step, 1e-3)
    return t


def probe_video(video: str | Path, rotate: int = 0) -> Any:
    """:func:`physiopose.capture.probe_video` with the native log lines kept off the terminal: size after the
    rotation tag and ``rotate``, declared frame count; refuses still images and files that are not videos
    (ValueError)."""
    quiet_native_logs()
    from physiopose.capture import probe_video as _probe

    with silenced_native_stderr():
        return _probe(video, rotate)


def extract_video(
    video: str | Path,
    model: str | Path | None = None,
    *,
    max_frames: int | None = None,
    progress: bool | None = None,
    rotate: int = 0,
) -> LandmarkData:
    """Run BlazePose on every frame of a video file (frames without a person are NaN rows); ``rotate``: the
    frames are turned that many degrees clockwise first (after the rotation tag).

    Raises:
        FileNotFoundError, ValueError: missing file, not a video, no decodable frame.
        ImportError: mediapipe / OpenCV missing.
    """
    quiet_native_logs()
    from physiopose.capture import LandmarkStream

    with silenced_native_stderr():
        stream = LandmarkStream(video, model, max_frames=max_frames, rotate=rotate)
    with stream:
        # MediaPipe logs its graph set-up on the first frames, FFmpeg a line per damaged packet on any frame
        # ("[h264 @ …] Invalid NAL unit size"): silenced throughout (the progress bar has its own stderr)
        frames = _read_stream(stream, "BlazePose", max_frames, progress, video, quiet_frames=None)
        data = _stream_data(frames, stream, source=str(video), kind="video")
        data.rotate_deg = stream.rotate
        data.declared_frames = stream.frame_count_hint
        return data


TRUNCATION_TOLERANCE = 1
"""Frames a video may decode fewer than its container declares without a warning (some containers round the
count they derive from the duration)."""


def truncation_message(
    video: str | Path, decoded: int, declared: int | None, max_frames: int | None = None
) -> str | None:
    """One line when fewer frames decoded than the container declares (a damaged or cut file: OpenCV stops at
    the first packet it cannot read, silently), None when the counts agree, none is declared, or ``max_frames``
    asked for fewer."""
    if declared is None or declared <= 0:
        return None
    expected = min(declared, max_frames) if max_frames is not None else declared
    if expected - decoded <= TRUNCATION_TOLERANCE:
        return None
    return (
        f"{video}: only {decoded} of the {expected} frames the video declares could be decoded (a damaged or cut "
        f"file; decoding stopped after frame {decoded - 1}, {100 * (1 - decoded / expected):.0f} % missing)"
    )


# ---------------------------------------------------------------------------------------------------------------
# several people in view: the multi-person landmarker (Tasks API, num_poses), tracks, one person's landmarks
# ---------------------------------------------------------------------------------------------------------------
SCAN_FRAMES = 100
"""At most about this many frames are looked at by :func:`scan_people` (at least every 3rd)."""


@dataclass
class PeopleScan:
    """People the multi-person landmarker found: tracks, the frames where several are in view, what ran."""

    tracks: list[Segment]
    together: list[tuple[int, int]]
    step: int
    model: str
    elapsed_s: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "tracks": [t.to_dict() for t in self.tracks],
            "several_in_view_frames": [list(r) for r in self.together],
            "frame_step": self.step,
            "model": self.model,
            "elapsed_s": self.elapsed_s,
        }


def scan_people(
    video: str | Path, *, n_frames: int | None = None, max_frames: int | None = None, rotate: int = 0
) -> PeopleScan:
    """Look for several people in view with the multi-person landmarker (VIDEO mode) on every ``step``-th frame
    (at least every 3rd, about :data:`SCAN_FRAMES` frames): the single-person pose follows only one of them.
    Track frame counts are of the frames looked at."""
    quiet_native_logs()
    from physiopose.capture import PeopleStream
    from physiopose.people import overlapping, track_people

    total = min(n for n in (n_frames, max_frames) if n) if (n_frames or max_frames) else SCAN_FRAMES * 3
    step = max(3, math.ceil(total / SCAN_FRAMES))
    with silenced_native_stderr():
        stream = PeopleStream(video, step=step, max_frames=max_frames, rotate=rotate)
        with stream:
            frames = list(stream)
    # identities over the sampled frames: gaps and movement are `step` times larger
    tracks, _ = track_people(frames, (frames[-1].index + 1) if frames else 0, stream.width, stream.height, step=step)
    return PeopleScan(tracks, overlapping(tracks), step, stream.model, stream.elapsed_s)


@dataclass
class PeoplePass:
    """Every person in view on every frame of a video (the multi-person landmarker, VIDEO mode), identities kept
    by :func:`physiopose.people.track_people`."""

    tracks: list[Segment]
    frames: list[Any]
    """:class:`physiopose.capture.PeopleFrame` per decoded frame."""
    members: dict[int, dict[int, int]]
    """For each track id, ``{frame index: pose index in that frame}``."""
    time_s: np.ndarray
    width: int | None
    height: int | None
    nominal_fps: float | None
    model: str
    source: str
    elapsed_s: float
    rotate_deg: int = 0
    declared_frames: int | None = None
    """The container's declared frame count (:attr:`LandmarkData.declared_frames`)."""

    def pick(self, track: Segment) -> LandmarkData:
        """That person's landmarks as a recording (rows where the person is not seen are NaN)."""
        T = len(self.frames)
        normalized = np.full((T, 33, 3), np.nan)
        world = np.full((T, 33, 3), np.nan)
        visibility = np.full((T, 33), np.nan)
        for i, k in self.members[track.id].items():
            normalized[i], world[i], visibility[i] = self.frames[i].poses[k][:3]
        return LandmarkData(
            time_s=self.time_s,
            normalized=normalized,
            world=world,
            visibility=visibility,
            width=self.width,
            height=self.height,
            fps=self.nominal_fps,
            model=self.model,
            source=self.source,
            kind="video",
            elapsed_s=self.elapsed_s,
            rotate_deg=self.rotate_deg,
            declared_frames=self.declared_frames,
        )

    def representative(self, track: Segment) -> tuple[int, tuple[float, float, float, float]]:
        """The frame that shows the person best (the highest mean landmark visibility of their frames; the
        earliest on a tie) and their landmarks' box in it (image fractions, clipped to the image)."""
        best, best_vis = -1, -1.0
        for i, k in sorted(self.members[track.id].items()):
            v = float(np.nanmean(self.frames[i].poses[k][2]))
            if np.isfinite(v) and v > best_vis:
                best, best_vis = i, v
        if best < 0:
            best = min(self.members[track.id])
        xy = self.frames[best].poses[self.members[track.id][best]][0][:, :2]
        lo, hi = np.clip(np.nanmin(xy, axis=0), 0, 1), np.clip(np.nanmax(xy, axis=0), 0, 1)
        return best, (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    def to_dict(self) -> dict[str, Any]:
        """``summary.json`` → ``people.in_view``: the tracks, the frames with several in view, every frame seen."""
        from physiopose.people import overlapping

        return {
            "tracks": [t.to_dict() for t in self.tracks],
            "several_in_view_frames": [list(r) for r in overlapping(self.tracks)],
            "frame_step": 1,
            "model": self.model,
        }


def extract_people(
    video: str | Path, *, max_frames: int | None = None, progress: bool | None = None, rotate: int = 0
) -> PeoplePass:
    """Every person in view on every frame (multi-person landmarker, VIDEO mode), with identities kept
    (:func:`physiopose.people.track_people`); ``rotate`` as in :func:`extract_video`."""
    quiet_native_logs()
    from physiopose.capture import PeopleStream
    from physiopose.people import track_people

    with silenced_native_stderr():
        stream = PeopleStream(video, max_frames=max_frames, rotate=rotate)
    with stream:
        frames = _read_stream(stream, "BlazePose (people)", max_frames, progress, video, quiet_frames=None)
    tracks, members = track_people(frames, len(frames), stream.width, stream.height)
    nominal = stream.fps if math.isfinite(stream.fps) else None
    return PeoplePass(
        tracks=tracks,
        frames=frames,
        members=members,
        time_s=strictly_increasing(np.array([f.time_s for f in frames]), nominal),
        width=stream.width,
        height=stream.height,
        nominal_fps=nominal,
        model=stream.model,
        source=str(video),
        elapsed_s=stream.elapsed_s,
        rotate_deg=stream.rotate,
        declared_frames=stream.frame_count_hint,
    )


THUMBNAIL_HEIGHT = 160
"""Height in pixels of the thumbnails of :func:`track_thumbnails`."""


def track_thumbnails(video: str | Path, people_pass: PeoplePass, height: int = THUMBNAIL_HEIGHT) -> dict[int, bytes]:
    """A JPEG crop of each track's representative frame (:meth:`PeoplePass.representative`: the person's box
    with a 15 % margin), ``height`` pixels high; ``{track id: JPEG bytes}``."""
    import cv2

    from physiopose.capture import read_frames

    wanted = {t.id: people_pass.representative(t) for t in people_pass.tracks}
    with silenced_native_stderr():
        images = read_frames(video, {i for i, _ in wanted.values()}, rotate=people_pass.rotate_deg)
    out = {}
    for tid, (i, (x0, y0, x1, y1)) in wanted.items():
        img = images.get(i)
        if img is None:
            continue
        h, w = img.shape[:2]
        mx, my = 0.15 * (x1 - x0), 0.15 * (y1 - y0)
        c0, c1 = max(0, int((x0 - mx) * w)), min(w, int(math.ceil((x1 + mx) * w)))
        r0, r1 = max(0, int((y0 - my) * h)), min(h, int(math.ceil((y1 + my) * h)))
        if c1 - c0 < 2 or r1 - r0 < 2:
            continue
        crop = img[r0:r1, c0:c1]
        scale = height / crop.shape[0]
        crop = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 85])
        if ok:
            out[tid] = buf.tobytes()
    return out


def _read_stream(
    stream: Any, label: str, max_frames: int | None, progress: bool | None, video: str | Path, quiet_frames: int | None
) -> list[Any]:
    """Every frame of an open landmark ``stream`` (:class:`physiopose.capture.LandmarkStream` or ``PeopleStream``)
    under a progress bar ``label``, with the native libraries' logs silenced for the first ``quiet_frames`` frames
    (None: for all). ValueError when no frame could be decoded."""
    total = stream.frame_count_hint
    if total is not None and max_frames is not None:
        total = min(total, max_frames)
    frames: list[Any] = []
    with progress_bar(label, total, progress) as bar:
        it = iter(stream)
        with silenced_native_stderr():
            for fr in it:
                frames.append(fr)
                bar.advance()
                if quiet_frames is not None and len(frames) >= quiet_frames:
                    break
        for fr in it:
            frames.append(fr)
            bar.advance()
    if not frames:
        raise ValueError(f"no frame could be decoded from {video} (not a video, or empty)")
    return frames


def _stream_data(frames: list[Any], stream: Any, source: str, kind: str) -> LandmarkData:
    """Stack the per-frame results of a :class:`physiopose.capture.LandmarkStream` into a recording."""
    nominal = stream.fps if math.isfinite(stream.fps) else None
    return LandmarkData(
        time_s=strictly_increasing(np.array([f.time_s for f in frames]), nominal),
        normalized=np.stack([f.normalized for f in frames]),
        world=np.stack([f.world for f in frames]),
        visibility=np.stack([f.visibility for f in frames]),
        width=stream.width,
        height=stream.height,
        fps=nominal,
        model=stream.model,
        source=source,
        kind=kind,
        elapsed_s=stream.elapsed_s,
    )


def load_landmark_file(path: str | Path) -> LandmarkData:
    """Read a landmark table (``.parquet``/``.csv``) or MediaPipe-style JSON (see docs/FILES.md)."""
    seq = pio.read_landmarks(path)
    return LandmarkData(
        time_s=seq.time_s,
        normalized=seq.normalized,
        world=seq.world,
        visibility=seq.visibility,
        width=seq.width,
        height=seq.height,
        fps=seq.fps,
        model="(from landmark file)",
        source=str(path),
        kind="landmarks",
    )


def keep_frames(data: LandmarkData, start: int, stop: int) -> LandmarkData:
    """The recording with no person outside rows ``start``..``stop - 1`` (same length: the files keep every
    frame and its time stamp)."""
    keep = np.zeros(data.n_frames, dtype=bool)
    keep[start:stop] = True
    normalized, world, visibility = data.normalized.copy(), data.world.copy(), data.visibility.copy()
    normalized[~keep] = np.nan
    world[~keep] = np.nan
    visibility[~keep] = np.nan
    return dataclasses.replace(data, normalized=normalized, world=world, visibility=visibility)


def choose_fps(time_s: np.ndarray, nominal_fps: float | None) -> tuple[float, str]:
    """The one frame rate the engine filters with, and where it came from."""
    if time_s.size >= 2:
        est = pio.estimate_fps(time_s)
        if est is not None and math.isfinite(est) and est > 0:
            if nominal_fps and math.isfinite(nominal_fps) and abs(est / nominal_fps - 1) < 1e-4:
                return float(nominal_fps), "container nominal rate (= median time step)"
            return float(est), "median time step"
    if nominal_fps and math.isfinite(nominal_fps) and nominal_fps > 0:
        return float(nominal_fps), "container nominal rate"
    return DEFAULT_FPS, "default"


def config_for_fps(fps: float, config: RefinementConfig = DEFAULT_CONFIG) -> RefinementConfig:
    """Lower the low-pass cutoff below Nyquist for slow streams (< 20 frames/s)."""
    if config.cutoff_hz < fps / 2:
        return config
    return config.with_(cutoff_hz=0.4 * fps)


# ---------------------------------------------------------------------------------------------------------------
# camera
# ---------------------------------------------------------------------------------------------------------------
QUALISYS_SUFFIX = ".qca.txt"


def read_intrinsics(path: str | Path, camera_name: str | None = None) -> Camera:
    """Intrinsics from a calibration file: JSON or OpenCV/Pose2Sim TOML (:func:`physiopose.io.read_intrinsics`)
    or a Qualisys ``.qca.txt`` (as ``evaluate --multiview`` reads it; ``camera_name`` = a camera's serial or its
    1-based position, default the first). Lens distortion is not modelled."""
    p = Path(path)
    if not p.name.lower().endswith(QUALISYS_SUFFIX):
        return pio.read_intrinsics(p, camera_name)
    from physiopose.multiview import read_qualisys_calibration

    cams = read_qualisys_calibration(p)
    if camera_name is None:
        key = next(iter(cams))
    elif camera_name in cams:
        key = camera_name
    elif camera_name.isdigit() and 1 <= int(camera_name) <= len(cams):
        key = list(cams)[int(camera_name) - 1]
    else:
        raise ValueError(f"{p}: no camera named {camera_name!r}; cameras: {', '.join(cams)}")
    return cams[key].to_camera()


CROP_MAX_PX = 15
"""A video at most this many pixels narrower/shorter than its calibration (and not of the same aspect ratio) is
taken as cropped at the right/bottom edge, with the intrinsics kept. The cause is codec padding: encoders work on
16-pixel macroblocks, so a camera's 1088-px frame is stored as 1080 px (Pose2Sim's cam01/02 of a 1088×1920
Qualisys calibration; ``evaluate --multiview`` measured the kept intrinsics best there). This replaced a 1 % rule,
which refused the same padding on small videos (368 → 360 px is 2.2 %) and allowed 19 px of a 1920-px side, more
than any padding."""


def fit_intrinsics(cam: Camera, width: int, height: int, where: str) -> tuple[Camera, str, str]:
    """Intrinsics calibrated for another image size, fitted to the video's: ``(camera, how, one-line note)``.

    Same aspect ratio (within 0.1 %): rescaled. At most :data:`CROP_MAX_PX` pixels fewer at the right/bottom edge
    (codec padding): taken as cropped, intrinsics kept (what ``evaluate --multiview`` measured best). Anything else
    is refused (ValueError)."""
    w0, h0 = int(cam.width), int(cam.height)
    sx, sy = width / w0, height / h0
    if abs(sx / sy - 1) <= 1e-3:
        scaled = Camera(cam.fx * sx, cam.fy * sy, cam.cx * sx, cam.cy * sy, width, height)
        return (
            scaled,
            "rescaled",
            f"intrinsics {where} are for {w0}x{h0} images: rescaled x{sx:.4g} to the video's {width}x{height}",
        )
    if 0 <= w0 - width <= CROP_MAX_PX and 0 <= h0 - height <= CROP_MAX_PX:
        kept = Camera(cam.fx, cam.fy, cam.cx, cam.cy, width, height)
        return (
            kept,
            "cropped",
            (
                f"intrinsics {where} are for {w0}x{h0} images, the video is {width}x{height}: taken as cropped at "
                f"the right/bottom edge by {w0 - width}x{h0 - height} px (codec padding to 16-px blocks), focal "
                "length and principal point kept; if the video was resized instead, give its own calibration"
            ),
        )
    raise ValueError(
        f"intrinsics {where} are for {w0}x{h0} images, the video is {width}x{height} (a different aspect "
        f"ratio, and not a crop of at most {CROP_MAX_PX} px at the right/bottom edge): give the calibration of this "
        "camera at this resolution"
    )


def make_camera(
    width: int | None,
    height: int | None,
    *,
    intrinsics: str | Path | None = None,
    camera_name: str | None = None,
    hfov_deg: float | None = None,
    normalized: np.ndarray | None = None,
    world: np.ndarray | None = None,
) -> tuple[Camera, dict[str, Any]]:
    """The camera for a recording: a calibration file, a horizontal field of view, or the default.

    The default is :meth:`Camera.from_fov` for the video's size (65° across the longer side). Without an image
    size (a landmark file without metadata) the aspect ratio is estimated from the landmarks, as the engine does.
    A calibration for another resolution of the same aspect ratio is rescaled to the video's size.
    """
    if intrinsics is not None and hfov_deg is not None:
        raise ValueError("give either --intrinsics or --hfov, not both")
    if intrinsics is not None:
        cam = read_intrinsics(intrinsics, camera_name)
        info: dict[str, Any] = {"source": "intrinsics", "file": str(intrinsics)}
        if camera_name is not None:
            info["camera_name"] = camera_name
        if width and height and (cam.width, cam.height) != (width, height):
            calibrated = [int(cam.width), int(cam.height)]
            cam, how, info["note"] = fit_intrinsics(cam, int(width), int(height), str(intrinsics))
            info["size_fit"] = how
            info["calibrated_size"] = calibrated
            if how == "rescaled":
                info["rescaled_from"] = calibrated
    else:
        if not (width and height):
            if normalized is None or world is None:
                raise ValueError("image size unknown: give --intrinsics, or landmarks to estimate the aspect ratio")
            det = np.isfinite(normalized[:, 0, 0]) & np.isfinite(world[:, 0, 0])
            aspect = estimate_aspect_ratio(normalized[det], world[det])
            width, height = 1000, max(1, int(round(1000 / aspect)))
            size_note = "estimated aspect ratio (image size unknown)"
        else:
            size_note = "video size"
        cam = Camera.from_fov(int(width), int(height), hfov_deg)
        info = {"source": "hfov" if hfov_deg is not None else "default", "size_from": size_note}
        if hfov_deg is not None:
            info["hfov_deg"] = float(hfov_deg)
    info.update(cam.to_dict())
    info["hfov_deg"] = cam.hfov_deg
    return cam, info


# ---------------------------------------------------------------------------------------------------------------
# bone ratios
# ---------------------------------------------------------------------------------------------------------------
def load_bone_ratios(path: str | Path | None, participant: str | None) -> tuple[BoneRatioState | None, str]:
    """A participant's stored ratios from ``path``; (None, reason) when there is nothing stored yet."""
    if path is None:
        return None, "initial (no --bone-ratios file)"
    p = Path(path)
    if not p.exists():
        return None, f"initial ({p} does not exist yet; it will be created)"
    who = participant
    if participant is not None and participant not in pio.list_participants(p):
        return None, f"initial (participant {participant!r} not yet in {p})"
    try:
        state = pio.read_bone_ratios(p, who)
    except ValueError:
        if who is None:  # file with participants only, no default state yet
            return None, f"initial (no default state in {p})"
        raise
    return BoneRatioState.from_dict(state), f"loaded from {p}" + (f" (participant {participant!r})" if who else "")


# ---------------------------------------------------------------------------------------------------------------
# refinement
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class RunData:
    """Everything a run produced: the inputs, the refinement and the figures for the summary."""

    data: LandmarkData
    result: RefinementResult
    camera_info: dict[str, Any]
    fps: float
    fps_source: str
    bone_ratios_source: str
    participant: str | None = None
    height_m: float | None = None
    refine_s: float = float("nan")
    timings: dict[str, float] = field(default_factory=dict)
    segments: list[Segment] = field(default_factory=list)
    """The people seen in turn (:func:`physiopose.people.person_segments`); one entry or more."""
    bone_ratios_person: int | None = None
    """With several people: whose final bone ratios ``result.bone_ratios`` are."""
    selection: dict[str, Any] = field(default_factory=dict)
    """What ``--frames`` / ``--person`` kept (recorded in summary.json → ``people.selection``)."""
    in_view: dict[str, Any] | None = None
    """:meth:`PeopleScan.to_dict` or the tracks of the multi-person pass (summary.json → ``people.in_view``)."""
    warnings: list[str] = field(default_factory=list)
    """The warning lines the command printed for this run (summary.json → ``warnings``; the report's quality
    box lists them)."""

    @functools.cached_property
    def blazepose_angles(self) -> dict[str, np.ndarray]:
        """The body angles of BlazePose's own world landmarks (computed once: the tables, the summary and the
        report all show them)."""
        return body_angles(self.data.world)


def refine_landmarks(
    data: LandmarkData,
    camera: Camera,
    *,
    camera_info: dict[str, Any] | None = None,
    bone_ratios: BoneRatioState | None = None,
    bone_ratios_source: str = "initial",
    height_m: float | None = None,
    participant: str | None = None,
    config: RefinementConfig = DEFAULT_CONFIG,
    progress: bool | None = None,
    split_people: bool = True,
    segments: list[Segment] | None = None,
) -> RunData:
    """Refine a recording with :func:`physiopose.refine_sequence`, with a progress bar.

    Where the tracked person changes (:func:`physiopose.people.person_segments`; ``split_people``), each
    person's frames are refined separately, from the same starting bone ratios; the final state is that of the
    person with the most frames (``RunData.bone_ratios_person``). numba's first-call compilation is done before
    the timing (:func:`warm_up`, ``timings.compile_s``). ``segments``: the people seen in turn when the caller
    found them already (:func:`physiopose.people.person_segments` of these very landmarks), not looked for again.

    Raises:
        NoPersonError: no frame has a person.
        ValueError: bad arrays, height, …
    """
    det = data.detected
    if not det.any():
        raise NoPersonError(f"no person detected in any of the {data.n_frames} frames of {data.source}")
    fps, fps_source = choose_fps(data.time_s, data.fps)
    config = config_for_fps(fps, config)
    if not split_people:
        segments = []
    elif segments is None:
        segments = person_segments(data.normalized, data.width, data.height)
    pieces = [(s.start, s.stop) for s in segments] if len(segments) > 1 else [(0, data.n_frames)]
    compile_s = warm_up(data, camera, fps, config)
    t0 = time.perf_counter()
    results = []
    with progress_bar("Refinement", data.n_frames, progress) as bar:
        for start, stop in pieces:  # one Refiner per person: bone ratios are never learnt across two people
            results.append(
                refine_sequence(
                    data.normalized[start:stop],
                    data.world[start:stop],
                    data.visibility[start:stop],
                    fps,
                    camera,
                    bone_ratios,
                    height_m,
                    config,
                    progress=bar.advance,
                )
            )
    refine_s = time.perf_counter() - t0
    ratios_from = None
    if len(results) > 1:
        ratios_from = max(range(len(segments)), key=lambda k: segments[k].frames_with_person)
    result = _join_results(results, ratios_from or 0)
    return RunData(
        data=data,
        result=result,
        camera_info=camera_info or camera.to_dict(),
        fps=fps,
        fps_source=fps_source,
        bone_ratios_source=bone_ratios_source,
        participant=participant,
        height_m=height_m,
        refine_s=refine_s,
        timings={"compile_s": compile_s} if compile_s is not None else {},
        segments=segments,
        bone_ratios_person=None if ratios_from is None else segments[ratios_from].id,
    )


def _join_results(results: list[RefinementResult], ratios_from: int) -> RefinementResult:
    """The per-person refinements of consecutive frame ranges as one result; the final bone-ratio state is the
    ``ratios_from``-th one's (one person's, never a mix)."""
    if len(results) == 1:
        return results[0]
    first = results[0]
    return dataclasses.replace(
        first,
        world=np.concatenate([r.world for r in results]),
        camera_frame=np.concatenate([r.camera_frame for r in results]),
        angles={k: np.concatenate([r.angles[k] for r in results]) for k in first.angles},
        bone_ratios=results[ratios_from].bone_ratios,
        ratio_history=np.concatenate([r.ratio_history for r in results]),
        detected=np.concatenate([r.detected for r in results]),
        swapped=np.concatenate([r.swapped for r in results]),
        cost=np.concatenate([r.cost for r in results]),
        iterations=np.concatenate([r.iterations for r in results]),
    )


_WARM = False


def warm_up(data: LandmarkData, camera: Camera, fps: float, config: RefinementConfig) -> float | None:
    """Refine a few frames once per process so that numba's one-time compilation is not counted in the
    refinement speed; returns the seconds it took (the compilation, mostly), None when already done."""
    global _WARM
    if _WARM:
        return None
    rows = np.flatnonzero(data.detected)[:WARM_UP_FRAMES]
    t0 = time.perf_counter()
    refine_sequence(data.normalized[rows], data.world[rows], data.visibility[rows], fps, camera, None, None, config)
    _WARM = True
    return time.perf_counter() - t0


WARM_UP_FRAMES = 4


# ---------------------------------------------------------------------------------------------------------------
# tables
# ---------------------------------------------------------------------------------------------------------------
def person_ids(run: RunData) -> np.ndarray:
    """``(T,)`` the id of the person each row describes (float, NaN where nobody is seen): the chosen person's
    (``--person``, ``--all-people``: the id of ``physiopose people`` / summary.json), else the id of the person
    seen in turn (:func:`physiopose.people.person_segments`; 0 when only one)."""
    det = run.data.detected
    ids = np.full(run.data.n_frames, np.nan)
    chosen = run.selection.get("person_id")
    if chosen is not None:
        ids[det] = float(chosen)
        return ids
    if not run.segments:
        ids[det] = 0.0
    for seg in run.segments:
        rows = np.arange(seg.start, seg.stop)
        ids[rows[det[seg.start : seg.stop]]] = float(seg.id)
    return ids


def person_column(ids: np.ndarray) -> Any:
    """:func:`person_ids` as the tables' ``person`` column (pandas ``Int64``, empty where nobody is seen)."""
    import pandas as pd

    return pd.array([None if not np.isfinite(v) else int(v) for v in ids], dtype="Int64")


def several_in_view_ranges(run: RunData) -> list[tuple[int, int]]:
    """The inclusive frame ranges in which the multi-person scan (or pass) saw several people at once."""
    found = (run.in_view or {}).get("several_in_view_frames") or []
    return [(int(a), int(b)) for a, b in found]


def person_change_frames(run: RunData) -> list[int]:
    """The first frame of each person after the first (:func:`physiopose.people.person_segments`)."""
    return [int(seg.first_frame) for seg in run.segments[1:]]


@dataclass
class FrameQuality:
    """Per-frame quality of a run (:mod:`physiopose.quality`): the three figures and each frame's flags."""

    visibility: np.ndarray
    ray_residual_mm: np.ndarray
    blazepose_disagreement_deg: np.ndarray
    flags: list[list[str]]


def frame_quality(run: RunData) -> FrameQuality:
    """angles.csv's quality columns and summary.json's ``quality`` from the run's arrays (:mod:`physiopose.quality`)."""
    from physiopose import quality as q

    d, r = run.data, run.result
    T = d.n_frames
    vis = q.limb_visibility(d.visibility)
    resid = q.ray_residual_mm(r.camera_frame, d.normalized, r.camera)
    width, height = (d.width, d.height) if d.width and d.height else (r.camera.width, r.camera.height)
    disagree = q.blazepose_disagreement_deg(d.normalized, d.world, width, height)
    det = d.detected
    flags = q.frame_flags(
        det,
        vis,
        resid,
        disagree,
        several=q.ranges_mask(T, several_in_view_ranges(run)),
        change=q.change_mask(T, person_change_frames(run)) & det,
        relabelled=r.swapped.any(axis=1) & det,
    )
    return FrameQuality(vis, resid, disagree, flags)


def unflagged_range_of_motion(run: RunData, quality: FrameQuality) -> dict[str, Any]:
    """``range_of_motion_unflagged``: each refined angle's range of motion over the frames without a doubt flag
    (:data:`physiopose.quality.DOUBT_FLAGS`: an extreme in a frame whose joints are off their rays or relabelled is
    more often BlazePose's than the person's), None where no frame is left; ``unflagged_frames``: how many."""
    from physiopose.motion import range_of_motion
    from physiopose.quality import DOUBT_FLAGS

    keep = np.array([not (set(f) & set(DOUBT_FLAGS)) for f in quality.flags], dtype=bool)
    t = run.data.time_s
    out = {}
    for name in ANGLE_NAMES:
        rom = range_of_motion(t, np.where(keep, run.result.angles[name], np.nan))
        out[name] = None if rom is None else rom.to_dict()
    return {"range_of_motion_unflagged": out, "unflagged_frames": int((keep & run.data.detected).sum())}


QUALITY_COLUMNS: tuple[str, ...] = ("visibility", "ray_residual_mm", "blazepose_disagreement_deg", "quality")
"""angles.csv's last columns (docs/FILES.md; :mod:`physiopose.quality`)."""


def angles_table(run: RunData, quality: FrameQuality | None = None, person: np.ndarray | None = None) -> Any:
    """``frame, time_s, person, blazepose_<angle>…, refined_<angle>…`` in degrees (BlazePose world vs refined;
    ``person``: :func:`person_ids`, empty where nobody is seen), then :data:`QUALITY_COLUMNS`: the limb
    visibility, the residual on the lines of sight (mm), BlazePose's image/world disagreement (degrees) and the
    frame's flags (``ok`` or ``;``-joined, :mod:`physiopose.quality`). ``quality``, ``person``: :func:`frame_quality`
    and :func:`person_ids` when already computed."""
    import pandas as pd

    from physiopose.quality import flags_text

    qual = quality if quality is not None else frame_quality(run)
    cols: dict[str, Any] = {
        "frame": np.arange(run.data.n_frames),
        "time_s": run.data.time_s,
        "person": person_column(person_ids(run) if person is None else person),
    }
    before = run.blazepose_angles
    for name in ANGLE_NAMES:
        cols[f"blazepose_{name}"] = before[name]
    for name in ANGLE_NAMES:
        cols[f"refined_{name}"] = run.result.angles[name]
    cols["visibility"] = np.round(qual.visibility, 4)
    cols["ray_residual_mm"] = np.round(qual.ray_residual_mm, 2)
    cols["blazepose_disagreement_deg"] = np.round(qual.blazepose_disagreement_deg, 2)
    cols["quality"] = [flags_text(f) for f in qual.flags]
    return pd.DataFrame(cols)


ANGLES_META_FORMAT = "physiopose.angles_meta"


def angles_meta(run: RunData) -> dict[str, Any]:
    """``angles.csv.meta.json``: what each column of angles.csv holds (unit), each angle's definition
    (:data:`physiopose.engine.angles.ANGLE_DEFINITIONS`) and each quality flag's meaning and threshold
    (:mod:`physiopose.quality`), so that the table can be read without the report."""
    from physiopose import quality as q
    from physiopose.engine.angles import angle_definition

    columns: dict[str, str] = {
        "frame": "0-based frame (row) index",
        "time_s": "the container's time stamp, seconds",
        "person": "id of the person the row describes (empty: nobody seen)",
    }
    for src, what in (("blazepose", "from BlazePose's world landmarks"), ("refined", "after refinement")):
        for name in ANGLE_NAMES:
            columns[f"{src}_{name}"] = f"degrees, {what}"
    columns.update(
        visibility="BlazePose's visibility, mean over the 12 limb landmarks (0-1)",
        ray_residual_mm="median distance of the refined limb joints from their lines of sight, mm",
        blazepose_disagreement_deg="median angle between a limb bone's image and world directions, degrees",
        quality="'ok' or the frame's flags joined by ';' (see flags)",
    )
    return {
        "format": ANGLES_META_FORMAT,
        "format_version": 1,
        "frames": run.data.n_frames,
        "fps": run.fps,
        "columns": columns,
        "angle_definitions": {name: angle_definition(name) for name in ANGLE_NAMES},
        "flags": dict(q.FLAG_TEXT),
        "thresholds": {
            "low_visibility": q.LOW_VISIBILITY,
            "off_ray_mm": q.OFF_RAY_MM,
            "blazepose_disagree_deg": q.DISAGREE_DEG,
            "person_change_margin_frames": q.PERSON_CHANGE_MARGIN,
        },
    }


def bones_table(run: RunData, person: np.ndarray | None = None) -> Any:
    """``frame, time_s, person, blazepose_<bone>…, refined_<bone>…`` (metres), ``ratio_<bone type>…`` (Kalman);
    ``person``: :func:`person_ids` when already computed."""
    import pandas as pd

    cols: dict[str, Any] = {
        "frame": np.arange(run.data.n_frames),
        "time_s": run.data.time_s,
        "person": person_column(person_ids(run) if person is None else person),
    }
    for prefix, pts in (("blazepose", run.data.world), ("refined", run.result.world)):
        for name, v in bone_lengths(pts).items():
            cols[f"{prefix}_{name}"] = v
    for k, t in enumerate(BONE_TYPES):
        cols[f"ratio_{t}"] = run.result.ratio_history[:, k]
    return pd.DataFrame(cols)


def _finite_mean(v: np.ndarray) -> float | None:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None


def summary_figures(run: RunData) -> dict[str, Any]:
    """Frames, detection rate, bone-length variance before/after (mm²), mean angles (degrees), and of the refined
    angles the range of motion, repetitions and left/right asymmetry (:func:`physiopose.motion.motion_summary`)."""
    d, r = run.data, run.result
    det = d.detected
    before = bone_length_variance(d.world)
    after = bone_length_variance(r.world, reference=d.world)
    ba = run.blazepose_angles
    return {
        "frames": d.n_frames,
        "frames_with_person": int(det.sum()),
        "detection_rate": float(det.mean()),
        "duration_s": float(d.time_s[-1] - d.time_s[0]) if d.n_frames > 1 else 0.0,
        "bone_length_variance_mm2": {
            "blazepose": before,
            "refined": after,
            "note": "per bone, variance over frames; refined scaled to BlazePose's mean summed fixed bone length",
        },
        "mean_angles_deg": {
            "blazepose": {k: _finite_mean(ba[k]) for k in ANGLE_NAMES},
            "refined": {k: _finite_mean(r.angles[k]) for k in ANGLE_NAMES},
        },
        "left_right_relabelled_frames": {"upper": int(r.swapped[:, 0].sum()), "lower": int(r.swapped[:, 1].sum())},
        "mean_solver_iterations": _finite_mean(r.iterations[det]),
        "bone_ratios_final": r.bone_ratios.to_dict()["ratios"],
        **motion_summary(d.time_s, {k: r.angles[k] for k in ANGLE_NAMES}),
    }


def summary_dict(run: RunData, outdir: Path, files: list[str], quality: FrameQuality | None = None) -> dict[str, Any]:
    """summary.json's content (docs/FILES.md §8); ``quality``: :func:`frame_quality` when already computed."""
    from physiopose.quality import quality_summary

    qual = quality if quality is not None else frame_quality(run)
    d = run.data
    timings = dict(run.timings)
    timings.setdefault("refinement_s", run.refine_s)
    if math.isfinite(d.elapsed_s):
        timings.setdefault("blazepose_s", d.elapsed_s)
    for key in ("blazepose", "refinement"):
        s = timings.get(f"{key}_s")
        if s and s > 0:
            timings[f"{key}_fps"] = d.n_frames / s
    return pio.to_jsonable(
        {
            "physiopose_version": physiopose.__version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "python": platform.python_version(),
            "input": {
                "kind": d.kind,
                "path": d.source,
                "path_resolved": input_identity(d.source, d.kind),
                "width": d.width,
                "height": d.height,
                "frames": d.n_frames,
                "declared_frames": d.declared_frames,
                "nominal_fps": d.fps,
                "fps_used": run.fps,
                "fps_source": run.fps_source,
                "time_s_first": float(d.time_s[0]),
                "time_s_last": float(d.time_s[-1]),
                "rotation_deg_applied": d.rotation_deg,
                "rotate_deg": d.rotate_deg,
            },
            "model": d.model,
            "camera": run.camera_info,
            "participant": run.participant,
            "height_m": run.height_m,
            "bone_ratios_source": run.bone_ratios_source,
            "parameters": run.result.config.to_dict(),
            "summary": {**summary_figures(run), **unflagged_range_of_motion(run, qual)},
            "quality": quality_summary(qual.flags),
            "warnings": list(run.warnings),
            "people": {
                "segments": run.selection.get("people_seen") or [seg.to_dict() for seg in run.segments],
                "refined_separately": len(run.segments) > 1,
                "bone_ratios_person": run.bone_ratios_person,
                "selection": {k: v for k, v in run.selection.items() if k != "people_seen"},
                "in_view": run.in_view,
                "note": "segments follow one person each (a change: a jump of the hip mid-point or of the body size "
                "in the image); frames are 0-based rows of the tables",
            },
            "timings": timings,
            "outputs": {"dir": str(outdir), "files": files},
        }
    )


# ---------------------------------------------------------------------------------------------------------------
# output folder: checked before any work, written beside it, moved into place at the end
# ---------------------------------------------------------------------------------------------------------------
STAGING_PREFIX = ".physiopose-partial-"
"""Name prefix of the temporary folder a run is written into, beside its output folder."""


def input_identity(source: str | Path, kind: str = "video") -> str:
    """What names an input for :func:`default_outdir`: a file's absolute resolved path, ``camera:N`` as is."""
    if kind == "webcam" or str(source).startswith("camera:"):
        return str(source)
    return str(Path(source).expanduser().resolve())


def _run_input(folder: Path) -> str | None:
    """The input of the run in ``folder`` (its summary.json), None when there is no readable summary."""
    try:
        doc = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        inp = doc["input"]
        return str(inp.get("path_resolved") or input_identity(inp["path"], inp.get("kind", "video")))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def default_outdir(source: str | Path, kind: str = "video", root: str | Path = "runs") -> tuple[Path, str | None]:
    """The default output folder of an input, never shared by two inputs: ``runs/<stem>``, or, when that folder
    holds anything else than a run of this same input (another ``demo.mp4``, or files without a summary.json),
    ``runs/<stem>-<8 hex digits of the input's path>`` (the same name every time for that input). Returns
    ``(folder, note)``; the note (one line) says why the name was derived, None when it was not."""
    ident = input_identity(source, kind)
    stem = ident.replace(":", "") if ident.startswith("camera:") else Path(ident).stem
    plain = Path(root) / stem
    if not plain.exists() or (plain.is_dir() and not any(plain.iterdir())) or _run_input(plain) == ident:
        return plain, None
    import hashlib

    derived = Path(root) / f"{stem}-{hashlib.sha1(ident.encode('utf-8')).hexdigest()[:8]}"
    other = _run_input(plain)
    what = f"the run of {other}" if other else "other files"
    return derived, f"{plain} holds {what}: this run of {ident} goes to {derived} (-o names the folder)"


def check_outdir(outdir: str | Path, overwrite: bool = False) -> Path:
    """Refuse an output folder before any work: under a file, not writable, or holding files (without
    ``overwrite``). Returns the folder as a :class:`Path` (not created)."""
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {out} is an existing file, not a folder")
    existing = next((p for p in (out, *out.parents) if p.exists()), Path("."))
    if not existing.is_dir():
        raise ValueError(f"output folder {out} cannot be created: {existing} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"output folder {out} already holds files (an earlier run?); give --overwrite to replace them")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise PermissionError(f"output folder {out} cannot be written: {existing} is not writable")
    return out


@contextlib.contextmanager
def staged_outdir(outdir: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """A temporary folder beside ``outdir`` to write a run into; moved into place when the block ends without an
    error (the previous folder's files are then removed, so no stale file remains). On an error or Ctrl-C the
    temporary folder is removed and the previous folder is left as it was."""
    out = check_outdir(outdir, overwrite)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{out.name}-", dir=out.parent))
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)
    except OSError as exc:
        raise PermissionError(f"output folder {out} cannot be written: {exc.strerror or exc}") from None
    try:
        yield tmp
        out = check_outdir(out, overwrite)  # someone else may have written there meanwhile
        old = None
        if out.exists():
            old = out.parent / f"{STAGING_PREFIX}{out.name}-old-{os.getpid()}"
            os.replace(out, old)
        try:
            os.replace(tmp, out)
        except OSError:
            if old is not None:
                os.replace(old, out)
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


COMPLETE_MARKER = "summary.json"
"""The file that marks a finished run folder (see :func:`completed_run_summary`)."""


def completed_run_summary(outdir: str | Path) -> dict[str, Any] | None:
    """The ``summary.json`` of a finished run folder, or None when ``outdir`` is not one (``physiopose batch``
    skips the finished ones). :func:`write_outputs` writes :data:`COMPLETE_MARKER` last, into the staging folder,
    and :func:`staged_outdir` moves the folder to its name only after that: a folder at its final name whose
    summary reads and whose listed output files are all there is complete."""
    path = Path(outdir) / COMPLETE_MARKER
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
        files = summary["outputs"]["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(files, list) or not all((path.parent / str(f)).exists() for f in files):  # person-<id>/
        return None
    return summary


# ---------------------------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------------------------
def write_landmark_files(outdir: Path, run: RunData, person: np.ndarray | None = None) -> list[str]:
    """``landmarks.parquet`` and ``landmarks.csv`` (with its metadata side file) of a run; their names.
    ``person``: :func:`person_ids` when already computed."""
    d, r = run.data, run.result
    ids = person_ids(run) if person is None else person
    seq = pio.LandmarkSequence(
        time_s=d.time_s,
        normalized=d.normalized,
        world=d.world,
        visibility=d.visibility,
        fps=run.fps,
        refined=r.world,
        refined_camera=r.camera_frame,
        width=d.width,
        height=d.height,
    )
    names = []
    for name in ("landmarks.parquet", "landmarks.csv"):
        pio.write_landmarks(outdir / name, seq, width=d.width, height=d.height, fps=run.fps, person=ids)
        names.append(name)
    names.append(pio.csv_meta_path(outdir / "landmarks.csv").name)  # the CSV's metadata (a plain CSV)
    return names


def write_outputs(
    outdir: str | Path,
    run: RunData,
    *,
    video: str | Path | None = None,
    bone_ratios_file: str | Path | None = None,
    overlay: bool = True,
    report: bool = True,
    progress: bool | None = None,
    final_dir: str | Path | None = None,
    pdf: bool = False,
) -> dict[str, Any]:
    """Write every output file into ``outdir`` (created); returns the summary dict (also in summary.json).

    ``final_dir``: where the folder will be moved to (:func:`staged_outdir`), recorded in the summary. ``pdf``:
    also the printable ``report.pdf`` (:func:`physiopose.clinical_report.write_pdf`)."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    d, r = run.data, run.result
    files: list[str] = []
    t0 = time.perf_counter()
    person = person_ids(run)  # the collected per-frame columns, computed once for every table
    files += write_landmark_files(out, run, person)
    qual = frame_quality(run)
    table = angles_table(run, qual, person)
    table.to_csv(out / "angles.csv", index=False, lineterminator="\n")
    (out / "angles.csv.meta.json").write_text(json.dumps(angles_meta(run), indent=2) + "\n", encoding="utf-8")
    bones_table(run, person).to_csv(out / "bones.csv", index=False, lineterminator="\n")
    files += ["angles.csv", "angles.csv.meta.json", "bones.csv"]
    pio.write_trc(out / "refined.trc", d.time_s, r.world, LANDMARK_NAMES, units="m", data_rate=run.fps)
    pio.write_mot(out / "angles.mot", d.time_s, {k: r.angles[k] for k in ANGLE_NAMES}, in_degrees=True)
    files += ["refined.trc", "angles.mot"]
    state = r.bone_ratios.to_dict()
    pio.write_bone_ratios(out / "bone_ratios.json", state, run.participant)
    files.append("bone_ratios.json")
    if bone_ratios_file is not None:
        pio.write_bone_ratios(bone_ratios_file, state, run.participant)
    run.timings["files_s"] = time.perf_counter() - t0

    if overlay and video is not None:
        from physiopose.overlay import write_overlay

        t0 = time.perf_counter()
        with progress_bar("Overlay", d.n_frames, progress) as bar, silenced_native_stderr():
            write_overlay(
                video,
                out / "overlay.mp4",
                d.normalized,
                d.visibility,
                r.camera_frame,
                r.camera,
                r.angles,
                fps=d.fps or run.fps,
                time_s=d.time_s,
                max_frames=d.n_frames,
                on_frame=bar.advance,
                rotate=d.rotate_deg,
            )
        files.append("overlay.mp4")
        run.timings["overlay_s"] = time.perf_counter() - t0

    summary = summary_dict(
        run,
        Path(final_dir) if final_dir is not None else out,
        files + ["summary.json"] + (["report.html"] if report else []) + (["report.pdf"] if pdf else []),
        qual,
    )
    if report:
        from physiopose.clinical_report import write_report

        t0 = time.perf_counter()
        write_report(out / "report.html", run, summary)
        run.timings["report_s"] = time.perf_counter() - t0
        summary["timings"]["report_s"] = run.timings["report_s"]
    if pdf:
        from physiopose.clinical_report import write_pdf

        t0 = time.perf_counter()
        write_pdf(out / "report.pdf", summary, table)
        summary["timings"]["report_pdf_s"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return summary


PERSON_FOLDER = "person-{id}"
"""Sub-folder of each person's run with ``--all-people``."""


def write_people_summary(
    outdir: str | Path, final_dir: str | Path, data: LandmarkData, runs: list[tuple[Segment, dict[str, Any]]], in_view
) -> dict[str, Any]:
    """The top-level ``summary.json`` of an ``--all-people`` run: the input, the people (tracks with their frame
    ranges) and, for each, its folder and a few figures of its own ``summary.json``."""
    people = []
    for seg, summary in runs:
        s = summary["summary"]
        people.append(
            {
                "id": seg.id,
                "folder": PERSON_FOLDER.format(id=seg.id),
                "frames": [seg.first_frame, seg.last_frame],
                "frames_with_person": s["frames_with_person"],
                "mean_box": [round(v, 4) for v in seg.box],
                "mean_hip": [round(v, 4) for v in seg.hip],
                "bone_ratios_final": s["bone_ratios_final"],
                "mean_angles_deg": s["mean_angles_deg"]["refined"],
            }
        )
    files = [p["folder"] + "/" for p in people] + ["summary.json"]
    doc = pio.to_jsonable(
        {
            "physiopose_version": physiopose.__version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "input": {
                "kind": data.kind,
                "path": data.source,
                "path_resolved": input_identity(data.source, data.kind),
                "width": data.width,
                "height": data.height,
                "frames": data.n_frames,
                "rotation_deg_applied": data.rotation_deg,
                "rotate_deg": data.rotate_deg,
            },
            "people": {
                "all_people": True,
                "runs": people,
                "in_view": in_view,
                "note": "each person refined separately into its own folder (own bone ratios, full outputs); frames "
                "are 0-based rows of the tables",
            },
            "outputs": {"dir": str(final_dir), "files": files},
        }
    )
    Path(outdir, "summary.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return doc


# ---------------------------------------------------------------------------------------------------------------
# webcam
# ---------------------------------------------------------------------------------------------------------------
def display_available() -> bool:
    """True if a window can be shown (a desktop session; on Linux DISPLAY or WAYLAND_DISPLAY is set)."""
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def capture_webcam(
    index: int,
    *,
    model: str | Path | None = None,
    max_frames: int | None = None,
    max_seconds: float | None = None,
    intrinsics: str | Path | None = None,
    camera_name: str | None = None,
    hfov_deg: float | None = None,
    bone_ratios: BoneRatioState | None = None,
    height_m: float | None = None,
    overlay_path: str | Path | None = None,
    show: bool | None = None,
    rotate: int = 0,
    config: RefinementConfig = DEFAULT_CONFIG,
) -> LandmarkData:
    """BlazePose + live refinement on a camera until ``q``/Esc in the window, Ctrl-C, or a frame/time limit.

    With a display, a window shows the refined skeleton (:class:`physiopose.Refiner`, causal, as the frames
    arrive). ``overlay_path`` records the annotated frames; ``rotate`` turns the frames clockwise first. Returns
    the landmarks for the offline pass (:func:`refine_landmarks`) that writes the files.

    Raises:
        RuntimeError: the camera cannot be opened.
    """
    quiet_native_logs()
    import cv2

    from physiopose.capture import LandmarkStream
    from physiopose.overlay import draw_frame, project_refined

    show = display_available() if show is None else show
    with silenced_native_stderr():
        stream = LandmarkStream(int(index), model, max_frames=max_frames, return_images=True, rotate=rotate)
    frames = []
    refiner = None
    writer = None
    window = f"physiopose - camera {index} (q to stop)"
    t_start = time.monotonic()
    try:
        with stream, progress_bar(f"camera {index}", None) as bar:
            for fr in stream:
                frames.append(fr)
                bar.advance()
                img = fr.image
                assert img is not None  # the stream was opened with return_images=True
                if refiner is None:
                    h, w = img.shape[:2]
                    cam, _ = make_camera(w, h, intrinsics=intrinsics, camera_name=camera_name, hfov_deg=hfov_deg)
                    fps = stream.fps if math.isfinite(stream.fps) and stream.fps > 0 else DEFAULT_FPS
                    refiner = Refiner(cam, fps, bone_ratios, height_m, config_for_fps(fps, config))
                    if overlay_path is not None:
                        Path(overlay_path).parent.mkdir(parents=True, exist_ok=True)
                        writer = cv2.VideoWriter(str(overlay_path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
                res = refiner.step(fr.normalized, fr.world, fr.visibility) if fr.detected else refiner.step(None)
                proj = project_refined(res.camera_frame[None], cam)[0] if res.detected else None
                draw_frame(img, fr.normalized, fr.visibility, proj, res.angles if res.detected else None, fr.time_s)
                if writer is not None:
                    writer.write(img)
                fr.image = None  # keep memory flat on long sessions
                if show:
                    try:
                        cv2.imshow(window, img)
                        key = cv2.waitKey(1) & 0xFF
                    except cv2.error:  # headless OpenCV build
                        show = False
                        key = -1
                    if key in (ord("q"), 27):
                        break
                if max_seconds is not None and time.monotonic() - t_start >= max_seconds:
                    break
    except KeyboardInterrupt:
        pass
    finally:
        if writer is not None:
            writer.release()
        if show:
            with contextlib.suppress(Exception):
                cv2.destroyWindow(window)
    if not frames:
        raise RuntimeError(f"camera {index} delivered no frame")
    data = _stream_data(frames, stream, source=f"camera:{int(index)}", kind="webcam")
    data.rotate_deg = stream.rotate
    return data


# ---------------------------------------------------------------------------------------------------------------
# a run: its options, its messages, and the two entry points (`physiopose run`, `physiopose refine`)
# ---------------------------------------------------------------------------------------------------------------
MODELS: tuple[str, ...] = ("lite", "full", "heavy")
"""The BlazePose models shipped with physiopose (:attr:`RunOptions.model`; else the path of a MediaPipe ``.task``)."""

FACINGS: tuple[str, ...] = ("median", "camera")
"""Values of :attr:`RunOptions.facing`, the OpenSim heading (:func:`physiopose.opensim.run_opensim`)."""

ALL_PEOPLE_BONE_SOURCE = "initial (--all-people: each person starts from the initial ratios)"
"""``bone_ratios_source`` of each person's run with ``all_people``."""


def model_name(model: str | Path | None) -> str | None:
    """``--model`` as :func:`extract_video` takes it: None, one of :data:`MODELS` (any case) or the path of a
    ``.task`` file (ValueError for anything else; whether the file exists is checked by :func:`check_model_file`)."""
    if model is None:
        return None
    if str(model).lower() in MODELS:
        return str(model).lower()
    if Path(model).suffix.lower() != ".task":
        raise ValueError(f"--model must be lite, full, heavy or a MediaPipe .task file, got {str(model)!r}")
    return str(Path(model))


def check_model_file(model: str | None) -> None:
    """A ``.task`` model (:func:`model_name`) must be a file (FileNotFoundError); the shipped ones always are."""
    if model is not None and model not in MODELS and not Path(model).is_file():
        raise FileNotFoundError(f"model file not found: {Path(model)}")


def prior_name(prior: str | Path) -> str:
    """``--prior`` as the configuration records it: ``"default"``, ``"none"`` or a file's absolute path."""
    value = str(prior).strip()
    if value.lower() in ("none", "default"):
        return value.lower()
    return str(Path(value).expanduser().resolve())


def prior_config(prior: str | Path) -> RefinementConfig:
    """``--prior`` → the refinement configuration using it; a file is loaded (and checked) here, before any video
    is read, so that a bad file fails with a one-line reason."""
    from physiopose.engine.pipeline import resolve_prior

    value = prior_name(prior)
    if value not in ("none", "default"):
        resolve_prior(value)
    return DEFAULT_CONFIG.with_(prior=value)


def check_opensim_options(opensim: bool, mass_kg: float | None, facing: str) -> None:
    """``facing`` one of :data:`FACINGS`; ``mass_kg`` only with ``opensim`` (ValueError otherwise)."""
    if facing not in FACINGS:
        raise ValueError(f"--facing must be 'median' or 'camera', got {facing!r}")
    if not opensim and mass_kg is not None:
        raise ValueError("--mass-kg is for the OpenSim model: give it with --opensim")


@dataclass(frozen=True)
class RunOptions:
    """What one run does: the options of ``physiopose run`` (:func:`run_video`) and ``physiopose refine``
    (:func:`refine_file`), named as their flags (``overlay``, ``report``, ``people_scan`` are ``--no-overlay``,
    ``--no-report``, ``--no-people-scan`` the other way round) with the same defaults (docs/CLI.md).

    Checked when made (ValueError, one line, before any file is read): ``webcam`` with a video, landmarks or
    ``all_people``; ``intrinsics`` with ``hfov``; ``model`` (:func:`model_name`; not with ``all_people``);
    ``rotate`` (:func:`physiopose.capture.check_rotation`); ``person`` and ``frames`` (their syntax);
    ``all_people`` with the options that name one person (``person``, ``bone_ratios``, ``participant``) or with
    ``opensim``; ``facing`` and ``mass_kg`` (:func:`check_opensim_options`). Paths become :class:`Path`, ``model``
    and ``prior`` their canonical form (:func:`prior_name`: a file's absolute path). What needs the file system or
    other packages (the model file, the prior file, the opensim package, the output folder) is checked by the entry
    points first, still before any work.
    """

    video: Path | None = None
    """:func:`run_video`: the video (None: the bundled demo, or the camera ``webcam``); :func:`refine_file`: the
    video the landmarks come from, to draw ``overlay.mp4`` (None: no overlay)."""
    landmarks: Path | None = None
    """:func:`refine_file`: the landmark file (``.parquet``/``.csv`` long table or MediaPipe-style ``.json``)."""
    webcam: int | None = None
    """:func:`run_video`: a camera index instead of a video (live BlazePose and refinement, then the files)."""
    outdir: Path | None = None
    """The output folder (None: :func:`default_outdir`, with a note when its name is derived)."""
    intrinsics: Path | None = None
    camera_name: str | None = None
    hfov: float | None = None
    height_m: float | None = None
    participant: str | None = None
    bone_ratios: Path | None = None
    """A bone-ratio file: read at the start when it exists, written at the end (after the folder is in place)."""
    model: str | None = None
    max_frames: int | None = None
    overlay: bool = True
    report: bool = True
    pdf: bool = False
    people_scan: bool = True
    overwrite: bool = False
    person: str | None = None
    frames: str | None = None
    all_people: bool = False
    rotate: int = 0
    prior: str = "default"
    allow_truncated: bool = False
    opensim: bool = False
    mass_kg: float | None = None
    facing: str = "median"

    def __post_init__(self) -> None:
        from physiopose.capture import check_rotation

        for name in ("video", "landmarks", "outdir", "intrinsics", "bone_ratios"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                object.__setattr__(self, name, Path(value))
        self._check_input()
        check_opensim_options(self.opensim, self.mass_kg, self.facing)
        self._check_all_people()
        object.__setattr__(self, "rotate", check_rotation(self.rotate))
        object.__setattr__(self, "model", model_name(self.model))
        if self.all_people and self.model is not None:
            raise ValueError("--all-people uses the multi-person landmarker; it cannot be combined with --model")
        object.__setattr__(self, "prior", prior_name(self.prior))
        if self.person is not None:
            check_person_arg(self.person)
        if self.frames is not None:
            parse_frames(self.frames, 2**62)
        if self.intrinsics is not None and self.hfov is not None:
            raise ValueError("give either --intrinsics or --hfov, not both")

    def _check_input(self) -> None:
        if self.webcam is None:
            return
        if self.video is not None or self.all_people:
            raise ValueError(f"give either {'--all-people' if self.all_people else 'a VIDEO'} or --webcam, not both")
        if self.landmarks is not None:
            raise ValueError("give either LANDMARKS or --webcam, not both")
        if isinstance(self.webcam, bool) or self.webcam < 0:
            raise ValueError(f"--webcam must be a camera index (0, 1, …), got {self.webcam!r}")

    def _check_all_people(self) -> None:
        """``all_people`` measures everyone: options naming one person conflict with it."""
        if not self.all_people:
            return
        for given, name in (
            (self.person, "--person"),
            (self.bone_ratios, "--bone-ratios"),
            (self.participant, "--participant"),
        ):
            if given is not None:
                raise ValueError(f"--all-people refines everyone separately; {name} names one person: give either")
        if self.opensim:
            raise ValueError(
                "--all-people cannot be combined with --opensim: run `physiopose opensim OUTDIR/person-<id>`"
            )


class RunLog:
    """The notes and warnings of a run, one line each (whitespace folded): told to ``listener(kind, line)`` as they
    come (``kind`` is ``"note"`` or ``"warning"``; the CLI prints ``physiopose: <kind>: <line>`` on stderr) and
    kept: :attr:`warnings` go into each ``summary.json`` (``warnings``) and the report's quality box."""

    def __init__(self, listener: Callable[[str, str], object] | None = None):
        self.listener = listener
        self.notes: list[str] = []
        self.warnings: list[str] = []

    def note(self, message: str | None) -> None:
        """Something the run decided for the user (a derived folder name, a fitted calibration…); None: nothing."""
        if message:
            line = " ".join(str(message).split())
            self.notes.append(line)
            self._tell("note", line)

    def warn(self, message: str) -> None:
        """Something that makes the result doubtful (several people in view, a change of person, missing frames)."""
        line = " ".join(str(message).split())
        self.warnings.append(line)
        self._tell("warning", line)

    def _tell(self, kind: str, line: str) -> None:
        if self.listener is not None:
            self.listener(kind, line)


@dataclass
class RunOutcome:
    """What :func:`run_video` / :func:`refine_file` did."""

    outdir: Path
    """The run folder, in place."""
    summary: dict[str, Any]
    """Its ``summary.json`` as written (before the OpenSim step; with ``all_people`` the top-level one)."""
    run: RunData | None = None
    """The run (None with ``all_people``: see :attr:`people`)."""
    people: list[tuple[Path, dict[str, Any]]] = field(default_factory=list)
    """With ``all_people``: each person's folder and ``summary.json``."""
    opensim: Any = None
    """With ``opensim``: the :class:`physiopose.opensim.OpenSimResult`."""


@dataclass(frozen=True)
class RunPlan:
    """How the landmarks of one run are refined and written, resolved from :class:`RunOptions` by the entry
    point before any landmark is read (:func:`refine_and_write` takes it)."""

    camera: tuple[Camera, dict[str, Any]] | None
    """:func:`make_camera`'s camera and summary entry (None until a camera's first frame gives the size)."""
    config: RefinementConfig
    bone_state: BoneRatioState | None
    bone_source: str
    participant: str | None
    height_m: float | None
    overlay_video: Path | None
    """The video to draw ``overlay.mp4`` from (None: no overlay)."""
    report: bool
    pdf: bool
    frames: str | None
    person: str | None
    """``--person`` applied to the landmarks (the people seen in turn); None when the person was chosen among
    those in view (a video's multi-person pass) or with ``all_people``."""

    def for_everyone(self) -> RunPlan:
        """The plan of each person's run with ``all_people``: initial bone ratios, no participant, no person."""
        return dataclasses.replace(
            self, bone_state=None, bone_source=ALL_PEOPLE_BONE_SOURCE, participant=None, person=None
        )


def _prepare(options: RunOptions, source: str | Path, kind: str, log: RunLog) -> tuple[Path, RunPlan]:
    """What fails before any work and needs more than the options: the opensim package, the prior and model
    files, the output folder (named by :func:`default_outdir` when not given), the bone-ratio file (read). Returns
    the folder and the plan, without a camera, an overlay or a person yet (the entry point adds them)."""
    if options.opensim:
        from physiopose.opensim import import_opensim

        import_opensim()
    config = prior_config(options.prior)
    check_model_file(options.model)
    if options.outdir is not None:
        out = options.outdir
    else:
        out, derived = default_outdir(source, kind)
        log.note(derived)
    check_outdir(out, options.overwrite)
    bone_state, bone_source = load_bone_ratios(options.bone_ratios, options.participant)
    plan = RunPlan(
        camera=None,
        config=config,
        bone_state=bone_state,
        bone_source=bone_source,
        participant=options.participant,
        height_m=options.height_m,
        overlay_video=None,
        report=options.report,
        pdf=options.pdf,
        frames=options.frames,
        person=None,
    )
    return out, plan


def _camera_of(
    options: RunOptions, data_or_size: Any, log: RunLog, first_note: str | None = None
) -> tuple[Camera, dict[str, Any]]:
    """:func:`make_camera` for the options and a recording (or a probe's size), made before any work; the notes
    ``first_note`` (the video's rotation) and, when a calibration was fitted to the size, that one."""
    camera = make_camera(
        data_or_size.width,
        data_or_size.height,
        intrinsics=options.intrinsics,
        camera_name=options.camera_name,
        hfov_deg=options.hfov,
        normalized=getattr(data_or_size, "normalized", None),
        world=getattr(data_or_size, "world", None),
    )
    log.note(first_note)
    log.note(camera[1].get("note"))
    return camera


def run_video(
    options: RunOptions, log: RunLog | None = None, on_written: Callable[[RunOutcome], None] | None = None
) -> RunOutcome:
    """``physiopose run``: BlazePose on a video (the bundled demo when ``options.video`` is None) or a camera,
    refinement and every output file, staged beside ``outdir`` and moved into place (:func:`staged_outdir`); then
    the bone-ratio file and, with ``opensim``, the OpenSim step.

    The landmarks flow down once: checked (:class:`RunOptions`; then the opensim package, the prior and model
    files, the output folder, the bone-ratio file; the video probed and the camera made before BlazePose), read
    (:func:`video_landmarks`; every person with ``all_people``), refined (:func:`refine_and_write`:
    ``--frames``/``--person``, :func:`refine_landmarks`), written (:func:`write_outputs`).
    ``log`` gets the notes and warnings; ``on_written(outcome)`` is called once the folder is in place, before the
    OpenSim step (the CLI prints the summary there).

    Raises:
        ValueError: before any work, for bad options, files or folders (also ``FileNotFoundError``,
            ``PermissionError``, ``RuntimeError``, ``ImportError``, as the case is).
        NoPersonError: no frame has a person.
    """
    log = RunLog() if log is None else log
    if options.landmarks is not None:
        raise ValueError("run_video reads a video or a camera: refine a landmark file with refine_file")
    path = None if options.webcam is not None else (options.video or bundled_demo())
    if path is None:
        out, plan = _prepare(options, f"camera:{options.webcam}", "webcam", log)
        if options.intrinsics is not None:
            read_intrinsics(options.intrinsics, options.camera_name)  # a bad file fails before the camera opens
        plan = dataclasses.replace(plan, person=options.person)  # a video's is chosen among those in view
    else:
        out, plan = _prepare(options, path, "video", log)
        probe = probe_video(path, options.rotate)
        camera = _camera_of(options, probe, log, probe.rotation_note)
        plan = dataclasses.replace(plan, camera=camera, overlay_video=path if options.overlay else None)
    with staged_outdir(out, options.overwrite) as stage:
        if path is None:
            data = capture_webcam_for(options, plan, stage)
            plan = dataclasses.replace(plan, camera=_camera_of(options, data, log))
            outcome = _one_run(data, stage, out, plan, log, None)
        elif options.all_people:
            found = extract_people(path, max_frames=options.max_frames, rotate=options.rotate)
            everyone = [(t, found.pick(t)) for t in found.tracks]
            for _, d in everyone:
                d.rotation_deg = probe.rotation_deg
            outcome = refine_everyone(everyone, stage, out, plan.for_everyone(), log, str(path), found.to_dict())
        else:
            data, in_view = video_landmarks(path, options, log)
            data.rotation_deg = probe.rotation_deg
            outcome = _one_run(data, stage, out, plan, log, in_view)
    return _finish(outcome, options, on_written)


def refine_file(
    options: RunOptions, log: RunLog | None = None, on_written: Callable[[RunOutcome], None] | None = None
) -> RunOutcome:
    """``physiopose refine``: a landmark file (``options.landmarks``) refined and written as :func:`run_video`
    writes a video's run (``options.video``, when given, only draws ``overlay.mp4``); with ``all_people`` each
    person seen in turn (:func:`physiopose.people.person_segments`) into ``person-<id>/``. Raises as
    :func:`run_video`; ValueError for the options that are a video's only (``webcam``, ``model``, ``max_frames``,
    ``rotate``)."""
    log = RunLog() if log is None else log
    if options.landmarks is None:
        raise ValueError("refine_file refines a landmark file: give RunOptions(landmarks=...)")
    video_only = {"webcam": None, "model": None, "max_frames": None, "rotate": 0}
    for name, default in video_only.items():
        if getattr(options, name) != default:
            raise ValueError(f"{name} is for a video (run_video); a landmark file has no frames to read")
    out, plan = _prepare(options, options.landmarks, "landmarks", log)
    data = load_landmark_file(options.landmarks)
    camera = _camera_of(options, data, log)
    overlay = options.video if options.overlay else None
    plan = dataclasses.replace(plan, camera=camera, overlay_video=overlay, person=options.person)
    with staged_outdir(out, options.overwrite) as stage:
        if options.all_people:  # the people seen in turn, each into person-<id>/
            segs = person_segments(data.normalized, data.width, data.height)
            everyone = [(seg, keep_frames(data, seg.start, seg.stop)) for seg in segs]
            in_view = {"tracks": [seg.to_dict() for seg in segs], "frame_step": 1, "model": data.model}
            outcome = refine_everyone(everyone, stage, out, plan.for_everyone(), log, str(options.landmarks), in_view)
        else:
            outcome = _one_run(data, stage, out, plan, log, None)
    return _finish(outcome, options, on_written)


def capture_webcam_for(options: RunOptions, plan: RunPlan, stage: Path) -> LandmarkData:
    """:func:`capture_webcam` with the run's options; the live overlay is recorded into the staging folder."""
    return capture_webcam(
        options.webcam,  # type: ignore[arg-type]  # run_video calls this only with a camera
        model=options.model,
        max_frames=options.max_frames,
        intrinsics=options.intrinsics,
        camera_name=options.camera_name,
        hfov_deg=options.hfov,
        bone_ratios=plan.bone_state,
        height_m=options.height_m,
        overlay_path=stage / "overlay.mp4" if options.overlay else None,
        rotate=options.rotate,
        config=plan.config,
    )


def _one_run(
    data: LandmarkData, stage: Path, out: Path, plan: RunPlan, log: RunLog, in_view: dict[str, Any] | None
) -> RunOutcome:
    run, summary = refine_and_write(data, stage, out, plan, log, in_view)
    return RunOutcome(out, summary, run)


def _finish(outcome: RunOutcome, options: RunOptions, on_written: Callable[[RunOutcome], None] | None) -> RunOutcome:
    """After the folder is in place: the bone-ratio file, ``on_written``, the OpenSim step."""
    if options.bone_ratios is not None and outcome.run is not None:
        run = outcome.run
        pio.write_bone_ratios(options.bone_ratios, run.result.bone_ratios.to_dict(), options.participant)
    if on_written is not None:
        on_written(outcome)
    if options.opensim:
        outcome.opensim = opensim_step(
            outcome.outdir,
            height_m=options.height_m,
            mass_kg=options.mass_kg,
            facing=options.facing,
            report=options.report,
        )
    return outcome


def video_landmarks(path: Path, options: RunOptions, log: RunLog) -> tuple[LandmarkData, dict[str, Any] | None]:
    """A video's landmarks: the chosen person's (``person``: the multi-person landmarker on every frame), else
    BlazePose's, and (``people_scan``) a look for several people in view; the second value is what goes into
    summary.json → ``people.in_view`` (``{"scan": …, "chosen": …}``). Fewer frames decoded than the video declares:
    refused, or a warning with ``allow_truncated``."""
    if options.person is not None:
        data, in_view = one_of_several(path, options, log)
    else:
        data = extract_video(path, options.model, max_frames=options.max_frames, rotate=options.rotate)
        in_view = None
    short = truncation_message(path, data.n_frames, data.declared_frames, options.max_frames)
    if short is not None:
        if not options.allow_truncated:
            raise ValueError(f"{short}; give --allow-truncated to measure the frames that decode")
        log.warn(short + " (--allow-truncated: measuring the frames that decode)")
    if options.person is None and options.people_scan:
        in_view = scan_for_people(path, data.n_frames, options, log)
    return data, in_view


def one_of_several(path: Path, options: RunOptions, log: RunLog) -> tuple[LandmarkData, dict[str, Any]]:
    """``person`` on a video: the multi-person landmarker on every frame, identities kept, one person's landmarks."""
    if options.model is not None:
        raise ValueError(
            "--person on a video uses the multi-person landmarker built from mediapipe's models; "
            "it cannot be combined with --model"
        )
    person = str(options.person)
    found = extract_people(path, max_frames=options.max_frames, rotate=options.rotate)
    track = choose_segment(found.tracks, person)
    listed = "; ".join(f"{t.id} at x,y {t.hip[0]:.2f},{t.hip[1]:.2f} frames {t.frames_text}" for t in found.tracks)
    log.note(f"--person {person}: person {track.id} of {len(found.tracks)} in view ({listed})")
    chosen = {"person": person, "person_id": track.id, "person_frames": track.frames_text}
    return found.pick(track), {"scan": found.to_dict(), "chosen": chosen}


def scan_for_people(path: Path, n_frames: int, options: RunOptions, log: RunLog) -> dict[str, Any] | None:
    """Several people in view at once (:func:`scan_people`)? One warning with the frame ranges and where each one
    is. Best effort: when the scan cannot run, a note and the single-person run stands (None)."""
    try:
        scan = scan_people(path, n_frames=n_frames, max_frames=options.max_frames, rotate=options.rotate)
    except (ImportError, RuntimeError, ValueError, OSError) as exc:
        log.note(f"could not look for several people in view ({exc}); --no-people-scan skips this")
        return None
    if scan.together:
        ranges = ", ".join(f"{a}-{b}" for a, b in scan.together)
        where = "; ".join(f"{t.id} at x,y {t.hip[0]:.2f},{t.hip[1]:.2f} frames {t.frames_text}" for t in scan.tracks)
        log.warn(
            f"several people in view at once (frames {ranges}; one frame in {scan.step} looked at): BlazePose "
            f"follows one of them. People: {where}. Measure one with --person X,Y (or largest, center)"
        )
    return {"scan": scan.to_dict()}


def select_people(
    data: LandmarkData, person: str | None, frames: str | None, log: RunLog
) -> tuple[LandmarkData, dict[str, Any], list[Segment] | None]:
    """Apply ``frames`` (A:B), then ``person`` (among the people seen in turn); warn in one line when the tracked
    person changes and nobody was chosen. Returns the landmarks, summary.json's ``people.selection``, and the
    people seen in turn in the landmarks returned (None when choosing a person changed them)."""
    selection: dict[str, Any] = {}
    if frames is not None:
        a, b = parse_frames(frames, data.n_frames)
        data = keep_frames(data, a, b)
        selection["frames"] = [a, b]
    segs = person_segments(data.normalized, data.width, data.height)
    if person is not None:
        seg = choose_segment(segs, person)
        data = keep_frames(data, seg.start, seg.stop)
        selection.update(
            person=person, person_id=seg.id, people_seen=[s.to_dict() for s in segs], person_frames=seg.frames_text
        )
        if len(segs) > 1:
            log.note(f"--person {person}: person {seg.id}, frames {seg.frames_text} (of: {changes_text(segs)})")
        return data, selection, None
    if len(segs) > 1:
        log.warn(
            f"the tracked person changes: {changes_text(segs)}. Each is refined separately (bone ratios "
            "restart); choose one with --person ID or --frames A:B"
        )
    return data, selection, segs


def refine_and_write(
    data: LandmarkData, stage: Path, out: Path, plan: RunPlan, log: RunLog, in_view: dict[str, Any] | None = None
) -> tuple[RunData, dict[str, Any]]:
    """One run: ``--frames``/``--person`` (:func:`select_people`), :func:`refine_landmarks`, every file into the
    staging folder ``stage`` (:func:`write_outputs`; moved to ``out`` by the caller). ``in_view``:
    ``{"scan": summary.json's people.in_view, "chosen": what goes into people.selection}``."""
    if plan.camera is None:
        raise ValueError("the run's camera is not known yet")  # pragma: no cover - run_video sets it
    cam, info = plan.camera
    data, selection, segments = select_people(data, plan.person, plan.frames, log)
    run = refine_landmarks(
        data,
        cam,
        camera_info=info,
        bone_ratios=plan.bone_state,
        bone_ratios_source=plan.bone_source,
        height_m=plan.height_m,
        participant=plan.participant,
        config=plan.config,
        segments=segments,
    )
    run.selection = selection
    run.warnings = list(log.warnings)
    if in_view is not None:
        run.in_view, chosen = in_view.get("scan", in_view), in_view.get("chosen")
        if chosen is not None:
            run.selection.update(chosen)
    video = plan.overlay_video
    summary = write_outputs(
        stage, run, video=video, overlay=video is not None, report=plan.report, final_dir=out, pdf=plan.pdf
    )
    return run, summary


def refine_everyone(
    everyone: list[tuple[Segment, LandmarkData]],
    stage: Path,
    out: Path,
    plan: RunPlan,
    log: RunLog,
    source: str,
    in_view: dict[str, Any],
) -> RunOutcome:
    """``all_people``: each person ``(segment, their landmarks)`` refined and written into ``person-<id>/``
    (:func:`refine_and_write`), then the top-level summary.json listing them (:func:`write_people_summary`)."""
    if not everyone:
        raise NoPersonError(f"no person detected in any frame of {source}")
    runs = []
    folders = []
    for seg, pdata in everyone:
        sub = PERSON_FOLDER.format(id=seg.id)
        chosen = {"person_id": seg.id, "person_frames": seg.frames_text, "all_people": True}
        _, summary = refine_and_write(pdata, stage / sub, out / sub, plan, log, {"scan": in_view, "chosen": chosen})
        runs.append((seg, summary))
        folders.append((out / sub, summary))
    top = write_people_summary(stage, out, everyone[0][1], runs, in_view)
    return RunOutcome(out, top, None, folders)


def opensim_step(
    run_dir: str | Path,
    *,
    height_m: float | None = None,
    mass_kg: float | None = None,
    facing: str = "median",
    report: bool = True,
    overwrite: bool = False,
) -> Any:
    """Scale an OpenSim model and run inverse kinematics on a run folder (:func:`physiopose.opensim.run_opensim`,
    with a progress bar), then record it in the folder's summary.json and (``report``) report.html; returns the
    :class:`physiopose.opensim.OpenSimResult`."""
    from physiopose import opensim as pos

    with progress_bar("OpenSim IK", None) as bar:
        res = pos.run_opensim(
            run_dir,
            height_m=height_m,
            mass_kg=mass_kg,
            facing=facing,
            progress=bar.advance,
            on_total=bar.set_total,
            overwrite=overwrite,
        )
    pos.update_run_summary(run_dir, res)
    if report:
        pos.update_run_report(run_dir, res)
    return res


LANDMARK_FILE_SUFFIXES: tuple[str, ...] = (".parquet", ".pq", ".csv", ".json")
"""What ``physiopose extract`` writes (:func:`physiopose.io.write_landmarks` picks the format by suffix)."""


def extract_file(
    video: str | Path,
    output: str | Path,
    *,
    model: str | None = None,
    max_frames: int | None = None,
    rotate: int = 0,
    allow_truncated: bool = False,
    log: RunLog | None = None,
) -> LandmarkData:
    """``physiopose extract``: BlazePose on a video (:func:`extract_video`) and its landmarks (normalized and world,
    the frame rate of :func:`choose_fps`) written to ``output`` (``.parquet``/``.csv``/``.json``). The suffix, the
    folder, the model and the video are checked before BlazePose; fewer frames decoded than the video declares
    are refused, or a warning with ``allow_truncated``. Returns the landmarks.

    Raises:
        NoPersonError: no frame has a person (nothing is written).
    """
    from physiopose.capture import check_rotation

    log = RunLog() if log is None else log
    out = Path(output)
    if out.suffix.lower() not in LANDMARK_FILE_SUFFIXES:
        raise ValueError(f"output must end in .parquet, .csv or .json, got {out.name!r}")
    model = model_name(model)
    check_model_file(model)
    check_rotation(rotate)
    if out.parent != Path(""):
        check_outdir(out.parent, overwrite=True)  # not under a file, writable: before BlazePose
    probe = probe_video(video, rotate)  # still images refused, rotation tag / rotate said
    log.note(probe.rotation_note)
    data = extract_video(video, model, max_frames=max_frames, rotate=rotate)
    short = truncation_message(video, data.n_frames, data.declared_frames, max_frames)
    if short is not None:
        if not allow_truncated:
            raise ValueError(f"{short}; give --allow-truncated to write the frames that decode")
        log.warn(short + " (--allow-truncated: writing the frames that decode)")
    if not data.detected.any():
        raise NoPersonError(f"no person detected in any of the {data.n_frames} frames of {video}")
    fps, _ = choose_fps(data.time_s, data.fps)
    seq = pio.LandmarkSequence(
        time_s=data.time_s,
        normalized=data.normalized,
        world=data.world,
        visibility=data.visibility,
        fps=fps,
        width=data.width,
        height=data.height,
    )
    pio.write_landmarks(out, seq, width=data.width, height=data.height, fps=fps)
    return data


PEOPLE_FILE_SUFFIXES: tuple[str, ...] = (".json", ".html", ".htm")
"""What ``physiopose people -o`` writes: the tracks as data (``.json``) or a page with a thumbnail of each person."""


def people_file(
    video: str | Path,
    output: str | Path | None = None,
    *,
    max_frames: int | None = None,
    rotate: int = 0,
    log: RunLog | None = None,
) -> PeoplePass:
    """``physiopose people``: every person in view (:func:`extract_people`) and, with ``output``, the tracks
    written as JSON (``{"video", "tracks", "several_in_view_frames"}``) or as a page with a thumbnail of each
    (:func:`physiopose.clinical_report.write_people_html`). The suffix and the folder are checked before the
    landmarker runs."""
    log = RunLog() if log is None else log
    out = None if output is None else Path(output)
    if out is not None:
        if out.suffix.lower() not in PEOPLE_FILE_SUFFIXES:
            raise ValueError(f"-o must end in .json or .html, got {out.name!r}")
        if out.parent != Path(""):
            check_outdir(out.parent, overwrite=True)  # not under a file, writable: before BlazePose
    log.note(probe_video(video, rotate).rotation_note)
    found = extract_people(video, max_frames=max_frames, rotate=rotate)
    if out is None:
        return found
    tracks = [t.to_dict() for t in found.tracks]
    together = found.to_dict()["several_in_view_frames"]
    if out.suffix.lower() == ".json":
        doc = {"video": str(video), "tracks": tracks, "several_in_view_frames": together}
        out.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    else:
        from physiopose.clinical_report import write_people_html

        write_people_html(out, str(video), tracks, track_thumbnails(video, found), together)
    return found
