"""MediaPipe-style landmark JSON (``docs/FILES.md`` §2)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from physiopose.engine.skeleton import N_LANDMARKS

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass

from physiopose.io._common import (
    FORMAT_VERSION,
    JSON_KEYS,
    SOURCE_NORMALIZED,
    SOURCE_REFINED,
    SOURCE_REFINED_CAMERA,
    SOURCE_WORLD,
    SOURCES,
    LandmarkLimitError,
    PathLike,
    check_time,
    frame_rate_of,
    load_json,
    optional_int,
    to_json_list,
    write_text_atomic,
)
from physiopose.io.sequence import LandmarkSequence

# ----------------------------------------------------------------------------------------------------------
# MediaPipe-style JSON
# ----------------------------------------------------------------------------------------------------------


def _parse_json_landmarks(value: Any, where: str) -> tuple[np.ndarray, np.ndarray] | None:
    """``[33 × {x, y, z[, visibility][, presence]}]`` → ``((33, 3), (33,))``, or ``None`` for no person."""
    if value is None:
        return None
    if not isinstance(value, list):
        raise ValueError(f"{where} must be a list of 33 landmarks, got {type(value).__name__}")
    if len(value) == 0:
        return None
    if isinstance(value[0], list):  # MediaPipe Tasks: a list of poses; take the first person
        value = value[0]
        if len(value) == 0:
            return None
    if len(value) != N_LANDMARKS:
        raise ValueError(f"{where} has {len(value)} landmarks, expected 33")
    xyz = np.empty((N_LANDMARKS, 3))
    vis = np.empty(N_LANDMARKS)
    for i, lm in enumerate(value):
        if not isinstance(lm, Mapping):
            raise ValueError(f"{where}[{i}] must be an object with x, y, z, got {type(lm).__name__}")
        for k, axis in enumerate(("x", "y", "z")):
            if axis not in lm:
                raise ValueError(f"{where}[{i}] has no {axis!r}")
            xyz[i, k] = _json_float(lm[axis], f"{where}[{i}].{axis}")
        vis[i] = _json_float(lm.get("visibility", 1.0), f"{where}[{i}].visibility")
    return xyz, vis


def _json_float(value: Any, where: str) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where} must be a number or null, got {value!r}")
    return float(value)


def _json_frames(doc: Any, p: Path, max_frames: int | None) -> tuple[list[Mapping[str, Any]], dict[str, Any]]:
    """The frame objects of a landmark JSON document and its wrapper's ``fps``/``width``/``height`` (checked)."""
    meta: dict[str, Any] = {}
    if isinstance(doc, Mapping):
        if "frames" not in doc:
            raise ValueError(f"{p}: JSON object must have a 'frames' list (or the file must be a list of frames)")
        frames = doc["frames"]
        meta = {k: doc.get(k) for k in ("fps", "width", "height")}
    else:
        frames = doc
    if not isinstance(frames, list):
        raise ValueError(f"{p}: 'frames' must be a list of frame objects, got {type(frames).__name__}")
    if len(frames) == 0:
        raise ValueError(f"{p}: no frames")
    fps_meta = meta.get("fps")
    if fps_meta is not None and (
        isinstance(fps_meta, bool) or not isinstance(fps_meta, (int, float)) or not fps_meta > 0
    ):
        raise ValueError(f"{p}: 'fps' must be a positive number, got {fps_meta!r}")
    if max_frames is not None and len(frames) > max_frames:
        raise LandmarkLimitError(f"{p}: {len(frames)} frames, more than the limit of {max_frames}")
    for i, fr in enumerate(frames):  # before allocating (T, 33, 3) arrays for whatever the list holds
        if not isinstance(fr, Mapping):
            raise ValueError(f"{p}: frame {i} must be an object, got {type(fr).__name__}")
    return frames, meta


def _frame_time(fr: Mapping[str, Any], i: int, fps_meta: float | None, where: str) -> float:
    """Frame ``i``'s time: ``time_s``, else ``timestamp_ms`` / 1000, else ``i / fps`` of the wrapper."""
    if "time_s" in fr:
        return _json_float(fr["time_s"], f"{where} time_s")
    if "timestamp_ms" in fr:
        return _json_float(fr["timestamp_ms"], f"{where} timestamp_ms") / 1000.0
    if fps_meta is not None:
        return i / float(fps_meta)
    raise ValueError(f"{where} has neither 'time_s' nor 'timestamp_ms' (and the file gives no 'fps')")


def read_landmarks_json(path: PathLike, *, max_frames: int | None = None) -> LandmarkSequence:
    """Read a MediaPipe-style JSON dump (schema in ``docs/FILES.md``).

    Accepts a list of frames or ``{"fps": .., "width": .., "height": .., "frames": [...]}``. Each frame is an
    object with ``"time_s"`` (seconds) or ``"timestamp_ms"`` (milliseconds) — or neither when the wrapper gives
    ``fps`` (then ``time_s = i / fps``) — and ``"pose_landmarks"``/``"landmarks"``,
    ``"pose_world_landmarks"``/``"world_landmarks"`` (optionally ``"refined_world_landmarks"``,
    ``"refined_camera_landmarks"``): 33 × ``{x, y, z[, visibility][, presence]}``. Empty or missing landmark
    lists mean no person (NaN rows). ``presence`` is ignored; a missing ``visibility`` reads as 1.0; ``null``
    coordinates read as NaN. With ``max_frames``, more frames raise :class:`LandmarkLimitError`. Nothing is
    allocated per frame before every item has been checked to be a frame object.
    """
    p = Path(path)
    frames, meta = _json_frames(load_json(p, "landmark JSON"), p, max_frames)
    fps_meta = meta.get("fps")
    T = len(frames)
    time_s = np.empty(T)
    arrays = {s: np.full((T, N_LANDMARKS, 3), np.nan) for s in SOURCES}
    vis = {s: np.full((T, N_LANDMARKS), np.nan) for s in SOURCES}
    seen = {s: False for s in SOURCES}
    for i, fr in enumerate(frames):
        where = f"{p}: frame {i}"
        time_s[i] = _frame_time(fr, i, fps_meta, where)
        for s, (key, alts) in JSON_KEYS.items():
            present = [k for k in (key, *alts) if k in fr]
            if not present:
                continue
            seen[s] = True
            parsed = _parse_json_landmarks(fr[present[0]], f"{where} {present[0]}")
            if parsed is not None:
                arrays[s][i], vis[s][i] = parsed
    check_time(time_s, f"{p}: frame times")
    if not (seen[SOURCE_NORMALIZED] or seen[SOURCE_WORLD]):
        raise ValueError(f"{p}: no frame has 'pose_landmarks'/'landmarks' or 'pose_world_landmarks'/'world_landmarks'")
    visibility = np.where(np.isnan(vis[SOURCE_NORMALIZED]), vis[SOURCE_WORLD], vis[SOURCE_NORMALIZED])
    fps = frame_rate_of(time_s, fps_meta)
    return LandmarkSequence(
        time_s=time_s,
        normalized=arrays[SOURCE_NORMALIZED],
        world=arrays[SOURCE_WORLD],
        visibility=visibility,
        fps=fps,
        refined=arrays[SOURCE_REFINED] if seen[SOURCE_REFINED] else None,
        refined_camera=arrays[SOURCE_REFINED_CAMERA] if seen[SOURCE_REFINED_CAMERA] else None,
        width=optional_int(meta.get("width"), str(p), "width"),
        height=optional_int(meta.get("height"), str(p), "height"),
    )


def _json_landmark_list(xyz: np.ndarray, vis: np.ndarray | None) -> list[dict[str, float | None]]:
    if np.all(np.isnan(xyz)):
        return []
    pts = to_json_list(xyz)
    v = None if vis is None else to_json_list(vis)
    out: list[dict[str, float | None]] = []
    for i in range(N_LANDMARKS):
        d: dict[str, float | None] = dict(zip("xyz", pts[i], strict=True))
        if v is not None:
            d["visibility"] = v[i]
        out.append(d)
    return out


def encode_landmarks_json(
    seq: LandmarkSequence, *, width: int | None = None, height: int | None = None, fps: float | None = None
) -> str:
    """The text :func:`write_landmarks_json` writes (``width``, ``height``, ``fps`` default to the sequence's)."""
    if not isinstance(seq, LandmarkSequence):
        raise ValueError(f"landmark JSON needs a LandmarkSequence, got {type(seq).__name__}")
    width = seq.width if width is None else width
    height = seq.height if height is None else height
    fps = seq.fps if fps is None else fps
    check_time(seq.time_s)
    frames = []
    for i in range(seq.n_frames):
        fr: dict[str, Any] = {"frame": int(seq.frame[i]), "time_s": float(seq.time_s[i])}
        for s, arr in seq.sources().items():
            v = seq.visibility[i] if s in (SOURCE_NORMALIZED, SOURCE_WORLD) else None
            fr[JSON_KEYS[s][0]] = _json_landmark_list(arr[i], v)
        frames.append(fr)
    doc: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "fps": None if fps is None else float(fps),
        "width": optional_int(width, "write_landmarks_json", "width"),
        "height": optional_int(height, "write_landmarks_json", "height"),
        "frames": frames,
    }
    return json.dumps(doc, allow_nan=False, separators=(",", ":")) + "\n"


def write_landmarks_json(
    path: PathLike,
    seq: LandmarkSequence,
    *,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
) -> Path:
    """Write a :class:`LandmarkSequence` as MediaPipe-style JSON (schema in ``docs/FILES.md``).

    Writes ``{"format_version": 1, "fps", "width", "height", "frames": [{"frame", "time_s", "pose_landmarks",
    "pose_world_landmarks"[, "refined_world_landmarks"][, "refined_camera_landmarks"]}, ...]}``. A source whose
    33 landmarks are all NaN in a frame is written as ``[]`` (no person); isolated NaN coordinates as ``null``.
    The output is strict JSON (no NaN literals).
    """
    p = Path(path)
    write_text_atomic(p, encode_landmarks_json(seq, width=width, height=height, fps=fps))
    return p
