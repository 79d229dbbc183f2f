"""The long format of a landmark table (``docs/FILES.md`` §1): one row per frame × source × landmark, the columns
:data:`~physiopose.io.LANDMARK_COLUMNS`. Built here and only here, from arrays (:func:`landmarks_to_frame`), for
:meth:`~physiopose.io.LandmarkSequence.to_frame` and the table writers of :mod:`physiopose.io.tables`; it needs
nothing of either (pandas is imported when a table is built)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from physiopose.engine.skeleton import LANDMARK_NAMES, N_LANDMARKS
from physiopose.io._common import LANDMARK_COLUMNS, SOURCES, check_time, import_pandas

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pandas


def check_source_name(source: str) -> None:
    """ValueError unless ``source`` is one of :data:`SOURCES`."""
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
    pd = import_pandas()
    t = check_time(time_s)
    T = t.shape[0]
    if not sources:
        raise ValueError("sources is empty: give at least one of " + ", ".join(SOURCES))
    frames = np.arange(T, dtype=np.int64) if frame is None else np.asarray(frame, dtype=np.int64)
    if frames.shape != (T,):
        raise ValueError(f"frame must have shape ({T},), got {frames.shape}")
    names = [s for s in SOURCES if s in sources]
    for s in sources:
        check_source_name(s)

    def vis_for(source: str) -> np.ndarray:
        if visibility is None:
            v = None
        elif isinstance(visibility, Mapping):
            for key in visibility:
                check_source_name(key)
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
