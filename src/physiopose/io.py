"""Reading and writing physiopose's files: landmarks, MediaPipe JSON, OpenSim TRC/MOT, intrinsics, bone ratios.

Every format is documented in ``docs/FILES.md``. In short:

* **Landmark tables** (``.parquet``, ``.csv``): long format, one row per frame × landmark × source, with the
  columns :data:`LANDMARK_COLUMNS`. A frame with no person keeps its 33 rows per source with NaN ``x, y, z``
  (and visibility), so gaps survive a round trip. Read back as a :class:`LandmarkSequence`.
* **MediaPipe-style JSON** (``.json``): a list of frames (optionally wrapped in ``{"fps", "width", "height",
  "frames"}``), each with a time and 33 ``{x, y, z, visibility}`` landmarks per source.
* **OpenSim** ``.trc`` (marker trajectories) and ``.mot`` (Storage, e.g. joint angles). TRC markers are rotated
  from BlazePose/camera axes (x right, y down, z away from the camera) to OpenSim's Y-up right-handed frame with
  :data:`BLAZEPOSE_TO_OPENSIM`: ``X_os = x, Y_os = −y, Z_os = −z`` (a 180° rotation about x).
* **Intrinsics** (``.json`` or Pose2Sim/OpenCV-style ``.toml``) → :class:`physiopose.camera.Camera`.
* **Bone-ratio state** (``.json``): the engine's ``BoneRatioState.to_dict()``, optionally keyed by participant.

pandas (and pyarrow for parquet) are imported only by the functions that need them (the ``io`` extra); the
JSON, TRC, MOT, intrinsics and bone-ratio functions need only numpy.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import numpy as np

from physiopose.camera import Camera
from physiopose.skeleton import LANDMARK_NAMES, N_LANDMARKS

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pandas

PathLike = Union[str, "os.PathLike[str]"]

# ----------------------------------------------------------------------------------------------------------
# constants
# ----------------------------------------------------------------------------------------------------------

LANDMARK_COLUMNS: tuple[str, ...] = ("frame", "time_s", "landmark", "name", "source", "x", "y", "z", "visibility")
"""The columns of a long-format landmark table, in file order."""

SOURCE_NORMALIZED = "blazepose_normalized"
SOURCE_WORLD = "blazepose_world"
SOURCE_REFINED = "refined"
SOURCE_REFINED_CAMERA = "refined_camera"
SOURCES: tuple[str, ...] = (SOURCE_NORMALIZED, SOURCE_WORLD, SOURCE_REFINED, SOURCE_REFINED_CAMERA)
"""Allowed values of the ``source`` column, in the order rows are written."""

FORMAT_VERSION = 1
"""Version of physiopose's own file layouts (landmark-table metadata, landmark JSON, bone-ratio files)."""

_PARQUET_META_KEY = b"physiopose"
_CSV_META_PREFIX = "# physiopose "
_TABLE_SUFFIXES = (".parquet", ".pq", ".csv", ".json")

# JSON keys per source: (key written, other keys accepted on read)
_JSON_KEYS: dict[str, tuple[str, tuple[str, ...]]] = {
    SOURCE_NORMALIZED: ("pose_landmarks", ("landmarks",)),
    SOURCE_WORLD: ("pose_world_landmarks", ("world_landmarks",)),
    SOURCE_REFINED: ("refined_world_landmarks", ("refined_landmarks",)),
    SOURCE_REFINED_CAMERA: ("refined_camera_landmarks", ()),
}

BLAZEPOSE_TO_OPENSIM: np.ndarray = np.diag([1.0, -1.0, -1.0])
"""Rotation taking BlazePose/camera axes (x right, y down, z away from the camera) to OpenSim axes
(X right in the image, Y up, Z toward the camera): ``p_os = BLAZEPOSE_TO_OPENSIM @ p``. It is its own inverse."""

UNITS_PER_M: dict[str, float] = {"m": 1.0, "mm": 1000.0, "cm": 100.0}
"""Length unit → units per metre: the one unit table (TRC files here, references in :mod:`physiopose.datasets`)."""


# ----------------------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------------------


def _require_file(path: PathLike, what: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} file not found: {p}")
    if not p.is_file():
        raise ValueError(f"{what} path is not a file: {p}")
    return p


def _num(value: float) -> str:
    """Shortest text that reads back as exactly ``value``; ``NaN`` for NaN; ``-0.0`` printed as ``0.0``."""
    v = float(value)
    if math.isnan(v):
        return "NaN"
    return repr(v + 0.0)


def _rate_text(rate: float) -> str:
    """A rate in Hz for a header, to 10 significant digits (``30``, ``29.97002997``): time-stamp jitter in an
    estimated rate (``30.000000000000007``) does not reach the file."""
    return format(float(rate), ".10g")


def _check_time(time_s: np.ndarray, what: str = "time_s") -> np.ndarray:
    t = np.asarray(time_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"{what} must be 1-D (T,), got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{what} must be finite; frame {int(np.argmin(np.isfinite(t)))} is {t[~np.isfinite(t)][0]}")
    if t.size > 1 and np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"{what} must be strictly increasing; frame {i + 1} ({t[i + 1]!r}) <= frame {i} ({t[i]!r})")
    return t


def estimate_fps(time_s: np.ndarray) -> float | None:
    """Frame rate from time stamps: ``1 / median(diff(time_s))``.

    Args:
        time_s: ``(T,)`` seconds.

    Returns:
        The rate in Hz, or ``None`` with fewer than two frames.
    """
    t = np.asarray(time_s, dtype=float)
    if t.size < 2:
        return None
    dt = float(np.median(np.diff(t)))
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"cannot estimate fps: median time step is {dt!r} s")
    return 1.0 / dt


def _frame_rate(time_s: np.ndarray, declared: float | None) -> float | None:
    """The declared frame rate when the time stamps agree with it (within 1 %), else the time stamps' estimate."""
    est = estimate_fps(time_s)
    if declared is not None and math.isfinite(float(declared)) and float(declared) > 0:
        if est is None or abs(est / float(declared) - 1.0) < 0.01:
            return float(declared)
    return est


def to_json_list(a: Any) -> Any:
    """An array as nested lists of floats with every non-finite value as None (strict JSON has no NaN)."""
    arr = np.asarray(a, dtype=float)
    finite = np.isfinite(arr)
    if finite.all():
        return arr.tolist()
    obj = arr.astype(object)
    obj[~finite] = None
    return obj.tolist()


def to_json_scalar(x: float) -> float | None:
    """``float(x)``, or None for NaN and ±inf."""
    f = float(x)
    return f if math.isfinite(f) else None


def to_jsonable(value: Any) -> Any:
    """Nested dicts/lists/NumPy values as plain JSON types; NaN and ±inf become None (strict JSON has neither).

    The one NumPy → JSON codec of physiopose (the service's :mod:`physiopose.service.codec` and the client use it).
    """
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json_list(value) if value.dtype.kind == "f" else to_jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return to_json_scalar(float(value))
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder, so readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = path.stat().st_mode & 0o777 if path.exists() else 0o644  # mkstemp's 0600 would hide the file
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _load_json(path: PathLike, what: str) -> Any:
    p = _require_file(path, what)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} file {p} is not valid JSON: {exc}") from None


def _import_pandas() -> Any:
    try:
        import pandas as pd
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("landmark tables need pandas: pip install 'physiopose[io]'") from exc
    return pd


# ----------------------------------------------------------------------------------------------------------
# landmark sequences and long tables
# ----------------------------------------------------------------------------------------------------------


@dataclass
class LandmarkSequence:
    """A sequence of BlazePose landmarks as read from a landmark table or JSON dump.

    Attributes:
        time_s: ``(T,)`` seconds, strictly increasing.
        normalized: ``(T, 33, 3)`` BlazePose normalized landmarks (x, y image fractions, z relative depth).
        world: ``(T, 33, 3)`` BlazePose world landmarks, metres, hip-centred, x right, y down, z away.
        visibility: ``(T, 33)`` in [0, 1] (from the normalized landmarks, else the world ones; NaN if neither).
        fps: frame rate estimated from ``time_s`` (median step), or the file's ``fps`` with fewer than two
            frames; ``None`` if neither is known.
        refined: ``(T, 33, 3)`` refined hip-centred landmarks (metres, BlazePose world axes), or ``None``.
        refined_camera: ``(T, 33, 3)`` refined camera-frame landmarks (metres), or ``None``.
        width, height: image size in pixels if the file records it, else ``None``.
        frame: ``(T,)`` frame numbers as stored (``0..T-1`` for files physiopose writes).
        presence: ``(T, 33)`` BlazePose presence in [0, 1], or ``None`` where the source does not report it.
        model, source: which pose model produced the landmarks and from what (a video path, ``camera:<index>``, a
            file); empty when unknown.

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


def _check_source_name(source: str) -> None:
    if source not in SOURCES:
        raise ValueError(f"unknown landmark source {source!r}; expected one of {', '.join(SOURCES)}")


def landmarks_to_frame(
    time_s: np.ndarray,
    sources: Mapping[str, np.ndarray],
    visibility: np.ndarray | Mapping[str, np.ndarray] | None = None,
    *,
    frame: np.ndarray | None = None,
) -> pandas.DataFrame:
    """Build a long-format landmark table.

    Args:
        time_s: ``(T,)`` seconds, finite and strictly increasing.
        sources: source name (one of :data:`SOURCES`) → ``(T, 33, 3)`` landmarks. NaN rows (no person) are kept.
        visibility: ``(T, 33)`` used for every source, or a mapping source → ``(T, 33)``; sources missing from
            the mapping (or ``None``) get NaN visibility.
        frame: ``(T,)`` frame numbers; default ``0..T-1``.

    Returns:
        DataFrame with the columns :data:`LANDMARK_COLUMNS` and ``T × 33 × len(sources)`` rows, ordered by frame,
        then source (in :data:`SOURCES` order), then landmark.
    """
    pd = _import_pandas()
    t = _check_time(time_s)
    T = t.shape[0]
    if not sources:
        raise ValueError("sources is empty: give at least one of " + ", ".join(SOURCES))
    frames = np.arange(T, dtype=np.int64) if frame is None else np.asarray(frame, dtype=np.int64)
    if frames.shape != (T,):
        raise ValueError(f"frame must have shape ({T},), got {frames.shape}")
    names = [s for s in SOURCES if s in sources]
    for s in sources:
        _check_source_name(s)

    def vis_for(source: str) -> np.ndarray:
        if visibility is None:
            v = None
        elif isinstance(visibility, Mapping):
            for key in visibility:
                _check_source_name(key)
            v = visibility.get(source)
        else:
            v = visibility
        if v is None:
            return np.full((T, N_LANDMARKS), np.nan)
        v = np.asarray(v, dtype=float)
        if v.shape != (T, N_LANDMARKS):
            raise ValueError(f"visibility for source {source!r} must have shape ({T}, 33), got {v.shape}")
        return v

    S = len(names)
    xyz = np.empty((T, S, N_LANDMARKS, 3))
    vis = np.empty((T, S, N_LANDMARKS))
    for k, s in enumerate(names):
        arr = np.asarray(sources[s], dtype=float)
        if arr.shape != (T, N_LANDMARKS, 3):
            raise ValueError(f"landmarks for source {s!r} must have shape ({T}, 33, 3), got {arr.shape}")
        xyz[:, k] = arr
        vis[:, k] = vis_for(s)
    n = T * S * N_LANDMARKS
    lm = np.tile(np.arange(N_LANDMARKS, dtype=np.int64), T * S)
    df = pd.DataFrame(
        {
            "frame": np.repeat(frames, S * N_LANDMARKS),
            "time_s": np.repeat(t, S * N_LANDMARKS),
            "landmark": lm,
            "name": np.asarray(LANDMARK_NAMES, dtype=object)[lm],
            "source": np.tile(np.repeat(np.asarray(names, dtype=object), N_LANDMARKS), T),
            "x": xyz[..., 0].reshape(n),
            "y": xyz[..., 1].reshape(n),
            "z": xyz[..., 2].reshape(n),
            "visibility": vis.reshape(n),
        },
        columns=list(LANDMARK_COLUMNS),
    )
    return df


def _validate_table(df: pandas.DataFrame, where: str) -> None:  # noqa: C901
    """Raise a one-line ValueError if ``df`` is not a valid long landmark table."""
    pd = _import_pandas()
    cols = list(df.columns)
    if set(cols) != set(LANDMARK_COLUMNS) or len(cols) != len(LANDMARK_COLUMNS):
        missing = [c for c in LANDMARK_COLUMNS if c not in cols]
        extra = [c for c in cols if c not in LANDMARK_COLUMNS]
        dup = sorted({c for c in cols if cols.count(c) > 1})
        parts = []
        if missing:
            parts.append(f"missing {missing}")
        if extra:
            parts.append(f"unexpected {extra}")
        if dup:
            parts.append(f"duplicated {dup}")
        raise ValueError(f"{where}: wrong columns ({'; '.join(parts)}); expected exactly {list(LANDMARK_COLUMNS)}")
    if len(df) == 0:
        raise ValueError(f"{where}: landmark table has no rows")
    for c in ("frame", "landmark"):
        if not pd.api.types.is_integer_dtype(df[c]):
            vals = pd.to_numeric(df[c], errors="coerce")
            if vals.isna().any() or not np.all(np.asarray(vals) == np.round(np.asarray(vals))):
                raise ValueError(f"{where}: column {c!r} must hold integers")
    for c in ("time_s", "x", "y", "z", "visibility"):
        if not pd.api.types.is_numeric_dtype(df[c]):
            bad = pd.to_numeric(df[c], errors="coerce").isna() & df[c].notna()
            example = df[c][bad].iloc[0] if bad.any() else df[c].iloc[0]
            raise ValueError(f"{where}: column {c!r} must be numeric, found {example!r}")
    lm = df["landmark"].astype(np.int64)
    out = (lm < 0) | (lm >= N_LANDMARKS)
    if out.any():
        raise ValueError(f"{where}: landmark index {int(lm[out].iloc[0])} out of range 0..32")
    srcs = df["source"].astype(str)
    unknown = sorted(set(srcs) - set(SOURCES))
    if unknown:
        raise ValueError(f"{where}: unknown source {unknown[0]!r}; expected one of {', '.join(SOURCES)}")
    expected_names = np.asarray(LANDMARK_NAMES, dtype=object)[lm.to_numpy()]
    bad_name = df["name"].astype(str).to_numpy() != expected_names
    if bad_name.any():
        i = int(np.argmax(bad_name))
        raise ValueError(
            f"{where}: landmark {int(lm.iloc[i])} is named {df['name'].iloc[i]!r}, expected {expected_names[i]!r}"
        )
    key = pd.DataFrame({"frame": df["frame"].astype(np.int64), "landmark": lm, "source": srcs})
    dup = key.duplicated()
    if dup.any():
        r = key[dup].iloc[0]
        raise ValueError(
            f"{where}: duplicated row for frame {int(r['frame'])}, landmark {int(r['landmark'])}, "
            f"source {r['source']!r}"
        )
    t = df["time_s"].astype(float)
    if not np.all(np.isfinite(t.to_numpy())):
        raise ValueError(f"{where}: column 'time_s' must be finite (a frame with no person still has a time)")
    per_frame = t.groupby(key["frame"]).agg(["min", "max"])
    incons = per_frame["min"] != per_frame["max"]
    if incons.any():
        f = int(per_frame.index[incons.to_numpy()][0])
        raise ValueError(f"{where}: frame {f} has more than one time_s value")


def _sequence_from_table(
    df: pandas.DataFrame, meta: Mapping[str, Any], where: str, max_frames: int | None = None, validated: bool = False
) -> LandmarkSequence:
    if not validated:  # read_landmarks_table has validated it already (seconds for a long recording)
        _validate_table(df, where)
    frame_col = df["frame"].astype(np.int64).to_numpy()
    frames, inverse = np.unique(frame_col, return_inverse=True)
    T = frames.shape[0]
    if max_frames is not None and T > max_frames:
        raise LandmarkLimitError(f"{where}: {T} frames, more than the limit of {max_frames}")
    time_s = np.empty(T)
    time_s[inverse] = df["time_s"].astype(float).to_numpy()
    _check_time(time_s, f"{where}: time_s (ordered by frame)")
    lm = df["landmark"].astype(np.int64).to_numpy()
    srcs = df["source"].astype(str).to_numpy()
    xyz = df[["x", "y", "z"]].astype(float).to_numpy()
    vis = df["visibility"].astype(float).to_numpy()
    arrays: dict[str, np.ndarray] = {}
    visib: dict[str, np.ndarray] = {}
    for s in SOURCES:
        sel = srcs == s
        if not sel.any():
            continue
        a = np.full((T, N_LANDMARKS, 3), np.nan)
        v = np.full((T, N_LANDMARKS), np.nan)
        a[inverse[sel], lm[sel]] = xyz[sel]
        v[inverse[sel], lm[sel]] = vis[sel]
        arrays[s] = a
        visib[s] = v
    for s in (SOURCE_NORMALIZED, SOURCE_WORLD):
        if s not in arrays:
            raise ValueError(
                f"{where}: no rows with source {s!r}; a landmark file needs both "
                f"{SOURCE_NORMALIZED!r} and {SOURCE_WORLD!r}"
            )
    visibility = np.where(np.isnan(visib[SOURCE_NORMALIZED]), visib[SOURCE_WORLD], visib[SOURCE_NORMALIZED])
    fps = _frame_rate(time_s, meta.get("fps"))
    return LandmarkSequence(
        time_s=time_s,
        normalized=arrays[SOURCE_NORMALIZED],
        world=arrays[SOURCE_WORLD],
        visibility=visibility,
        fps=fps,
        refined=arrays.get(SOURCE_REFINED),
        refined_camera=arrays.get(SOURCE_REFINED_CAMERA),
        width=_opt_int(meta.get("width"), where, "width"),
        height=_opt_int(meta.get("height"), where, "height"),
        frame=frames,
    )


def _opt_int(value: Any, where: str, what: str) -> int | None:
    if value is None:
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {what} must be a number, got {value!r}") from None
    if not f.is_integer() or f <= 0:
        raise ValueError(f"{where}: {what} must be a positive integer, got {value!r}")
    return int(f)


def _table_and_meta(
    data: pandas.DataFrame | LandmarkSequence | Mapping[str, Any],
    width: int | None,
    height: int | None,
    fps: float | None,
) -> tuple[pandas.DataFrame, dict[str, Any]]:
    pd = _import_pandas()
    if isinstance(data, LandmarkSequence):
        df = data.to_frame()
        width = data.width if width is None else width
        height = data.height if height is None else height
        fps = data.fps if fps is None else fps
    elif isinstance(data, pd.DataFrame):
        df = data
    elif isinstance(data, Mapping):
        if "time_s" not in data:
            raise ValueError("landmark arrays mapping needs a 'time_s' entry")
        src = {k: v for k, v in data.items() if k not in ("time_s", "visibility")}
        df = landmarks_to_frame(data["time_s"], src, data.get("visibility"))
    else:
        raise ValueError(
            f"cannot write landmarks from {type(data).__name__}: give a DataFrame, a LandmarkSequence or a mapping "
            "{'time_s': (T,), '<source>': (T,33,3), 'visibility': (T,33)}"
        )
    _validate_table(df, "landmark table to write")
    df = df[list(LANDMARK_COLUMNS)].copy()
    df["frame"] = df["frame"].astype(np.int64)
    df["landmark"] = df["landmark"].astype(np.int64)
    for c in ("time_s", "x", "y", "z", "visibility"):
        df[c] = df[c].astype(np.float64)
    meta: dict[str, Any] = {"format_version": FORMAT_VERSION}
    if width is not None:
        meta["width"] = _opt_int(width, "write_landmarks", "width")
    if height is not None:
        meta["height"] = _opt_int(height, "write_landmarks", "height")
    if fps is not None:
        meta["fps"] = float(fps)
    meta["frames"] = int(df["frame"].nunique())
    meta["rows"] = int(len(df))
    return df, meta


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in _TABLE_SUFFIXES:
        raise ValueError(
            f"unsupported landmark file suffix {path.suffix!r} for {path}; use one of {', '.join(_TABLE_SUFFIXES)}"
        )
    return s


def write_landmarks(
    path: PathLike,
    data: pandas.DataFrame | LandmarkSequence | Mapping[str, Any],
    *,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
) -> Path:
    """Write landmarks as a long table (``.parquet``/``.pq`` via pyarrow, ``.csv``) or JSON (``.json``).

    Args:
        path: destination; the suffix picks the format.
        data: a long table (validated as :func:`read_landmarks` would), a :class:`LandmarkSequence`, or a mapping
            ``{"time_s": (T,), "<source>": (T, 33, 3), ..., "visibility": (T, 33) or {source: (T, 33)}}``.
        width, height: image size in pixels, stored as file metadata (default: the sequence's, if any).
        fps: nominal frame rate stored as metadata (readers estimate fps from ``time_s`` anyway).

    Returns:
        The path written.
    """
    p = Path(path)
    kind = _suffix(p)
    if kind == ".json":
        if not isinstance(data, LandmarkSequence):
            data = _sequence_from_table(
                _table_and_meta(data, width, height, fps)[0],
                {"width": width, "height": height, "fps": fps},
                "landmark table to write",
            )
        return write_landmarks_json(p, data, width=width, height=height, fps=fps)
    df, meta = _table_and_meta(data, width, height, fps)
    p.parent.mkdir(parents=True, exist_ok=True)
    if kind in (".parquet", ".pq"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(df, preserve_index=False)
        schema_meta = dict(table.schema.metadata or {})
        schema_meta[_PARQUET_META_KEY] = json.dumps(meta).encode("utf-8")
        pq.write_table(table.replace_schema_metadata(schema_meta), p)
    else:
        with open(p, "w", encoding="utf-8", newline="\n") as fh:  # a plain CSV: pandas/spreadsheets read it as is
            df.to_csv(fh, index=False, lineterminator="\n")
        _write_text_atomic(csv_meta_path(p), json.dumps({"format": CSV_META_FORMAT, **meta}, indent=2) + "\n")
    return p


def read_landmarks_table(path: PathLike, *, max_frames: int | None = None) -> tuple[pandas.DataFrame, dict[str, Any]]:
    """Read a ``.parquet``/``.pq``/``.csv`` landmark table without converting it.

    With ``max_frames``, a table with more rows than that many frames can have (one per source and landmark) is
    refused before it is loaded (:class:`LandmarkLimitError`); for Parquet also one whose uncompressed data
    exceed 400 bytes a row (a compression bomb).

    Returns:
        ``(df, metadata)``: the validated long table and the file's metadata dict (``width``, ``height``, ``fps``
        when recorded; empty for files without metadata).
    """
    pd = _import_pandas()
    p = _require_file(path, "landmark")
    kind = _suffix(p)
    if kind == ".json":
        raise ValueError(f"{p} is a JSON dump, not a table; use read_landmarks or read_landmarks_json")
    meta: dict[str, Any] = {}
    max_rows = None if max_frames is None else max_frames * len(SOURCES) * N_LANDMARKS
    if kind in (".parquet", ".pq"):
        import pyarrow.parquet as pq

        try:
            if max_rows is not None:
                _check_parquet_size(pq.ParquetFile(p).metadata, max_rows, p)
            table = pq.read_table(p)
        except (OSError, ValueError) as exc:
            if isinstance(exc, LandmarkLimitError):
                raise
            raise ValueError(f"{p} is not a readable parquet file: {exc}") from None
        raw = (table.schema.metadata or {}).get(_PARQUET_META_KEY)
        if raw is not None:
            meta = _parse_meta(raw.decode("utf-8"), p)
        df = table.to_pandas()
    else:
        with open(p, encoding="utf-8") as fh:
            first = fh.readline()
            if first.startswith(_CSV_META_PREFIX):  # files of physiopose <= 0.2.0: the metadata as a first line
                meta = _parse_meta(first[len(_CSV_META_PREFIX) :], p)
            else:
                fh.seek(0)
                meta = _read_csv_sidecar(p)
            try:
                df = pd.read_csv(
                    fh,
                    keep_default_na=False,
                    na_values=["", "NaN", "nan"],
                    float_precision="round_trip",
                    nrows=None if max_rows is None else max_rows + 1,
                )
            except pd.errors.ParserError as exc:
                raise ValueError(f"{p} is not a readable CSV landmark table: {exc}") from None
            except pd.errors.EmptyDataError:
                raise ValueError(f"{p}: landmark table is empty") from None
    if max_rows is not None and len(df) > max_rows:
        raise LandmarkLimitError(f"{p}: more than {max_rows} rows, more than {max_frames} frames can have")
    _validate_table(df, str(p))
    _check_complete(df, meta, p)
    return df, meta


CSV_META_FORMAT = "physiopose.landmarks_meta"
"""``format`` of a CSV landmark table's sidecar JSON (:func:`csv_meta_path`)."""


def csv_meta_path(path: PathLike) -> Path:
    """The sidecar JSON of a CSV landmark table: ``landmarks.csv`` → ``landmarks.csv.meta.json``."""
    p = Path(path)
    return p.with_name(p.name + ".meta.json")


def _read_csv_sidecar(p: Path) -> dict[str, Any]:
    side = csv_meta_path(p)
    if not side.is_file():
        return {}
    meta = _parse_meta(side.read_text(encoding="utf-8"), side)
    if meta.pop("format", CSV_META_FORMAT) != CSV_META_FORMAT:
        raise ValueError(f"{side}: not a physiopose landmark-table sidecar (format {CSV_META_FORMAT!r})")
    return meta


def _check_complete(df: pandas.DataFrame, meta: Mapping[str, Any], p: Path) -> None:
    """A table cut short (a copy or a download stopped mid-way) is an error, not fewer frames: fewer frames or
    rows than the metadata declares, or (physiopose's files have the same rows in every frame) a last frame
    with fewer rows than the others."""
    if not meta or df.empty:
        return
    frames = int(df["frame"].nunique())
    declared = meta.get("frames")
    if isinstance(declared, int) and frames < declared:
        raise ValueError(f"{p} is truncated: {frames} of the {declared} frames its metadata declares")
    rows = meta.get("rows")
    if isinstance(rows, int) and len(df) < rows:
        raise ValueError(f"{p} is truncated: {len(df)} of the {rows} rows its metadata declares")
    counts = df.groupby("frame").size()
    if len(counts) >= 2 and counts.iloc[-1] < counts.iloc[:-1].min():
        raise ValueError(
            f"{p} is truncated: its last frame ({counts.index[-1]}) has {int(counts.iloc[-1])} rows, the others "
            f"{int(counts.iloc[:-1].min())}"
        )


_PARQUET_BYTES_PER_ROW = 400
"""Uncompressed bytes a landmark-table row may take (9 columns: a few numbers and two short names)."""


def _check_parquet_size(metadata: Any, max_rows: int, p: Path) -> None:
    if metadata.num_rows > max_rows:
        raise LandmarkLimitError(f"{p}: {metadata.num_rows} rows, more than {max_rows} (the frame limit)")
    size = sum(metadata.row_group(i).total_byte_size for i in range(metadata.num_row_groups))
    if size > _PARQUET_BYTES_PER_ROW * max(metadata.num_rows, 1):
        raise LandmarkLimitError(
            f"{p}: {size} bytes of uncompressed data for {metadata.num_rows} rows; not a landmark table"
        )


def _parse_meta(text: str, p: Path) -> dict[str, Any]:
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: physiopose metadata is not valid JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{p}: physiopose metadata must be a JSON object")
    return meta


class LandmarkLimitError(ValueError):
    """A landmark file has more frames (or, for Parquet, more rows or data) than the reader was allowed to load."""


def read_landmarks(path: PathLike, *, max_frames: int | None = None) -> LandmarkSequence:
    """Read landmarks from a ``.parquet``/``.pq``/``.csv`` long table or a MediaPipe-style ``.json`` dump.

    Missing (frame, source, landmark) rows read as NaN; the table must contain ``blazepose_normalized`` and
    ``blazepose_world`` rows.

    Args:
        max_frames: refuse files with more frames, before allocating anything per frame (a server reading
            uploads); None: no limit.

    Raises:
        FileNotFoundError: no such file.
        LandmarkLimitError: more than ``max_frames`` frames (a ValueError).
        ValueError: one line naming the problem (wrong columns, unknown source, landmark index out of 0..32,
            duplicated rows, inconsistent time, unsupported suffix, bad JSON structure).
    """
    p = Path(path)
    if _suffix(p) == ".json":
        return read_landmarks_json(p, max_frames=max_frames)
    df, meta = read_landmarks_table(p, max_frames=max_frames)
    return _sequence_from_table(df, meta, str(p), max_frames, validated=True)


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


def read_landmarks_json(path: PathLike, *, max_frames: int | None = None) -> LandmarkSequence:  # noqa: C901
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
    doc = _load_json(p, "landmark JSON")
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
    T = len(frames)
    if max_frames is not None and T > max_frames:
        raise LandmarkLimitError(f"{p}: {T} frames, more than the limit of {max_frames}")
    for i, fr in enumerate(frames):  # before allocating (T, 33, 3) arrays for whatever the list holds
        if not isinstance(fr, Mapping):
            raise ValueError(f"{p}: frame {i} must be an object, got {type(fr).__name__}")
    time_s = np.empty(T)
    arrays = {s: np.full((T, N_LANDMARKS, 3), np.nan) for s in SOURCES}
    vis = {s: np.full((T, N_LANDMARKS), np.nan) for s in SOURCES}
    seen = {s: False for s in SOURCES}
    for i, fr in enumerate(frames):
        where = f"{p}: frame {i}"
        if not isinstance(fr, Mapping):
            raise ValueError(f"{where} must be an object, got {type(fr).__name__}")
        if "time_s" in fr:
            time_s[i] = _json_float(fr["time_s"], f"{where} time_s")
        elif "timestamp_ms" in fr:
            time_s[i] = _json_float(fr["timestamp_ms"], f"{where} timestamp_ms") / 1000.0
        elif fps_meta is not None:
            time_s[i] = i / float(fps_meta)
        else:
            raise ValueError(f"{where} has neither 'time_s' nor 'timestamp_ms' (and the file gives no 'fps')")
        for s, (key, alts) in _JSON_KEYS.items():
            present = [k for k in (key, *alts) if k in fr]
            if not present:
                continue
            seen[s] = True
            parsed = _parse_json_landmarks(fr[present[0]], f"{where} {present[0]}")
            if parsed is not None:
                arrays[s][i], vis[s][i] = parsed
    _check_time(time_s, f"{p}: frame times")
    if not (seen[SOURCE_NORMALIZED] or seen[SOURCE_WORLD]):
        raise ValueError(f"{p}: no frame has 'pose_landmarks'/'landmarks' or 'pose_world_landmarks'/'world_landmarks'")
    visibility = np.where(np.isnan(vis[SOURCE_NORMALIZED]), vis[SOURCE_WORLD], vis[SOURCE_NORMALIZED])
    fps = _frame_rate(time_s, fps_meta)
    return LandmarkSequence(
        time_s=time_s,
        normalized=arrays[SOURCE_NORMALIZED],
        world=arrays[SOURCE_WORLD],
        visibility=visibility,
        fps=fps,
        refined=arrays[SOURCE_REFINED] if seen[SOURCE_REFINED] else None,
        refined_camera=arrays[SOURCE_REFINED_CAMERA] if seen[SOURCE_REFINED_CAMERA] else None,
        width=_opt_int(meta.get("width"), str(p), "width"),
        height=_opt_int(meta.get("height"), str(p), "height"),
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
    _check_time(seq.time_s)
    frames = []
    for i in range(seq.n_frames):
        fr: dict[str, Any] = {"frame": int(seq.frame[i]), "time_s": float(seq.time_s[i])}
        for s, arr in seq.sources().items():
            v = seq.visibility[i] if s in (SOURCE_NORMALIZED, SOURCE_WORLD) else None
            fr[_JSON_KEYS[s][0]] = _json_landmark_list(arr[i], v)
        frames.append(fr)
    doc: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "fps": None if fps is None else float(fps),
        "width": _opt_int(width, "write_landmarks_json", "width"),
        "height": _opt_int(height, "write_landmarks_json", "height"),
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
    _write_text_atomic(p, encode_landmarks_json(seq, width=width, height=height, fps=fps))
    return p


# ----------------------------------------------------------------------------------------------------------
# OpenSim TRC
# ----------------------------------------------------------------------------------------------------------


@dataclass
class TrcData:
    """Marker trajectories read from a TRC file.

    Attributes:
        time_s: ``(T,)`` seconds.
        markers: ``(T, N, 3)`` metres; BlazePose axes if read with ``convert_axes=True`` (the default), else the
            file's own (OpenSim) axes. Missing markers are NaN.
        marker_names: the N marker names.
        data_rate: the header's DataRate (Hz).
        units: the file's units (``m``, ``mm`` or ``cm``); ``markers`` are converted to metres regardless.
        frame_numbers: ``(T,)`` the ``Frame#`` column.
        header: the header's key → value strings (DataRate, CameraRate, NumFrames, ...).
    """

    time_s: np.ndarray
    markers: np.ndarray
    marker_names: list[str]
    data_rate: float
    units: str
    frame_numbers: np.ndarray
    header: dict[str, str]


_TRC_KEYS: tuple[str, ...] = (
    "DataRate",
    "CameraRate",
    "NumFrames",
    "NumMarkers",
    "Units",
    "OrigDataRate",
    "OrigDataStartFrame",
    "OrigNumFrames",
)


def _check_label(name: Any, what: str) -> str:
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what} must be a non-empty string, got {name!r}")
    if any(ch.isspace() for ch in name):
        raise ValueError(f"{what} {name!r} contains whitespace, which OpenSim's parsers split on")
    return name


def write_trc(
    path: PathLike,
    time_s: np.ndarray,
    markers: np.ndarray,
    marker_names: Sequence[str],
    units: str = "m",
    *,
    data_rate: float | None = None,
    convert_axes: bool = True,
) -> Path:
    """Write marker trajectories as an OpenSim TRC file.

    Layout (tab-separated, ``\\n`` line ends)::

        PathFileType  4  (X/Y/Z)  <file name>
        DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
        <rate>  <rate>  <T>  <N>  <units>  <rate>  1  <T>
        Frame#  Time  <name1>  ''  ''  <name2>  ''  ''  ...
        ''  ''  X1  Y1  Z1  X2  Y2  Z2  ...
        (blank line)
        1  <t0>  <x>  <y>  <z>  ...

    Every data field is followed by a tab (as OpenSim's own writer does), so a row always has ``2 + 3N`` fields
    for OpenSim's tokenizer even when its last markers are missing. A marker with any non-finite coordinate is
    written as three empty fields, which OpenSim reads as a missing marker (NaN).

    Args:
        path: destination ``.trc``.
        time_s: ``(T,)`` seconds, strictly increasing.
        markers: ``(T, N, 3)`` metres, BlazePose/camera axes (x right, y down, z away from the camera) if
            ``convert_axes`` (default), else already in OpenSim axes.
        marker_names: N distinct names without whitespace.
        units: ``"m"`` (default), ``"mm"`` or ``"cm"``; coordinates are scaled from metres accordingly.
        data_rate: DataRate/CameraRate/OrigDataRate in Hz; default ``1 / median(diff(time_s))``.
        convert_axes: rotate with :data:`BLAZEPOSE_TO_OPENSIM` (``X = x, Y = −y, Z = −z``).

    Returns:
        The path written.
    """
    p = Path(path)
    t = _check_time(time_s)
    m = np.asarray(markers, dtype=float)
    T = t.shape[0]
    if m.ndim != 3 or m.shape[0] != T or m.shape[2] != 3:
        raise ValueError(f"markers must have shape ({T}, N, 3) to match time_s, got {m.shape}")
    if T == 0:
        raise ValueError("a TRC file needs at least one frame")
    N = m.shape[1]
    names = [_check_label(n, "marker name") for n in marker_names]
    if len(names) != N:
        raise ValueError(f"got {len(names)} marker names for {N} markers")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"duplicated marker names: {dup}")
    if units not in UNITS_PER_M:
        raise ValueError(f"units must be one of {', '.join(UNITS_PER_M)}, got {units!r}")
    if data_rate is None:
        data_rate = estimate_fps(t)
        if data_rate is None:
            raise ValueError("data_rate is required for a single-frame TRC file")
    if not (math.isfinite(data_rate) and data_rate > 0):
        raise ValueError(f"data_rate must be a positive number, got {data_rate!r}")
    if convert_axes:
        m = m @ BLAZEPOSE_TO_OPENSIM.T
    m = m * UNITS_PER_M[units]
    rate = _rate_text(data_rate)
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{p.name}",
        "\t".join(_TRC_KEYS),
        "\t".join([rate, rate, str(T), str(N), units, rate, "1", str(T)]),
        "Frame#\tTime\t" + "".join(f"{n}\t\t\t" for n in names),
        "\t\t" + "".join(f"X{i}\tY{i}\tZ{i}\t" for i in range(1, N + 1)),
        "",
    ]
    ok = np.all(np.isfinite(m), axis=2)
    for f in range(T):
        parts = [str(f + 1), _num(t[f])]
        for k in range(N):
            if ok[f, k]:
                parts.extend(_num(c) for c in m[f, k])
            else:
                parts.extend(("", "", ""))
        lines.append("\t".join(parts) + "\t")
    _write_text_atomic(p, "\n".join(lines) + "\n")
    return p


def read_trc(path: PathLike, *, convert_axes: bool = True) -> TrcData:  # noqa: C901
    """Read a TRC file (as written by :func:`write_trc`, OpenSim or Pose2Sim).

    Args:
        path: the ``.trc`` file.
        convert_axes: rotate from OpenSim axes back to BlazePose axes (the inverse of :func:`write_trc`'s).

    Returns:
        :class:`TrcData`, coordinates in metres; empty fields and ``NaN`` read as NaN.
    """
    p = _require_file(path, "TRC")
    lines = p.read_text(encoding="utf-8").splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise ValueError(f"{p}: not a TRC file (first line must start with 'PathFileType' and 5 header lines follow)")
    keys = [k for k in lines[1].split("\t") if k.strip()]
    values = [v.strip() for v in lines[2].split("\t") if v.strip()]
    if keys != list(_TRC_KEYS):
        raise ValueError(f"{p}: TRC line 2 must be {' '.join(_TRC_KEYS)}, got {' '.join(keys)!r}")
    if len(values) != len(keys):
        raise ValueError(f"{p}: TRC line 3 has {len(values)} values for {len(keys)} keys")
    header = dict(zip(keys, values, strict=True))
    try:
        n_markers = int(header["NumMarkers"])
        data_rate = float(header["DataRate"])
    except ValueError:
        raise ValueError(f"{p}: TRC NumMarkers/DataRate are not numbers: {header}") from None
    units = header["Units"]
    if units not in UNITS_PER_M:
        raise ValueError(f"{p}: unsupported TRC units {units!r}; expected one of {', '.join(UNITS_PER_M)}")
    labels = [s.strip() for s in lines[3].split("\t") if s.strip()]
    if labels[:2] != ["Frame#", "Time"]:
        raise ValueError(f"{p}: TRC line 4 must start with 'Frame#' and 'Time', got {labels[:2]}")
    names = labels[2:]
    if len(names) != n_markers:
        raise ValueError(f"{p}: TRC header says NumMarkers={n_markers} but line 4 names {len(names)} markers")
    rows: list[tuple[int, list[str]]] = []
    for ln, line in enumerate(lines[5:], start=6):
        if not line.strip():
            if rows:
                break  # OpenSim: a blank line after data ends the data
            continue
        fields = line.rstrip("\r\n").split("\t")
        if len(fields) > 2 + 3 * n_markers and all(not f.strip() for f in fields[2 + 3 * n_markers :]):
            fields = fields[: 2 + 3 * n_markers]
        if len(fields) > 2 + 3 * n_markers:
            raise ValueError(f"{p}: TRC line {ln} has {len(fields)} fields, expected {2 + 3 * n_markers}")
        rows.append((ln, fields + [""] * (2 + 3 * n_markers - len(fields))))
    T = len(rows)
    frames = np.empty(T, dtype=np.int64)
    time_s = np.empty(T)
    data = np.full((T, n_markers * 3), np.nan)
    for i, (ln, fields) in enumerate(rows):
        try:
            frames[i] = int(float(fields[0]))
            time_s[i] = float(fields[1])
            for j, f in enumerate(fields[2:]):
                if f.strip():
                    data[i, j] = float(f)
        except ValueError:
            raise ValueError(f"{p}: TRC line {ln} has a non-numeric field") from None
    markers = data.reshape(T, n_markers, 3)
    # a marker with any missing coordinate is missing, as in OpenSim
    markers[~np.all(np.isfinite(markers), axis=2)] = np.nan
    markers = markers / UNITS_PER_M[units]
    if convert_axes:
        markers = markers @ BLAZEPOSE_TO_OPENSIM  # inverse of the write rotation (orthogonal, symmetric)
    return TrcData(
        time_s=time_s,
        markers=markers,
        marker_names=names,
        data_rate=data_rate,
        units=units,
        frame_numbers=frames,
        header=header,
    )


# ----------------------------------------------------------------------------------------------------------
# OpenSim MOT / Storage
# ----------------------------------------------------------------------------------------------------------


@dataclass
class MotData:
    """A table read from an OpenSim ``.mot``/``.sto`` Storage file.

    Attributes:
        name: the first header line (e.g. ``Coordinates``).
        time_s: ``(T,)`` the ``time`` column.
        columns: column label → ``(T,)`` values, in file order (excluding ``time``).
        in_degrees: the ``inDegrees`` header value (``True`` for ``yes``); ``None`` if absent.
        header: every ``key=value`` header line, as strings.
    """

    name: str
    time_s: np.ndarray
    columns: dict[str, np.ndarray]
    in_degrees: bool | None
    header: dict[str, str]


def write_mot(
    path: PathLike,
    time_s: np.ndarray,
    columns: Mapping[str, np.ndarray],
    in_degrees: bool = True,
    *,
    name: str | None = None,
) -> Path:
    """Write an OpenSim Storage (``.mot``) file, e.g. joint angles.

    Layout (``\\n`` line ends; the data are tab-separated)::

        <name>
        version=1
        nRows=<T>
        nColumns=<1 + number of columns>
        inDegrees=yes|no
        endheader
        time  <col1>  <col2> ...
        <t0>  <v>  <v> ...

    ``nColumns`` counts the ``time`` column, as OpenSim's Storage does. NaN values are written as ``NaN``.

    Args:
        path: destination.
        time_s: ``(T,)`` seconds, strictly increasing.
        columns: label → ``(T,)`` values (labels distinct, no whitespace, not ``time``), written in mapping order.
        in_degrees: whether rotational values are degrees (``inDegrees=yes``) or radians (``no``).
        name: the first header line; default the file's stem.

    Returns:
        The path written.
    """
    p = Path(path)
    t = _check_time(time_s)
    T = t.shape[0]
    title = p.stem if name is None else name
    if not title or "\n" in title or "=" in title or title.strip() == "endheader":
        raise ValueError(f"MOT name line must be non-empty text without '=' or newlines, got {title!r}")
    labels: list[str] = []
    cols: list[np.ndarray] = []
    for label, values in columns.items():
        _check_label(label, "MOT column label")
        if label == "time":
            raise ValueError("MOT column label 'time' is reserved for the time column")
        v = np.asarray(values, dtype=float)
        if v.shape != (T,):
            raise ValueError(f"MOT column {label!r} must have shape ({T},) to match time_s, got {v.shape}")
        labels.append(label)
        cols.append(v)
    lines = [
        title,
        "version=1",
        f"nRows={T}",
        f"nColumns={len(labels) + 1}",
        f"inDegrees={'yes' if in_degrees else 'no'}",
        "endheader",
        "\t".join(["time", *labels]),
    ]
    for i in range(T):
        lines.append("\t".join([_num(t[i]), *(_num(c[i]) for c in cols)]))
    _write_text_atomic(p, "\n".join(lines) + "\n")
    return p


def read_mot(path: PathLike) -> MotData:
    """Read an OpenSim ``.mot``/``.sto`` Storage file (header up to ``endheader``, then ``time`` + columns).

    Data may be tab- or whitespace-separated; ``nan``/``NaN`` read as NaN.
    """
    p = _require_file(path, "MOT")
    lines = p.read_text(encoding="utf-8").splitlines()
    try:
        end = next(i for i, ln in enumerate(lines) if ln.strip() == "endheader")
    except StopIteration:
        raise ValueError(f"{p}: no 'endheader' line; not an OpenSim Storage file") from None
    header: dict[str, str] = {}
    name = ""
    for i, ln in enumerate(lines[:end]):
        if "=" in ln:
            k, _, v = ln.partition("=")
            header[k.strip()] = v.strip()
        elif i == 0:
            name = ln.strip()
    body = [ln for ln in lines[end + 1 :] if ln.strip()]
    if not body:
        raise ValueError(f"{p}: no column labels after 'endheader'")

    def split(line: str) -> list[str]:
        return [s.strip() for s in line.split("\t")] if "\t" in line else line.split()

    labels = split(body[0])
    if not labels or labels[0] != "time":
        raise ValueError(f"{p}: first column label must be 'time', got {labels[0] if labels else ''!r}")
    rows = []
    for j, ln in enumerate(body[1:]):
        fields = split(ln)
        if len(fields) != len(labels):
            raise ValueError(f"{p}: data row {j + 1} has {len(fields)} values for {len(labels)} columns")
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise ValueError(f"{p}: data row {j + 1} has a non-numeric value") from None
    data = np.asarray(rows, dtype=float).reshape(len(rows), len(labels))
    if "nRows" in header and header["nRows"].isdigit() and int(header["nRows"]) != data.shape[0]:
        raise ValueError(f"{p}: header says nRows={header['nRows']} but the file has {data.shape[0]} rows")
    in_deg_text = header.get("inDegrees")
    in_degrees = None if in_deg_text is None else in_deg_text.lower() == "yes"
    return MotData(
        name=name,
        time_s=data[:, 0].copy(),
        columns={lab: data[:, k].copy() for k, lab in enumerate(labels) if k > 0},
        in_degrees=in_degrees,
        header=header,
    )


# ----------------------------------------------------------------------------------------------------------
# intrinsics
# ----------------------------------------------------------------------------------------------------------


def read_toml(path: PathLike, what: str = "calibration") -> dict[str, Any]:
    """Parse a TOML file (physiopose's one TOML reader: intrinsics, and multiview's calibrations).

    Raises:
        FileNotFoundError: no such file (``"<what> file not found"``); ValueError: not a file, or invalid TOML.
    """
    import tomllib

    p = _require_file(path, what)
    try:
        with open(p, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p} is not valid TOML: {exc}") from None


def camera_tables(doc: Mapping[str, Any]) -> dict[str, Mapping[str, Any]]:
    """The camera tables of an OpenCV/Pose2Sim calibration document (tables with ``matrix``, ``K`` or ``fx``), in
    file order; other tables (e.g. ``[metadata]``) are left out."""
    return {k: v for k, v in doc.items() if isinstance(v, Mapping) and ("matrix" in v or "K" in v or "fx" in v)}


def _camera_from_mapping(d: Mapping[str, Any], where: str) -> Camera:
    def size_from(obj: Mapping[str, Any]) -> tuple[Any, Any]:
        if "width" in obj and "height" in obj:
            return obj["width"], obj["height"]
        if "size" in obj:
            size = obj["size"]
            if not isinstance(size, (list, tuple)) or len(size) != 2:
                raise ValueError(f"{where}: 'size' must be [width, height], got {size!r}")
            return size[0], size[1]
        raise ValueError(f"{where}: image size missing; give 'width' and 'height' (or 'size' = [W, H])")

    w, h = size_from(d)
    width = _opt_int(w, where, "width")
    height = _opt_int(h, where, "height")
    assert width is not None and height is not None
    K_raw = d.get("K", d.get("matrix"))
    if K_raw is not None:
        try:
            K = np.asarray(K_raw, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: intrinsic matrix must be 3x3 numbers, got {K_raw!r}") from None
        if K.shape != (3, 3):
            raise ValueError(f"{where}: intrinsic matrix must be 3x3, got shape {K.shape}")
        try:
            return Camera.from_matrix(K, width, height)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in d]
    if missing:
        raise ValueError(f"{where}: intrinsics need 'K' (3x3) or 'fx', 'fy', 'cx', 'cy'; missing {missing}")
    try:
        fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
    except (TypeError, ValueError):
        raise ValueError(f"{where}: fx, fy, cx, cy must be numbers") from None
    try:
        return Camera(fx, fy, cx, cy, width, height)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def read_intrinsics(path: PathLike, name: str | None = None) -> Camera:
    """Read camera intrinsics for the CLI.

    Accepted files:

    * JSON: ``{"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "width": W, "height": H}`` or
      ``{"fx", "fy", "cx", "cy", "width", "height"}`` (pixels).
    * TOML (OpenCV/Pose2Sim calibration): one table per camera with ``size = [W, H]`` and
      ``matrix = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``; tables without ``matrix`` (e.g. ``[metadata]``) are
      ignored, as are distortions and extrinsics. With several cameras, ``name`` selects one by table key or its
      ``name`` field; without ``name`` the first camera is used.

    Args:
        path: ``.json`` or ``.toml`` file.
        name: camera to pick from a multi-camera TOML file.

    Raises:
        FileNotFoundError: no such file.
        ValueError: malformed file, or ``name`` not found (the message lists the cameras).
    """
    p = _require_file(path, "intrinsics")
    suffix = p.suffix.lower()
    if suffix == ".json":
        d = _load_json(p, "intrinsics")
        if not isinstance(d, Mapping):
            raise ValueError(f"{p}: intrinsics JSON must be an object, got {type(d).__name__}")
        return _camera_from_mapping(d, str(p))
    if suffix != ".toml":
        raise ValueError(f"unsupported intrinsics file suffix {p.suffix!r} for {p}; use .json or .toml")
    doc = read_toml(p, "intrinsics")
    if "matrix" in doc or "K" in doc or "fx" in doc:  # a single camera at the top level
        return _camera_from_mapping(doc, str(p))
    cams = camera_tables(doc)
    if not cams:
        raise ValueError(f"{p}: no camera table (a table with 'size' and 'matrix') found")
    if name is None:
        key = next(iter(cams))
    else:
        matches = [k for k, v in cams.items() if k == name or v.get("name") == name]
        if not matches:
            listed = ", ".join(
                f"{k}" + (f" (name={v['name']!r})" if "name" in v and v["name"] != k else "") for k, v in cams.items()
            )
            raise ValueError(f"{p}: no camera named {name!r}; cameras: {listed}")
        if len(matches) > 1:
            raise ValueError(f"{p}: camera name {name!r} is ambiguous; it matches tables {matches}")
        key = matches[0]
    return _camera_from_mapping(cams[key], f"{p} [{key}]")


def list_cameras(path: PathLike) -> list[str]:
    """Names (table keys) of the cameras in a TOML calibration file, in file order."""
    return list(camera_tables(read_toml(path, "intrinsics")))


# ----------------------------------------------------------------------------------------------------------
# bone-ratio state
# ----------------------------------------------------------------------------------------------------------

BONE_RATIOS_FORMAT = "physiopose.bone_ratios"


def _read_bone_doc(p: Path) -> dict[str, Any]:
    doc = _load_json(p, "bone-ratio")
    if not isinstance(doc, dict) or doc.get("format") != BONE_RATIOS_FORMAT:
        raise ValueError(f'{p}: not a bone-ratio file (expected a JSON object with "format": "{BONE_RATIOS_FORMAT}")')
    if "participants" in doc and not isinstance(doc["participants"], dict):
        raise ValueError(f"{p}: 'participants' must be an object mapping participant id to state")
    if "state" in doc and not isinstance(doc["state"], dict):
        raise ValueError(f"{p}: 'state' must be an object")
    return doc


def write_bone_ratios(path: PathLike, state_dict: Mapping[str, Any], participant: str | None = None) -> Path:
    """Persist a bone-ratio state dict (``BoneRatioState.to_dict()``) as JSON.

    Without ``participant`` the file's default ``"state"`` is (re)written; with one, the state is stored under
    ``"participants"[participant]`` and the other participants already in the file are kept. The write is
    atomic (temporary file + rename).

    Args:
        path: the ``.json`` file (created if missing).
        state_dict: a JSON-serialisable mapping (finite numbers only).
        participant: participant id (non-empty string).

    Returns:
        The path written.
    """
    p = Path(path)
    if not isinstance(state_dict, Mapping):
        raise ValueError(f"state_dict must be a mapping (BoneRatioState.to_dict()), got {type(state_dict).__name__}")
    if participant is not None and (not isinstance(participant, str) or not participant):
        raise ValueError(f"participant must be a non-empty string, got {participant!r}")
    try:
        state = json.loads(json.dumps(dict(state_dict), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"state_dict is not JSON-serialisable with finite numbers: {exc}") from None
    doc: dict[str, Any] = _read_bone_doc(p) if p.exists() else {"format": BONE_RATIOS_FORMAT}
    doc["version"] = FORMAT_VERSION
    if participant is None:
        doc["state"] = state
    else:
        doc.setdefault("participants", {})[participant] = state
    _write_text_atomic(p, json.dumps(doc, indent=2, sort_keys=False, allow_nan=False) + "\n")
    return p


def read_bone_ratios(path: PathLike, participant: str | None = None) -> dict[str, Any]:
    """Read a bone-ratio state dict written by :func:`write_bone_ratios` (feed it to ``BoneRatioState.from_dict``).

    Args:
        path: the ``.json`` file.
        participant: which participant's state; ``None`` for the file's default state.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a bone-ratio file, or the requested state is absent (the message lists participants).
    """
    p = _require_file(path, "bone-ratio")
    doc = _read_bone_doc(p)
    people = doc.get("participants", {})
    if participant is None:
        if "state" not in doc:
            raise ValueError(f"{p}: no default bone-ratio state; participants: {sorted(people) or 'none'}")
        return dict(doc["state"])
    if participant not in people:
        raise ValueError(
            f"{p}: no bone-ratio state for participant {participant!r}; participants: {sorted(people) or 'none'}"
        )
    return dict(people[participant])


def list_participants(path: PathLike) -> list[str]:
    """Participant ids stored in a bone-ratio file, sorted."""
    p = _require_file(path, "bone-ratio")
    return sorted(_read_bone_doc(p).get("participants", {}))


__all__ = [
    "BLAZEPOSE_TO_OPENSIM",
    "LANDMARK_COLUMNS",
    "SOURCES",
    "LandmarkSequence",
    "MotData",
    "TrcData",
    "estimate_fps",
    "landmarks_to_frame",
    "list_cameras",
    "list_participants",
    "read_bone_ratios",
    "read_intrinsics",
    "read_landmarks",
    "read_landmarks_json",
    "read_landmarks_table",
    "read_mot",
    "read_trc",
    "write_bone_ratios",
    "write_landmarks",
    "write_landmarks_json",
    "write_mot",
    "write_trc",
]
