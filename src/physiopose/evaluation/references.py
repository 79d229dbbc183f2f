"""Reference (ground-truth) loaders for evaluation: TRC/C3D marker or joint-centre files, BVH skeletons, CSV/NPZ
joint arrays and physiopose's own multi-view references, brought onto an estimate's time line and into its camera frame.

Every loader returns a :class:`JointReference`: joint positions ``(T, 33, 3)`` in **BlazePose indexing** (NaN for
landmarks the reference does not have), metres, with the reference's own time stamps. The steps to compare it
with a single-view estimate are then:

1. **Joint mapping** (:func:`map_to_blazepose`): reference names → BlazePose landmark indices. The default
   mapping knows BlazePose's own names (``left_shoulder`` …), OpenPose/Pose2Sim joint names (``LShoulder``,
   ``RHip`` …) and common variants (``L_Shoulder``, ``LeftShoulder``, ``l_shoulder`` …), case-insensitively.
   A custom mapping may map one BlazePose landmark to *several* markers (their mean is used, e.g. the lateral
   and medial knee markers for a knee joint centre).
2. **Extrinsics** (:func:`apply_extrinsics`): ``X_cam = R @ X + t`` takes lab coordinates into the camera frame
   (x right, y down, z forward: the axes of BlazePose's world landmarks). :func:`extrinsics_from_calibration`
   reads ``R, t`` of one camera from a Qualisys ``.qca.txt`` or OpenCV/Pose2Sim ``.toml`` calibration.
3. **Time offset** (:func:`estimate_time_offset`): when the clocks' offset is unknown it is estimated by
   cross-correlating the eight body angles of both (angles do not depend on the frame, so this works before the
   extrinsics are known) with sub-frame (parabolic) refinement. Convention: ``t_reference = t_estimate + offset``.
4. **Resampling** (:func:`resample`) onto the estimate's time stamps (linear, NaN outside the reference's span).

:func:`align_reference` chains 2–4.

TRC axes: :func:`physiopose.io.read_trc` converts OpenSim axes (Y up) to BlazePose axes by default
(``convert_axes=True``), the inverse of :func:`physiopose.io.write_trc`. A TRC file in *lab* coordinates that is
to be moved into a camera frame with that camera's extrinsics must be read with ``convert_axes=False`` (the
extrinsics refer to the raw lab coordinates). C3D and BVH files are always read in their own (lab) axes.

BVH (:func:`read_bvh`): the joints' world positions, frame by frame, by the hierarchy's forward kinematics
(``bvhio``); a BVH joint is where its segment starts, so a knee is the shank's joint, not the thigh's. BVH files
do not say their unit: ``units`` (``"cm"`` for the CMU conversions) is the caller's.
"""

from __future__ import annotations

import csv
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.angles import ANGLE_NAMES, body_angles
from physiopose.engine.skeleton import LANDMARK_INDEX, LANDMARK_NAMES, N_LANDMARKS
from physiopose.io import UNITS_PER_M, PathLike


# ---------------------------------------------------------------------------------------------------------------
# joint-name mapping
# ---------------------------------------------------------------------------------------------------------------
def _norm(name: str) -> str:
    """Lower-case, strip separators: ``"L_Shoulder"`` → ``"lshoulder"``, ``"left_shoulder"`` → ``"leftshoulder"``."""
    return re.sub(r"[^a-z0-9]", "", name.lower())


_PARTS = {
    "shoulder": "shoulder",
    "elbow": "elbow",
    "wrist": "wrist",
    "hip": "hip",
    "knee": "knee",
    "ankle": "ankle",
    "heel": "heel",
    "eye": "eye",
    "ear": "ear",
    "pinky": "pinky",
    "index": "index",
    "thumb": "thumb",
    "bigtoe": "foot_index",
    "foot_index": "foot_index",
    "footindex": "foot_index",
    "toe": "foot_index",
}


def _default_aliases() -> dict[str, int]:
    out: dict[str, int] = {}
    for i, name in enumerate(LANDMARK_NAMES):
        out[_norm(name)] = i
    for part, bp in _PARTS.items():
        for side, long in (("l", "left"), ("r", "right")):
            idx = LANDMARK_INDEX.get(f"{long}_{bp}")
            if idx is None:
                continue
            p = _norm(part)
            for alias in (f"{side}{p}", f"{long}{p}", f"{p}{side}", f"{p}{long}"):
                out.setdefault(alias, idx)
    out["nose"] = 0
    return out


DEFAULT_ALIASES: dict[str, int] = _default_aliases()
"""Normalised reference joint name → BlazePose landmark index (see the module docstring)."""


def default_mapping(names: Sequence[str]) -> dict[int, list[str]]:
    """BlazePose index → the reference names that map to it by :data:`DEFAULT_ALIASES` (unknown names ignored)."""
    out: dict[int, list[str]] = {}
    for n in names:
        idx = DEFAULT_ALIASES.get(_norm(n))
        if idx is not None:
            out.setdefault(idx, []).append(n)
    return out


def _parse_mapping(mapping: Mapping[Any, Any], names: Sequence[str]) -> dict[int, list[str]]:
    """Accept ``{blazepose name|index: ref name | [ref names]}`` or ``{ref name: blazepose name|index}``."""
    known = set(names)
    out: dict[int, list[str]] = {}

    def bp_index(key: Any) -> int | None:
        if isinstance(key, (int, np.integer)) and 0 <= int(key) < N_LANDMARKS:
            return int(key)
        if isinstance(key, str):
            if key in LANDMARK_INDEX:
                return LANDMARK_INDEX[key]
            if key.isdigit() and 0 <= int(key) < N_LANDMARKS:
                return int(key)
        return None

    for k, v in mapping.items():
        ki = bp_index(k)
        if ki is not None and (isinstance(v, (list, tuple)) or (isinstance(v, str) and v in known)):
            refs = [v] if isinstance(v, str) else list(v)
        elif isinstance(k, str) and k in known and (vi := bp_index(v)) is not None:
            ki, refs = vi, [k]
        else:
            raise ValueError(
                f"joint mapping entry {k!r}: {v!r} names neither a BlazePose landmark and reference "
                f"joint(s) nor a reference joint and a BlazePose landmark"
            )
        missing = [r for r in refs if r not in known]
        if missing:
            raise ValueError(f"joint mapping refers to {missing}, not in the reference (it has {list(names)})")
        out.setdefault(ki, []).extend(refs)
    return out


def map_to_blazepose(
    points: np.ndarray, names: Sequence[str], mapping: Mapping[Any, Any] | None = None
) -> tuple[np.ndarray, dict[int, list[str]]]:
    """Put reference points into BlazePose indexing.

    Args:
        points: ``(T, N, 3)``.
        names: the N reference joint/marker names.
        mapping: None for :func:`default_mapping`; else ``{BlazePose name or index: reference name or list of
            names}`` (a list is averaged) or ``{reference name: BlazePose name or index}``.

    Returns:
        ``(T, 33, 3)`` (NaN where unmapped) and the mapping used (index → reference names).

    Raises:
        ValueError: no landmark could be mapped, or the mapping names unknown joints.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] != len(names):
        raise ValueError(f"points must be (T, {len(names)}, 3) for {len(names)} names, got {points.shape}")
    m = default_mapping(names) if mapping is None else _parse_mapping(mapping, names)
    if not m:
        raise ValueError(
            f"no reference joint maps to a BlazePose landmark (names: {list(names)[:20]}…); pass a joint mapping"
        )
    points = points.copy()
    points[~np.all(np.isfinite(points), axis=2)] = np.nan  # a point with a missing coordinate is missing
    col = {n: i for i, n in enumerate(names)}
    out = np.full((points.shape[0], N_LANDMARKS, 3), np.nan)
    for idx, refs in m.items():
        sel = points[:, [col[r] for r in refs]]
        with np.errstate(invalid="ignore"):
            out[:, idx] = sel.mean(axis=1)  # NaN if any marker of the group is missing
    return out, m


# ---------------------------------------------------------------------------------------------------------------
# reference container and loaders
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class JointReference:
    """Reference joint positions in BlazePose indexing.

    Attributes:
        time_s: ``(T,)`` seconds on the reference's clock.
        joints: ``(T, 33, 3)`` metres; NaN where the reference lacks a landmark or a frame.
        fps: frame rate.
        frame: ``"camera"`` (camera frame, BlazePose axes) or ``"lab"``.
        source: file it came from; mapping: BlazePose index → reference names used.
    """

    time_s: np.ndarray
    joints: np.ndarray
    fps: float
    frame: str = "lab"
    source: str = ""
    mapping: dict[int, list[str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.time_s = np.asarray(self.time_s, dtype=float)
        self.joints = np.asarray(self.joints, dtype=float)
        if self.joints.shape != (len(self.time_s), N_LANDMARKS, 3):
            raise ValueError(f"JointReference.joints must be ({len(self.time_s)}, 33, 3), got {self.joints.shape}")


def _fps_from_time(t: np.ndarray) -> float:
    if len(t) < 2:
        raise ValueError("a reference needs at least two frames")
    return float(1.0 / np.median(np.diff(t)))


def load_trc(path: PathLike, mapping: Mapping[Any, Any] | None = None, *, convert_axes: bool = True) -> JointReference:
    """A TRC marker / joint-centre file (see the module docstring about ``convert_axes``)."""
    from physiopose.io import read_trc

    d = read_trc(path, convert_axes=convert_axes)
    joints, m = map_to_blazepose(d.markers, d.marker_names, mapping)
    return JointReference(d.time_s, joints, float(d.data_rate), "camera" if convert_axes else "lab", str(path), m)


def _import_c3d() -> Any:
    try:
        import c3d
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("reading C3D files needs the `c3d` package: `pip install c3d`") from exc
    return c3d


def read_c3d(path: PathLike) -> tuple[np.ndarray, np.ndarray, list[str], float]:
    """Raw C3D points: ``(time_s (T,), points (T, N, 3) metres, labels, rate)``; invalid points (residual < 0) NaN."""
    c3d = _import_c3d()
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"C3D file not found: {p}")
    with p.open("rb") as fh:
        reader = c3d.Reader(fh)
        labels = [str(s).strip() for s in reader.point_labels]
        rate = float(reader.point_rate)
        units = "mm"
        try:
            u = reader.get("POINT:UNITS")
            if u is not None:
                units = u.string_value.strip().lower() or "mm"
        except Exception:  # pragma: no cover - malformed parameter section
            pass
        if units not in UNITS_PER_M:
            raise ValueError(f"{p}: unsupported C3D POINT:UNITS {units!r}")
        frames, pts = [], []
        for frame_no, points, _analog in reader.read_frames(copy=True):
            xyz = np.array(points[:, :3], dtype=float)
            xyz[points[:, 3] < 0] = np.nan
            frames.append(frame_no)
            pts.append(xyz)
    if not pts:
        raise ValueError(f"{p}: no frames")
    frames_a = np.asarray(frames, dtype=float)
    time_s = (frames_a - frames_a[0]) / rate
    return time_s, np.stack(pts) / UNITS_PER_M[units], labels, rate


def load_c3d(path: PathLike, mapping: Mapping[Any, Any] | None = None) -> JointReference:
    """A C3D marker / joint-centre file (lab axes, units from ``POINT:UNITS``)."""
    t, pts, labels, rate = read_c3d(path)
    joints, m = map_to_blazepose(pts, labels, mapping)
    return JointReference(t, joints, rate, "lab", str(path), m)


def _time_from(time_s: np.ndarray | None, fps: float | None, T: int, where: str) -> tuple[np.ndarray, float]:
    if time_s is not None:
        t = np.asarray(time_s, dtype=float).reshape(-1)
        if t.shape != (T,):
            raise ValueError(f"{where}: time has {t.shape[0]} values for {T} frames")
        return t, (float(fps) if fps else _fps_from_time(t))
    if fps:
        return np.arange(T) / float(fps), float(fps)
    raise ValueError(f"{where}: needs a time column/array or an fps")


def load_npz(
    path: PathLike, mapping: Mapping[Any, Any] | None = None, *, view: str | None = None, fps: float | None = None
) -> JointReference:
    """An NPZ joint array, or a :class:`physiopose.multiview.MultiviewReference` file.

    Joint arrays: key ``joints`` (or ``points``/``markers``) ``(T, N, 3)``; ``names`` ``(N,)`` (optional when
    N = 33: BlazePose order); ``time_s`` and/or ``fps``; optional ``units`` (``m`` default, ``mm``, ``cm``) and
    ``frame`` (``"camera"``/``"lab"``, default lab).

    Multi-view references (keys ``names`` and ``loo_<view>``): the leave-one-out reference of ``view`` in that
    camera's frame (required when the file has several views).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"reference file not found: {p}")
    with np.load(p, allow_pickle=False) as z:
        files = set(z.files)
        if "names" in files and any(f.startswith("loo_") for f in files):
            views = [str(n) for n in z["names"]]
            if view is None:
                raise ValueError(f"{p} is a multi-view reference; choose a view from {views}")
            if f"loo_{view}" not in files:
                raise ValueError(f"{p}: no leave-one-out reference for view {view!r}; views: {views}")
            t, f = _time_from(
                z["time_s"] if "time_s" in files else None,
                float(z["fps"]) if "fps" in files else fps,
                len(z[f"loo_{view}"]),
                str(p),
            )
            return JointReference(
                t,
                z[f"loo_{view}"].astype(float),
                f,
                "camera",
                f"{p}:{view}",
                {i: [LANDMARK_NAMES[i]] for i in range(N_LANDMARKS)},
            )
        key = next((k for k in ("joints", "points", "markers") if k in files), None)
        if key is None:
            raise ValueError(f"{p}: no 'joints', 'points' or 'markers' array")
        pts = z[key].astype(float)
        if pts.ndim != 3 or pts.shape[2] != 3:
            raise ValueError(f"{p}: {key} must be (T, N, 3), got {pts.shape}")
        units = str(z["units"]) if "units" in files else "m"
        if units not in UNITS_PER_M:
            raise ValueError(f"{p}: unsupported units {units!r}")
        pts = pts / UNITS_PER_M[units]
        names = [str(n) for n in z["names"]] if "names" in files else None
        t, f = _time_from(
            z["time_s"] if "time_s" in files else None, float(z["fps"]) if "fps" in files else fps, pts.shape[0], str(p)
        )
        frame = str(z["frame"]) if "frame" in files else "lab"
    if names is None:
        if pts.shape[1] != N_LANDMARKS:
            raise ValueError(f"{p}: 'names' is required unless the array has the 33 BlazePose landmarks")
        names = list(LANDMARK_NAMES)
    joints, m = map_to_blazepose(pts, names, mapping)
    return JointReference(t, joints, f, frame, str(p), m)


_CSV_SUFFIX = re.compile(r"^(?P<name>.+?)[_.: ]?(?P<axis>[xyzXYZ])$")


def load_csv(
    path: PathLike,
    mapping: Mapping[Any, Any] | None = None,
    *,
    fps: float | None = None,
    units: str = "m",
    frame: str = "lab",
) -> JointReference:
    """A wide CSV joint table: a ``time_s`` (or ``time``) column, then ``<name>_x, <name>_y, <name>_z`` columns.

    Empty fields are NaN. Without a time column ``fps`` is required.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"reference file not found: {p}")
    if units not in UNITS_PER_M:
        raise ValueError(f"unsupported units {units!r}")
    with p.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if len(rows) < 2:
        raise ValueError(f"{p}: needs a header and at least one row")
    header = [h.strip() for h in rows[0]]
    data = np.array([[float(v) if v.strip() not in ("", "nan", "NaN") else np.nan for v in r] for r in rows[1:]])
    time_col = next((i for i, h in enumerate(header) if h.lower() in ("time_s", "time", "t")), None)
    groups: dict[str, dict[str, int]] = {}
    order: list[str] = []
    for i, h in enumerate(header):
        if i == time_col or h.lower() in ("frame", "frame#"):
            continue
        mt = _CSV_SUFFIX.match(h)
        if not mt:
            raise ValueError(f"{p}: column {h!r} is not '<joint>_x|y|z'")
        n, a = mt.group("name"), mt.group("axis").lower()
        if n not in groups:
            groups[n] = {}
            order.append(n)
        groups[n][a] = i
    bad = [n for n in order if set(groups[n]) != {"x", "y", "z"}]
    if bad:
        raise ValueError(f"{p}: joints without all of x, y, z columns: {bad}")
    pts = np.stack([data[:, [groups[n]["x"], groups[n]["y"], groups[n]["z"]]] for n in order], axis=1)
    pts = pts / UNITS_PER_M[units]
    t, f = _time_from(data[:, time_col] if time_col is not None else None, fps, pts.shape[0], str(p))
    joints, m = map_to_blazepose(pts, order, mapping)
    return JointReference(t, joints, f, frame, str(p), m)


def _import_bvhio() -> Any:
    import warnings

    try:
        with warnings.catch_warnings():  # bvhio 1.5 imports PyGLM as `glm`, which PyGLM 2.8 calls deprecated
            warnings.simplefilter("ignore", PendingDeprecationWarning)
            import bvhio
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("reading BVH files needs the `bvhio` package: `pip install bvhio`") from exc
    return bvhio


def read_bvh(
    path: PathLike, units: str = "cm", joints: Sequence[str] | None = None
) -> tuple[np.ndarray, np.ndarray, list[str], float]:
    """World positions of a BVH file's joints: ``(time_s (T,), points (T, N, 3) metres, names, rate)``.

    Args:
        path: the ``.bvh`` file.
        units: the file's length unit (BVH does not record it): ``"m"``, ``"cm"`` or ``"mm"``.
        joints: the joints to compute (default: all, in the hierarchy's order); unknown names are refused.

    The positions are the hierarchy's forward kinematics (``bvhio``'s ``loadPose``), in the file's own axes.
    """
    bvhio = _import_bvhio()
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"BVH file not found: {p}")
    if units not in UNITS_PER_M:
        raise ValueError(f"units must be one of {sorted(UNITS_PER_M)}, got {units!r}")
    try:
        bvh = bvhio.readAsBvh(str(p))
        root = bvhio.convertBvhToHierarchy(bvh.Root)
    except Exception as exc:  # bvhio raises bare exceptions (ValueError, IndexError, …) on malformed files
        raise ValueError(f"{p}: not a readable BVH file ({type(exc).__name__}: {exc})") from exc
    layout = {j.Name: j for j, _, _ in root.layout()}
    names = list(layout) if joints is None else list(joints)
    unknown = [n for n in names if n not in layout]
    if unknown:
        raise ValueError(f"{p}: no joints {unknown} (the file has {list(layout)[:12]}…)")
    n_frames, rate = int(bvh.FrameCount), 1.0 / float(bvh.FrameTime)
    if n_frames < 1 or not np.isfinite(rate) or rate <= 0:
        raise ValueError(f"{p}: {n_frames} frames at a frame time of {bvh.FrameTime}")
    sel = [layout[n] for n in names]
    pts = np.empty((n_frames, len(sel), 3))
    for t in range(n_frames):
        root.loadPose(t)
        for k, j in enumerate(sel):
            pts[t, k] = tuple(j.PositionWorld)
    return np.arange(n_frames) / rate, pts / UNITS_PER_M[units], names, rate


def load_bvh(path: PathLike, mapping: Mapping[Any, Any] | None = None, *, units: str = "cm") -> JointReference:
    """A BVH skeleton's joint positions (lab axes; see :func:`read_bvh`), mapped to BlazePose's landmarks."""
    names: list[str] | None = None
    if mapping is not None:  # only the mapped joints: forward kinematics of 100-joint rigs is the slow part
        if not all(isinstance(k, str | int) for k in mapping):
            raise ValueError("a BVH joint mapping is {BlazePose name: BVH joint name(s)}")
        vals = [v if isinstance(v, list) else [v] for v in mapping.values()]
        names = list(dict.fromkeys(str(n) for v in vals for n in v))
    t, pts, found, rate = read_bvh(path, units, names)
    joints, m = map_to_blazepose(pts, found, mapping)
    return JointReference(t, joints, rate, "lab", str(path), m)


def asf_of(amc: PathLike) -> Path:
    """The skeleton of an ``.amc`` motion: ``<subject>.asf`` beside it (CMU's ``02_05.amc`` → ``02.asf``), else
    the folder's only ``.asf``."""
    p = Path(amc)
    named = p.with_name(p.stem.split("_", 1)[0] + ".asf")
    if named.is_file():
        return named
    found = sorted(p.parent.glob("*.asf"))
    if len(found) == 1:
        return found[0]
    raise FileNotFoundError(f"{p}: no skeleton {named.name} beside it (and {len(found)} other .asf files)")


def load_amc(path: PathLike, mapping: Mapping[Any, Any] | None = None, *, fps: float = 120.0) -> JointReference:
    """An Acclaim ``.amc`` motion with its ``.asf`` skeleton (:func:`asf_of`), as bone ends
    (:mod:`physiopose.io.acclaim`); AMC files do not record their rate: ``fps`` (CMU: 120)."""
    from physiopose.io.acclaim import read_asf_amc

    pts, names = read_asf_amc(asf_of(path), path)
    joints, m = map_to_blazepose(pts, names, mapping)
    return JointReference(np.arange(len(pts)) / fps, joints, fps, "lab", str(path), m)


def load_reference(
    path: PathLike,
    mapping: Mapping[Any, Any] | None = None,
    *,
    view: str | None = None,
    fps: float | None = None,
    convert_axes: bool = True,
    units: str = "m",
) -> JointReference:
    """Load a reference by suffix: ``.trc``, ``.c3d``, ``.bvh``, ``.amc`` (with its ``.asf``), ``.npz``, ``.csv``
    (see the specific loaders).

    ``units`` is the length unit of ``.csv`` and ``.bvh`` files (the others record theirs); ``fps`` the rate of
    ``.npz``/``.csv`` files without time stamps and of ``.amc`` files (default 120, CMU's).
    """
    p = Path(path)
    s = p.suffix.lower()
    if s == ".trc":
        return load_trc(p, mapping, convert_axes=convert_axes)
    if s == ".c3d":
        return load_c3d(p, mapping)
    if s == ".bvh":
        return load_bvh(p, mapping, units=units)
    if s == ".amc":
        return load_amc(p, mapping, fps=fps or 120.0)
    if s == ".npz":
        return load_npz(p, mapping, view=view, fps=fps)
    if s == ".csv":
        return load_csv(p, mapping, fps=fps, units=units)
    raise ValueError(f"unsupported reference file {p.name!r}: use .trc, .c3d, .bvh, .amc, .npz or .csv")


# ---------------------------------------------------------------------------------------------------------------
# extrinsics, time offset, resampling
# ---------------------------------------------------------------------------------------------------------------
def apply_extrinsics(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Lab → camera frame, ``X_cam = R @ X + t``; ``(..., 3)`` → ``(..., 3)`` (NaN stays NaN)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float).reshape(3)
    if R.shape != (3, 3):
        raise ValueError(f"R must be 3x3, got {R.shape}")
    return np.asarray(points, dtype=float) @ R.T + t


def extrinsics_from_calibration(path: PathLike, camera: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` world → camera of one camera of a ``.qca.txt`` (Qualisys) or ``.toml`` (OpenCV/Pose2Sim) file."""
    from physiopose.multiview import read_calibration

    p = Path(path)
    cams = read_calibration(p)
    if camera is None:
        if len(cams) != 1:
            raise ValueError(f"{p} has cameras {list(cams)}: name one")
        camera = next(iter(cams))
    if camera not in cams:
        raise ValueError(f"{p}: no camera {camera!r}; cameras: {list(cams)}")
    return cams[camera].R.copy(), cams[camera].t.copy()


def _angle_signals(x: np.ndarray) -> np.ndarray:
    a = body_angles(x)
    return np.stack([a[k] for k in ANGLE_NAMES], axis=1)  # (T, 8)


def resample(time_src: np.ndarray, values: np.ndarray, time_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``(T_src, ...)`` values at ``time_dst``; NaN outside the source span or next to NaN."""
    ts = np.asarray(time_src, dtype=float)
    v = np.asarray(values, dtype=float)
    td = np.asarray(time_dst, dtype=float)
    flat = v.reshape(len(ts), -1)
    out = np.full((len(td), flat.shape[1]), np.nan)
    idx = np.searchsorted(ts, td, side="right") - 1
    inside = (td >= ts[0] - 1e-9) & (td <= ts[-1] + 1e-9)
    idx = np.clip(idx, 0, len(ts) - 2)
    w = np.where(inside, (td - ts[idx]) / np.maximum(ts[idx + 1] - ts[idx], 1e-12), 0.0)
    w = np.clip(w, 0.0, 1.0)
    a, b = flat[idx], flat[idx + 1]
    # exact hits on a sample use that sample only (so a NaN neighbour does not spoil them)
    val = np.where(w[:, None] < 1e-9, a, np.where(w[:, None] > 1 - 1e-9, b, (1 - w[:, None]) * a + w[:, None] * b))
    out[inside] = val[inside]
    return out.reshape((len(td),) + v.shape[1:])


def estimate_time_offset(
    est_time: np.ndarray,
    est_signal: np.ndarray,
    ref_time: np.ndarray,
    ref_signal: np.ndarray,
    max_offset_s: float | None = None,
    step_s: float | None = None,
) -> float:
    """Clock offset between two recordings of the same motion, by normalised cross-correlation.

    Args:
        est_time, est_signal: ``(T1,)`` and ``(T1, C)`` (or ``(T1,)``) channels of the estimate.
        ref_time, ref_signal: ``(T2,)`` and ``(T2, C)`` the same channels of the reference.
        max_offset_s: largest ``|offset|`` searched (default: any offset leaving half of the shorter recording
            overlapping).
        step_s: search grid (default: the estimate's frame period); the peak is refined by a parabola.

    Returns:
        ``offset`` such that ``reference(t + offset) ≈ estimate(t)``, i.e. ``t_reference = t_estimate + offset``.
    """
    et = np.asarray(est_time, dtype=float)
    rt = np.asarray(ref_time, dtype=float)
    es = np.asarray(est_signal, dtype=float).reshape(len(et), -1)
    rs = np.asarray(ref_signal, dtype=float).reshape(len(rt), -1)
    if es.shape[1] != rs.shape[1]:
        raise ValueError(f"signals have {es.shape[1]} and {rs.shape[1]} channels")
    dt = float(np.median(np.diff(et))) if step_s is None else float(step_s)
    # every lag that keeps at least half of the shorter recording overlapping, within ±max_offset_s
    half = 0.5 * min(et[-1] - et[0], rt[-1] - rt[0])
    lo, hi = rt[0] - et[-1] + half, rt[-1] - et[0] - half
    if max_offset_s is not None:
        lo, hi = max(lo, -max_offset_s), min(hi, max_offset_s)
    if hi < lo:
        raise ValueError("the recordings do not overlap enough to estimate a time offset")
    lags = np.arange(np.floor(lo / dt), np.ceil(hi / dt) + 1) * dt

    def score(lag: float) -> float:
        r = resample(rt, rs, et + lag)
        ok = np.isfinite(r) & np.isfinite(es)
        tot, n = 0.0, 0
        for c in range(es.shape[1]):
            m = ok[:, c]
            if m.sum() < 5:
                continue
            a = es[m, c] - es[m, c].mean()
            b = r[m, c] - r[m, c].mean()
            den = np.sqrt((a * a).sum() * (b * b).sum())
            if den > 0:
                tot += float((a * b).sum() / den) * m.sum()
                n += int(m.sum())
        return tot / n if n else -np.inf

    scores = np.array([score(lag) for lag in lags])
    if not np.isfinite(scores).any():
        raise ValueError("the signals do not overlap enough to estimate a time offset")
    k = int(np.nanargmax(scores))
    best = float(lags[k])
    if 0 < k < len(lags) - 1 and np.all(np.isfinite(scores[k - 1 : k + 2])):
        y0, y1, y2 = scores[k - 1 : k + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            best += 0.5 * (y0 - y2) / den * dt
    return best


def estimate_reference_offset(
    est_time: np.ndarray, est_landmarks: np.ndarray, reference: JointReference, max_offset_s: float | None = None
) -> float:
    """:func:`estimate_time_offset` on the eight body angles of an estimate and a reference."""
    return estimate_time_offset(
        est_time, _angle_signals(est_landmarks), reference.time_s, _angle_signals(reference.joints), max_offset_s
    )


def align_reference(
    reference: JointReference,
    est_time: np.ndarray,
    est_landmarks: np.ndarray | None = None,
    *,
    offset_s: float | None = 0.0,
    R: np.ndarray | None = None,
    t: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """The reference on the estimate's time line and in its camera frame.

    Args:
        reference: loaded reference.
        est_time: ``(T,)`` the estimate's time stamps.
        est_landmarks: ``(T, 33, 3)`` the estimate (needed only to estimate the offset).
        offset_s: known offset (``t_reference = t_estimate + offset``); None estimates it by cross-correlation.
        R, t: extrinsics lab → camera (None: the reference is already in the camera frame).

    Returns:
        ``((T, 33, 3) reference, offset used)``.
    """
    if offset_s is None:
        if est_landmarks is None:
            raise ValueError("estimating the time offset needs the estimate's landmarks")
        offset_s = estimate_reference_offset(est_time, est_landmarks, reference)
    joints = reference.joints
    if R is not None:
        joints = apply_extrinsics(joints, R, np.zeros(3) if t is None else t)
    et = np.asarray(est_time, dtype=float)
    if len(reference.time_s) == len(et) and np.allclose(reference.time_s, et + offset_s, atol=1e-6):
        return joints.copy(), float(offset_s)
    return resample(reference.time_s, joints, et + offset_s), float(offset_s)
