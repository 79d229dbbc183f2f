"""OpenSim marker (``.trc``) and Storage (``.mot``/``.sto``) files."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass

from physiopose.io._common import (
    BLAZEPOSE_TO_OPENSIM,
    UNITS_PER_M,
    PathLike,
    check_time,
    estimate_fps,
    exact_text,
    rate_text,
    require_file,
    write_text_atomic,
)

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
    t = check_time(time_s)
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
    rate = rate_text(data_rate)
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
        parts = [str(f + 1), exact_text(t[f])]
        for k in range(N):
            if ok[f, k]:
                parts.extend(exact_text(c) for c in m[f, k])
            else:
                parts.extend(("", "", ""))
        lines.append("\t".join(parts) + "\t")
    write_text_atomic(p, "\n".join(lines) + "\n")
    return p


def _trc_header(lines: list[str], p: Path) -> tuple[dict[str, str], list[str]]:
    """The TRC header (lines 1–4): its key/value line as a dict (NumMarkers, DataRate, Units checked) and the
    marker names."""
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
        float(header["DataRate"])
    except ValueError:
        raise ValueError(f"{p}: TRC NumMarkers/DataRate are not numbers: {header}") from None
    if header["Units"] not in UNITS_PER_M:
        raise ValueError(f"{p}: unsupported TRC units {header['Units']!r}; expected one of {', '.join(UNITS_PER_M)}")
    labels = [s.strip() for s in lines[3].split("\t") if s.strip()]
    if labels[:2] != ["Frame#", "Time"]:
        raise ValueError(f"{p}: TRC line 4 must start with 'Frame#' and 'Time', got {labels[:2]}")
    names = labels[2:]
    if len(names) != n_markers:
        raise ValueError(f"{p}: TRC header says NumMarkers={n_markers} but line 4 names {len(names)} markers")
    return header, names


def _trc_rows(lines: list[str], n_markers: int, p: Path) -> list[tuple[int, list[str]]]:
    """``[(line number, fields)]`` of the data lines, padded to ``2 + 3·n_markers`` fields (trailing empty ones cut)."""
    n_fields = 2 + 3 * n_markers
    rows: list[tuple[int, list[str]]] = []
    for ln, line in enumerate(lines[5:], start=6):
        if not line.strip():
            if rows:
                break  # OpenSim: a blank line after data ends the data
            continue
        fields = line.rstrip("\r\n").split("\t")
        if len(fields) > n_fields and all(not f.strip() for f in fields[n_fields:]):
            fields = fields[:n_fields]
        if len(fields) > n_fields:
            raise ValueError(f"{p}: TRC line {ln} has {len(fields)} fields, expected {n_fields}")
        rows.append((ln, fields + [""] * (n_fields - len(fields))))
    return rows


def read_trc(path: PathLike, *, convert_axes: bool = True) -> TrcData:
    """Read a TRC file (as written by :func:`write_trc`, OpenSim or Pose2Sim).

    Args:
        path: the ``.trc`` file.
        convert_axes: rotate from OpenSim axes back to BlazePose axes (the inverse of :func:`write_trc`'s).

    Returns:
        :class:`TrcData`, coordinates in metres; empty fields and ``NaN`` read as NaN.
    """
    p = require_file(path, "TRC")
    lines = p.read_text(encoding="utf-8").splitlines()
    header, names = _trc_header(lines, p)
    n_markers, data_rate, units = len(names), float(header["DataRate"]), header["Units"]
    rows = _trc_rows(lines, n_markers, p)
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
    t = check_time(time_s)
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
        lines.append("\t".join([exact_text(t[i]), *(exact_text(c[i]) for c in cols)]))
    write_text_atomic(p, "\n".join(lines) + "\n")
    return p


def read_mot(path: PathLike) -> MotData:
    """Read an OpenSim ``.mot``/``.sto`` Storage file (header up to ``endheader``, then ``time`` + columns).

    Data may be tab- or whitespace-separated; ``nan``/``NaN`` read as NaN.
    """
    p = require_file(path, "MOT")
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
