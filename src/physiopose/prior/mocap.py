"""Motion capture for training the posture prior: joint centres of the 12 modelled joints, lab frame, +Y up.

* **TotalCapture layout** (:func:`read_totalcapture`): ``DIR/totalcapture_dataset/positions/<S>/<take>/
  gt_skel_gbl_pos.txt`` (the Vicon joint centres, inches, Y up; :mod:`physiopose.evaluation.totalcapture`). Only
  the subjects asked for are read — nothing is globbed, so a held-out subject is never touched by accident.
* **Files** (:func:`read_mocap_file`): TRC, C3D, BVH, AMC (with its ASF), NPZ or CSV joint centres through
  :func:`physiopose.evaluation.references.load_reference` and its joint mapping (``{BlazePose name: file name(s)}``),
  with the file's up axis named (``up="y"`` or ``"z"``) and, for BVH and CSV, its length unit. A body whose mean
  thigh is not 0.25–0.65 m long is refused: the unit or the mapping is wrong.

Each returns ``(T, 12, 3)`` metres in :data:`physiopose.engine.skeleton.JOINTS` order and the frame rate.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.skeleton import JOINT_OF_LANDMARK, JOINTS, L_HIP, L_KNEE, R_HIP, R_KNEE

THIGH_RANGE_M = (0.25, 0.65)
"""Median hip–knee distance a read body must have (adults and children): outside it the unit or mapping is wrong."""
_HIP_L, _HIP_R = JOINT_OF_LANDMARK[L_HIP], JOINT_OF_LANDMARK[R_HIP]
_KNEE_L, _KNEE_R = JOINT_OF_LANDMARK[L_KNEE], JOINT_OF_LANDMARK[R_KNEE]


@dataclass
class MocapSequence:
    name: str
    joints: np.ndarray
    """(T, 12, 3) metres, lab frame, +Y up."""
    fps: float
    sha256: str
    """Hash of the file it was read from (provenance)."""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _clean(joints: np.ndarray) -> np.ndarray:
    ok = np.isfinite(joints).all(axis=(1, 2))
    return joints[ok]


def read_totalcapture(root: str | Path, subjects: Sequence[str]) -> list[MocapSequence]:
    """Every take of ``subjects`` under ``root`` (the Blaze2Cap layout)."""
    from physiopose.evaluation.totalcapture import FPS, JOINT_MAP, read_positions

    base = Path(root) / "totalcapture_dataset" / "positions"
    if not base.is_dir():
        raise FileNotFoundError(f"{base}: not a TotalCapture folder (expected totalcapture_dataset/positions/)")
    out = []
    for subject in subjects:
        sdir = base / subject
        if not sdir.is_dir():
            raise FileNotFoundError(f"{sdir}: subject {subject!r} not found")
        for take in sorted(p for p in sdir.iterdir() if p.is_dir()):
            f = take / "gt_skel_gbl_pos.txt"
            if not f.is_file() or f.stat().st_size == 0:
                continue
            gt, names = read_positions(f)
            idx = [list(names).index(JOINT_MAP[int(j)]) for j in JOINTS]
            out.append(MocapSequence(f"{subject}/{take.name}", _clean(gt[:, idx]), FPS, file_sha256(f)))
    if not out:
        raise ValueError(f"{base}: no gt_skel_gbl_pos.txt for subjects {list(subjects)}")
    return out


def read_mocap_file(
    path: str | Path, mapping: Mapping[Any, Any] | None = None, up: str = "y", units: str = "m"
) -> MocapSequence:
    """One TRC/C3D/BVH/AMC/NPZ/CSV file of joint centres (lab frame), turned so that +Y is up.

    ``units``: the length unit of BVH and CSV files (``"m"``, ``"cm"``, ``"mm"``; the other formats record theirs).
    """
    from physiopose.evaluation.references import load_reference

    if up not in ("y", "z"):
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    p = Path(path)
    suffix = p.suffix.lower()
    kwargs: dict[str, Any] = {}
    if suffix == ".trc":
        kwargs["convert_axes"] = False
    if suffix in (".csv", ".bvh"):
        kwargs["units"] = units
    ref = load_reference(p, mapping, **kwargs)
    joints = ref.joints[:, JOINTS]
    missing = [int(JOINTS[j]) for j in range(len(JOINTS)) if not np.isfinite(joints[:, j]).any()]
    if missing:
        raise ValueError(f"{p}: no data for BlazePose landmarks {missing}; pass a joint mapping")
    if up == "z":
        joints = joints[..., [0, 2, 1]] * np.array([1.0, 1.0, -1.0])
    joints = _clean(joints)
    if len(joints) < 10:
        raise ValueError(f"{p}: fewer than 10 frames with all 12 joints")
    thigh = float(np.median(np.linalg.norm(joints[:, [_HIP_L, _HIP_R]] - joints[:, [_KNEE_L, _KNEE_R]], axis=-1)))
    if not THIGH_RANGE_M[0] <= thigh <= THIGH_RANGE_M[1]:
        raise ValueError(
            f"{p}: the thighs are {thigh:.3g} m long (expected {THIGH_RANGE_M[0]}-{THIGH_RANGE_M[1]} m): "
            f"wrong length unit (read as {units!r}) or joint mapping"
        )
    return MocapSequence(p.name, joints, float(ref.fps), file_sha256(p))
