"""``overlay.mp4``: the video with BlazePose's 2D skeleton and the refined skeleton reprojected, angles at the joints.

* BlazePose 2D skeleton (the normalized landmarks × image size): thin cyan lines, landmarks below 0.5
  visibility drawn dashed-grey.
* Refined skeleton: the camera-frame landmarks projected with the run's camera (``result.camera``), thick
  orange lines (person's left side lighter than the right).
* The eight refined body angles printed in degrees next to their joint (elbows, shoulders, knees, hips).
* A legend and the frame time in the top-left corner.

Written with OpenCV's ``VideoWriter`` (``mp4v``), one output frame per input frame, at the input's size.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from physiopose.engine.camera import Camera
from physiopose.engine.skeleton import (
    L_ANKLE,
    L_ELBOW,
    L_HIP,
    L_KNEE,
    L_SHOULDER,
    L_WRIST,
    R_ANKLE,
    R_ELBOW,
    R_HIP,
    R_KNEE,
    R_SHOULDER,
    R_WRIST,
)

# landmark pairs drawn (BlazePose indices)
CONNECTIONS: tuple[tuple[int, int], ...] = (
    (11, 12),
    (11, 23),
    (12, 24),
    (23, 24),  # torso
    (11, 13),
    (13, 15),
    (15, 17),
    (15, 19),
    (15, 21),
    (17, 19),  # left arm, hand
    (12, 14),
    (14, 16),
    (16, 18),
    (16, 20),
    (16, 22),
    (18, 20),  # right arm, hand
    (23, 25),
    (25, 27),
    (27, 29),
    (27, 31),
    (29, 31),  # left leg, foot
    (24, 26),
    (26, 28),
    (28, 30),
    (28, 32),
    (30, 32),  # right leg, foot
    (0, 7),
    (0, 8),  # nose - ears
)
_LEFT = {11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31, 7}

ANGLE_JOINT: dict[str, int] = {
    "left_elbow_flexion": L_ELBOW,
    "right_elbow_flexion": R_ELBOW,
    "left_shoulder_elevation": L_SHOULDER,
    "right_shoulder_elevation": R_SHOULDER,
    "left_knee_flexion": L_KNEE,
    "right_knee_flexion": R_KNEE,
    "left_hip_flexion": L_HIP,
    "right_hip_flexion": R_HIP,
}
"""Where each body angle is printed."""
del L_ANKLE, L_WRIST, R_ANKLE, R_WRIST

# BGR colours
BLAZE_COLOUR = (255, 220, 0)  # cyan
REFINED_LEFT = (60, 180, 255)  # light orange
REFINED_RIGHT = (0, 110, 255)  # orange
TEXT_COLOUR = (255, 255, 255)


def _import_cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover
        raise ImportError("the overlay video needs OpenCV: pip install 'physiopose[video]'") from exc
    return cv2


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, colour=TEXT_COLOUR, thick: int = 1) -> None:
    cv2 = _import_cv2()
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)


def _pixel(p: np.ndarray, w: int, h: int) -> tuple[int, int] | None:
    if not np.isfinite(p[:2]).all():
        return None
    x, y = float(p[0]) * w, float(p[1]) * h
    if abs(x) > 4 * w or abs(y) > 4 * h:
        return None
    return int(round(x)), int(round(y))


_ANGLE_LETTER = {"elbow": "E", "shoulder": "S", "hip": "H", "knee": "K"}


def _draw_angle_labels(image: np.ndarray, pts: np.ndarray, angles: Mapping[str, float], unit: float) -> None:
    """Angle values beside the skeleton, one column per side, each with a leader line to its joint.

    The person's left joints are labelled on the side where their left shoulder is (image right when they face
    the camera); labels are pushed apart vertically so that they never overlap."""
    cv2 = _import_cv2()
    h, w = image.shape[:2]
    body = [p for p in (_pixel(q, w, h) for q in pts[[11, 12, 23, 24, 13, 14, 15, 16, 25, 26, 27, 28]]) if p]
    if not body:
        return
    xs = [p[0] for p in body]
    left_sh, right_sh = _pixel(pts[11], w, h), _pixel(pts[12], w, h)
    left_on_right = left_sh is None or right_sh is None or left_sh[0] >= right_sh[0]
    scale = 0.42 * unit
    thick = max(1, int(round(unit)))
    (_, th), _ = cv2.getTextSize("0", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    gap, spacing = int(10 * unit), th + int(5 * unit)
    for side in ("left", "right"):
        on_right = left_on_right if side == "left" else not left_on_right
        items = []
        for name, joint in ANGLE_JOINT.items():
            if not name.startswith(side):
                continue
            v = angles.get(name)
            p = _pixel(pts[joint], w, h)
            if v is None or not np.isfinite(v) or p is None:
                continue
            items.append((p[1], p, f"{_ANGLE_LETTER[name.split('_')[1]]} {v:.0f}"))
        items.sort()
        last_y = -(10**9)
        colour = REFINED_LEFT if side == "left" else REFINED_RIGHT
        for y, p, label in items:
            y = max(y + th // 2, last_y + spacing)
            last_y = y
            (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
            x = max(xs) + gap if on_right else min(xs) - gap - tw
            x = int(min(max(x, 2), w - tw - 2))
            anchor = (x - 2, y - th // 2) if on_right else (x + tw + 2, y - th // 2)
            cv2.line(image, p, anchor, colour, 1, cv2.LINE_AA)
            _text(image, label, (x, y), scale, colour, thick)


def draw_frame(
    image: np.ndarray,
    blazepose_2d: np.ndarray | None,
    visibility: np.ndarray | None,
    refined_2d: np.ndarray | None,
    angles: Mapping[str, float] | None = None,
    time_s: float | None = None,
    legend: bool = True,
) -> np.ndarray:
    """Draw one overlay frame in place (and return it).

    Args:
        image: BGR ``(H, W, 3)`` uint8.
        blazepose_2d: ``(33, 2|3)`` BlazePose normalized landmarks (image fractions), or None / NaN.
        visibility: ``(33,)`` BlazePose visibility, or None.
        refined_2d: ``(33, 2)`` refined landmarks projected to normalized image coordinates, or None / NaN.
        angles: refined body angles in degrees (name → value).
        time_s: frame time printed in the corner.
    """
    cv2 = _import_cv2()
    h, w = image.shape[:2]
    unit = max(1.0, min(w, h) / 360.0)
    thin, thick = max(1, int(round(unit))), max(2, int(round(2.5 * unit)))
    if blazepose_2d is not None:
        for a, b in CONNECTIONS:
            pa, pb = _pixel(blazepose_2d[a], w, h), _pixel(blazepose_2d[b], w, h)
            if pa is None or pb is None:
                continue
            low = visibility is not None and min(visibility[a], visibility[b]) < 0.5
            cv2.line(image, pa, pb, (150, 150, 150) if low else BLAZE_COLOUR, thin, cv2.LINE_AA)
    if refined_2d is not None:
        for a, b in CONNECTIONS:
            pa, pb = _pixel(refined_2d[a], w, h), _pixel(refined_2d[b], w, h)
            if pa is None or pb is None:
                continue
            colour = REFINED_LEFT if (a in _LEFT and b in _LEFT) else REFINED_RIGHT
            cv2.line(image, pa, pb, colour, thick, cv2.LINE_AA)
        for i in set(np.ravel(CONNECTIONS)):
            p = _pixel(refined_2d[i], w, h)
            if p is not None:
                cv2.circle(image, p, thick, (255, 255, 255), -1, cv2.LINE_AA)
        if angles:
            _draw_angle_labels(image, refined_2d, angles, unit)
    if legend:  # bottom-left corner, on a dark band
        s = 0.4 * unit
        lines = [
            ("BlazePose 2D", BLAZE_COLOUR),
            ("refined (reprojected)", REFINED_RIGHT),
            ("E elbow flex., S shoulder elev., H hip flex., K knee flex. (deg)", TEXT_COLOUR),
        ]
        if time_s is not None:
            lines.append((f"t = {time_s:.2f} s", TEXT_COLOUR))
        step = int(14 * unit)
        y = h - int(8 * unit) - step * (len(lines) - 1)
        band = image[max(0, y - step) : h, : int(330 * unit)]
        band[:] = (0.45 * band).astype(image.dtype)
        for text, colour in lines:
            _text(image, text, (int(8 * unit), y), s, colour)
            y += step
    return image


def open_video(path: str | Path):
    """OpenCV capture of a video file with rotation metadata honoured (as :mod:`physiopose.capture` reads it)."""
    cv2 = _import_cv2()
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"video file not found: {p}")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        raise ValueError(f"not a readable video file (OpenCV could not open it): {p}")
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return cap


def project_refined(camera_frame: np.ndarray, camera: Camera) -> np.ndarray:
    """``(T, 33, 3)`` camera-frame landmarks → ``(T, 33, 2)`` normalized image coordinates (NaN stays NaN)."""
    p = np.asarray(camera_frame, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = camera.project(p)
    out[~(p[..., 2] > 1e-6)] = np.nan
    return out


def write_overlay(
    video: str | Path,
    out_path: str | Path,
    normalized: np.ndarray,
    visibility: np.ndarray | None,
    camera_frame: np.ndarray,
    camera: Camera,
    angles: Mapping[str, np.ndarray] | None = None,
    *,
    fps: float = 30.0,
    time_s: np.ndarray | None = None,
    max_frames: int | None = None,
    on_frame: Callable[[], None] | None = None,
    rotate: int = 0,
) -> int:
    """Write ``overlay.mp4``: every frame of ``video`` (up to ``max_frames``) with both skeletons drawn.

    Frame ``t`` of the video gets row ``t`` of the landmark arrays; frames beyond the arrays are written
    without skeleton. ``rotate``: the frames are turned as BlazePose saw them (``--rotate``,
    :func:`physiopose.capture.rotate_frame`). Returns the number of frames written.
    """
    from physiopose.capture import check_rotation, rotate_frame

    rotate = check_rotation(rotate)
    cv2 = _import_cv2()
    cap = open_video(video)
    refined_2d = project_refined(camera_frame, camera)
    T = normalized.shape[0]
    limit = T if max_frames is None else min(T, max_frames)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    n = 0
    try:
        while n < limit:
            ok, frame = cap.read()
            if not ok or frame is None:
                break
            if frame.ndim == 2:
                frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
            frame = rotate_frame(frame, rotate)
            if writer is None:
                h, w = frame.shape[:2]
                writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
                if not writer.isOpened():
                    raise RuntimeError(f"could not open {out} for writing (OpenCV mp4v)")
            a = {k: float(v[n]) for k, v in angles.items()} if angles else None
            draw_frame(
                frame,
                normalized[n],
                None if visibility is None else visibility[n],
                refined_2d[n],
                a,
                None if time_s is None else float(time_s[n]),
            )
            writer.write(frame)
            n += 1
            if on_frame is not None:
                on_frame()
    finally:
        cap.release()
        if writer is not None:
            writer.release()
    if n == 0:
        raise ValueError(f"no frame could be decoded from {video}")
    return n
