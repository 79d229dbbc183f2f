"""Long-format landmark tables (``.parquet``, ``.csv`` with its metadata side file; ``docs/FILES.md`` §1) and the
readers/writers that pick a format by suffix."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from physiopose.engine.skeleton import LANDMARK_INDEX, LANDMARK_NAMES, N_LANDMARKS

if TYPE_CHECKING:  # pragma: no cover - typing only
    import pandas

from physiopose.io._common import (
    CSV_META_PREFIX,
    FORMAT_VERSION,
    LANDMARK_COLUMNS,
    PARQUET_META_KEY,
    PERSON_COLUMN,
    SOURCE_NORMALIZED,
    SOURCE_REFINED,
    SOURCE_REFINED_CAMERA,
    SOURCE_WORLD,
    SOURCES,
    TABLE_SUFFIXES,
    LandmarkLimitError,
    PathLike,
    check_time,
    frame_rate_of,
    import_pandas,
    optional_int,
    require_file,
    write_text_atomic,
)
from physiopose.io.landmark_json import read_landmarks_json, write_landmarks_json
from physiopose.io.long_table import landmarks_to_frame
from physiopose.io.sequence import LandmarkSequence


def _columns_of(df: pandas.DataFrame) -> list[str]:
    """The table's columns in file order: :data:`LANDMARK_COLUMNS`, then :data:`PERSON_COLUMN` if it has one."""
    return list(LANDMARK_COLUMNS) + ([PERSON_COLUMN] if PERSON_COLUMN in df.columns else [])


MAX_TABLE_COLUMNS = 64
"""Most columns a landmark table's header may name (it needs 9, or 10 with ``person``). Checked before a table is
parsed: pandas makes an object per column, and a CSV header of 100,000 names in a 690 kB upload held a service
worker for minutes."""

_NAMES_SHOWN = 5
_NAME_CHARS = 40


def _names(names: list[str]) -> str:
    """At most :data:`_NAMES_SHOWN` column names, each cut to :data:`_NAME_CHARS` characters, and how many more:
    an error message stays one short line whatever the file's header holds (a reply must not echo an upload)."""
    shown = [n if len(n) <= _NAME_CHARS else n[:_NAME_CHARS] + "…" for n in names[:_NAMES_SHOWN]]
    more = len(names) - len(shown)
    return repr(shown) + (f" and {more} more" if more > 0 else "")


def _short(value: Any) -> str:
    """``repr(value)`` cut to :data:`_NAME_CHARS` characters (a cell of a file can be megabytes long)."""
    text = repr(value)
    return text if len(text) <= _NAME_CHARS else text[:_NAME_CHARS] + "…"


def _check_column_count(n: int, where: str) -> None:
    if n > MAX_TABLE_COLUMNS:
        raise ValueError(
            f"{where}: {n} columns, more than the {MAX_TABLE_COLUMNS} a landmark table may have "
            f"(expected exactly {list(LANDMARK_COLUMNS)} and optionally {PERSON_COLUMN!r})"
        )


def _check_columns(df: pandas.DataFrame, where: str) -> None:
    """Exactly :data:`LANDMARK_COLUMNS` (and optionally :data:`PERSON_COLUMN`), each once, with integer and numeric
    types where due. Linear in the number of columns (a ``Counter``, not ``list.count`` per column)."""
    from collections import Counter

    pd = import_pandas()
    cols = [str(c) for c in df.columns]
    _check_column_count(len(cols), where)
    expected = _columns_of(df)
    if set(cols) != set(expected) or len(cols) != len(expected):
        counts = Counter(cols)
        missing = [c for c in LANDMARK_COLUMNS if c not in counts]
        wanted = set(expected)
        extra = [c for c in cols if c not in wanted]
        dup = sorted(c for c, k in counts.items() if k > 1)
        parts = [
            f"{what} {_names(names)}"
            for what, names in (("missing", missing), ("unexpected", extra), ("duplicated", dup))
            if names
        ]
        raise ValueError(
            f"{where}: wrong columns ({'; '.join(parts)}); expected exactly {list(LANDMARK_COLUMNS)} "
            f"(and optionally {PERSON_COLUMN!r})"
        )
    if PERSON_COLUMN in cols:
        ids = pd.to_numeric(df[PERSON_COLUMN], errors="coerce")
        given = df[PERSON_COLUMN].notna()
        bad = given & ~(ids.notna() & (ids >= 0) & (ids == ids.round()))
        if bad.any():
            raise ValueError(
                f"{where}: column {PERSON_COLUMN!r} must hold person ids (integers >= 0) or be empty, "
                f"got {_short(df[PERSON_COLUMN][bad].iloc[0])}"
            )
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
            raise ValueError(f"{where}: column {c!r} must be numeric, found {_short(example)}")


def _source_index(df: pandas.DataFrame, where: str) -> np.ndarray:
    """``(N,)`` position of each row's ``source`` in :data:`SOURCES` (by factorising the column: no per-row
    strings); an unknown source is a one-line ValueError."""
    pd = import_pandas()
    codes, uniques = pd.factorize(df["source"])
    names = [str(u) for u in uniques]
    unknown = sorted(set(names) - set(SOURCES))
    if unknown or (codes < 0).any():
        raise ValueError(
            f"{where}: unknown source {unknown[0] if unknown else None!r}; expected one of {', '.join(SOURCES)}"
        )
    return np.array([SOURCES.index(n) for n in names], dtype=np.int64)[codes]


def _check_rows(df: pandas.DataFrame, where: str) -> None:
    """Landmark indices, sources and names valid; no (frame, landmark, source) twice; one finite time a frame.

    Works on integer codes of the string columns (a 30,000-frame table has two million rows)."""
    pd = import_pandas()
    lm = df["landmark"].astype(np.int64).to_numpy()
    out = (lm < 0) | (lm >= N_LANDMARKS)
    if out.any():
        raise ValueError(f"{where}: landmark index {int(lm[out][0])} out of range 0..32")
    src = _source_index(df, where)
    name_codes, name_uniques = pd.factorize(df["name"])
    index_of_name = np.array([LANDMARK_INDEX.get(str(u), -1) for u in name_uniques] + [-1], dtype=np.int64)
    bad_name = index_of_name[name_codes] != lm  # a missing name (code -1) takes the appended -1
    if bad_name.any():
        i = int(np.argmax(bad_name))
        raise ValueError(
            f"{where}: landmark {int(lm[i])} is named {df['name'].iloc[i]!r}, expected {LANDMARK_NAMES[lm[i]]!r}"
        )
    frame = df["frame"].astype(np.int64).to_numpy()
    key = (frame * len(SOURCES) + src) * N_LANDMARKS + lm
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    dup = np.flatnonzero(sorted_key[1:] == sorted_key[:-1])
    if dup.size:
        r = int(order[dup[0] + 1])
        raise ValueError(
            f"{where}: duplicated row for frame {int(frame[r])}, landmark {int(lm[r])}, source {SOURCES[src[r]]!r}"
        )
    t = df["time_s"].astype(float).to_numpy()
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{where}: column 'time_s' must be finite (a frame with no person still has a time)")
    by_frame = np.argsort(frame, kind="stable")
    f_sorted, t_sorted = frame[by_frame], t[by_frame]
    same_frame = f_sorted[1:] == f_sorted[:-1]
    incons = same_frame & (t_sorted[1:] != t_sorted[:-1])
    if incons.any():
        f = int(f_sorted[1:][incons].min())
        raise ValueError(f"{where}: frame {f} has more than one time_s value")


def _validate_table(df: pandas.DataFrame, where: str) -> None:
    """Raise a one-line ValueError if ``df`` is not a valid long landmark table."""
    _check_columns(df, where)
    _check_rows(df, where)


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
    check_time(time_s, f"{where}: time_s (ordered by frame)")
    lm = df["landmark"].astype(np.int64).to_numpy()
    src = _source_index(df, where)
    xyz = df[["x", "y", "z"]].astype(float).to_numpy()
    vis = df["visibility"].astype(float).to_numpy()
    arrays: dict[str, np.ndarray] = {}
    visib: dict[str, np.ndarray] = {}
    for k, s in enumerate(SOURCES):
        sel = src == k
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
    fps = frame_rate_of(time_s, meta.get("fps"))
    return LandmarkSequence(
        time_s=time_s,
        normalized=arrays[SOURCE_NORMALIZED],
        world=arrays[SOURCE_WORLD],
        visibility=visibility,
        fps=fps,
        refined=arrays.get(SOURCE_REFINED),
        refined_camera=arrays.get(SOURCE_REFINED_CAMERA),
        width=optional_int(meta.get("width"), where, "width"),
        height=optional_int(meta.get("height"), where, "height"),
        frame=frames,
    )


def _with_person(df: pandas.DataFrame, person: np.ndarray) -> pandas.DataFrame:
    """``df`` with :data:`PERSON_COLUMN` from ``person`` (T,) per frame (NaN: nobody), frames in table order."""
    pd = import_pandas()
    frames = np.unique(df["frame"].to_numpy())
    ids = np.asarray(person, dtype=float)
    if ids.shape != frames.shape:
        raise ValueError(f"person must have one id per frame ({frames.shape[0]}), got shape {ids.shape}")
    per_row = ids[np.searchsorted(frames, df["frame"].to_numpy())]
    out = df.copy()
    out[PERSON_COLUMN] = pd.array([None if np.isnan(v) else int(v) for v in per_row], dtype="Int64")
    return out


def _table_and_meta(
    data: pandas.DataFrame | LandmarkSequence | Mapping[str, Any],
    width: int | None,
    height: int | None,
    fps: float | None,
    person: np.ndarray | None = None,
) -> tuple[pandas.DataFrame, dict[str, Any]]:
    pd = import_pandas()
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
    if person is not None:
        df = _with_person(df, person)
    _validate_table(df, "landmark table to write")
    df = df[_columns_of(df)].copy()
    if PERSON_COLUMN in df.columns:
        df[PERSON_COLUMN] = pd.to_numeric(df[PERSON_COLUMN]).astype("Int64")
    df["frame"] = df["frame"].astype(np.int64)
    df["landmark"] = df["landmark"].astype(np.int64)
    for c in ("time_s", "x", "y", "z", "visibility"):
        df[c] = df[c].astype(np.float64)
    meta: dict[str, Any] = {"format_version": FORMAT_VERSION}
    if width is not None:
        meta["width"] = optional_int(width, "write_landmarks", "width")
    if height is not None:
        meta["height"] = optional_int(height, "write_landmarks", "height")
    if fps is not None:
        meta["fps"] = float(fps)
    meta["frames"] = int(df["frame"].nunique())
    meta["rows"] = int(len(df))
    return df, meta


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in TABLE_SUFFIXES:
        raise ValueError(
            f"unsupported landmark file suffix {path.suffix!r} for {path}; use one of {', '.join(TABLE_SUFFIXES)}"
        )
    return s


def write_landmarks(
    path: PathLike,
    data: pandas.DataFrame | LandmarkSequence | Mapping[str, Any],
    *,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
    person: np.ndarray | None = None,
) -> Path:
    """Write landmarks as a long table (``.parquet``/``.pq`` via pyarrow, ``.csv``) or JSON (``.json``).

    Args:
        path: destination; the suffix picks the format.
        data: a long table (validated as :func:`read_landmarks` would), a :class:`LandmarkSequence`, or a mapping
            ``{"time_s": (T,), "<source>": (T, 33, 3), ..., "visibility": (T, 33) or {source: (T, 33)}}``.
        width, height: image size in pixels, stored as file metadata (default: the sequence's, if any).
        fps: nominal frame rate stored as metadata (readers estimate fps from ``time_s`` anyway).
        person: ``(T,)`` the id of the person each frame shows (NaN: nobody), written as the tables' last column
            :data:`PERSON_COLUMN`; not stored in JSON.

    Returns:
        The path written.
    """
    p = Path(path)
    kind = _suffix(p)
    if kind == ".json":
        if person is not None:
            raise ValueError(f"person ids are stored in landmark tables (.parquet, .csv), not in JSON: {p}")
        if not isinstance(data, LandmarkSequence):
            data = _sequence_from_table(
                _table_and_meta(data, width, height, fps)[0],
                {"width": width, "height": height, "fps": fps},
                "landmark table to write",
            )
        return write_landmarks_json(p, data, width=width, height=height, fps=fps)
    df, meta = _table_and_meta(data, width, height, fps, person)
    p.parent.mkdir(parents=True, exist_ok=True)
    if kind in (".parquet", ".pq"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(df, preserve_index=False)
        schema_meta = dict(table.schema.metadata or {})
        schema_meta[PARQUET_META_KEY] = json.dumps(meta).encode("utf-8")
        pq.write_table(table.replace_schema_metadata(schema_meta), p)
    else:
        with open(p, "w", encoding="utf-8", newline="\n") as fh:  # a plain CSV: pandas/spreadsheets read it as is
            df.to_csv(fh, index=False, lineterminator="\n")
        write_text_atomic(csv_meta_path(p), json.dumps({"format": CSV_META_FORMAT, **meta}, indent=2) + "\n")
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
    pd = import_pandas()
    p = require_file(path, "landmark")
    kind = _suffix(p)
    if kind == ".json":
        raise ValueError(f"{p} is a JSON dump, not a table; use read_landmarks or read_landmarks_json")
    meta: dict[str, Any] = {}
    max_rows = None if max_frames is None else max_frames * len(SOURCES) * N_LANDMARKS
    if kind in (".parquet", ".pq"):
        import pyarrow.parquet as pq

        try:
            metadata = pq.ParquetFile(p).metadata
            _check_column_count(metadata.num_columns, str(p))
            if max_rows is not None:
                _check_parquet_size(metadata, max_rows, p)
            table = pq.read_table(p, read_dictionary=["name", "source"])  # categoricals, not 2 M strings
        except (OSError, ValueError) as exc:
            if isinstance(exc, LandmarkLimitError):
                raise
            raise ValueError(f"{p} is not a readable parquet file: {exc}") from None
        raw = (table.schema.metadata or {}).get(PARQUET_META_KEY)
        if raw is not None:
            meta = _parse_meta(raw.decode("utf-8"), p)
        df = table.to_pandas(self_destruct=True, split_blocks=True)  # frees the Arrow buffers as it converts
        del table
    else:
        with open(p, encoding="utf-8") as fh:
            first = fh.readline(1 << 20)  # bounded: a file of one 60 MB line is no landmark table either
            if first.startswith(CSV_META_PREFIX):  # files of physiopose <= 0.2.0: the metadata as a first line
                meta = _parse_meta(first[len(CSV_META_PREFIX) :], p)
            else:
                fh.seek(0)
                meta = _read_csv_sidecar(p)
            _check_csv_header(fh, p)
            try:
                df = pd.read_csv(
                    fh,
                    keep_default_na=False,
                    na_values=["", "NaN", "nan"],
                    float_precision="round_trip",
                    dtype={"name": "category", "source": "category"},  # not one string object per row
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


_CSV_HEADER_CHARS = 4096
"""Longest CSV header line read (the ten column names take 70 characters)."""


def _check_csv_header(fh: Any, p: Path) -> None:
    """Refuse a CSV whose header names more than :data:`MAX_TABLE_COLUMNS` columns, before pandas parses it
    (reading at most :data:`_CSV_HEADER_CHARS` characters); ``fh`` is left where it was."""
    pos = fh.tell()
    line = fh.readline(_CSV_HEADER_CHARS + 1)
    fh.seek(pos)
    if len(line) > _CSV_HEADER_CHARS and not line.endswith("\n"):
        raise ValueError(
            f"{p}: the CSV header line is longer than {_CSV_HEADER_CHARS} characters; a landmark table has "
            f"the columns {list(LANDMARK_COLUMNS)}"
        )
    _check_column_count(line.count(",") + 1, str(p))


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
