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

from physiopose.angles import ANGLE_NAMES
from physiopose.skeleton import BONE_TYPES, INITIAL_RATIOS, bone_lengths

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


def angles_figure(
    time_s: np.ndarray,
    blazepose: Mapping[str, np.ndarray],
    refined: Mapping[str, np.ndarray],
    detected: np.ndarray | None = None,
) -> Any:
    """Body angles over time: 4 rows (elbow, shoulder, hip, knee) × 2 columns (left, right)."""
    plt = _plt()
    t = np.asarray(time_s, dtype=float)
    fig, axes = plt.subplots(4, 2, figsize=(12, 10), sharex=True, constrained_layout=True)
    for r, (title, left, right) in enumerate(_ANGLE_ROWS):
        for c, name in enumerate((left, right)):
            ax = axes[r, c]
            _nan_gaps(ax, t, detected)
            ax.plot(t, blazepose[name], color=BLAZE, lw=1.0, label="BlazePose (world landmarks)")
            ax.plot(t, refined[name], color=REFINED, lw=1.8, label="refined")
            ax.set_title(f"{'left' if c == 0 else 'right'} {title}", fontsize=11)
            ax.set_ylabel("degrees")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncol=2, fontsize=10, frameon=False)
    return fig


# (panel title, bone keys of physiopose.skeleton.bone_lengths)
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
        ("arm_flex_l", "arm_flex_r"),
        "elevation (any plane) vs flexion",
    ),
    (
        "hip flexion",
        ("left_hip_flexion", "right_hip_flexion"),
        ("hip_flexion_l", "hip_flexion_r"),
        "thigh vs trunk / vs pelvis",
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
    det = res.solved
    return {
        "opensim_angles": figure_png(opensim_angles_figure(res.time_s, res.body_angles, res.coordinates, det)),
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
        "elbow flexion are the same angle; OpenSim's hip flexion is measured against the pelvis (physiopose's "
        "against the trunk) and arm flexion only in the sagittal plane.</p>",
        _img(figures["opensim_angles"], "OpenSim joint angles") if "opensim_angles" in figures else "",
        _table(["physiopose angle", "OpenSim coordinate", "mean diff (°)", "mean |diff| (°)", "correlation"], ang_rows),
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


def report_figures(run: Any) -> dict[str, bytes]:
    """The report's figures as PNG bytes, keyed ``angles``, ``bones``, ``ratios``, ``skeleton``."""
    d, r = run.data, run.result
    det = d.detected
    return {
        "angles": figure_png(angles_figure(d.time_s, run.blazepose_angles, r.angles, det)),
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
        f"<h1>physiopose report — {html.escape(Path(str(inp.get('path', ''))).name)}</h1>",
        _table(["", ""], [[html.escape(k), v] for k, v in overview]),
        "<h2>Body angles over time</h2>",
        "<p class='note'>Angles in degrees from BlazePose's world landmarks (grey) and after refinement (blue); "
        "shaded: frames without a person.</p>",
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
    p.write_text(render_html(summary, report_figures(run)), encoding="utf-8")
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
