"""Constants and helpers shared by the :mod:`physiopose.io` modules (paths, times, the JSON codec)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass

PathLike = Union[str, "os.PathLike[str]"]

# ----------------------------------------------------------------------------------------------------------
# constants
# ----------------------------------------------------------------------------------------------------------

LANDMARK_COLUMNS: tuple[str, ...] = ("frame", "time_s", "landmark", "name", "source", "x", "y", "z", "visibility")
"""The columns of a long-format landmark table, in file order."""
PERSON_COLUMN = "person"
"""An optional last column of a landmark table: the id of the person the frame's landmarks belong to (empty where
nobody is seen; ``physiopose run`` writes it, readers do not need it)."""

SOURCE_NORMALIZED = "blazepose_normalized"
SOURCE_WORLD = "blazepose_world"
SOURCE_REFINED = "refined"
SOURCE_REFINED_CAMERA = "refined_camera"
SOURCES: tuple[str, ...] = (SOURCE_NORMALIZED, SOURCE_WORLD, SOURCE_REFINED, SOURCE_REFINED_CAMERA)
"""Allowed values of the ``source`` column, in the order rows are written."""

FORMAT_VERSION = 1
"""Version of physiopose's own file layouts (landmark-table metadata, landmark JSON, bone-ratio files)."""

PARQUET_META_KEY = b"physiopose"
CSV_META_PREFIX = "# physiopose "
TABLE_SUFFIXES = (".parquet", ".pq", ".csv", ".json")

# JSON keys per source: (key written, other keys accepted on read)
JSON_KEYS: dict[str, tuple[str, tuple[str, ...]]] = {
    SOURCE_NORMALIZED: ("pose_landmarks", ("landmarks",)),
    SOURCE_WORLD: ("pose_world_landmarks", ("world_landmarks",)),
    SOURCE_REFINED: ("refined_world_landmarks", ("refined_landmarks",)),
    SOURCE_REFINED_CAMERA: ("refined_camera_landmarks", ()),
}

BLAZEPOSE_TO_OPENSIM: np.ndarray = np.diag([1.0, -1.0, -1.0])
"""Rotation taking BlazePose/camera axes (x right, y down, z away from the camera) to OpenSim axes
(X right in the image, Y up, Z toward the camera): ``p_os = BLAZEPOSE_TO_OPENSIM @ p``. It is its own inverse."""

UNITS_PER_M: dict[str, float] = {"m": 1.0, "mm": 1000.0, "cm": 100.0}
"""Length unit → units per metre: the one unit table (TRC files here, references in
:mod:`physiopose.evaluation.references`)."""


# ----------------------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------------------


def require_file(path: PathLike, what: str) -> Path:
    """``path`` as a :class:`Path` if it is an existing file; FileNotFoundError (missing) or ValueError (a folder,
    a device) saying which ``what`` file it is."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} file not found: {p}")
    if not p.is_file():
        raise ValueError(f"{what} path is not a file: {p}")
    return p


@contextlib.contextmanager
def open_npz(path: PathLike, required: Iterable[str], name: str, kind: str | None = None) -> Iterator[Any]:
    """``np.load(path)`` (no pickles) after checking that the file exists and holds the ``required`` keys: the one
    key check of physiopose's ``.npz`` files (landmarks, multi-view references).

    Raises:
        FileNotFoundError: ``"<name> not found: <path>"``.
        ValueError: ``"<path> is not a <kind or name>: missing keys [...]"``.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name} not found: {p}")
    with np.load(p, allow_pickle=False) as z:
        missing = set(required) - set(z.files)
        if missing:
            raise ValueError(f"{p} is not a {kind or name}: missing keys {sorted(missing)}")
        yield z


def exact_text(value: float) -> str:
    """Shortest text that reads back as exactly ``value``; ``NaN`` for NaN; ``-0.0`` printed as ``0.0``."""
    v = float(value)
    if math.isnan(v):
        return "NaN"
    return repr(v + 0.0)


def rate_text(rate: float) -> str:
    """A rate in Hz for a header, to 10 significant digits (``30``, ``29.97002997``): time-stamp jitter in an
    estimated rate (``30.000000000000007``) does not reach the file."""
    return format(float(rate), ".10g")


def check_time(time_s: np.ndarray, what: str = "time_s") -> np.ndarray:
    """``time_s`` as a float array if it is 1-D, finite and strictly increasing (ValueError naming ``what`` and the
    first offending frame otherwise)."""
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


def frame_rate_of(time_s: np.ndarray, declared: float | None) -> float | None:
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


def write_text_atomic(path: Path, text: str) -> None:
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


def load_json(path: PathLike, what: str) -> Any:
    """The JSON document of the ``what`` file at ``path`` (:func:`require_file`; ValueError if it is no JSON)."""
    p = require_file(path, what)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} file {p} is not valid JSON: {exc}") from None


def import_pandas() -> Any:
    """pandas, or an ImportError that says which extra installs it (landmark tables only need it)."""
    try:
        import pandas as pd
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("landmark tables need pandas: pip install 'physiopose[io]'") from exc
    return pd


def optional_int(value: Any, where: str, what: str) -> int | None:
    """None, or ``value`` as a positive integer (an integral float such as ``640.0`` too); ValueError naming
    ``where`` and ``what`` otherwise (image sizes of metadata)."""
    if value is None:
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {what} must be a number, got {value!r}") from None
    if not f.is_integer() or f <= 0:
        raise ValueError(f"{where}: {what} must be a positive integer, got {value!r}")
    return int(f)


class LandmarkLimitError(ValueError):
    """A landmark file has more frames (or, for Parquet, more rows or data) than the reader was allowed to load."""
