"""Who is in the frames: changes of the tracked person in single-person BlazePose output, and choosing one.

MediaPipe's single-person pose (``solutions.pose``) follows one person and, when it loses them, re-detects
whoever its detector finds first. The landmarks then describe someone else without any flag. Measured on the
shared Sports2D demo (1768×994, 230 frames): the tracked hip mid-point jumps by 5.2 and 8.7 torso lengths
across one-frame detection gaps at frames 169 and 201 (the man on the box → a woman → a crouching man), while
within one person it moves by less than 0.35 torso lengths between consecutive frames (the largest, 0.34, while
the first detections settle). A change is therefore declared between two frames with a person when the hip
mid-point moved by more than :data:`JUMP_TORSO` torso lengths (plus :data:`JUMP_PER_GAP_FRAME` for each frame
without a person in between), or when the torso length in the image changed by more than :data:`SIZE_RATIO` after
a gap (:data:`SIZE_RATIO_NO_GAP` without one).

Each run of frames between two changes is a *segment* (one person). The refinement is run on each segment
separately (:func:`physiopose.runner.refine_landmarks`), so bone ratios are never learnt across two people.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from physiopose.engine.skeleton import hip_mid, shoulder_mid

JUMP_TORSO = 1.5
"""Hip mid-point jump between consecutive frames with a person, in torso lengths, that means another person."""
JUMP_PER_GAP_FRAME = 0.25
"""Allowed extra movement per frame without a person in between (torso lengths)."""
SIZE_RATIO = 1.6
"""Change of the torso length in the image across a detection gap that means another person."""
SIZE_RATIO_NO_GAP = 2.0
"""The same between two consecutive frames."""


@dataclass
class Segment:
    """Frames ``start``..``stop - 1`` follow one person (frames without a person included)."""

    id: int
    start: int
    stop: int
    first_frame: int
    """First frame of the segment with a person."""
    last_frame: int
    frames_with_person: int
    box: tuple[float, float, float, float]
    """Mean bounding box of the landmarks (x0, y0, x1, y1), image fractions."""
    hip: tuple[float, float]
    """Mean hip mid-point (x, y), image fractions."""
    torso_px: float
    """Median torso length (shoulder mid-point to hip mid-point) in pixels (image fractions × size)."""
    reason: str
    """Why it starts: "start", or the change that was seen."""

    @property
    def frames_text(self) -> str:
        return f"{self.first_frame}-{self.last_frame}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "frames": [self.first_frame, self.last_frame],
            "rows": [self.start, self.stop - 1],
            "frames_with_person": self.frames_with_person,
            "mean_box": [round(v, 4) for v in self.box],
            "mean_hip": [round(v, 4) for v in self.hip],
            "torso_px": round(self.torso_px, 1),
            "starts_because": self.reason,
        }


def _geometry(normalized: np.ndarray, width: int | None, height: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Hip mid-point (T, 2) and torso length (T,) in pixels (or square image fractions without a size)."""
    scale = np.array([float(width or 1), float(height or 1)])
    xy = normalized[:, :, :2] * scale
    hip = hip_mid(xy)
    return hip, np.linalg.norm(shoulder_mid(xy) - hip, axis=1)


def person_segments(normalized: np.ndarray, width: int | None = None, height: int | None = None) -> list[Segment]:
    """Split a recording where the tracked person changes (see the module doc). Empty if nobody is seen."""
    normalized = np.asarray(normalized, dtype=float)
    hip, torso = _geometry(normalized, width, height)
    det = np.isfinite(hip).all(axis=1) & np.isfinite(torso) & (torso > 0)
    idx = np.flatnonzero(det)
    if idx.size == 0:
        return []
    starts: list[tuple[int, str]] = [(int(idx[0]), "start")]
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        gap = int(b - a - 1)
        size = max(torso[a], torso[b])
        jump = float(np.linalg.norm(hip[b] - hip[a]) / size)
        ratio = float(size / min(torso[a], torso[b]))
        if jump > JUMP_TORSO + JUMP_PER_GAP_FRAME * gap:
            starts.append(
                (int(b), f"hip mid-point jumped {jump:.1f} torso lengths" + (f" over a {gap}-frame gap" if gap else ""))
            )
        elif ratio > (SIZE_RATIO if gap else SIZE_RATIO_NO_GAP):
            starts.append((int(b), f"body size changed x{ratio:.1f}" + (f" over a {gap}-frame gap" if gap else "")))
    T = normalized.shape[0]
    segments = []
    for k, (first, reason) in enumerate(starts):
        start = 0 if k == 0 else first
        stop = starts[k + 1][0] if k + 1 < len(starts) else T
        rows = idx[(idx >= start) & (idx < stop)]
        pts = normalized[rows, :, :2]
        box = (
            float(np.nanmin(pts[..., 0], axis=1).mean()),
            float(np.nanmin(pts[..., 1], axis=1).mean()),
            float(np.nanmax(pts[..., 0], axis=1).mean()),
            float(np.nanmax(pts[..., 1], axis=1).mean()),
        )
        hip_f = hip_mid(normalized[rows, :, :2]).mean(axis=0)
        segments.append(
            Segment(
                id=k,
                start=start,
                stop=stop,
                first_frame=int(rows[0]),
                last_frame=int(rows[-1]),
                frames_with_person=int(rows.size),
                box=box,
                hip=(float(hip_f[0]), float(hip_f[1])),
                torso_px=float(np.median(torso[rows])),
                reason=reason,
            )
        )
    return segments


def parse_frames(text: str, n_frames: int) -> tuple[int, int]:
    """``A:B`` (frame indices, B exclusive; either may be empty) → ``(start, stop)`` within the recording."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        a = int(parts[0]) if parts[0].strip() else 0
        b = int(parts[1]) if parts[1].strip() else n_frames
    except ValueError:
        raise ValueError(f"--frames must be A:B (frame indices, B exclusive), got {text!r}") from None
    a, b = max(a, 0), min(b, n_frames)
    if a >= b:
        raise ValueError(f"--frames {text}: no frame of the {n_frames} in that range")
    return a, b


def choose_segment(segments: list[Segment], person: str) -> Segment:
    """The segment ``--person`` names: an id (``0``, ``1``…), ``largest`` (the biggest torso), ``longest``
    (the most frames with a person), ``center`` (hip nearest the image centre), or ``X,Y`` (hip nearest that point,
    image fractions)."""
    if not segments:
        raise ValueError("no person detected, nobody to choose")
    p = person.strip().lower()
    listed = "; ".join(f"{s.id}: frames {s.frames_text}" for s in segments)
    if p.isdigit():
        k = int(p)
        if k >= len(segments):
            raise ValueError(f"--person {person}: no such person; people seen: {listed}")
        return segments[k]
    if p == "largest":
        return max(segments, key=lambda s: s.torso_px)
    if p == "longest":
        return max(segments, key=lambda s: s.frames_with_person)
    if p in ("center", "centre"):
        target = (0.5, 0.5)
    else:
        try:
            x, y = (float(v) for v in p.split(","))
        except ValueError:
            raise ValueError(
                f"--person must be an id, largest, longest, center or X,Y (image fractions), got {person!r}"
            ) from None
        if not (0 <= x <= 1 and 0 <= y <= 1):
            raise ValueError(f"--person X,Y must be image fractions in [0, 1], got {person!r}")
        target = (x, y)
    return min(segments, key=lambda s: (s.hip[0] - target[0]) ** 2 + (s.hip[1] - target[1]) ** 2)


def check_person_arg(person: str) -> None:
    """Refuse a malformed ``--person`` before any work (ValueError)."""
    p = person.strip().lower()
    if p.isdigit() or p in ("largest", "longest", "center", "centre"):
        return
    dummy = Segment(0, 0, 1, 0, 0, 1, (0.0, 0.0, 1.0, 1.0), (0.5, 0.5), 1.0, "start")
    choose_segment([dummy], person)


def changes_text(segments: list[Segment]) -> str:
    """One line: the people seen, their frames and why each one starts."""
    return "; ".join(
        f"person {s.id} frames {s.frames_text}" + ("" if s.reason == "start" else f" ({s.reason})") for s in segments
    )


# ---------------------------------------------------------------------------------------------------------------
# several people in view (the multi-person landmarker, physiopose.capture.PeopleStream)
# ---------------------------------------------------------------------------------------------------------------
TRACK_MAX_GAP = 15
"""Frames a person may be missed and still keep their identity."""
MIN_TRACK_FRAMES = 5
"""Tracks seen in fewer frames are dropped as spurious detections."""


def _pose_geometry(normalized: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, float]:
    xy = normalized[:, :2] * scale
    hip = hip_mid(xy)
    torso = float(np.linalg.norm(shoulder_mid(xy) - hip))
    return hip, max(torso, 1e-6)


DUPLICATE_TORSO = 0.5
"""Two poses of one frame whose hip mid-points are closer than this (torso lengths) are one person found twice;
the one with the higher mean visibility is kept."""


def _distinct(geo: list[tuple[np.ndarray, float]], vis: list[float]) -> list[int]:
    order = sorted(range(len(geo)), key=lambda i: -vis[i] if np.isfinite(vis[i]) else 0.0)
    keep: list[int] = []
    for i in order:
        hip, torso = geo[i]
        if all(np.linalg.norm(hip - geo[j][0]) > DUPLICATE_TORSO * max(torso, geo[j][1]) for j in keep):
            keep.append(i)
    return sorted(keep)


def track_people(
    frames: list[Any], n_frames: int, width: int | None, height: int | None, step: int = 1
) -> tuple[list[Segment], dict[int, dict[int, int]]]:
    """Keep identities across frames: each pose joins the track whose last hip mid-point is nearest (greedy, in
    torso lengths, within the same limits as :func:`person_segments`); the others start new tracks.

    Args:
        frames: :class:`physiopose.capture.PeopleFrame` items (``index``, ``poses``).

    Returns:
        ``(tracks, members)`` (``step``: only every ``step``-th frame was looked at): tracks
        as :class:`Segment` (ids 0, 1… by first appearance, ``start``/``stop`` the
        rows from first to last frame seen), and for each track id ``{frame index: pose index}``.
    """
    scale = np.array([float(width or 1), float(height or 1)])
    active: list[dict[str, Any]] = []
    done: list[dict[str, Any]] = []
    for fr in frames:
        geo = [_pose_geometry(p[0], scale) for p in fr.poses]
        keep = _distinct(geo, [float(np.nanmean(p[2])) for p in fr.poses])
        geo = [geo[pi] for pi in keep]
        live = [t for t in active if fr.index - t["last"] <= TRACK_MAX_GAP + step]
        done += [t for t in active if t not in live]
        active = live
        pairs = []
        for ti, t in enumerate(active):
            gap = fr.index - t["last"] - 1  # frames not seen (or not looked at, with step > 1)
            for pi, (hip, torso) in enumerate(geo):
                size = max(torso, t["torso"])
                jump = float(np.linalg.norm(hip - t["hip"]) / size)
                ratio = size / min(torso, t["torso"])
                if jump <= JUMP_TORSO + JUMP_PER_GAP_FRAME * gap and ratio <= SIZE_RATIO_NO_GAP:
                    pairs.append((jump, ti, pi))
        used_t, used_p = set(), set()
        for _, ti, pi in sorted(pairs):
            if ti in used_t or pi in used_p:
                continue
            used_t.add(ti)
            used_p.add(pi)
            t = active[ti]
            t["members"][fr.index] = keep[pi]
            t["last"], (t["hip"], t["torso"]) = fr.index, geo[pi]
        for pi, (hip, torso) in enumerate(geo):
            if pi not in used_p:
                active.append({"members": {fr.index: keep[pi]}, "last": fr.index, "hip": hip, "torso": torso})
    kept = [t for t in done + active if len(t["members"]) >= max(2, MIN_TRACK_FRAMES // step)]
    kept.sort(key=lambda t: min(t["members"]))
    by_index = {fr.index: fr for fr in frames}
    tracks, members = [], {}
    for k, t in enumerate(kept):
        rows = sorted(t["members"])
        norms = np.stack([by_index[i].poses[t["members"][i]][0] for i in rows])
        hip = hip_mid(norms[:, :, :2])
        torso_lengths = [_pose_geometry(n, scale)[1] for n in norms]
        tracks.append(
            Segment(
                id=k,
                start=rows[0],
                stop=rows[-1] + 1,
                first_frame=rows[0],
                last_frame=rows[-1],
                frames_with_person=len(rows),
                box=(
                    float(norms[:, :, 0].min(axis=1).mean()),
                    float(norms[:, :, 1].min(axis=1).mean()),
                    float(norms[:, :, 0].max(axis=1).mean()),
                    float(norms[:, :, 1].max(axis=1).mean()),
                ),
                hip=(float(hip[:, 0].mean()), float(hip[:, 1].mean())),
                torso_px=float(np.median(torso_lengths)),
                reason="in view",
            )
        )
        members[k] = t["members"]
    return tracks, members


def overlapping(tracks: list[Segment]) -> list[tuple[int, int]]:
    """Frame ranges in which two or more tracks are in view at once (merged)."""
    if len(tracks) < 2:
        return []
    n = max(t.stop for t in tracks)
    count = np.zeros(n + 1, dtype=int)
    for t in tracks:
        count[t.start : t.stop] += 1
    many = np.flatnonzero(count >= 2)
    if many.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(many) > 1)
    starts = np.r_[many[0], many[breaks + 1]]
    ends = np.r_[many[breaks], many[-1]]
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]
