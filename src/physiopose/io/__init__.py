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
* **Intrinsics** (``.json`` or Pose2Sim/OpenCV-style ``.toml``) → :class:`physiopose.engine.camera.Camera`.
* **Bone-ratio state** (``.json``): the engine's ``BoneRatioState.to_dict()``, optionally keyed by participant.

pandas (and pyarrow for parquet) are imported only by the functions that need them (the ``io`` extra); the
JSON, TRC, MOT, intrinsics and bone-ratio functions need only numpy.

The package's modules follow these sections: :mod:`~physiopose.io.sequence` (:class:`LandmarkSequence`, the one
recording type), :mod:`~physiopose.io.long_table` (the long format, built from arrays),
:mod:`~physiopose.io.tables` (long tables in files; :func:`read_landmarks`/:func:`write_landmarks` pick a format by
suffix), :mod:`~physiopose.io.landmark_json`, :mod:`~physiopose.io.opensim_files` (TRC, MOT),
:mod:`~physiopose.io.intrinsics` (and the one TOML reader), :mod:`~physiopose.io.bone_ratios`, and
:mod:`~physiopose.io._common` (constants, the unit table, the NumPy → JSON codec, the small checks and writers the
other modules share). They import each other without a cycle (``_common`` ← ``long_table`` ← ``sequence`` ←
``landmark_json`` ← ``tables``; ``tests/io/test_io.py`` checks it) and never another module's underscore names.
Every public name is importable from ``physiopose.io`` itself.
"""

from __future__ import annotations

from physiopose.io._common import (
    BLAZEPOSE_TO_OPENSIM,
    FORMAT_VERSION,
    LANDMARK_COLUMNS,
    PERSON_COLUMN,
    SOURCE_NORMALIZED,
    SOURCE_REFINED,
    SOURCE_REFINED_CAMERA,
    SOURCE_WORLD,
    SOURCES,
    UNITS_PER_M,
    LandmarkLimitError,
    PathLike,
    estimate_fps,
    to_json_list,
    to_json_scalar,
    to_jsonable,
    write_text_atomic,
)
from physiopose.io.bone_ratios import (
    BONE_RATIOS_FORMAT,
    list_participants,
    read_bone_ratios,
    write_bone_ratios,
)
from physiopose.io.intrinsics import (
    camera_tables,
    list_cameras,
    read_intrinsics,
    read_toml,
)
from physiopose.io.landmark_json import (
    encode_landmarks_json,
    read_landmarks_json,
    write_landmarks_json,
)
from physiopose.io.opensim_files import (
    MotData,
    TrcData,
    read_mot,
    read_trc,
    write_mot,
    write_trc,
)
from physiopose.io.sequence import (
    LandmarkSequence,
)
from physiopose.io.tables import (
    CSV_META_FORMAT,
    csv_meta_path,
    landmarks_to_frame,
    read_landmarks,
    read_landmarks_table,
    write_landmarks,
)

__all__ = [
    "BLAZEPOSE_TO_OPENSIM",
    "BONE_RATIOS_FORMAT",
    "CSV_META_FORMAT",
    "FORMAT_VERSION",
    "LANDMARK_COLUMNS",
    "PERSON_COLUMN",
    "LandmarkLimitError",
    "LandmarkSequence",
    "MotData",
    "PathLike",
    "SOURCES",
    "SOURCE_NORMALIZED",
    "SOURCE_REFINED",
    "SOURCE_REFINED_CAMERA",
    "SOURCE_WORLD",
    "TrcData",
    "UNITS_PER_M",
    "camera_tables",
    "csv_meta_path",
    "encode_landmarks_json",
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
    "read_toml",
    "read_trc",
    "to_json_list",
    "to_json_scalar",
    "to_jsonable",
    "write_bone_ratios",
    "write_landmarks",
    "write_landmarks_json",
    "write_mot",
    "write_text_atomic",
    "write_trc",
]
