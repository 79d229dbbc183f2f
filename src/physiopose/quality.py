"""How far to trust each frame: per-frame quality figures and flags (angles.csv's quality columns, the report's
shaded bands and its "how far to trust this" box).

Pure functions over a run's arrays. The figures, each ``(T,)`` with NaN where nobody is seen:

* :func:`limb_visibility` — BlazePose's visibility averaged over the twelve limb landmarks the eight angles use
  (shoulders, elbows, wrists, hips, knees, ankles). Low: the joints are guessed (hidden, out of the image).
* :func:`ray_residual_mm` — the refinement's residual on the lines of sight: the median over those twelve joints
  of the distance (mm) from the refined joint to the camera ray through BlazePose's 2D landmark. The refinement
  keeps joints near their rays unless the bone lengths and the world landmarks' limb directions disagree with the
  image; a large residual means the refined skeleton no longer sits on the person in the picture.
* :func:`blazepose_disagreement_deg` — how far BlazePose's two outputs disagree: the median over the limb bones of
  the angle between a bone's direction in the image (normalized landmarks, in pixels) and the same bone's
  direction in the world landmarks seen along the camera axis (their x, y: BlazePose's world axes are the
  camera's). Both come from one network and agree to about 10° on a clear view; they part when it is unsure
  (a second person, a hidden limb). Bones pointing nearly along the camera axis (their image length under
  :data:`MIN_IMAGE_FRACTION` of their 3D length) have no reliable image direction and are left out.

Flags (:func:`frame_flags`), ``;``-joined in angles.csv's ``quality`` column, ``ok`` when none: ``no_person``,
``low_visibility``, ``off_ray``, ``blazepose_disagree``, ``several_people`` (the multi-person scan saw two or
more people in view at once), ``person_change`` (the tracked person changes at this frame: the
:data:`PERSON_CHANGE_MARGIN` frames either side are flagged, where the filters still carry the previous person),
``left_right_relabelled`` (the refinement swapped BlazePose's left and right).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

LIMB_LANDMARKS: tuple[int, ...] = (11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28)
"""Shoulders, elbows, wrists, hips, knees, ankles (MediaPipe indices)."""
LIMB_BONES: tuple[tuple[int, int], ...] = (
    (11, 13),
    (13, 15),
    (12, 14),
    (14, 16),
    (23, 25),
    (25, 27),
    (24, 26),
    (26, 28),
    (11, 23),
    (12, 24),
)
"""Upper arms, forearms, thighs, shanks, and the trunk's sides."""

LOW_VISIBILITY = 0.65
"""Mean limb visibility below this: ``low_visibility`` (a clear view gives 0.9 or more; on the bundled demo the
first five frames, where BlazePose is still finding the man, are at 0.61–0.65)."""
OFF_RAY_MM = 100.0
"""Median distance of the joints from their lines of sight above this: ``off_ray`` (on the bundled demo the median
frame is at 32 mm, a tenth of the frames above 100 mm, up to 490 mm: there the drawn skeleton visibly leaves the
person)."""
DISAGREE_DEG = 25.0
"""Median bone-direction disagreement between BlazePose's outputs above this: ``blazepose_disagree``."""
MIN_IMAGE_FRACTION = 0.3
"""A bone enters :func:`blazepose_disagreement_deg` only when its world x, y length is at least this fraction of
its 3D length."""
PERSON_CHANGE_MARGIN = 3
"""Frames flagged ``person_change`` on each side of a change of person."""

FLAGS: tuple[str, ...] = (
    "no_person",
    "low_visibility",
    "off_ray",
    "blazepose_disagree",
    "several_people",
    "person_change",
    "left_right_relabelled",
)
"""Every flag, in the order they are listed."""

DOUBT_FLAGS: tuple[str, ...] = (
    "low_visibility",
    "off_ray",
    "blazepose_disagree",
    "person_change",
    "left_right_relabelled",
)
"""The flags that make a frame's angles doubtful in themselves (``several_people`` is about whom BlazePose follows,
which the frame's own figures cannot tell): the range of motion "over unflagged frames" leaves these out."""

FLAG_TEXT: dict[str, str] = {
    "no_person": "no person",
    "low_visibility": f"BlazePose's limb visibility below {LOW_VISIBILITY:g}",
    "off_ray": f"refined joints more than {OFF_RAY_MM:g} mm (median) off their lines of sight",
    "blazepose_disagree": (
        f"BlazePose's image and world landmarks disagree by more than {DISAGREE_DEG:g}° (median bone)"
    ),
    "several_people": "several people in view at once",
    "person_change": "the tracked person changes",
    "left_right_relabelled": "left and right relabelled (BlazePose swapped them)",
}
"""One line per flag, for the report."""


def limb_visibility(visibility: Any) -> np.ndarray:
    """``(T, 33)`` → ``(T,)`` mean visibility of :data:`LIMB_LANDMARKS` (NaN where a frame has none)."""
    v = np.asarray(visibility, dtype=float)
    if v.ndim != 2 or v.shape[1] != 33:
        raise ValueError(f"visibility must have shape (T, 33), got {v.shape}")
    sub = v[:, LIMB_LANDMARKS]
    out = np.full(v.shape[0], np.nan)
    ok = np.isfinite(sub).all(axis=1)
    out[ok] = sub[ok].mean(axis=1)
    return out


def ray_residual_mm(camera_frame: Any, normalized: Any, camera: Any) -> np.ndarray:
    """``(T, 33, 3)`` refined camera-frame points (m), ``(T, 33, 2|3)`` normalized landmarks and the
    :class:`physiopose.Camera` → ``(T,)`` median over :data:`LIMB_LANDMARKS` of each point's distance to its line
    of sight, millimetres (NaN where a frame has no person)."""
    p = np.asarray(camera_frame, dtype=float)[:, LIMB_LANDMARKS]
    n = np.asarray(normalized, dtype=float)[:, LIMB_LANDMARKS]
    rays = camera.rays(n)
    along = np.einsum("tjk,tjk->tj", p, rays)
    perp = np.linalg.norm(p - along[..., None] * rays, axis=-1)
    out = np.full(p.shape[0], np.nan)
    ok = np.isfinite(perp).all(axis=1)
    out[ok] = 1000.0 * np.median(perp[ok], axis=1)
    return out


def blazepose_disagreement_deg(normalized: Any, world: Any, width: float, height: float) -> np.ndarray:
    """``(T, 33, 2|3)`` normalized and ``(T, 33, 3)`` world landmarks, the image size → ``(T,)`` median over
    :data:`LIMB_BONES` of the angle (degrees) between each bone's image direction and its world x, y direction
    (NaN without a person or without a bone that :data:`MIN_IMAGE_FRACTION` lets in)."""
    n = np.asarray(normalized, dtype=float)[..., :2] * np.array([float(width), float(height)])
    w = np.asarray(world, dtype=float)
    a, b = np.array([i for i, _ in LIMB_BONES]), np.array([j for _, j in LIMB_BONES])
    d_img = n[:, b] - n[:, a]
    d_w3 = w[:, b] - w[:, a]
    d_w = d_w3[..., :2]
    len_w = np.linalg.norm(d_w, axis=-1)
    usable = (len_w >= MIN_IMAGE_FRACTION * np.linalg.norm(d_w3, axis=-1)) & (np.linalg.norm(d_img, axis=-1) > 0)
    cross = d_img[..., 0] * d_w[..., 1] - d_img[..., 1] * d_w[..., 0]
    dot = (d_img * d_w).sum(axis=-1)
    ang = np.degrees(np.abs(np.arctan2(cross, dot)))
    ang = np.where(usable & np.isfinite(ang), ang, np.nan)
    out = np.full(n.shape[0], np.nan)
    has = np.isfinite(ang).any(axis=1)
    out[has] = np.nanmedian(ang[has], axis=1)
    return out


def ranges_mask(n_frames: int, ranges: Iterable[Sequence[int]]) -> np.ndarray:
    """``(T,)`` True in the inclusive frame ranges ``[(first, last), …]`` (clipped to the recording)."""
    m = np.zeros(n_frames, dtype=bool)
    for first, last in ranges:
        m[max(0, int(first)) : min(n_frames, int(last) + 1)] = True
    return m


def change_mask(n_frames: int, change_frames: Iterable[int], margin: int = PERSON_CHANGE_MARGIN) -> np.ndarray:
    """``(T,)`` True within ``margin`` frames of each frame where a new person starts."""
    m = np.zeros(n_frames, dtype=bool)
    for f in change_frames:
        m[max(0, int(f) - margin) : min(n_frames, int(f) + margin + 1)] = True
    return m


def frame_flags(
    detected: Any,
    visibility: Any,
    residual_mm: Any,
    disagreement_deg: Any,
    several: Any | None = None,
    change: Any | None = None,
    relabelled: Any | None = None,
) -> list[list[str]]:
    """Each frame's flags (:data:`FLAGS` order; empty = ok). ``several``, ``change``, ``relabelled``: ``(T,)``
    bool masks (None: never)."""
    det = np.asarray(detected, dtype=bool)
    T = det.size
    with np.errstate(invalid="ignore"):
        masks = {
            "no_person": ~det,
            "low_visibility": det & (np.asarray(visibility, dtype=float) < LOW_VISIBILITY),
            "off_ray": det & (np.asarray(residual_mm, dtype=float) > OFF_RAY_MM),
            "blazepose_disagree": det & (np.asarray(disagreement_deg, dtype=float) > DISAGREE_DEG),
            "several_people": np.zeros(T, bool) if several is None else np.asarray(several, dtype=bool),
            "person_change": np.zeros(T, bool) if change is None else np.asarray(change, dtype=bool),
            "left_right_relabelled": np.zeros(T, bool) if relabelled is None else np.asarray(relabelled, dtype=bool),
        }
    for k, m in masks.items():
        if m.shape != (T,):
            raise ValueError(f"{k} mask must have shape ({T},), got {m.shape}")
    return [[k for k in FLAGS if masks[k][i]] for i in range(T)]


def flags_text(flags: Sequence[str]) -> str:
    """angles.csv's ``quality`` cell: ``ok`` or the flags joined by ``;``."""
    return ";".join(flags) if flags else "ok"


def bands(mask: Any) -> list[tuple[int, int]]:
    """Inclusive ``(first, last)`` frame ranges where ``mask`` is True."""
    m = np.asarray(mask, dtype=bool)
    edges = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    return [(int(a), int(b) - 1) for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True)]


def ranges_text(ranges: Sequence[Sequence[int]]) -> str:
    """``"3-7, 12"``: the ranges of :func:`bands` for a sentence."""
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in ranges)


def quality_summary(flags: Sequence[Sequence[str]]) -> dict[str, Any]:
    """``summary.json``'s ``quality``: per flag the number of frames and their ranges; the frames with no flag."""
    T = len(flags)
    per: dict[str, Any] = {}
    for k in FLAGS:
        m = np.array([k in f for f in flags], dtype=bool)
        if m.any():
            per[k] = {"frames": int(m.sum()), "ranges": [list(r) for r in bands(m)], "meaning": FLAG_TEXT[k]}
    ok = sum(1 for f in flags if not f)
    return {"frames_ok": ok, "frames": T, "ok_rate": ok / T if T else None, "flags": per}


def parse_flags(cells: Iterable[Any]) -> list[list[str]]:
    """angles.csv's ``quality`` cells back to flag lists (``ok`` or empty → none); unknown flags are refused."""
    out = []
    for c in cells:
        text = "" if c is None or (isinstance(c, float) and not np.isfinite(c)) else str(c).strip()
        flags = [] if text in ("", "ok") else text.split(";")
        unknown = [f for f in flags if f not in FLAGS]
        if unknown:
            raise ValueError(f"unknown quality flag {unknown[0]!r}; known: {', '.join(FLAGS)}")
        out.append(flags)
    return out


def flag_masks(flags: Sequence[Sequence[str]]) -> dict[str, np.ndarray]:
    """``{flag: (T,) bool}`` for every flag of :data:`FLAGS`."""
    return {k: np.array([k in f for f in flags], dtype=bool) for k in FLAGS}
