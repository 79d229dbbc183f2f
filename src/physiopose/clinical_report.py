"""Plots of a run and the single-file ``report.html`` (PNG figures embedded as base64), matplotlib Agg backend.

Figures (each a function returning a matplotlib ``Figure``; :func:`figure_png` renders one to PNG bytes):

* :func:`angles_figure` — the eight body angles over time, BlazePose world landmarks vs refined.
* :func:`bones_figure` — bone lengths over time, BlazePose vs refined (the jitter the bone model removes).
* :func:`ratios_figure` — the Kalman bone-ratio estimates over time.
* :func:`skeleton_figure` — a 3D view of a few frames, BlazePose world vs refined (hip-centred, y up).

After ``physiopose opensim`` (:mod:`physiopose.opensim`) the page gains an OpenSim section
(:func:`opensim_section`, put into an existing report by :func:`splice_opensim_section`):

* :func:`opensim_angles_figure` — OpenSim's joint coordinates next to physiopose's body angles.
* :func:`opensim_coordinates_figure` — the other OpenSim coordinates (pelvis, lumbar, hip, ankle, shoulder).
* :func:`marker_error_figure` — inverse kinematics' marker error RMS (and maximum) over time.
"""

from __future__ import annotations

import base64
import html
import io as _io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from physiopose import motion as _motion
from physiopose.engine.angles import ANGLE_NAMES
from physiopose.engine.skeleton import BONE_TYPES, INITIAL_RATIOS, bone_lengths

BLAZE = "#8c8c8c"
REFINED = "#1f5fbf"


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover
        raise ImportError("plots need matplotlib: pip install 'physiopose[report]'") from exc
    return plt


def figure_png(fig: Any, dpi: int = 110) -> bytes:
    """Render a figure to PNG bytes and close it."""
    plt = _plt()
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _pretty(name: str) -> str:
    return name.replace("_", " ")


def _nan_gaps(ax: Any, t: np.ndarray, detected: np.ndarray | None) -> None:
    """Shade the stretches without a person."""
    if detected is None or detected.all() or t.size < 2:
        return
    miss = ~detected
    dt = float(np.median(np.diff(t)))
    start = None
    for i, m in enumerate(np.append(miss, False)):
        if m and start is None:
            start = i
        elif not m and start is not None:
            ax.axvspan(t[start] - dt / 2, t[i - 1] + dt / 2, color="#f2d7d5", lw=0, zorder=0)
            start = None


# (row title, left name, right name)
_ANGLE_ROWS = (
    ("elbow flexion", "left_elbow_flexion", "right_elbow_flexion"),
    ("shoulder elevation", "left_shoulder_elevation", "right_shoulder_elevation"),
    ("hip flexion", "left_hip_flexion", "right_hip_flexion"),
    ("knee flexion", "left_knee_flexion", "right_knee_flexion"),
)


SEVERAL = "#f5cba7"
DOUBT = "#fcf3b0"
PEAK = "#c0392b"
_DOUBT_FLAGS = ("low_visibility", "off_ray", "blazepose_disagree", "person_change")


def _bands(ax: Any, t: np.ndarray, mask: np.ndarray | None, colour: str, hatch: str | None = None) -> None:
    """Shade the frames where ``mask`` is True (each frame ± half a frame step)."""
    if mask is None or not np.any(mask) or t.size < 2:
        return
    from physiopose.quality import bands

    dt = float(np.median(np.diff(t)))
    for a, b in bands(mask):
        ax.axvspan(t[a] - dt / 2, t[b] + dt / 2, color=colour, lw=0, zorder=0, hatch=hatch)


def angles_figure(
    time_s: np.ndarray,
    blazepose: Mapping[str, np.ndarray],
    refined: Mapping[str, np.ndarray],
    detected: np.ndarray | None = None,
    flags: Mapping[str, np.ndarray] | None = None,
    peaks: Mapping[str, Sequence[int]] | None = None,
    figsize: tuple[float, float] = (12, 10),
) -> Any:
    """Body angles over time: 4 rows (elbow, shoulder, hip, knee) × 2 columns (left, right).

    ``flags`` (:func:`physiopose.quality.flag_masks`) shades the frames to doubt: several people in view (orange),
    low visibility, joints off their lines of sight, BlazePose's outputs disagreeing or a change of person
    (yellow); frames without a person are pink. ``peaks``: each angle's repetition peaks (frames), marked red."""
    plt = _plt()
    t = np.asarray(time_s, dtype=float)
    fig, axes = plt.subplots(4, 2, figsize=figsize, sharex=True, constrained_layout=True)
    several = None if flags is None else flags.get("several_people")
    doubt = None
    if flags is not None:
        doubt = np.zeros(t.size, bool)
        for k in _DOUBT_FLAGS:
            if k in flags:
                doubt |= np.asarray(flags[k], bool)
    for r, (title, left, right) in enumerate(_ANGLE_ROWS):
        for c, name in enumerate((left, right)):
            ax = axes[r, c]
            _nan_gaps(ax, t, detected)
            _bands(ax, t, several, SEVERAL)
            _bands(ax, t, doubt, DOUBT)
            ax.plot(t, blazepose[name], color=BLAZE, lw=1.0, label="BlazePose (world landmarks)")
            ax.plot(t, refined[name], color=REFINED, lw=1.8, label="refined")
            if peaks is not None and peaks.get(name):
                idx = np.asarray(peaks[name], dtype=int)
                ax.plot(t[idx], np.asarray(refined[name])[idx], "v", color=PEAK, ms=6, label="repetition peak")
            ax.set_title(f"{'left' if c == 0 else 'right'} {title}", fontsize=11)
            ax.set_ylabel("degrees")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    from matplotlib.patches import Patch

    handles, labels = [], []
    for ax in axes.ravel():
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    extra = [
        (several, Patch(color=SEVERAL), "several people in view"),
        (doubt, Patch(color=DOUBT), "doubtful frames (quality flags)"),
        (None if detected is None else ~np.asarray(detected, bool), Patch(color="#f2d7d5"), "no person"),
    ]
    for mask, h, lab in extra:
        if mask is not None and np.any(mask):
            handles.append(h)
            labels.append(lab)
    fig.legend(handles, labels, loc="outside upper center", ncol=min(len(labels), 3), fontsize=10, frameon=False)
    return fig


def angle_definitions_figure(figsize: tuple[float, float] = (7.5, 5.2)) -> Any:
    """A side view of a stick figure with the four angles drawn (the same on the left and right): what each
    angle measures and where its 0° is (:data:`physiopose.engine.angles.ANGLE_DEFINITIONS`)."""
    plt = _plt()
    from matplotlib.patches import Arc

    fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)

    def pt(origin: np.ndarray, length: float, deg: float) -> np.ndarray:  # deg: 0 = straight down, + = forward
        r = np.radians(deg)
        return origin + length * np.array([np.sin(r), -np.cos(r)])

    shoulder, hip = np.array([0.0, 1.45]), np.array([0.0, 0.9])
    head = shoulder + np.array([0.0, 0.2])
    elbow = pt(shoulder, 0.3, 70)  # shoulder elevation 70°
    wrist = pt(elbow, 0.27, 70 + 60)  # elbow flexion 60°
    knee = pt(hip, 0.45, 60)  # hip flexion 60°
    ankle = pt(knee, 0.45, 60 - 70)  # knee flexion 70°
    for a, b in ((shoulder, hip), (shoulder, elbow), (elbow, wrist), (hip, knee), (knee, ankle)):
        ax.plot(*np.array([a, b]).T, color=REFINED, lw=4, solid_capstyle="round")
    ax.add_patch(plt.Circle(tuple(head), 0.09, fill=False, color=REFINED, lw=3))
    for p in (shoulder, elbow, wrist, hip, knee, ankle):
        ax.plot(*p, "o", color="white", mec=REFINED, mew=2, ms=8, zorder=5)

    def ref(origin: np.ndarray, deg: float, length: float) -> None:
        ax.plot(*np.array([origin, pt(origin, length, deg)]).T, ls="--", color=BLAZE, lw=1.2)

    def arc(centre: np.ndarray, r: float, a_deg: float, b_deg: float, text: str, colour: str) -> None:
        # angles measured from straight down, forward positive → matplotlib's from +x, counter-clockwise
        t1, t2 = sorted((a_deg - 90, b_deg - 90))
        ax.add_patch(Arc(tuple(centre), 2 * r, 2 * r, theta1=t1, theta2=t2, color=colour, lw=2.2))
        mid = np.radians(0.5 * (t1 + t2))
        ax.text(*(centre + (r + 0.05) * np.array([np.cos(mid), np.sin(mid)]) + [0.02, 0]), text, color=colour,
                fontsize=10, ha="left", va="top")  # fmt: skip

    ref(shoulder, 0, 0.32)  # trunk axis down, from the shoulder
    arc(shoulder, 0.14, 0, 70, "shoulder\nelevation", "#c0392b")
    ref(elbow, 70, 0.2)  # the upper arm carried on: 0° of elbow flexion
    arc(elbow, 0.1, 70, 130, "elbow\nflexion", "#8e44ad")
    ref(hip, 0, 0.3)  # trunk axis carried down through the hip
    arc(hip, 0.16, 0, 60, "hip\nflexion", "#d35400")
    ref(knee, 60, 0.22)  # the thigh carried on: 0° of knee flexion
    arc(knee, 0.12, -10, 60, "knee\nflexion", "#16a085")
    ax.annotate("trunk axis\n(shoulder mid-point\n→ hip mid-point)", xy=(-0.01, 1.2), xytext=(-0.9, 1.25),
                fontsize=8.5, color="#555", arrowprops={"arrowstyle": "->", "color": "#888"})  # fmt: skip
    ax.text(-0.95, 0.1, "dashed: the 0° line of each angle\n(trunk axis down; the limb carried straight on)",
            fontsize=8.5, color="#555")  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlim(-1.0, 1.0)
    ax.set_ylim(0.0, 1.75)
    ax.axis("off")
    ax.set_title("The eight body angles (each on the left and the right side), person seen from the side", fontsize=10)
    return fig


# (panel title, bone keys of physiopose.engine.skeleton.bone_lengths)
_BONE_PANELS = (
    ("forearm (ulna)", ("left_ulna", "right_ulna")),
    ("upper arm (humerus)", ("left_humerus", "right_humerus")),
    ("thigh (femur)", ("left_femur", "right_femur")),
    ("shank (tibia)", ("left_tibia", "right_tibia")),
    ("pelvis width", ("pelvis",)),
    ("shoulder width", ("shoulder_width",)),
    ("spine", ("spine",)),
    ("lateral trunk", ("left_lateral_trunk", "right_lateral_trunk")),
)


def _sd_mm(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(np.std(v) * 1000) if v.size > 1 else float("nan")


def bones_figure(
    time_s: np.ndarray,
    blazepose_world: np.ndarray,
    refined_world: np.ndarray,
    detected: np.ndarray | None = None,
) -> Any:
    """Bone lengths over time (cm), BlazePose world landmarks vs refined; solid = left, dashed = right.

    Each panel's title gives the standard deviation over frames (mm), BlazePose → refined, averaged over sides.
    """
    plt = _plt()
    t = np.asarray(time_s, dtype=float)
    before, after = bone_lengths(np.asarray(blazepose_world)), bone_lengths(np.asarray(refined_world))
    fig, axes = plt.subplots(4, 2, figsize=(12, 10), sharex=True, constrained_layout=True)
    for ax, (title, keys) in zip(axes.ravel(), _BONE_PANELS, strict=True):
        _nan_gaps(ax, t, detected)
        for k in keys:
            style = "--" if k.startswith("right") else "-"
            side = "left " if k.startswith("left") else "right " if k.startswith("right") else ""
            ax.plot(t, 100 * before[k], style, color=BLAZE, lw=1.0, label=f"BlazePose {side}".strip())
            ax.plot(t, 100 * after[k], style, color=REFINED, lw=1.8, label=f"refined {side}".strip())
        sd_b = np.nanmean([_sd_mm(before[k]) for k in keys])
        sd_a = np.nanmean([_sd_mm(after[k]) for k in keys])
        ax.set_title(f"{title}   (SD {sd_b:.0f} mm → {sd_a:.0f} mm)", fontsize=11)
        ax.set_ylabel("length (cm)")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncol=4, fontsize=10, frameon=False)
    return fig


def ratios_figure(time_s: np.ndarray, ratio_history: np.ndarray) -> Any:
    """Kalman bone-ratio estimates over time (bone length / summed fixed bones), with the initial values."""
    plt = _plt()
    t = np.asarray(time_s, dtype=float)
    fig, ax = plt.subplots(figsize=(12, 4.5), constrained_layout=True)
    colours = plt.get_cmap("tab10").colors
    for k, name in enumerate(BONE_TYPES):
        ax.plot(t, ratio_history[:, k], color=colours[k], lw=1.8, label=_pretty(name))
        ax.axhline(INITIAL_RATIOS[name], color=colours[k], lw=0.8, ls=":")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ratio to summed fixed bones")
    ax.set_title("Kalman bone-ratio estimates (dotted: initial values)", fontsize=11)
    ax.grid(alpha=0.3)
    ax.legend(ncol=4, fontsize=9, loc="upper center", bbox_to_anchor=(0.5, -0.18), frameon=False)
    return fig


_BONES_3D = (
    (11, 12),
    (11, 23),
    (12, 24),
    (23, 24),
    (11, 13),
    (13, 15),
    (12, 14),
    (14, 16),
    (23, 25),
    (25, 27),
    (24, 26),
    (26, 28),
    (27, 31),
    (28, 32),
    (0, 11),
    (0, 12),
)


def pick_frames(detected: np.ndarray, n: int = 4) -> list[int]:
    """``n`` frames spread evenly over the frames with a person."""
    idx = np.flatnonzero(detected)
    if idx.size == 0:
        return []
    take = np.unique(np.round(np.linspace(0, idx.size - 1, min(n, idx.size))).astype(int))
    return [int(idx[i]) for i in take]


def skeleton_figure(
    blazepose_world: np.ndarray,
    refined_world: np.ndarray,
    frames: Sequence[int],
    time_s: np.ndarray | None = None,
) -> Any:
    """3D view of a few frames: BlazePose world (grey) vs refined (blue), hip-centred, metres, y up."""
    plt = _plt()
    n = max(1, len(frames))
    fig = plt.figure(figsize=(3.6 * n, 4.6), constrained_layout=True)

    def to_plot(p: np.ndarray) -> np.ndarray:  # BlazePose axes (x right, y down, z away) → (x, depth, up)
        return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)

    for k, f in enumerate(frames):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        pts = [to_plot(np.asarray(blazepose_world[f])), to_plot(np.asarray(refined_world[f]))]
        for p, colour, lw, label in ((pts[0], BLAZE, 1.2, "BlazePose"), (pts[1], REFINED, 2.2, "refined")):
            first = True
            for a, b in _BONES_3D:
                if np.isfinite(p[[a, b]]).all():
                    ax.plot(*p[[a, b]].T, color=colour, lw=lw, label=label if first else None)
                    first = False
        allp = (
            np.concatenate([q[np.isfinite(q).all(axis=1)] for q in pts])
            if any(np.isfinite(q).any() for q in pts)
            else np.zeros((1, 3))
        )
        centre = 0.5 * (allp.max(0) + allp.min(0))
        half = max(0.5 * float(np.max(allp.max(0) - allp.min(0))), 0.3)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=12, azim=-60)
        ax.set_xlabel("x (m)", fontsize=8, labelpad=-4)
        ax.set_ylabel("depth (m)", fontsize=8, labelpad=-4)
        ax.set_zlabel("up (m)", fontsize=8, labelpad=-4)
        ax.tick_params(labelsize=7, pad=-2)
        ts = f", t = {float(time_s[f]):.2f} s" if time_s is not None else ""
        ax.set_title(f"frame {f}{ts}", fontsize=10)
        if k == 0:
            ax.legend(fontsize=8, loc="upper left")
    return fig


# ---------------------------------------------------------------------------------------------------------------
# OpenSim
# ---------------------------------------------------------------------------------------------------------------
OPENSIM = "#c0392b"

# (row title, physiopose angle (left, right), OpenSim coordinate (left, right), how they relate)
_OPENSIM_ROWS = (
    ("elbow flexion", ("left_elbow_flexion", "right_elbow_flexion"), ("elbow_flex_l", "elbow_flex_r"), "same angle"),
    (
        "shoulder",
        ("left_shoulder_elevation", "right_shoulder_elevation"),
        ("arm_elevation_l", "arm_elevation_r"),
        "elevation, any plane, both",
    ),
    (
        "hip flexion",
        ("left_hip_flexion", "right_hip_flexion"),
        ("hip_flexion_l", "hip_flexion_r"),
        "thigh vs trunk / vs pelvis: different definitions",
    ),
    ("knee flexion", ("left_knee_flexion", "right_knee_flexion"), ("knee_angle_l", "knee_angle_r"), "same angle"),
)


def opensim_angles_figure(
    time_s: np.ndarray,
    body_angles: Mapping[str, np.ndarray],
    coordinates: Mapping[str, np.ndarray],
    detected: np.ndarray | None = None,
) -> Any:
    """physiopose's refined body angles (blue) next to OpenSim's coordinates (red), 4 rows × left/right."""
    plt = _plt()
    t = np.asarray(time_s, dtype=float)
    fig, axes = plt.subplots(4, 2, figsize=(12, 10), sharex=True, constrained_layout=True)
    for r, (title, ours, theirs, note) in enumerate(_OPENSIM_ROWS):
        for c in range(2):
            ax = axes[r, c]
            _nan_gaps(ax, t, detected)
            if ours[c] in body_angles:
                ax.plot(t, body_angles[ours[c]], color=REFINED, lw=1.6, label="physiopose (refined)")
            if theirs[c] in coordinates:
                ax.plot(t, coordinates[theirs[c]], color=OPENSIM, lw=1.6, label="OpenSim IK")
            ax.set_title(
                f"{'left' if c == 0 else 'right'} {title}: {_pretty(ours[c].split('_', 1)[1])} / {theirs[c]} ({note})",
                fontsize=10,
            )
            ax.set_ylabel("degrees")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    handles, labels = axes[-1, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncol=2, fontsize=10, frameon=False)
    return fig


_COORD_PANELS = (
    ("pelvis (tilt, list, rotation)", ("pelvis_tilt", "pelvis_list", "pelvis_rotation")),
    ("lumbar L5/S1 (extension, bending, rotation)", ("L5_S1_Flex_Ext", "L5_S1_Lat_Bending", "L5_S1_axial_rotation")),
    ("hip adduction", ("hip_adduction_l", "hip_adduction_r")),
    ("hip rotation", ("hip_rotation_l", "hip_rotation_r")),
    ("ankle angle", ("ankle_angle_l", "ankle_angle_r")),
    ("arm adduction", ("arm_add_l", "arm_add_r")),
    ("arm rotation", ("arm_rot_l", "arm_rot_r")),
    ("forearm pronation/supination", ("pro_sup_l", "pro_sup_r")),
)


def opensim_coordinates_figure(
    time_s: np.ndarray, coordinates: Mapping[str, np.ndarray], detected: np.ndarray | None = None
) -> Any:
    """The other OpenSim coordinates over time (degrees): pelvis, lumbar, hip, ankle, shoulder, forearm."""
    plt = _plt()
    t = np.asarray(time_s, dtype=float)
    fig, axes = plt.subplots(4, 2, figsize=(12, 10), sharex=True, constrained_layout=True)
    colours = ("#1f77b4", "#d62728", "#2ca02c")
    for ax, (title, names) in zip(axes.ravel(), _COORD_PANELS, strict=True):
        _nan_gaps(ax, t, detected)
        for k, name in enumerate(names):
            if name in coordinates:
                style = "--" if name.endswith("_r") else "-"
                ax.plot(t, coordinates[name], style, color=colours[k], lw=1.4, label=name)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel("degrees")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=9)
        ax.legend(fontsize=8, loc="best", frameon=False)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    return fig


def marker_error_figure(
    time_s: np.ndarray,
    rms_all_m: np.ndarray,
    rms_body_m: np.ndarray,
    max_m: np.ndarray,
    detected: np.ndarray | None = None,
) -> Any:
    """Inverse kinematics' marker errors per frame (cm): RMS over all markers, over the body markers, maximum."""
    plt = _plt()
    t = np.asarray(time_s, dtype=float)
    fig, ax = plt.subplots(figsize=(12, 4), constrained_layout=True)
    _nan_gaps(ax, t, detected)
    ax.plot(t, 100 * np.asarray(rms_body_m), color=REFINED, lw=1.8, label="RMS, 16 body markers")
    ax.plot(t, 100 * np.asarray(rms_all_m), color=OPENSIM, lw=1.4, label="RMS, all 25 markers (OpenSim's)")
    ax.plot(t, 100 * np.asarray(max_m), color=BLAZE, lw=1.0, ls=":", label="largest marker error")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("marker error (cm)")
    ax.set_title("OpenSim inverse kinematics: model markers vs refined landmarks", fontsize=11)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    return fig


def opensim_figures(res: Any) -> dict[str, bytes]:
    """The OpenSim section's figures for a :class:`physiopose.opensim.OpenSimResult`."""
    from physiopose.opensim import derived_coordinates

    det = res.solved
    coords = {**res.coordinates, **derived_coordinates(res.coordinates)}
    return {
        "opensim_angles": figure_png(opensim_angles_figure(res.time_s, res.body_angles, coords, det)),
        "opensim_coordinates": figure_png(opensim_coordinates_figure(res.time_s, res.coordinates, det)),
        "marker_errors": figure_png(
            marker_error_figure(res.time_s, res.marker_rms_m, res.marker_rms_body_m, res.marker_max_m, det)
        ),
    }


OPENSIM_BEGIN = "<!-- physiopose:opensim -->"
OPENSIM_END = "<!-- /physiopose:opensim -->"


def opensim_section(info: Mapping[str, Any], figures: Mapping[str, bytes]) -> str:
    """The report's OpenSim section (HTML) from ``opensim.json``'s content and :func:`opensim_figures`."""
    sc = info.get("scaling", {})

    def cm(d: Mapping[str, Any], key: str) -> str:
        v = d.get(key)
        return "–" if v is None else f"{100 * v:.1f}"

    rb, ra, mx = (
        info.get("marker_error_rms_body_m", {}),
        info.get("marker_error_rms_m", {}),
        info.get("marker_error_max_m", {}),
    )
    height = "–" if info.get("height_m") is None else f"{info['height_m']:.2f} m"
    overview = [
        ("OpenSim", _fmt(info.get("opensim_version"))),
        ("model", _fmt(info.get("model"))),
        ("height / mass", f"{height} / {_fmt(info.get('mass_kg'))} kg ({_fmt(info.get('mass_source'))})"),
        (
            "summed fixed bones",
            f"{_fmt(sc.get('summed_fixed_bones_m'), 3)} m ({_fmt(sc.get('summed_fixed_bones_source'))})",
        ),
        ("bone ratios", _fmt(sc.get("bone_ratios_source"))),
        ("heading turned to +X", f"{_fmt(info.get('heading_deg'), 0)}° (facing: {_fmt(info.get('facing'))})"),
        ("frames solved", f"{_fmt(info.get('frames_solved'))} of {_fmt(info.get('frames'))}"),
        ("IK time", f"{_fmt(info.get('ik_ms_per_frame'), 1)} ms/frame ({_fmt(info.get('ik_s'), 1)} s)"),
        (
            "marker error RMS (mean / median / 95th pct)",
            f"body {cm(rb, 'mean')} / {cm(rb, 'median')} / {cm(rb, 'p95')} cm; "
            f"all 25 {cm(ra, 'mean')} / {cm(ra, 'median')} / {cm(ra, 'p95')} cm",
        ),
        ("largest marker error (median / worst frame)", f"{cm(mx, 'median')} / {cm(mx, 'max')} cm"),
    ]
    seg_rows = [
        [
            html.escape(k),
            _fmt(100 * v, 1),
            _fmt(100 * sc.get("achieved_m", {}).get(k, float("nan")), 1),
            _fmt(sc.get("factors", {}).get(k), 3),
        ]
        for k, v in sc.get("targets_m", {}).items()
    ]
    agree = info.get("angle_agreement", {})
    ang_rows = [
        [
            html.escape(_pretty(k)),
            html.escape(a["opensim"]),
            _fmt(a["mean_diff_deg"]),
            _fmt(a["mean_abs_diff_deg"]),
            _fmt(a["correlation"], 2),
            html.escape(str(a.get("definition", ""))),
        ]
        for k, a in agree.items()
    ]
    parts = [
        OPENSIM_BEGIN,
        "<h2>OpenSim: scaled model and inverse kinematics</h2>",
        "<p class='note'>Files in <code>opensim/</code>: open <code>model_scaled.osim</code> in the OpenSim GUI, "
        "then load <code>ik.mot</code> (File → Load Motion) and <code>markers.trc</code> (File → Load Motion, "
        "as experimental markers) to replay them.</p>",
        _table(["", ""], [[html.escape(k), v] for k, v in overview]),
        "<h3>Joint angles: OpenSim next to physiopose</h3>",
        "<p class='note'>OpenSim's coordinates (red) and physiopose's refined body angles (blue), degrees. Knee and "
        "elbow flexion are the same angle; the shoulder is compared like with like, OpenSim's arm elevation in any "
        "plane (arccos(cos arm_flex · cos arm_add)) against physiopose's humerothoracic elevation; OpenSim's hip "
        "flexion is measured against the pelvis, physiopose's against the trunk: their difference is one of "
        "definition (pelvis tilt, lumbar extension), not an error.</p>",
        _img(figures["opensim_angles"], "OpenSim joint angles") if "opensim_angles" in figures else "",
        _table(
            ["physiopose angle", "OpenSim coordinate", "mean diff (°)", "mean |diff| (°)", "r", "definitions"],
            ang_rows,
        ),
        "<h3>Other OpenSim coordinates</h3>",
        _img(figures["opensim_coordinates"], "OpenSim coordinates") if "opensim_coordinates" in figures else "",
        "<h3>Marker errors over time</h3>",
        "<p class='note'>Distance between each model marker and its refined landmark after IK. Body markers: "
        "shoulders, elbows, wrists, hips, knees, ankles, heels, toes; the face and hand markers have IK weights "
        "0.05–0.1.</p>",
        _img(figures["marker_errors"], "marker errors") if "marker_errors" in figures else "",
        "<h3>Segment scaling</h3>",
        _table(["measurement", "target (cm)", "scaled model (cm)", "scale factor"], seg_rows),
        OPENSIM_END,
    ]
    return "\n".join(parts)


def splice_opensim_section(page: str, section: str) -> str:
    """Put (or replace) the OpenSim section in a report page, before its Parameters section."""
    if OPENSIM_BEGIN in page and OPENSIM_END in page:
        a = page.index(OPENSIM_BEGIN)
        b = page.index(OPENSIM_END) + len(OPENSIM_END)
        return page[:a] + section + page[b:]
    for anchor in ("<h2>Parameters</h2>", "</body>"):
        if anchor in page:
            k = page.index(anchor)
            return page[:k] + section + "\n" + page[k:]
    return page + section


# ---------------------------------------------------------------------------------------------------------------
# HTML
# ---------------------------------------------------------------------------------------------------------------
_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1200px;
       color: #222; padding: 0 1em; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.92em; }
td, th { border: 1px solid #ddd; padding: 3px 9px; text-align: right; }
th { background: #f4f4f4; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; } .note { color: #666; font-size: 0.9em; }
pre { background: #f7f7f7; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
.trust { border: 2px solid #e0b050; background: #fffbea; padding: 0.2em 1em 0.6em; margin: 1em 0; }
.trust h2 { border: none; margin-top: 0.5em; } .trust li.warn { color: #8a4b00; font-weight: 600; }
"""


def _fmt(v: Any, digits: int = 1) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return "–" if not np.isfinite(v) else f"{v:.{digits}f}"
    return html.escape(str(v))


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'


# ---------------------------------------------------------------------------------------------------------------
# what a clinician reads first: quality, range of motion, repetitions, asymmetry, definitions (HTML and PDF)
# ---------------------------------------------------------------------------------------------------------------
def _frame_time(summary: Mapping[str, Any], frame: int) -> float | None:
    inp = summary.get("input", {})
    fps, t0 = inp.get("fps_used"), inp.get("time_s_first") or 0.0
    return None if not fps else float(t0) + frame / float(fps)


def _ranges_with_times(summary: Mapping[str, Any], ranges: Sequence[Sequence[int]], limit: int = 8) -> str:
    parts = []
    for a, b in ranges[:limit]:
        ta, tb = _frame_time(summary, a), _frame_time(summary, b)
        when = "" if ta is None or tb is None else (f" ({ta:.2f} s)" if a == b else f" ({ta:.2f}–{tb:.2f} s)")
        parts.append((f"{a}" if a == b else f"{a}–{b}") + when)
    more = len(ranges) - limit
    return ", ".join(parts) + (f" and {more} more" if more > 0 else "")


def trust_lines(summary: Mapping[str, Any]) -> tuple[str, list[str], list[str]]:
    """The "how far to trust this" box: a headline, the warnings the run printed, one line per quality flag
    (frames and times; :mod:`physiopose.quality`)."""
    q = summary.get("quality") or {}
    n, ok = q.get("frames"), q.get("frames_ok")
    if n and ok is not None:
        headline = f"{ok} of {n} frames ({100 * ok / n:.0f} %) passed every quality check."
    else:
        headline = "No per-frame quality recorded (a run of an older physiopose)."
    flags = []
    for name, f in (q.get("flags") or {}).items():
        flags.append(
            f"{f.get('meaning', name)} [{name}]: {f['frames']} frames, {_ranges_with_times(summary, f['ranges'])}"
        )
    return headline, [str(w) for w in summary.get("warnings") or []], flags


def _deg(v: Any, digits: int = 0) -> str:
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


ROM_HEADER = (
    "angle",
    "min (°)",
    "at frame (s)",
    "max (°)",
    "at frame (s)",
    "range (°)",
    "unflagged (°)",
    "repetitions",
    "peaks (°)",
)


def rom_rows(summary: Mapping[str, Any]) -> list[list[str]]:
    """Per angle: min and max with the frame and time, range, repetitions and their peaks' mean ± SD (plain text)."""
    s = summary.get("summary", {})
    roms, reps = s.get("range_of_motion") or {}, s.get("repetitions") or {}
    clean = s.get("range_of_motion_unflagged") or {}
    rows = []
    for name in ANGLE_NAMES:
        r, p, c = roms.get(name), reps.get(name) or {}, clean.get(name)
        if r is None:
            rows.append([_pretty(name), "–", "", "–", "", "–", "–", "–", "–"])
            continue
        peak = "–"
        if p.get("mean_peak_deg") is not None:
            sd = p.get("sd_peak_deg")
            peak = _deg(p["mean_peak_deg"]) + ("" if sd is None else f" ± {sd:.0f}")
        rows.append(
            [
                _pretty(name),
                _deg(r["min_deg"]),
                f"{r['min_frame']} ({r['min_time_s']:.2f})",
                _deg(r["max_deg"]),
                f"{r['max_frame']} ({r['max_time_s']:.2f})",
                _deg(r["range_deg"]),
                "–" if c is None else f"{_deg(c['range_deg'])} ({_deg(c['min_deg'])}–{_deg(c['max_deg'])})",
                str(p.get("count", "–")),
                peak,
            ]
        )
    return rows


def repetition_lines(summary: Mapping[str, Any]) -> list[str]:
    """One line per angle with repetitions: each peak's time and value."""
    reps = summary.get("summary", {}).get("repetitions") or {}
    out = []
    for name in ANGLE_NAMES:
        p = reps.get(name) or {}
        if p.get("count"):
            peaks = ", ".join(f"{t:.2f} s: {v:.0f}°" for t, v in zip(p["peak_times_s"], p["peak_deg"], strict=True))
            out.append(f"{_pretty(name)}: {peaks}")
    return out


ASYMMETRY_HEADER = ("joint", "range left (°)", "range right (°)", "left − right (°)", "symmetry index (%)")


def asymmetry_rows(summary: Mapping[str, Any]) -> list[list[str]]:
    """Per joint: both ranges, their difference and the symmetry index (:func:`physiopose.motion.asymmetry`)."""
    s = summary.get("summary", {})
    roms, asym = s.get("range_of_motion") or {}, s.get("asymmetry") or {}
    rows = []
    for joint, a in asym.items():
        lr, rr = roms.get(f"left_{joint}"), roms.get(f"right_{joint}")
        rows.append(
            [
                _pretty(joint),
                _deg(lr["range_deg"] if lr else None),
                _deg(rr["range_deg"] if rr else None),
                _deg(a.get("range_diff_deg")),
                _deg(a.get("symmetry_index_pct")),
            ]
        )
    return rows


def definition_rows() -> list[list[str]]:
    """``[joint, definition]`` for the four joints (:data:`physiopose.engine.angles.ANGLE_DEFINITIONS`)."""
    from physiopose.engine.angles import ANGLE_DEFINITIONS

    return [[_pretty(k), v] for k, v in ANGLE_DEFINITIONS.items()]


REPETITION_NOTE = (
    "Repetitions: the peaks of each angle's curve (red triangles in the plots) that rise at least the larger of "
    f"{_motion.MIN_PROMINENCE_DEG:g}° and {_motion.PROMINENCE_FRACTION:g} × the angle's range above the troughs on "
    f"both sides, at least {_motion.MIN_PERIOD_S:g} s apart. Symmetry index: |left − right| / the larger range."
)


def _trust_html(summary: Mapping[str, Any]) -> str:
    headline, warns, flags = trust_lines(summary)
    items = "".join(f"<li class='warn'>{html.escape(w)}</li>" for w in warns)
    items += "".join(f"<li>{html.escape(f)}</li>" for f in flags)
    if not items:
        items = "<li>No warning, no flagged frame.</li>"
    return (
        "<div class='trust'><h2>How far to trust this</h2>"
        f"<p><b>{html.escape(headline)}</b> Warnings the run printed and the frames flagged (shaded in the plots; "
        "angles.csv's <code>quality</code> column names each frame's flags):</p>"
        f"<ul>{items}</ul></div>"
    )


def _text_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    return _table(list(header), [[html.escape(c) for c in row] for row in rows])


def _motion_html(summary: Mapping[str, Any], figures: Mapping[str, bytes]) -> str:
    return "\n".join(
        [
            "<h2>Range of motion and repetitions</h2>",
            "<p class='note'>Refined angles, degrees; frames are 0-based rows of angles.csv. "
            + html.escape(REPETITION_NOTE)
            + "</p>",
            _text_table(ROM_HEADER, rom_rows(summary)),
            "<p class='note'>Peaks: the repetitions' peaks, mean ± SD. Unflagged: the range over the frames without a "
            "doubt flag (low visibility, joints off "
            "their lines of sight, BlazePose's outputs disagreeing, a change of person, left/right relabelled; "
            f"{_fmt(summary.get('summary', {}).get('unflagged_frames'))} frames), with its min–max.</p>",
            "<details><summary>Each repetition's peak</summary><ul>"
            + "".join(f"<li>{html.escape(ln)}</li>" for ln in repetition_lines(summary))
            + "</ul></details>",
            "<h3>Left / right</h3>",
            _text_table(ASYMMETRY_HEADER, asymmetry_rows(summary)),
            "<h3>What the angles measure</h3>",
            _img(figures["definitions"], "the body angles drawn on a stick figure") if "definitions" in figures else "",
            _text_table(("angle", "definition (left and right alike)"), definition_rows()),
        ]
    )


def report_figures(run: Any, summary: Mapping[str, Any] | None = None) -> dict[str, bytes]:
    """The report's figures as PNG bytes, keyed ``angles``, ``definitions``, ``bones``, ``ratios``, ``skeleton``
    (``summary``: the run's summary.json content, for the repetition peaks; computed when None)."""
    from physiopose import runner
    from physiopose.quality import flag_masks

    d, r = run.data, run.result
    det = d.detected
    flags = flag_masks(runner.frame_quality(run).flags)
    reps = runner.summary_figures(run)["repetitions"] if summary is None else summary["summary"]["repetitions"]
    peaks = {k: v["peak_frames"] for k, v in reps.items()}
    return {
        "angles": figure_png(angles_figure(d.time_s, run.blazepose_angles, r.angles, det, flags, peaks)),
        "definitions": figure_png(angle_definitions_figure()),
        "bones": figure_png(bones_figure(d.time_s, d.world, r.world, det)),
        "ratios": figure_png(ratios_figure(d.time_s, r.ratio_history)),
        "skeleton": figure_png(skeleton_figure(d.world, r.world, pick_frames(det, 4), d.time_s)),
    }


def render_html(summary: Mapping[str, Any], figures: Mapping[str, bytes]) -> str:
    """The report page from ``summary.json``'s content and the PNG figures."""
    s = summary.get("summary", {})
    inp = summary.get("input", {})
    cam = summary.get("camera", {})
    tim = summary.get("timings", {})
    overview = [
        ("input", _fmt(inp.get("path"))),
        ("frames", _fmt(s.get("frames"))),
        ("frames with a person", f"{s.get('frames_with_person')} ({100 * (s.get('detection_rate') or 0):.1f} %)"),
        ("duration", f"{_fmt(s.get('duration_s'), 2)} s"),
        ("frame rate used", f"{_fmt(inp.get('fps_used'), 3)} frames/s ({_fmt(inp.get('fps_source'))})"),
        ("image size", f"{_fmt(inp.get('width'))} × {_fmt(inp.get('height'))}"),
        ("model", _fmt(summary.get("model"))),
        (
            "camera",
            f"{_fmt(cam.get('source'))}: f = {_fmt(cam.get('fx'), 1)} px, "
            f"horizontal FOV {_fmt(cam.get('hfov_deg'), 1)}°",
        ),
        ("participant", _fmt(summary.get("participant"))),
        ("height", "–" if summary.get("height_m") is None else f"{summary['height_m']:.2f} m"),
        ("bone ratios", _fmt(summary.get("bone_ratios_source"))),
        ("BlazePose speed", f"{_fmt(tim.get('blazepose_fps'), 1)} frames/s"),
        ("refinement speed", f"{_fmt(tim.get('refinement_fps'), 1)} frames/s"),
        ("physiopose", _fmt(summary.get("physiopose_version"))),
    ]
    var = s.get("bone_length_variance_mm2", {})
    vb, va = var.get("blazepose", {}), var.get("refined", {})
    var_rows = []
    for k in vb:
        b, a = vb.get(k), va.get(k)
        sd_b = np.sqrt(b) if b is not None else None
        sd_a = np.sqrt(a) if a is not None else None
        var_rows.append([html.escape(_pretty(k)), _fmt(b, 0), _fmt(a, 0), _fmt(sd_b, 1), _fmt(sd_a, 1)])
    ma = s.get("mean_angles_deg", {})
    ang_rows = [
        [html.escape(_pretty(k)), _fmt(ma.get("blazepose", {}).get(k)), _fmt(ma.get("refined", {}).get(k))]
        for k in ANGLE_NAMES
    ]
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>physiopose report</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>physiopose report — {html.escape(Path(str(inp.get('path', ''))).name)}"
        + (f" — participant {html.escape(str(summary['participant']))}" if summary.get("participant") else "")
        + "</h1>",
        _trust_html(summary),
        _table(["", ""], [[html.escape(k), v] for k, v in overview]),
        _motion_html(summary, figures),
        "<h2>Body angles over time</h2>",
        "<p class='note'>Angles in degrees from BlazePose's world landmarks (grey) and after refinement (blue); "
        "red triangles: repetition peaks; shaded: several people in view (orange), frames with a quality flag "
        "(yellow), frames without a person (pink).</p>",
        _img(figures["angles"], "body angles") if "angles" in figures else "",
        _table(["mean angle (°)", "BlazePose", "refined"], ang_rows),
        "<h2>Bone lengths over time</h2>",
        "<p class='note'>Each bone's length per frame; the refined skeleton keeps the Kalman-estimated "
        "proportions, so its lengths stay nearly constant.</p>",
        _img(figures["bones"], "bone lengths") if "bones" in figures else "",
        _table(
            ["bone", "variance BlazePose (mm²)", "variance refined (mm²)", "SD BlazePose (mm)", "SD refined (mm)"],
            var_rows,
        ),
        f"<p class='note'>{html.escape(str(var.get('note', '')))}</p>",
        "<h2>Bone-ratio estimates</h2>",
        _img(figures["ratios"], "bone ratios") if "ratios" in figures else "",
        "<h2>3D view of a few frames</h2>",
        "<p class='note'>Hip-centred, metres, y up; BlazePose world landmarks (grey) and refined (blue).</p>",
        _img(figures["skeleton"], "3D skeletons") if "skeleton" in figures else "",
        "<h2>Parameters</h2><details><summary>summary.json</summary><pre>",
        html.escape(json.dumps(summary, indent=2)),
        "</pre></details></body></html>",
    ]
    return "\n".join(parts)


def write_report(path: str | Path, run: Any, summary: Mapping[str, Any]) -> Path:
    """Write the single-file ``report.html`` for a run (:class:`physiopose.runner.RunData`)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(render_html(summary, report_figures(run, summary)), encoding="utf-8")
    return p


# ---------------------------------------------------------------------------------------------------------------
# people in view (`physiopose people VIDEO -o people.html`)
# ---------------------------------------------------------------------------------------------------------------
def render_people_html(
    video: str, tracks: Sequence[Mapping[str, Any]], thumbnails: Mapping[int, bytes], together: Sequence[Any]
) -> str:
    """The page of ``physiopose people``: one row per track (``Segment.to_dict()``) with a JPEG thumbnail (a crop
    of the frame that shows the person best), id, frame range, frames seen, mean hip and mean box."""
    rows = []
    for t in tracks:
        jpg = thumbnails.get(int(t["id"]))
        thumb = (
            f'<img alt="person {t["id"]}" src="data:image/jpeg;base64,{base64.b64encode(jpg).decode("ascii")}">'
            if jpg
            else "–"
        )
        x0, y0, x1, y1 = t["mean_box"]
        hx, hy = t["mean_hip"]
        rows.append(
            [
                thumb,
                _fmt(t["id"]),
                f"{t['frames'][0]}–{t['frames'][1]}",
                _fmt(t["frames_with_person"]),
                f"{hx:.2f}, {hy:.2f}",
                f"{x0:.2f}, {y0:.2f} – {x1:.2f}, {y1:.2f}",
                f"<code>--person {t['id']}</code> or <code>--person {hx:.2f},{hy:.2f}</code>",
            ]
        )
    several = ", ".join(f"{a}–{b}" for a, b in together) or "none"
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>physiopose people</title>",
        f"<style>{_CSS} td:first-child img {{ height: 160px; }}</style></head><body>",
        f"<h1>People in view — {html.escape(Path(video).name)}</h1>",
        f"<p class='note'>{html.escape(video)}: {len(tracks)} people; several in view at once in frames "
        f"{html.escape(several)}. Frames are 0-based; positions are image fractions (x of the width, y of the "
        "height, from the top left).</p>",
        _table(
            ["thumbnail", "id", "frames", "frames seen", "mean hip x, y", "mean box x0, y0 – x1, y1", "choose"], rows
        ),
        "</body></html>",
    ]
    return "\n".join(parts)


def write_people_html(
    path: str | Path,
    video: str,
    tracks: Sequence[Mapping[str, Any]],
    thumbnails: Mapping[int, bytes],
    together: Sequence[Any],
) -> Path:
    """Write :func:`render_people_html` to ``path``."""
    p = Path(path)
    p.write_text(render_people_html(video, tracks, thumbnails, together), encoding="utf-8")
    return p


# ---------------------------------------------------------------------------------------------------------------
# printable report (`physiopose run --pdf`, `physiopose report RUN_DIR --pdf`): matplotlib's PDF backend
# ---------------------------------------------------------------------------------------------------------------
A4_IN = (8.27, 11.69)
PDF_NAME = "report.pdf"


def _table_series(table: Any) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray], list[list[str]]]:
    """angles.csv (a DataFrame or a mapping of columns) → time, BlazePose angles, refined angles, flags."""
    from physiopose.quality import parse_flags

    missing = [c for c in ("time_s", *(f"refined_{n}" for n in ANGLE_NAMES)) if c not in table]
    if missing:
        raise ValueError(f"angles.csv lacks the column {missing[0]!r} (not a physiopose angles table?)")
    t = np.asarray(table["time_s"], dtype=float)
    refined = {n: np.asarray(table[f"refined_{n}"], dtype=float) for n in ANGLE_NAMES}
    blaze = {
        n: np.asarray(table[f"blazepose_{n}"], dtype=float) if f"blazepose_{n}" in table else np.full(t.size, np.nan)
        for n in ANGLE_NAMES
    }
    det = np.isfinite(np.stack(list(refined.values()))).any(axis=0)
    flags = (
        parse_flags(list(table["quality"]))
        if "quality" in table
        else [[] if d else ["no_person"] for d in det]  # an older run: only the frames without a person
    )
    return t, blaze, refined, flags


def _height_text(h: Any) -> str:
    return "–" if h is None else f"{float(h):.2f} m"


class _PdfPage:
    """A4 text flow for the PDF's first pages: lines and tables from the top down, new page when full."""

    def __init__(self, pdf: Any, plt: Any, footer: str):
        self.pdf, self.plt, self.footer = pdf, plt, footer
        self.fig: Any = None
        self.y = 0.0
        self.pages = 0

    def _new(self) -> None:
        self.close()
        self.fig = self.plt.figure(figsize=A4_IN)
        self.pages += 1
        self.fig.text(0.5, 0.02, f"{self.footer} — page {self.pages}", ha="center", fontsize=7.5, color="#777")
        self.y = 0.95

    def need(self, h: float) -> None:
        if self.fig is None or self.y - h < 0.05:
            self._new()

    def text(self, s: str, size: float = 9.5, width: int = 110, colour: str = "#222", bold: bool = False) -> None:
        import textwrap

        lines = textwrap.wrap(s, width=width) or [""]
        h = 0.0165 * size / 9.5
        for ln in lines:
            self.need(h)
            self.fig.text(0.07, self.y, ln, fontsize=size, color=colour, weight="bold" if bold else "normal", va="top")
            self.y -= h
        self.y -= 0.004

    def table(self, header: Sequence[str], rows: Sequence[Sequence[str]], col_widths: Sequence[float]) -> None:
        row_h = 0.019
        h = row_h * (len(rows) + 1)
        self.need(h)
        ax = self.fig.add_axes((0.07, self.y - h, 0.86, h))
        ax.axis("off")
        tab = ax.table(
            cellText=[list(r) for r in rows],
            colLabels=list(header),
            colWidths=list(col_widths),
            loc="upper left",
            cellLoc="left",
            colLoc="left",
            bbox=(0, 0, 1, 1),
        )
        tab.auto_set_font_size(False)
        tab.set_fontsize(7.5)
        for (r, _), cell in tab.get_celld().items():
            cell.set_edgecolor("#bbb")
            if r == 0:
                cell.set_facecolor("#eeeeee")
        self.y -= h + 0.015

    def close(self) -> None:
        if self.fig is not None:
            self.pdf.savefig(self.fig)
            self.plt.close(self.fig)
            self.fig = None


def write_pdf(path: str | Path, summary: Mapping[str, Any], table: Any) -> Path:
    """The printable session report: participant and recording, the "how far to trust this" box, the range of
    motion and repetition table, left/right asymmetry, the angle plots with the quality bands, and the angle
    definitions with their figure. ``summary``: summary.json's content; ``table``: angles.csv (DataFrame or a
    mapping of its columns). Text is embedded as TrueType (``pdf.fonttype`` 42), so it can be searched and
    extracted."""
    plt = _plt()
    import matplotlib
    from matplotlib.backends.backend_pdf import PdfPages

    from physiopose.quality import flag_masks

    t, blaze, refined, flags = _table_series(table)
    inp, s = summary.get("input", {}), summary.get("summary", {})
    name = Path(str(inp.get("path", ""))).name
    who = summary.get("participant")
    reps = s.get("repetitions") or {}
    peaks = {k: v.get("peak_frames", []) for k, v in reps.items()}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "Title": f"physiopose report — {name}",
        "Subject": f"participant {who}" if who else "participant not given",
        "Creator": f"physiopose {summary.get('physiopose_version', '')}",
    }
    footer = f"physiopose {summary.get('physiopose_version', '')} — {name}" + (f" — participant {who}" if who else "")
    with matplotlib.rc_context({"pdf.fonttype": 42, "font.family": "DejaVu Sans"}), PdfPages(p, metadata=meta) as pdf:
        page = _PdfPage(pdf, plt, footer)
        page.text("physiopose session report", size=16, bold=True)
        page.text(f"Participant: {who if who else '(not given: --participant ID)'}", size=11, bold=True)
        page.text(
            f"Recording: {name} — {s.get('frames', '–')} frames, {_deg(s.get('duration_s'), 2)} s at "
            f"{_deg(inp.get('fps_used'), 1)} frames/s; created {summary.get('created', '–')}; "
            f"height {_height_text(summary.get('height_m'))}.",
        )
        page.text(f"Input: {inp.get('path', '–')}", size=8, colour="#555", width=130)
        page.y -= 0.01
        headline, warns, flag_lines = trust_lines(summary)
        page.text("How far to trust this", size=12, bold=True)
        page.text(headline, bold=True)
        for w in warns:
            page.text("Warning: " + w, colour="#8a4b00")
        for f in flag_lines:
            page.text("• " + f)
        if not warns and not flag_lines:
            page.text("No warning, no flagged frame.")
        page.y -= 0.01
        page.text("Range of motion and repetitions (refined angles)", size=12, bold=True)
        page.table(ROM_HEADER, rom_rows(summary), (0.2, 0.07, 0.11, 0.07, 0.11, 0.08, 0.13, 0.1, 0.13))
        page.text(
            REPETITION_NOTE + " Peaks: their mean ± SD. Unflagged: the range (min–max) over the frames without a "
            "doubt flag (low visibility, off the "
            "lines of sight, BlazePose's outputs disagreeing, a change of person, left/right relabelled).",
            size=8,
            colour="#555",
            width=125,
        )
        for ln in repetition_lines(summary):
            page.text("Peaks — " + ln, size=8, width=125)
        page.text("Left / right", size=12, bold=True)
        page.table(ASYMMETRY_HEADER, asymmetry_rows(summary), (0.22, 0.17, 0.17, 0.2, 0.2))
        page.close()

        fig = angles_figure(t, blaze, refined, np.isfinite(refined[ANGLE_NAMES[0]]), flag_masks(flags), peaks,
                            figsize=A4_IN)  # fmt: skip
        fig.text(0.5, 0.005, f"Body angles over time (degrees) — {footer} — page 2", ha="center", fontsize=7.5,
                 color="#777")  # fmt: skip
        pdf.savefig(fig)
        plt.close(fig)

        page = _PdfPage(pdf, plt, footer)
        page.pages = 2
        page.text("What the angles measure", size=12, bold=True)
        page.need(0.45)
        ax = page.fig.add_axes((0.07, page.y - 0.42, 0.86, 0.42))
        ax.axis("off")
        png = figure_png(angle_definitions_figure(), dpi=150)
        ax.imshow(plt.imread(_io.BytesIO(png), format="png"))
        page.y -= 0.45
        for joint, text in definition_rows():
            page.text(f"{joint}: {text}")
        page.text(
            "All angles are 3D, from the refined skeleton; left and right are the person's own. angles.csv has "
            "every frame's values and quality flags.",
            size=8,
            colour="#555",
        )
        page.close()
    return p


def write_run_pdf(run_dir: str | Path, overwrite: bool = False) -> Path:
    """``physiopose report RUN_DIR --pdf``: RUN_DIR/report.pdf from the run's summary.json and angles.csv, listed
    in summary.json's ``outputs.files``. An existing report.pdf is refused without ``overwrite`` (as ``run``
    refuses an existing run); the PDF is written beside it and moved into place, so a failure leaves none."""
    import os
    import tempfile

    d = Path(run_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"run folder not found: {d}")
    spath = d / "summary.json"
    try:
        summary = json.loads(spath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{d} has no summary.json: not a run folder of `physiopose run` / `refine`") from None
    except ValueError as exc:
        raise ValueError(f"{spath} is not valid JSON: {exc}") from None
    if summary.get("people", {}).get("all_people"):
        raise ValueError(f"{d} is an --all-people run: give one person's folder, e.g. {d / 'person-0'}")
    apath = d / "angles.csv"
    if not apath.is_file():
        raise FileNotFoundError(f"{d} has no angles.csv")
    out = d / PDF_NAME
    if out.exists() and not overwrite:
        raise ValueError(f"{out} already exists; give --overwrite to replace it")
    import pandas as pd

    table = pd.read_csv(apath)
    fd, tmp = tempfile.mkstemp(prefix=".report-", suffix=".pdf", dir=d)
    os.close(fd)
    try:
        write_pdf(tmp, summary, table)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    files = summary.setdefault("outputs", {}).setdefault("files", [])
    if PDF_NAME not in files:
        files.append(PDF_NAME)
        fd, tmp = tempfile.mkstemp(prefix=".summary-", suffix=".json", dir=d)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        os.replace(tmp, spath)
    return out
