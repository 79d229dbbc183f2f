"""OpenSim: scale a musculoskeletal model to the person and run inverse kinematics on the refined landmarks.

``physiopose opensim RUN_DIR`` (or ``physiopose run VIDEO --opensim``) turns a run folder's refined landmarks
into OpenSim's joint coordinates (hip flexion/adduction/rotation, knee angle, ankle angle, lumbar L5/S1
extension, arm flexion/adduction/rotation, elbow flexion, …) and writes into ``RUN_DIR/opensim/`` everything a
user needs to open and replay it in the OpenSim GUI (docs/FILES.md §7)::

    from physiopose import opensim as pos
    res = pos.run_opensim("runs/demo", height_m=1.75, mass_kg=70)
    res.coordinates["knee_angle_r"]      # (T,) degrees, NaN where no person
    res.marker_rms_m, res.ik_ms_per_frame

**Model and setups.** The model (``Model_Pose2Sim_simple.osim``: Rajagopal et al.'s full-body model as adapted by
Pose2Sim, no muscles), its BlazePose marker set and the scaling / IK setups come from Pose2Sim 0.10.49
(BSD-3-Clause, David Pagnon), shipped in ``physiopose/data/opensim`` with their licence; see the README there.

**Markers.** The TRC that OpenSim reads (``opensim/markers.trc``) holds the 25 landmarks that the marker set
models, under the marker set's names (:data:`MARKERS`: ``LHip`` = BlazePose's ``left_hip``, ``LBigToe`` =
``left_foot_index``, …). Pose2Sim placed each model marker where BlazePose puts that landmark (e.g. the hip
markers on the pelvis, lateral of the hip joint centres), so the refined landmarks are used as they are.

**Axes and facing.** OpenSim's ground is Y up and its models face +X with their right side at +Z. The refined
landmarks are in camera axes; turned to Y up (``physiopose.io.BLAZEPOSE_TO_OPENSIM``), a person facing the camera
faces +Z, which would put about −90° into ``pelvis_rotation`` (at the end of the model's ±90° range). We rotate
the whole recording about the vertical by one angle so that the person's **median heading** (the horizontal
direction ``up × (right hip − left hip + right shoulder − left shoulder)`` averaged over the recording) points
along +X: ``pelvis_rotation`` is then about 0° when the person faces their usual direction and shows turns away
from it. The heading removed is ``heading_deg`` in ``opensim.json``, measured in ``refined.trc``'s axes about +Y
from +X: −90° = facing the camera, 0° = facing the image's right, +90° = facing away, ±180° = facing the image's
left. ``facing="camera"`` (``--facing camera``) instead turns a person facing the camera to +X, so that
``pelvis_rotation`` is the heading relative to the camera (0° facing it). The model turns its pelvis by
``pelvis_tilt`` about the ground's Z, then ``pelvis_list`` about X, then ``pelvis_rotation`` about Y (body-fixed),
so tilt and list read as forward tilt and side list only while ``pelvis_rotation`` is near 0°: another reason
for the median convention (with ``camera`` and a person walking across the image they mix).

**Position.** ``refined.trc`` is hip-centred (monocular depth makes the camera-frame position of the person
jitter by tens of centimetres), so the hip mid-point stays above the origin and each frame is lifted so that
its lowest foot marker (heels, toes) is :data:`FOOT_MARKER_HEIGHT_M` above the floor (Y = 0): standing, squatting
and walking look right in the GUI; a jump's flight phase is not shown (``pelvis_ty`` stays near standing).
The vertical is the camera's up (its −y axis), as in ``refined.trc``.

**Scaling** (OpenSim's ScaleTool, manual scale factors, mass distribution preserved). Each segment's target
length is its learnt bone ratio (``bone_ratios.json``) times the summed fixed-bone length ``S``:
``S = 1.775 · height`` with ``--height-m`` (the engine's gauge, ``physiopose.engine.pipeline.FIXED_SUM_PER_HEIGHT``),
otherwise the run's own scale (the median over frames of the refined skeleton's summed fixed bones). The feet,
which the engine carries rigidly from the ankles, use the median heel–toe distance of the refined landmarks, unless
its factor is more than :data:`FOOT_TOLERANCE` from the legs' (BlazePose's feet foreshortened): then the legs'
factor (:func:`foot_target`, ``opensim.json`` → ``scaling.foot_length_source``).
A body's factor is the target over the same marker pair's distance in the model (default pose), refined by a few
fixed-point passes because a pair such as hip–knee spans two bodies; the scaled model then matches every target
to < 0.5 %. When ``height_m`` differs from the run's own scale, the markers are scaled by the same ratio. The
pairs, and the bodies each scales (Pose2Sim's measurement set, plus the shoulder width for the torso's width):

=================== =========================== ==============================================================
bone ratio          marker pairs                bodies (axes)
=================== =========================== ==============================================================
``pelvis``          LHip–RHip                   pelvis, sacrum (XYZ)
``femur``           L/RHip–L/RKnee              femur_l/r (XYZ)
``tibia``           L/RKnee–L/RAnkle            tibia_l/r (XYZ)
(feet, measured)    L/RHeel–L/RBigToe           talus, calcn, toes (XYZ)
``humerus``         L/RShoulder–L/RElbow        humerus_l/r (XYZ)
``ulna``            L/RElbow–L/RWrist           ulna, radius, hand (XYZ)
``lateral_trunk``   L/RShoulder–L/RHip          torso (X, Y), head (XYZ)
``shoulder_width``  LShoulder–RShoulder         torso (Z)
=================== =========================== ==============================================================

Mass: ``mass_kg`` when given, else the generic model's 75.2 kg (it does not affect inverse kinematics).

**Inverse kinematics**: OpenSim's ``InverseKinematicsSolver`` with Pose2Sim's BlazePose marker weights and
coordinate task (``ik_setup.xml``), accuracy 1e-5. Each frame is solved (OpenSim's ``assemble``) from a neutral
pose: standing, arms hanging, the pelvis on the frame's hip markers and turned to the frame's heading
(:func:`neutral_pose`). Not from the previous frame: on the demo, tracking (the IK tool's way) kept a humerus
twisted by 150° with the elbow locked straight once a noisy frame had put it there (elbow flexion correlated
0.2–0.5 with physiopose's instead of 0.66–0.84, marker RMS 4.1 instead of 3.6 cm); the neutral start costs
about twice the time of tracking (35 instead of 18 ms per frame on one core). ``ik_setup.xml`` still runs as it
is in the GUI's IK tool (which tracks). Frames without the hips and shoulders are skipped (NaN in
``coordinates``, absent from ``ik.mot``). Marker errors per frame are OpenSim's: RMS and maximum over the 25
markers in use, plus the RMS over the 16 :data:`BODY_MARKERS`.

**Errors** (one line each at the CLI): the ``opensim`` package missing (:class:`OpenSimNotInstalled`, an
ImportError naming the install command), a folder without ``refined.trc`` (FileNotFoundError), fewer than
:data:`MIN_FRAMES` frames with every scaling marker (:class:`RecordingTooShort`, a ValueError).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import shutil
import tarfile
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from physiopose import io as pio
from physiopose.engine.skeleton import BONE_TYPES, INITIAL_RATIOS, LANDMARK_INDEX, LANDMARK_NAMES, fixed_bone_sum

OPENSIM_REQUIREMENT = "opensim==4.6"
"""The OpenSim release physiopose is tested with (the only one on PyPI; the ``opensim`` extra asks for
``opensim>=4.6,<4.7``, an ordinary dependency since the core moved to NumPy 2)."""

INSTALL_HINT = "pip install 'physiopose[opensim]'"

MIN_FRAMES = 10
"""Fewest frames with every scaling marker for which a model is scaled: the feet and the run's own scale are
medians over frames, and below a third of a second at 30 frames/s the bone ratios have barely left their
anthropometric start."""

FIXED_SUM_PER_HEIGHT = 1.775
"""Summed fixed bone length per unit of height, the engine's gauge
(``physiopose.engine.pipeline.FIXED_SUM_PER_HEIGHT``)."""

FOOT_MARKER_HEIGHT_M = 0.05
"""Height of the lowest foot marker above the sole in the generic model standing (toe marker 5.0 cm, heel 6.6 cm
above the bottom of its foot contact spheres): each frame's lowest foot marker is put this high above the floor."""

GENERIC_MODEL = "Model_Pose2Sim_simple.osim"
MARKER_SET = "Markers_BlazePose.xml"
SCALING_TEMPLATE = "Scaling_Setup_Pose2Sim_Blazepose.xml"
IK_TEMPLATE = "IK_Setup_Pose2Sim_Blazepose.xml"
GEOMETRY_ARCHIVE = "Geometry.tar.gz"

MARKERS: tuple[tuple[str, str], ...] = (
    ("Nose", "nose"),
    ("LEye", "left_eye"),
    ("REye", "right_eye"),
    ("LShoulder", "left_shoulder"),
    ("RShoulder", "right_shoulder"),
    ("LElbow", "left_elbow"),
    ("RElbow", "right_elbow"),
    ("LWrist", "left_wrist"),
    ("RWrist", "right_wrist"),
    ("LHip", "left_hip"),
    ("RHip", "right_hip"),
    ("LKnee", "left_knee"),
    ("RKnee", "right_knee"),
    ("LAnkle", "left_ankle"),
    ("RAnkle", "right_ankle"),
    ("LBigToe", "left_foot_index"),
    ("LHeel", "left_heel"),
    ("RBigToe", "right_foot_index"),
    ("RHeel", "right_heel"),
    ("RThumb", "right_thumb"),
    ("RPinky", "right_pinky"),
    ("RIndex", "right_index"),
    ("LThumb", "left_thumb"),
    ("LPinky", "left_pinky"),
    ("LIndex", "left_index"),
)
"""(model marker, BlazePose landmark) for the 25 markers of Pose2Sim's BlazePose marker set, in its order."""

MARKER_NAMES: tuple[str, ...] = tuple(m for m, _ in MARKERS)
BODY_MARKERS: tuple[str, ...] = (
    "LShoulder",
    "RShoulder",
    "LElbow",
    "RElbow",
    "LWrist",
    "RWrist",
    "LHip",
    "RHip",
    "LKnee",
    "RKnee",
    "LAnkle",
    "RAnkle",
    "LBigToe",
    "RBigToe",
    "LHeel",
    "RHeel",
)
"""The 16 markers with IK weight 1 or 2 (the joints the engine models, heels and toes); the face and hand markers
(weights 0.05–0.1, carried rigidly by the engine from the shoulders and wrists) are the other 9. ``body`` marker
errors are over these 16, OpenSim's own over all 25."""
_MARKER_LANDMARKS = np.array([LANDMARK_INDEX[lm] for _, lm in MARKERS])

# (measurement, source of the target, marker pairs, {body: axes scaled})
_XYZ = (0, 1, 2)
MEASUREMENTS: tuple[tuple[str, str, tuple[tuple[str, str], ...], dict[str, tuple[int, ...]]], ...] = (
    ("pelvis", "pelvis", (("LHip", "RHip"),), {"pelvis": _XYZ, "sacrum": _XYZ}),
    ("thigh", "femur", (("LHip", "LKnee"), ("RHip", "RKnee")), {"femur_l": _XYZ, "femur_r": _XYZ}),
    ("shank", "tibia", (("LKnee", "LAnkle"), ("RKnee", "RAnkle")), {"tibia_l": _XYZ, "tibia_r": _XYZ}),
    (
        "foot",
        "foot",
        (("LHeel", "LBigToe"), ("RHeel", "RBigToe")),
        {b: _XYZ for b in ("talus_l", "calcn_l", "toes_l", "talus_r", "calcn_r", "toes_r")},
    ),
    ("arm", "humerus", (("LShoulder", "LElbow"), ("RShoulder", "RElbow")), {"humerus_l": _XYZ, "humerus_r": _XYZ}),
    (
        "forearm",
        "ulna",
        (("LElbow", "LWrist"), ("RElbow", "RWrist")),
        {b: _XYZ for b in ("ulna_l", "radius_l", "hand_l", "ulna_r", "radius_r", "hand_r")},
    ),
    ("trunk", "lateral_trunk", (("LShoulder", "LHip"), ("RShoulder", "RHip")), {"torso": (0, 1), "head": _XYZ}),
    ("shoulders", "shoulder_width", (("LShoulder", "RShoulder"),), {"torso": (2,)}),
)
"""How each body is scaled: see the module docstring's table."""

SCALING_MARKERS: tuple[str, ...] = tuple(sorted({m for _, _, pairs, _ in MEASUREMENTS for p in pairs for m in p}))

# physiopose body angle -> OpenSim coordinate(s) that measure (about) the same thing
ANGLE_COUNTERPARTS: dict[str, str] = {
    "left_knee_flexion": "knee_angle_l",
    "right_knee_flexion": "knee_angle_r",
    "left_elbow_flexion": "elbow_flex_l",
    "right_elbow_flexion": "elbow_flex_r",
    "left_hip_flexion": "hip_flexion_l",
    "right_hip_flexion": "hip_flexion_r",
    "left_shoulder_elevation": "arm_elevation_l",
    "right_shoulder_elevation": "arm_elevation_r",
}
"""The OpenSim coordinate plotted next to each physiopose body angle. Knee and elbow flexion are the same angle
(0° straight). The shoulder is compared like with like: ``arm_elevation`` (:func:`derived_coordinates`) is the
humerus's elevation from the torso's long axis in any plane, computed from ``arm_flex`` and ``arm_add``, as
physiopose's humerothoracic elevation (``arm_flex`` alone is flexion in the sagittal plane only, which an arm
raised sideways leaves near 0°). OpenSim's hip flexion stays the thigh against the pelvis (physiopose's is against
the trunk): they differ by pelvis tilt and lumbar extension, a difference of definition, not an error."""

DEFINITION_NOTES: dict[str, str] = {
    "elbow_flexion": "same angle",
    "knee_flexion": "same angle",
    "shoulder_elevation": "same angle: elevation in any plane from arm_flex and arm_add",
    "hip_flexion": "different definitions: thigh vs trunk (physiopose) / vs pelvis (OpenSim)",
}
"""How each compared pair relates (``angle_agreement`` → ``definition``)."""


def derived_coordinates(coordinates: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``arm_elevation_l/r`` (degrees) from ``arm_flex`` and ``arm_add``: the shoulder joint turns the humerus by
    ``R_z(arm_flex) R_x(arm_add) R_y(arm_rot)`` (the model's axis order), so the humerus's long axis ends at
    ``arccos(cos(arm_flex) · cos(arm_add))`` from the torso's (``arm_rot`` turns about that axis and leaves it)."""
    out: dict[str, np.ndarray] = {}
    for side in ("l", "r"):
        f, a = coordinates.get(f"arm_flex_{side}"), coordinates.get(f"arm_add_{side}")
        if f is None or a is None:
            continue
        c = np.cos(np.radians(np.asarray(f, dtype=float))) * np.cos(np.radians(np.asarray(a, dtype=float)))
        out[f"arm_elevation_{side}"] = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    return out


OUTPUT_DIR = "opensim"
OUTPUT_FILES: tuple[str, ...] = (
    "markers.trc",
    "model_scaled.osim",
    "ik.mot",
    "marker_errors.csv",
    "ik_marker_errors.sto",
    "scaling_setup.xml",
    "ik_setup.xml",
    "scale_factors.xml",
    "generic/" + GENERIC_MODEL,
    "generic/" + MARKER_SET,
    "Geometry/",
    "opensim.json",
    "opensim.log",
)
"""What :func:`run_opensim` writes into ``RUN_DIR/opensim/`` (docs/FILES.md §7)."""


class OpenSimNotInstalled(ImportError):
    """The ``opensim`` package cannot be imported."""


class RecordingTooShort(ValueError):
    """Too few frames with the person to scale a model."""


# ---------------------------------------------------------------------------------------------------------------
# opensim package
# ---------------------------------------------------------------------------------------------------------------
def import_opensim() -> Any:
    """``import opensim`` with its log file turned off (it would write ``opensim.log`` into the working directory).

    Raises:
        OpenSimNotInstalled: the package is missing or broken; the message names the install command.
    """
    try:
        import opensim as osim
    except ImportError as exc:
        if getattr(exc, "name", None) == "opensim":
            raise OpenSimNotInstalled(
                f"the OpenSim step needs the 'opensim' package, which is not installed: {INSTALL_HINT}"
            ) from None
        raise OpenSimNotInstalled(
            f"the 'opensim' package cannot be imported ({exc}); reinstall it: {INSTALL_HINT}"
        ) from None
    osim.Logger.removeFileSink()
    return osim


def opensim_version() -> str | None:
    """The installed OpenSim version (``4.6``), or None when it is not installed."""
    try:
        osim = import_opensim()
    except OpenSimNotInstalled:
        return None
    return str(getattr(osim, "__version__", osim.GetVersion()))


def setup_dir() -> Path:
    """The folder of the bundled model, marker set, setups, geometry archive and licence."""
    return Path(str(resources.files("physiopose").joinpath("data", "opensim")))


@contextlib.contextmanager
def _opensim_log(osim: Any, log_file: Path, level: str = "info") -> Iterator[None]:
    """OpenSim's messages go to ``log_file`` and not to the terminal while the block runs.

    OpenSim logs through a console sink on standard output (which cannot be removed) and optional file sinks;
    file descriptor 1 points at /dev/null for the duration, Python's ``sys.stdout`` being flushed first."""
    import os
    import sys

    previous = osim.Logger.getLevelString()
    saved = None
    try:
        sys.stdout.flush()
        fd = sys.stdout.fileno()
        saved = os.dup(fd)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    except (AttributeError, OSError, ValueError):  # no real stdout (a notebook, a test runner's capture):
        saved = None  # then only warnings and errors, which reach the terminal too
    osim.Logger.addFileSink(str(log_file))
    osim.Logger.setLevelString(level if saved is not None else "warn")
    try:
        yield
    finally:
        if osim.Logger.getLevelString() != previous:
            osim.Logger.setLevelString(previous)
        osim.Logger.removeFileSink()
        if saved is not None:
            os.dup2(saved, sys.stdout.fileno())
            os.close(saved)


# ---------------------------------------------------------------------------------------------------------------
# reading a run folder
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class RunFolder:
    """What the OpenSim step reads from a run folder."""

    path: Path
    time_s: np.ndarray
    """(T,) seconds."""
    landmarks: np.ndarray
    """(T, 33, 3) refined landmarks, metres, hip-centred, OpenSim axes (Y up, Z toward the camera)."""
    bone_ratios: dict[str, float] | None
    summary: dict[str, Any]
    body_angles: dict[str, np.ndarray]
    """physiopose's refined body angles from ``angles.csv`` (empty when absent)."""

    @property
    def height_m(self) -> float | None:
        h = self.summary.get("height_m")
        return float(h) if isinstance(h, (int, float)) and h > 0 else None

    @property
    def participant(self) -> str | None:
        p = self.summary.get("participant")
        return str(p) if p else None


def _read_angles_csv(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        return {}
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if len(rows) < 2:
        return {}
    header = rows[0]
    out = {}
    for k, name in enumerate(header):
        if name.startswith("refined_"):
            out[name[len("refined_") :]] = np.array(
                [float(r[k]) if r[k] not in ("", "nan", "NaN") else np.nan for r in rows[1:]]
            )
    return out


def read_run_folder(run_dir: str | Path) -> RunFolder:
    """Read a run folder written by ``physiopose run`` / ``refine``.

    Raises:
        FileNotFoundError: no such folder, or no ``refined.trc`` in it.
        ValueError: a TRC without the 33 landmarks, an unreadable bone-ratio file.
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"run folder not found: {d}")
    trc_path = d / "refined.trc"
    if not trc_path.is_file():
        raise FileNotFoundError(
            f"{d} has no refined.trc: not a physiopose run folder (write one with "
            f"`physiopose run VIDEO -o {d}` or `physiopose refine LANDMARKS -o {d}`)"
        )
    trc = pio.read_trc(trc_path, convert_axes=False)
    missing = [n for n in LANDMARK_NAMES if n not in trc.marker_names]
    if missing:
        raise ValueError(
            f"{trc_path} lacks the landmarks {', '.join(missing[:5])}"
            f"{' …' if len(missing) > 5 else ''}: not a physiopose refined.trc"
        )
    order = [trc.marker_names.index(n) for n in LANDMARK_NAMES]
    landmarks = trc.markers[:, order, :]

    summary: dict[str, Any] = {}
    if (d / "summary.json").is_file():
        try:
            summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{d / 'summary.json'} is not valid JSON: {exc}") from None
    participant = summary.get("participant") or None

    ratios = None
    if (d / "bone_ratios.json").is_file():
        state = None
        for who in dict.fromkeys((participant, None)):  # the run's participant, else the default state
            try:
                state = pio.read_bone_ratios(d / "bone_ratios.json", who)
                break
            except ValueError:
                continue
        if state is not None:
            ratios = {k: float(v) for k, v in state.get("ratios", {}).items() if k in BONE_TYPES}
            if set(ratios) != set(BONE_TYPES):
                raise ValueError(f"{d / 'bone_ratios.json'}: bone ratios for {sorted(BONE_TYPES)} expected")

    return RunFolder(
        path=d,
        time_s=trc.time_s,
        landmarks=landmarks,
        bone_ratios=ratios,
        summary=summary,
        body_angles=_read_angles_csv(d / "angles.csv"),
    )


# ---------------------------------------------------------------------------------------------------------------
# markers in OpenSim's ground
# ---------------------------------------------------------------------------------------------------------------
def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation about +Y (OpenSim's vertical) by ``angle_rad``: +X turns toward −Z."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def heading_angles(landmarks_os: np.ndarray) -> np.ndarray:
    """Per-frame heading (radians) of the person's forward direction about +Y, 0 along +X (OpenSim axes).

    Forward is ``up × right`` with ``right`` the horizontal part of (right hip − left hip) + (right shoulder −
    left shoulder); a person facing the camera (+Z) has heading −90°. NaN where the landmarks are missing.
    """
    p = np.asarray(landmarks_os, dtype=float)
    i = LANDMARK_INDEX
    right = (p[:, i["right_hip"]] - p[:, i["left_hip"]]) + (p[:, i["right_shoulder"]] - p[:, i["left_shoulder"]])
    fx, fz = right[:, 2], -right[:, 0]  # up × right with up = +Y
    return np.arctan2(-fz, fx)


def median_heading(headings: np.ndarray) -> float:
    """Median of the finite headings (radians) on the circle: the median of their differences from the circular
    mean, added to it (robust to the heading flips of single frames); 0 when there is none."""
    h = headings[np.isfinite(headings)]
    if h.size == 0:
        return 0.0
    mean = math.atan2(float(np.sin(h).mean()), float(np.cos(h).mean()))
    d = np.angle(np.exp(1j * (h - mean)))
    return float(np.angle(np.exp(1j * (mean + float(np.median(d))))))


@dataclass
class MarkerPlacement:
    """How the refined landmarks were put into OpenSim's ground."""

    markers: np.ndarray
    """(T, 25, 3) metres, in :data:`MARKER_NAMES` order."""
    heading_deg: float
    """The person's median heading in ``refined.trc``'s axes, degrees (−90° = facing the camera)."""
    rotation_deg: float
    """The rotation applied about +Y, degrees."""
    hip_height_m: np.ndarray
    """(T,) height of the hip mid-point above the floor (the lift that puts the lowest foot marker on it)."""
    marker_scale: float
    """Factor applied to the landmarks (S_target / S_run; 1 when the run already had this height)."""


def place_markers(folder: RunFolder, *, facing: str = "median", marker_scale: float = 1.0) -> MarkerPlacement:
    """The 25 model markers in OpenSim's ground: scaled, turned by one heading, the lowest foot on the floor."""
    if facing not in ("median", "camera"):
        raise ValueError(f"facing must be 'median' or 'camera', got {facing!r}")
    lm = folder.landmarks * marker_scale
    heading = median_heading(heading_angles(lm))
    if facing == "camera":
        rotation = math.pi / 2  # facing the camera (+Z) → +X
    else:
        rotation = -heading
    R = rot_y(rotation)
    pts = lm[:, _MARKER_LANDMARKS, :] @ R.T
    feet = [MARKER_NAMES.index(n) for n in ("LHeel", "RHeel", "LBigToe", "RBigToe")]
    feet_y = pts[:, feet, 1]
    have = np.isfinite(feet_y).any(axis=1)
    lift = np.full(pts.shape[0], np.nan)
    lift[have] = FOOT_MARKER_HEIGHT_M - np.nanmin(feet_y[have], axis=1)
    lift[~have] = float(np.median(lift[have])) if have.any() else 0.0
    pts = pts + lift[:, None, None] * np.array([0.0, 1.0, 0.0])
    return MarkerPlacement(
        markers=pts,
        heading_deg=math.degrees(heading),
        rotation_deg=math.degrees(rotation),
        hip_height_m=lift,
        marker_scale=marker_scale,
    )


# ---------------------------------------------------------------------------------------------------------------
# scaling targets
# ---------------------------------------------------------------------------------------------------------------
def _pair_lengths(markers: np.ndarray, pair: tuple[str, str]) -> np.ndarray:
    a, b = MARKER_NAMES.index(pair[0]), MARKER_NAMES.index(pair[1])
    return np.linalg.norm(markers[:, a] - markers[:, b], axis=-1)


def scaling_frames(landmarks: np.ndarray) -> np.ndarray:
    """Frames in which every scaling marker is present."""
    idx = [LANDMARK_INDEX[lm] for m, lm in MARKERS if m in SCALING_MARKERS]
    return np.isfinite(landmarks[:, idx, :]).all(axis=(1, 2))


def scale_targets(folder: RunFolder, height_m: float | None) -> tuple[dict[str, float], dict[str, Any]]:
    """Target marker-pair length (metres) per measurement, and how they were obtained.

    Raises:
        RecordingTooShort: fewer than :data:`MIN_FRAMES` frames with every scaling marker.
    """
    ok = scaling_frames(folder.landmarks)
    n = int(ok.sum())
    if n < MIN_FRAMES:
        raise RecordingTooShort(
            f"recording too short to scale a model: {n} frame{'s' if n != 1 else ''} with the person's shoulders, "
            f"elbows, wrists, hips, knees, ankles, heels and toes, at least {MIN_FRAMES} needed"
        )
    lm = folder.landmarks[ok]
    s_run = float(np.median(fixed_bone_sum(lm)))
    if height_m is not None:
        if not (math.isfinite(height_m) and 0.5 <= height_m <= 2.6):
            raise ValueError(f"height must be between 0.5 and 2.6 m, got {height_m}")
        s_target, s_source = FIXED_SUM_PER_HEIGHT * height_m, f"{FIXED_SUM_PER_HEIGHT} x height ({height_m} m)"
    else:
        s_target, s_source = s_run, "the run's scale (median summed fixed bones)"
    k = s_target / s_run
    if folder.bone_ratios is not None:
        ratios, r_source = dict(folder.bone_ratios), "bone_ratios.json (learnt)"
    else:
        from physiopose.engine.skeleton import bone_lengths

        bl = bone_lengths(lm)
        s = fixed_bone_sum(lm)
        ratios = {}
        for t in BONE_TYPES:
            keys = [key for key in bl if key == t or key.endswith("_" + t)]
            ratios[t] = float(np.median(np.mean([bl[key] / s for key in keys], axis=0))) if keys else INITIAL_RATIOS[t]
        r_source = "medians of the refined landmarks (no bone_ratios.json)"
    markers = lm[:, _MARKER_LANDMARKS, :] * k
    foot = float(
        np.median(np.concatenate([_pair_lengths(markers, p) for p in (("LHeel", "LBigToe"), ("RHeel", "RBigToe"))]))
    )
    targets = {}
    for name, source, _pairs, _bodies in MEASUREMENTS:
        targets[name] = foot if source == "foot" else ratios[source] * s_target
    info = {
        "frames_used": n,
        "summed_fixed_bones_m": s_target,
        "summed_fixed_bones_source": s_source,
        "run_summed_fixed_bones_m": s_run,
        "marker_scale": k,
        "bone_ratios": ratios,
        "bone_ratios_source": r_source,
        "foot_length_source": "median heel-toe distance of the refined landmarks",
    }
    return targets, info


# ---------------------------------------------------------------------------------------------------------------
# OpenSim helpers
# ---------------------------------------------------------------------------------------------------------------
def _vec(v: Any) -> np.ndarray:
    return np.array([v.get(0), v.get(1), v.get(2)])


def _load_model(osim: Any, model_file: Path, marker_file: Path | None = None) -> Any:
    model = osim.Model(str(model_file))
    if marker_file is not None:
        model.updateMarkerSet(osim.MarkerSet(str(marker_file)))
    return model


def pair_distances(osim: Any, model: Any, state: Any | None = None) -> dict[str, float]:
    """Mean marker-pair distance per measurement in the model's default pose (metres)."""
    if state is None:
        state = model.initSystem()
    ms = model.getMarkerSet()
    pos = {n: _vec(ms.get(n).getLocationInGround(state)) for n in SCALING_MARKERS}
    return {
        name: float(np.mean([np.linalg.norm(pos[a] - pos[b]) for a, b in pairs]))
        for name, _s, pairs, _b in MEASUREMENTS
    }


def _body_factors(factors: Mapping[str, float]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for name, _s, _p, bodies in MEASUREMENTS:
        for body, axes in bodies.items():
            f = out.setdefault(body, [1.0, 1.0, 1.0])
            for a in axes:
                f[a] = factors[name]
    return out


def _scale_set(osim: Any, body_factors: Mapping[str, list[float]]) -> Any:
    ss = osim.ScaleSet()
    for body, f in body_factors.items():
        sc = osim.Scale()
        sc.setSegmentName(body)
        sc.setScaleFactors(osim.Vec3(*f))
        sc.setApply(True)
        ss.cloneAndAppend(sc)
    return ss


FOOT_TOLERANCE = 0.2
"""The foot's scale factor may differ from the legs' (thigh and shank, mean) by this fraction; beyond it the
measured heel–toe length is taken as BlazePose's (a foot pointing at the camera is foreshortened in its world
landmarks, which the refinement does not model: no foot bone) and the foot is scaled with the legs. Adults' foot
length is about 15 % of their stature, varying by a few percent from person to person, so 20 % is well outside
the anatomy; the bundled demo's refined heel–toe distance (13.3 cm, a factor 0.66 beside the legs' 0.90: 27 % off)
and the issue's 8.6 cm foot (0.43) are both replaced."""


def foot_target(
    targets: Mapping[str, float], generic: Mapping[str, float], tolerance: float = FOOT_TOLERANCE
) -> tuple[dict[str, float], dict[str, Any]]:
    """The targets with the foot's checked against the legs: ``(targets, info)``; ``info`` says which length was
    used (``foot_length_source``), the measured one and both factors. ``generic``: the generic model's pair
    distances (:func:`pair_distances`)."""
    out = dict(targets)
    leg = float(np.mean([targets[k] / generic[k] for k in ("thigh", "shank")]))
    measured = float(targets["foot"])
    foot = measured / generic["foot"]
    info: dict[str, Any] = {"foot_measured_m": measured, "foot_factor_measured": foot, "leg_factor": leg}
    if abs(foot / leg - 1) <= tolerance:
        info["foot_length_source"] = "median heel-toe distance of the refined landmarks"
        return out, info
    out["foot"] = leg * generic["foot"]
    info["foot_length_source"] = (
        f"the legs' scale factor {leg:.3f}: the refined landmarks' heel-toe distance ({100 * measured:.1f} cm) gives "
        f"{foot:.3f}, more than {100 * tolerance:.0f} % from it (BlazePose's feet foreshortened)"
    )
    return out, info


def solve_scale_factors(
    osim: Any, model_file: Path, marker_file: Path, targets: Mapping[str, float], passes: int = 4
) -> tuple[dict[str, float], dict[str, float]]:
    """Scale factor per measurement such that the scaled model's marker pairs have the target lengths.

    Starts from target / generic distance and corrects multiplicatively (a pair spanning two bodies moves with
    both); returns the factors and the scaled model's pair distances.
    """
    generic = _load_model(osim, model_file, marker_file)
    base = pair_distances(osim, generic)
    factors = {k: targets[k] / base[k] for k in targets}
    achieved = dict(base)
    for _ in range(passes):
        m = _load_model(osim, model_file, marker_file)
        s = m.initSystem()
        m.scale(s, _scale_set(osim, _body_factors(factors)), True, -1.0)
        achieved = pair_distances(osim, m)
        worst = max(abs(achieved[k] / targets[k] - 1) for k in targets)
        if worst < 1e-4:
            break
        factors = {k: factors[k] * targets[k] / achieved[k] for k in targets}
    return factors, achieved


def _array_str(osim: Any, values: list[str]) -> Any:
    a = osim.ArrayStr()
    for v in values:
        a.append(v)
    return a


def _array_double(osim: Any, values: list[float]) -> Any:
    a = osim.ArrayDouble()
    for v in values:
        a.append(float(v))
    return a


def generic_mass(osim: Any, model_file: Path) -> float:
    m = osim.Model(str(model_file))
    return float(sum(m.getBodySet().get(i).getMass() for i in range(m.getBodySet().getSize())))


def write_scaling_setup(
    osim: Any,
    out: Path,
    body_factors: Mapping[str, list[float]],
    *,
    mass_kg: float,
    height_m: float | None,
    time_range: tuple[float, float],
    name: str,
) -> Path:
    """``scaling_setup.xml`` from Pose2Sim's, with our manual scale factors; all paths relative to ``out``."""
    tool = osim.ScaleTool(str(setup_dir() / SCALING_TEMPLATE))
    tool.setName(name)
    tool.setSubjectMass(float(mass_kg))
    tool.setSubjectHeight(float(height_m * 1000.0) if height_m else -1.0)  # OpenSim wants millimetres
    gmm = tool.getGenericModelMaker()
    gmm.setModelFileName(f"generic/{GENERIC_MODEL}")
    gmm.setMarkerSetFileName(f"generic/{MARKER_SET}")
    ms = tool.getModelScaler()
    ms.setApply(True)
    ms.setScalingOrder(_array_str(osim, ["manualScale"]))
    scale_set = ms.getScaleSet()
    scale_set.clearAndDestroy()
    for sc in _iter_set(_scale_set(osim, body_factors)):
        scale_set.cloneAndAppend(sc)
    ms.setMarkerFileName("markers.trc")
    ms.setTimeRange(_array_double(osim, list(time_range)))
    ms.setPreserveMassDist(True)
    ms.setOutputModelFileName("model_scaled.osim")
    ms.setOutputScaleFileName("scale_factors.xml")
    mp = tool.getMarkerPlacer()
    mp.setApply(False)
    mp.setMarkerFileName("markers.trc")
    mp.setTimeRange(_array_double(osim, list(time_range)))
    mp.setOutputModelFileName("")
    path = out / "scaling_setup.xml"
    tool.printToXML(str(path))
    return path


def _iter_set(s: Any) -> Iterator[Any]:
    for i in range(s.getSize()):
        yield s.get(i)


def write_ik_setup(osim: Any, out: Path, time_range: tuple[float, float], name: str) -> Path:
    """``ik_setup.xml`` from Pose2Sim's (its marker weights), pointing at the files in ``out``."""
    tool = osim.InverseKinematicsTool(str(setup_dir() / IK_TEMPLATE))
    tool.setName(name)
    tool.set_model_file("model_scaled.osim")
    tool.set_marker_file("markers.trc")
    tool.setResultsDir("./")
    tool.setOutputMotionFileName("ik_opensim_tool.mot")
    tool.setStartTime(float(time_range[0]))
    tool.setEndTime(float(time_range[1]))
    path = out / "ik_setup.xml"
    tool.printToXML(str(path))
    return path


def _ik_weights(osim: Any, ik_setup: Path) -> tuple[dict[str, float], list[tuple[str, float, float]]]:
    """Marker weights and coordinate tasks (name, weight, value in the model's units) of an IK setup."""
    tool = osim.InverseKinematicsTool(str(ik_setup))
    tasks = tool.getIKTaskSet()
    markers: dict[str, float] = {}
    coords: list[tuple[str, float, float]] = []
    for i in range(tasks.getSize()):
        t = tasks.get(i)
        if not t.getApply():
            continue
        mt = osim.IKMarkerTask.safeDownCast(t)
        if mt is not None:
            markers[t.getName()] = float(t.getWeight())
            continue
        ct = osim.IKCoordinateTask.safeDownCast(t)
        if ct is not None:
            coords.append((t.getName(), float(t.getWeight()), float(ct.getValue())))
    return markers, coords


# ---------------------------------------------------------------------------------------------------------------
# inverse kinematics
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class IKResult:
    coordinate_names: list[str]
    coordinates: np.ndarray
    """(T, n) in OpenSim's units (radians, metres); NaN rows where no person."""
    rotational: np.ndarray
    """(n,) bool: which coordinates are rotational."""
    marker_rms_m: np.ndarray
    marker_max_m: np.ndarray
    marker_errors_m: np.ndarray
    """(T, 25) per marker (NaN when not in use)."""
    worst_marker: list[str]
    solved: np.ndarray
    ik_s: float
    frame_s: np.ndarray
    """(T,) wall time per solved frame (NaN otherwise)."""


def run_ik(
    osim: Any,
    model_file: Path,
    markers: np.ndarray,
    time_s: np.ndarray,
    ik_setup: Path,
    progress: Callable[[int], None] | None = None,
) -> IKResult:
    """OpenSim's InverseKinematicsSolver over the recording (see the module docstring)."""
    model = osim.Model(str(model_file))
    state = model.initSystem()
    weights, coord_tasks = _ik_weights(osim, ik_setup)

    table = osim.TimeSeriesTableVec3()
    table.setColumnLabels(_string_vector(osim, list(MARKER_NAMES)))
    T = markers.shape[0]
    solved = np.isfinite(markers).all(axis=2).sum(axis=1) >= 4  # a pose needs a few markers
    solved &= np.isfinite(markers[:, [MARKER_NAMES.index(n) for n in ("LHip", "RHip", "LShoulder", "RShoulder")]]).all(
        axis=(1, 2)
    )
    rows = np.flatnonzero(solved)
    for t in rows:
        row = osim.RowVectorVec3(len(MARKER_NAMES))
        for j in range(len(MARKER_NAMES)):
            x = markers[t, j]
            row[j] = osim.Vec3(*(x if np.isfinite(x).all() else (np.nan, np.nan, np.nan)))
        table.appendRow(float(time_s[t]), row)
    table.addTableMetaDataString("Units", "m")
    weight_set = osim.SetMarkerWeights()
    for name, w in weights.items():
        weight_set.cloneAndAppend(osim.MarkerWeight(name, w))
    mref = osim.MarkersReference(table, weight_set, osim.Units(osim.Units.Meters))
    crefs = osim.SimTKArrayCoordinateReference()
    for name, w, value in coord_tasks:
        crefs.push_back(osim.CoordinateReference(name, osim.Constant(value)))
        crefs.back().setWeight(w)
    solver = osim.InverseKinematicsSolver(model, mref, crefs, math.inf)
    solver.setAccuracy(1e-5)

    cs = model.getCoordinateSet()
    coords = [cs.get(i) for i in range(cs.getSize())]
    names = [c.getName() for c in coords]
    rotational = np.array([c.getMotionType() == 1 for c in coords])  # 1 = Rotational
    defaults = [c.getDefaultValue() for c in coords]
    q = np.full((T, len(names)), np.nan)
    rms = np.full(T, np.nan)
    mx = np.full(T, np.nan)
    per = np.full((T, len(MARKER_NAMES)), np.nan)
    worst = [""] * T
    frame_s = np.full(T, np.nan)
    errs = osim.SimTKArrayDouble()
    t_start = time.perf_counter()
    for t in rows:
        t0 = time.perf_counter()
        state.setTime(float(time_s[t]))
        for c, v in zip(coords, defaults, strict=True):
            c.setValue(state, v, False)
        for name, v in neutral_pose(markers[t]).items():
            if name in names:
                coords[names.index(name)].setValue(state, v, False)
        solver.assemble(state)
        frame_s[t] = time.perf_counter() - t0
        q[t] = [c.getValue(state) for c in coords]
        solver.computeCurrentMarkerErrors(errs)
        e = np.array([errs.getElt(i) for i in range(errs.size())])
        used = [solver.getMarkerNameForIndex(i) for i in range(errs.size())]
        for i, n in enumerate(used):
            per[t, MARKER_NAMES.index(n)] = e[i]
        ok = np.isfinite(e)
        if ok.any():
            rms[t] = float(np.sqrt(np.mean(e[ok] ** 2)))
            k = int(np.nanargmax(np.where(ok, e, -np.inf)))
            mx[t] = float(e[k])
            worst[t] = used[k]
        if progress is not None:
            progress(1)
    ik_s = time.perf_counter() - t_start
    return IKResult(
        coordinate_names=names,
        coordinates=q,
        rotational=rotational,
        marker_rms_m=rms,
        marker_max_m=mx,
        marker_errors_m=per,
        worst_marker=worst,
        solved=solved,
        ik_s=ik_s,
        frame_s=frame_s,
    )


def neutral_pose(markers: np.ndarray) -> dict[str, float]:
    """The start of each frame's IK: standing, arms hanging, knees and elbows slightly bent, the pelvis on the
    frame's hip markers and turned to the frame's heading (radians and metres, for the coordinates named)."""
    n = MARKER_NAMES.index
    hip = 0.5 * (markers[n("LHip")] + markers[n("RHip")])
    right = markers[n("RHip")] - markers[n("LHip")] + markers[n("RShoulder")] - markers[n("LShoulder")]
    pose = {
        "pelvis_rotation": math.atan2(right[0], right[2]),  # heading of up × right about +Y
        "pelvis_tx": hip[0],
        "pelvis_ty": hip[1] + 0.08,
        "pelvis_tz": hip[2],  # hip markers 8 cm below origin
        "arm_add_l": 0.0,
        "arm_add_r": 0.0,
        "elbow_flex_l": 0.3,
        "elbow_flex_r": 0.3,
        "knee_angle_l": 0.2,
        "knee_angle_r": 0.2,
    }
    return {k: float(v) for k, v in pose.items() if math.isfinite(v)}


def _string_vector(osim: Any, values: list[str]) -> Any:
    v = osim.StdVectorString()
    for s in values:
        v.append(s)
    return v


# ---------------------------------------------------------------------------------------------------------------
# the step
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class OpenSimResult:
    """What :func:`run_opensim` computed and wrote."""

    outdir: Path
    time_s: np.ndarray
    coordinates: dict[str, np.ndarray]
    """Coordinate → (T,) values: degrees for rotations, metres for translations; NaN where no person."""
    marker_rms_m: np.ndarray
    """(T,) OpenSim's marker error RMS over the markers in use (all 25), metres."""
    marker_max_m: np.ndarray
    marker_rms_body_m: np.ndarray
    """(T,) RMS over :data:`BODY_MARKERS`, metres."""
    solved: np.ndarray
    ik_s: float
    ik_ms_per_frame: float
    body_angles: dict[str, np.ndarray]
    """physiopose's refined body angles of the run (from ``angles.csv``), for the comparison."""
    info: dict[str, Any] = field(default_factory=dict)
    """The content of ``opensim.json``."""


def _finite_stats(v: np.ndarray) -> dict[str, float | None]:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"mean": None, "median": None, "p95": None, "max": None}
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
    }


def angle_agreement(
    body_angles: Mapping[str, np.ndarray], coordinates: Mapping[str, np.ndarray]
) -> dict[str, dict[str, str | float | None]]:
    """Per physiopose angle: mean absolute difference (degrees), mean difference and correlation with its OpenSim
    counterpart (:data:`ANGLE_COUNTERPARTS`) over the frames where both exist."""
    out: dict[str, dict[str, str | float | None]] = {}  # the coordinate's name, frame count, figures
    coords = {**coordinates, **derived_coordinates(coordinates)}
    for name, coord in ANGLE_COUNTERPARTS.items():
        a, b = body_angles.get(name), coords.get(coord)
        if a is None or b is None or a.shape != b.shape:
            continue
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() < 3:
            continue
        d = b[ok] - a[ok]
        r = float(np.corrcoef(a[ok], b[ok])[0, 1]) if np.std(a[ok]) > 0 and np.std(b[ok]) > 0 else None
        out[name] = {
            "opensim": coord,
            "frames": int(ok.sum()),
            "mean_abs_diff_deg": float(np.abs(d).mean()),
            "mean_diff_deg": float(d.mean()),
            "correlation": r,
            "definition": DEFINITION_NOTES[name.split("_", 1)[1]],
        }
    return out


def _extract_geometry(out: Path) -> None:
    with tarfile.open(setup_dir() / GEOMETRY_ARCHIVE, "r:gz") as tf:
        for member in tf.getmembers():
            if not member.isfile() or not member.name.startswith("Geometry/") or ".." in member.name:
                continue
            target = out / member.name
            target.parent.mkdir(parents=True, exist_ok=True)
            src = tf.extractfile(member)
            assert src is not None
            target.write_bytes(src.read())


def check_output_dir(run_dir: str | Path, overwrite: bool = False) -> Path:
    """``RUN_DIR/opensim/``, refused (ValueError, one line) when it already holds files and not ``overwrite``."""
    out = Path(run_dir) / OUTPUT_DIR
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        what = ""
        try:
            info = json.loads((out / "opensim.json").read_text(encoding="utf-8"))
            what = f" (a {info['mass_kg']:.1f} kg model, {info.get('frames_solved')} frames)"
        except (OSError, ValueError, KeyError, TypeError):
            pass
        raise ValueError(f"{out} already holds an OpenSim step{what}; give --overwrite to replace it")
    return out


def run_opensim(
    run_dir: str | Path,
    *,
    height_m: float | None = None,
    mass_kg: float | None = None,
    facing: str = "median",
    progress: Callable[[int], None] | None = None,
    on_total: Callable[[int], None] | None = None,
    overwrite: bool = False,
) -> OpenSimResult:
    """Scale the model to the person of a run folder and run inverse kinematics; write ``RUN_DIR/opensim/``.

    An earlier ``RUN_DIR/opensim/`` is refused without ``overwrite`` (:func:`check_output_dir`), the rule of
    ``physiopose run``: a second step with other options (another mass) must not replace the first silently.

    Args:
        run_dir: a folder written by ``physiopose run`` / ``refine`` (needs ``refined.trc``; uses
            ``bone_ratios.json``, ``summary.json`` and ``angles.csv`` when present).
        height_m: the person's height (default: the run's ``height_m``, else the run's own scale).
        mass_kg: the person's mass (default: the generic model's).
        facing: ``median`` (the person's median heading along +X) or ``camera`` (facing the camera = +X).
        progress: called with 1 after each IK frame; ``on_total`` first with the number of frames to solve.

    Raises:
        OpenSimNotInstalled, FileNotFoundError, RecordingTooShort, ValueError: see the module docstring.
    """
    import_opensim()
    check_output_dir(run_dir, overwrite)
    folder = read_run_folder(run_dir)
    return opensim_on_folder(
        folder,
        folder.path / OUTPUT_DIR,
        height_m=height_m,
        mass_kg=mass_kg,
        facing=facing,
        progress=progress,
        on_total=on_total,
    )


def folder_from_landmarks(
    landmarks: np.ndarray,
    time_s: np.ndarray,
    *,
    bone_ratios: Mapping[str, float] | None = None,
    body_angles: Mapping[str, np.ndarray] | None = None,
    name: str = "landmarks",
) -> RunFolder:
    """A :class:`RunFolder` from landmarks in BlazePose/camera axes (any origin; hip-centred here), e.g. a
    reference or BlazePose's world landmarks, for :func:`opensim_on_folder`."""
    p = np.asarray(landmarks, dtype=float)
    if p.ndim != 3 or p.shape[1:] != (33, 3):
        raise ValueError(f"landmarks must be (T, 33, 3), got {p.shape}")
    hip = 0.5 * (p[:, LANDMARK_INDEX["left_hip"]] + p[:, LANDMARK_INDEX["right_hip"]])
    lm = (p - hip[:, None, :]) @ pio.BLAZEPOSE_TO_OPENSIM.T
    return RunFolder(
        path=Path(name),
        time_s=np.asarray(time_s, dtype=float),
        landmarks=lm,
        bone_ratios=None if bone_ratios is None else dict(bone_ratios),
        summary={},
        body_angles=dict(body_angles or {}),
    )


def opensim_on_folder(
    folder: RunFolder,
    out: str | Path,
    *,
    height_m: float | None = None,
    mass_kg: float | None = None,
    facing: str = "median",
    progress: Callable[[int], None] | None = None,
    on_total: Callable[[int], None] | None = None,
    geometry: bool = True,
) -> OpenSimResult:
    """:func:`run_opensim` on landmarks already read: scale, IK, and every file into ``out`` (replaced).
    ``geometry=False`` leaves out the 3.6 MB of bone meshes (the GUI then shows the model without bones)."""
    osim = import_opensim()
    if mass_kg is not None and not (math.isfinite(mass_kg) and 10 <= mass_kg <= 300):
        raise ValueError(f"mass must be between 10 and 300 kg, got {mass_kg}")
    height = height_m if height_m is not None else folder.height_m
    targets, scale_info = scale_targets(folder, height)
    placement = place_markers(folder, facing=facing, marker_scale=scale_info["marker_scale"])

    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    (out / "generic").mkdir(parents=True)
    src = setup_dir()
    for name in (GENERIC_MODEL, MARKER_SET):
        shutil.copyfile(src / name, out / "generic" / name)
    shutil.copyfile(src / "LICENSE-Pose2Sim.txt", out / "generic" / "LICENSE-Pose2Sim.txt")
    if geometry:
        _extract_geometry(out)
        osim.ModelVisualizer.addDirToGeometrySearchPaths(str(out / "Geometry"))

    t = folder.time_s
    pio.write_trc(
        out / "markers.trc",
        t,
        placement.markers,
        MARKER_NAMES,
        units="m",
        data_rate=pio.estimate_fps(t),
        convert_axes=False,
    )
    ok = scaling_frames(folder.landmarks)
    time_range = (float(t[ok][0]), float(t[ok][-1]))
    stem = folder.participant or folder.path.name

    timings: dict[str, float] = {}
    with _opensim_log(osim, out / "opensim.log"):
        t0 = time.perf_counter()
        mass = float(mass_kg) if mass_kg is not None else generic_mass(osim, src / GENERIC_MODEL)
        generic_pairs = pair_distances(osim, _load_model(osim, src / GENERIC_MODEL, src / MARKER_SET))
        targets, foot_info = foot_target(targets, generic_pairs)
        scale_info.update(foot_info)
        factors, achieved = solve_scale_factors(osim, src / GENERIC_MODEL, src / MARKER_SET, targets)
        body_factors = _body_factors(factors)
        setup = write_scaling_setup(
            osim, out, body_factors, mass_kg=mass, height_m=height, time_range=time_range, name=f"{stem}_scaled"
        )
        tool = osim.ScaleTool(str(setup))
        tool.run()  # its return value is False whenever the marker placer is off; the model file tells
        scaled_file = out / "model_scaled.osim"
        if not scaled_file.is_file():
            raise RuntimeError(f"OpenSim's ScaleTool wrote no model (see {out / 'opensim.log'})")
        timings["scaling_s"] = time.perf_counter() - t0
        scaled = osim.Model(str(scaled_file))
        scaled_mass = float(sum(b.getMass() for b in _iter_set(scaled.getBodySet())))
        final = pair_distances(osim, scaled)

        ik_setup = write_ik_setup(osim, out, time_range, f"{stem}_ik")
        if on_total is not None:
            on_total(int(np.isfinite(placement.markers).all(axis=2).any(axis=1).sum()))
        ik = run_ik(osim, scaled_file, placement.markers, t, ik_setup, progress)
    timings["ik_s"] = ik.ik_s

    coords = {}
    for k, name in enumerate(ik.coordinate_names):
        v = ik.coordinates[:, k]
        coords[name] = np.degrees(v) if ik.rotational[k] else v.copy()
    rows = ik.solved
    pio.write_mot(out / "ik.mot", t[rows], {n: c[rows] for n, c in coords.items()}, in_degrees=True, name="Coordinates")
    pio.write_mot(
        out / "ik_marker_errors.sto",
        t[rows],
        {
            "total_squared_error": np.nansum(ik.marker_errors_m[rows] ** 2, axis=1),
            "marker_error_RMS": ik.marker_rms_m[rows],
            "marker_error_max": ik.marker_max_m[rows],
        },
        in_degrees=False,
        name="Model Marker Errors from IK",
    )
    body = [MARKER_NAMES.index(m) for m in BODY_MARKERS]
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        body_rms = np.sqrt(np.nanmean(ik.marker_errors_m[:, body] ** 2, axis=1))
    _write_marker_errors_csv(out / "marker_errors.csv", t, ik, body_rms)

    n = int(rows.sum())
    ms_per_frame = 1000.0 * ik.ik_s / n if n else float("nan")
    agreement = angle_agreement(folder.body_angles, coords)
    info = pio.to_jsonable(
        {
            "opensim_version": str(getattr(osim, "__version__", osim.GetVersion())),
            "opensim_build": str(osim.GetVersion()),
            "model": f"generic/{GENERIC_MODEL} (Pose2Sim 0.10.49, BSD-3-Clause)",
            "marker_set": f"generic/{MARKER_SET}",
            "run_dir": str(folder.path),
            "frames": int(t.size),
            "frames_solved": n,
            "time_range_s": list(time_range),
            "height_m": height,
            "mass_kg": mass,
            "mass_source": "--mass-kg" if mass_kg is not None else "the generic model's",
            "scaled_model_mass_kg": scaled_mass,
            "facing": facing,
            "heading_deg": placement.heading_deg,
            "rotation_about_vertical_deg": placement.rotation_deg,
            "hip_height_m": _finite_stats(placement.hip_height_m),
            "scaling": {
                **scale_info,
                "targets_m": targets,
                "achieved_m": final,
                "factors": factors,
                "body_factors": body_factors,
            },
            "marker_error_rms_m": _finite_stats(ik.marker_rms_m),
            "marker_error_max_m": _finite_stats(ik.marker_max_m),
            "marker_error_rms_body_m": _finite_stats(body_rms),
            "marker_error_rms_per_marker_m": {
                m: _finite_rms(ik.marker_errors_m[:, j]) for j, m in enumerate(MARKER_NAMES)
            },
            "ik_s": ik.ik_s,
            "ik_ms_per_frame": ms_per_frame,
            "ik_ms_per_frame_median": float(np.nanmedian(ik.frame_s) * 1000.0) if n else None,
            "timings": timings,
            "angle_agreement": agreement,
            "conventions": {
                "axes": "OpenSim ground: Y up (the camera's up), X the person's median heading (facing=median) or the "
                "direction toward the camera (facing=camera), Z to the right of X",
                "coordinates": "ik.mot: rotations in degrees, translations in metres",
            },
            "files": [f for f in OUTPUT_FILES if geometry or f != "Geometry/"],
        }
    )
    (out / "opensim.json").write_text(json.dumps(info, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return OpenSimResult(
        outdir=out,
        time_s=t,
        coordinates=coords,
        marker_rms_m=ik.marker_rms_m,
        marker_max_m=ik.marker_max_m,
        marker_rms_body_m=body_rms,
        solved=ik.solved,
        ik_s=ik.ik_s,
        ik_ms_per_frame=ms_per_frame,
        body_angles=folder.body_angles,
        info=info,
    )


def update_run_summary(run_dir: str | Path, res: OpenSimResult) -> dict[str, Any] | None:
    """Add an ``opensim`` block (figures of ``opensim.json``) to the run's ``summary.json``; None if it has none."""
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        return None
    summary = json.loads(path.read_text(encoding="utf-8"))
    i = res.info
    summary["opensim"] = pio.to_jsonable(
        {
            "dir": OUTPUT_DIR,
            "opensim_version": i["opensim_version"],
            "height_m": i["height_m"],
            "mass_kg": i["mass_kg"],
            "facing": i["facing"],
            "heading_deg": i["heading_deg"],
            "frames_solved": i["frames_solved"],
            "ik_ms_per_frame": i["ik_ms_per_frame"],
            "marker_error_rms_mean_m": i["marker_error_rms_m"]["mean"],
            "marker_error_rms_body_mean_m": i["marker_error_rms_body_m"]["mean"],
            "marker_error_max_median_m": i["marker_error_max_m"]["median"],
            "angle_agreement": i["angle_agreement"],
        }
    )
    timings = summary.setdefault("timings", {})
    timings["opensim_scaling_s"] = i["timings"]["scaling_s"]
    timings["opensim_ik_s"] = i["timings"]["ik_s"]
    files = summary.setdefault("outputs", {}).setdefault("files", [])
    if OUTPUT_DIR + "/" not in files:
        files.append(OUTPUT_DIR + "/")
    path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return summary


def update_run_report(run_dir: str | Path, res: OpenSimResult) -> Path | None:
    """Put the OpenSim section (joint angles next to the body angles, marker errors) into the run's
    ``report.html`` (replacing an earlier one); None when the run has no report."""
    from physiopose import clinical_report as report

    path = Path(run_dir) / "report.html"
    if not path.is_file():
        return None
    section = report.opensim_section(res.info, report.opensim_figures(res))
    page = report.splice_opensim_section(path.read_text(encoding="utf-8"), section)
    path.write_text(page, encoding="utf-8")
    return path


def _finite_rms(v: np.ndarray) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if v.size else None


def _write_marker_errors_csv(path: Path, time_s: np.ndarray, ik: IKResult, body_rms: np.ndarray) -> None:
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(
            ["frame", "time_s", "rms_m", "max_m", "max_marker", "body_rms_m", *(f"error_{m}_m" for m in MARKER_NAMES)]
        )
        for i in range(time_s.size):

            def num(x: float) -> str:
                return repr(float(x)) if np.isfinite(x) else ""

            w.writerow(
                [
                    i,
                    repr(float(time_s[i])),
                    num(ik.marker_rms_m[i]),
                    num(ik.marker_max_m[i]),
                    ik.worst_marker[i],
                    num(body_rms[i]),
                    *(num(x) for x in ik.marker_errors_m[i]),
                ]
            )


__all__ = [
    "ANGLE_COUNTERPARTS",
    "BODY_MARKERS",
    "MARKERS",
    "MARKER_NAMES",
    "MIN_FRAMES",
    "OPENSIM_REQUIREMENT",
    "OpenSimNotInstalled",
    "OpenSimResult",
    "RecordingTooShort",
    "angle_agreement",
    "folder_from_landmarks",
    "heading_angles",
    "import_opensim",
    "opensim_on_folder",
    "place_markers",
    "read_run_folder",
    "run_opensim",
    "scale_targets",
    "setup_dir",
    "update_run_report",
    "update_run_summary",
]
