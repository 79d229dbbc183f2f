"""Camera intrinsics files (JSON, OpenCV/Pose2Sim TOML) and physiopose's one TOML reader."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from physiopose.engine.camera import Camera

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass

from physiopose.io._common import (
    PathLike,
    load_json,
    optional_int,
    require_file,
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

    p = require_file(path, what)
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
    width = optional_int(w, where, "width")
    height = optional_int(h, where, "height")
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
    p = require_file(path, "intrinsics")
    suffix = p.suffix.lower()
    if suffix == ".json":
        d = load_json(p, "intrinsics")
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
