"""The landmark sequence: physiopose's one recording type."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from physiopose.engine.skeleton import N_LANDMARKS

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pandas

from physiopose.io._common import (
    SOURCE_NORMALIZED,
    SOURCE_REFINED,
    SOURCE_REFINED_CAMERA,
    SOURCE_WORLD,
    PathLike,
    open_npz,
)
from physiopose.io.long_table import landmarks_to_frame

_Seq = TypeVar("_Seq", bound="LandmarkSequence")

NPZ_KEYS: tuple[str, ...] = ("normalized", "world", "visibility", "time_s", "fps", "width", "height")
"""The keys a landmark ``.npz`` (:meth:`LandmarkSequence.save_npz`) must hold; ``presence``, ``model`` and
``source`` are optional."""

# ----------------------------------------------------------------------------------------------------------
# the landmark sequence
# ----------------------------------------------------------------------------------------------------------


@dataclass
class LandmarkSequence:
    """A sequence of BlazePose landmarks: a video's BlazePose output (:func:`physiopose.capture.extract_landmarks`),
    or what a landmark table, JSON dump or ``.npz`` holds.

    Attributes:
        time_s: ``(T,)`` seconds, strictly increasing.
        normalized: ``(T, 33, 3)`` BlazePose normalized landmarks (x, y image fractions, z relative depth).
        world: ``(T, 33, 3)`` BlazePose world landmarks, metres, hip-centred, x right, y down, z away.
        visibility: ``(T, 33)`` in [0, 1] (from the normalized landmarks, else the world ones; NaN if neither).
        fps: the frame rate: a video's nominal (container) rate; for a landmark file the one it declares when
            the time stamps agree with it, else the one estimated from ``time_s`` (median step); ``None`` if
            neither is known.
        refined: ``(T, 33, 3)`` refined hip-centred landmarks (metres, BlazePose world axes), or ``None``.
        refined_camera: ``(T, 33, 3)`` refined camera-frame landmarks (metres), or ``None``.
        width, height: image size in pixels if the file records it, else ``None``.
        frame: ``(T,)`` frame numbers as stored (``0..T-1`` for files physiopose writes).
        presence: ``(T, 33)`` BlazePose presence in [0, 1], or ``None`` where the source does not report it.
        model, source: which pose model produced the landmarks and from what (a video path, ``camera:<index>``, a
            file); empty when unknown. E.g. ``"mediapipe-1.5.0:tasks.PoseLandmarker:pose_landmarker_full.task"``.
        elapsed_s: wall-clock seconds spent decoding the video and running BlazePose (NaN when read from a file);
            not compared.

    Rows of NaN (all 33 landmarks) mark frames with no person. This is the one recording type of physiopose:
    :class:`physiopose.synthetic.SyntheticRecording` is one with its ground truth added.
    """

    time_s: np.ndarray
    normalized: np.ndarray
    world: np.ndarray
    visibility: np.ndarray
    fps: float | None = None
    refined: np.ndarray | None = None
    refined_camera: np.ndarray | None = None
    width: int | None = None
    height: int | None = None
    # None (the default) becomes 0..T-1 in __post_init__, so after construction it is always an array
    frame: np.ndarray = field(default=None)  # type: ignore[arg-type]
    presence: np.ndarray | None = None
    model: str = ""
    source: str = ""
    elapsed_s: float = field(default=math.nan, compare=False)

    def __post_init__(self) -> None:
        self.time_s = np.asarray(self.time_s, dtype=float)
        T = self.time_s.shape[0]
        if self.frame is None:
            self.frame = np.arange(T, dtype=np.int64)
        self.frame = np.asarray(self.frame, dtype=np.int64)
        for name in ("normalized", "world", "refined", "refined_camera"):
            arr = getattr(self, name)
            if arr is None:
                continue
            arr = np.asarray(arr, dtype=float)
            if arr.shape != (T, N_LANDMARKS, 3):
                raise ValueError(f"LandmarkSequence.{name} must have shape ({T}, 33, 3), got {arr.shape}")
            setattr(self, name, arr)
        self.visibility = np.asarray(self.visibility, dtype=float)
        if self.visibility.shape != (T, N_LANDMARKS):
            raise ValueError(f"LandmarkSequence.visibility must have shape ({T}, 33), got {self.visibility.shape}")
        if self.frame.shape != (T,):
            raise ValueError(f"LandmarkSequence.frame must have shape ({T},), got {self.frame.shape}")
        if self.presence is not None:
            self.presence = np.asarray(self.presence, dtype=float)
            if self.presence.shape != (T, N_LANDMARKS):
                raise ValueError(f"LandmarkSequence.presence must have shape ({T}, 33), got {self.presence.shape}")

    @property
    def n_frames(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def detected(self) -> np.ndarray:
        """``(T,)`` bool: a person was found in the frame (finite normalized x, y and world landmarks)."""
        return np.isfinite(self.normalized[:, :, :2]).all(axis=(1, 2)) & np.isfinite(self.world).all(axis=(1, 2))

    def sources(self) -> dict[str, np.ndarray]:
        """The landmark arrays present, keyed by table source name; each ``(T, 33, 3)``."""
        out = {SOURCE_NORMALIZED: self.normalized, SOURCE_WORLD: self.world}
        if self.refined is not None:
            out[SOURCE_REFINED] = self.refined
        if self.refined_camera is not None:
            out[SOURCE_REFINED_CAMERA] = self.refined_camera
        return out

    def to_frame(self) -> pandas.DataFrame:
        """This sequence as a long landmark table (see :func:`landmarks_to_frame`)."""
        vis: dict[str, np.ndarray] = {SOURCE_NORMALIZED: self.visibility, SOURCE_WORLD: self.visibility}
        return landmarks_to_frame(self.time_s, self.sources(), vis, frame=self.frame)

    def save_npz(self, path: PathLike) -> None:
        """Write the landmarks as a compressed ``.npz`` (float32 arrays; keys as the attribute names, see
        :data:`NPZ_KEYS`); the format of BlazePose's cached output (``data/landmarks``). A missing ``presence`` is
        written as NaN; the frame rate and image size must be known."""
        if self.fps is None or self.width is None or self.height is None:
            raise ValueError("a landmark .npz needs the frame rate and the image size (fps, width, height)")
        T = self.n_frames
        presence = np.full((T, N_LANDMARKS), np.nan) if self.presence is None else self.presence
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            normalized=self.normalized.astype(np.float32),
            world=self.world.astype(np.float32),
            visibility=self.visibility.astype(np.float32),
            presence=presence.astype(np.float32),
            time_s=self.time_s.astype(np.float64),
            fps=np.float64(self.fps),
            width=np.int64(self.width),
            height=np.int64(self.height),
            model=np.str_(self.model),
            source=np.str_(self.source),
        )

    @classmethod
    def load_npz(cls: type[_Seq], path: PathLike) -> _Seq:
        """Read a file written by :meth:`save_npz` (arrays come back as float64; a file without ``presence``
        reads it as NaN, one without ``source`` as its own path)."""
        with open_npz(path, NPZ_KEYS, "landmark file") as z:
            T = len(z["time_s"])
            presence = z["presence"] if "presence" in z.files else np.full((T, N_LANDMARKS), np.nan)
            return cls(
                normalized=z["normalized"].astype(float),
                world=z["world"].astype(float),
                visibility=z["visibility"].astype(float),
                presence=presence.astype(float),
                time_s=z["time_s"].astype(float),
                fps=float(z["fps"]),
                width=int(z["width"]),
                height=int(z["height"]),
                model=str(z["model"]) if "model" in z.files else "",
                source=str(z["source"]) if "source" in z.files else str(path),
            )
