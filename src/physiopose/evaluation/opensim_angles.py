"""OpenSim joint angles against a reference: ``physiopose evaluate --multiview DIR --opensim``.

See :data:`NOTE` (also printed in the report): the same OpenSim step as ``physiopose opensim`` runs, per view, on
the reference, on BlazePose's world landmarks and on physiopose's refined landmarks, and each set's coordinates are
compared with the reference's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

SOURCES: tuple[str, ...] = ("blazepose", "refined_reset")
"""The estimates compared with the reference (keys of :class:`physiopose.evaluation.core.Evaluation`'s
``estimates``)."""

SOURCE_LABELS = {"reference": "multi-view reference", "blazepose": "BlazePose world", "refined_reset": "physiopose"}

NOTE = (
    "For every view, the same OpenSim step as `physiopose opensim` (Pose2Sim's model scaled to the landmarks, "
    "per-frame inverse kinematics; `physiopose.opensim`) runs on three landmark sets in that view's camera axes: "
    "the reference (the leave-one-out triangulation of the other views), BlazePose's world landmarks and "
    "physiopose's refined landmarks (ratios reset). Each set gets its own model, scaled to the medians of its own "
    "segment lengths (the same rule for all three), and its own median heading turned to +X. The table gives the "
    "mean absolute difference over the frames between each set's OpenSim coordinate and the reference's, in "
    "degrees (differences wrapped to ±180°). Left out: `pelvis_rotation` (relative to each set's own heading), "
    "the pelvis translations, and `L5_S1_Flex_Ext`, which Pose2Sim's IK setup holds near 0° (with only the two "
    "hip markers on the pelvis, pelvis tilt and lumbar extension cannot be told apart: trunk lean shows as "
    "`pelvis_tilt`). Bone meshes are not written (`opensim/<view>/<set>/`). The reference is itself BlazePose-"
    "based (see the reference noise above)."
)

COORDINATES: tuple[str, ...] = (
    "pelvis_tilt",
    "pelvis_list",
    "L5_S1_Lat_Bending",
    "L5_S1_axial_rotation",
    "hip_flexion_l",
    "hip_flexion_r",
    "hip_adduction_l",
    "hip_adduction_r",
    "hip_rotation_l",
    "hip_rotation_r",
    "knee_angle_l",
    "knee_angle_r",
    "ankle_angle_l",
    "ankle_angle_r",
    "arm_flex_l",
    "arm_flex_r",
    "arm_add_l",
    "arm_add_r",
    "arm_rot_l",
    "arm_rot_r",
    "elbow_flex_l",
    "elbow_flex_r",
)
"""The OpenSim coordinates compared (degrees)."""


def _wrapped_abs_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a − b| in degrees with the difference wrapped to [−180°, 180°) (unbounded coordinates such as arm rotation
    can differ by a full turn for the same pose)."""
    return np.abs((a - b + 180.0) % 360.0 - 180.0)


def compare_coordinates(
    reference: Mapping[str, np.ndarray], estimate: Mapping[str, np.ndarray], names: Sequence[str] = COORDINATES
) -> dict[str, float | None]:
    """Mean absolute difference (degrees) per coordinate over the frames where both are finite, and ``mean``."""
    out: dict[str, float | None] = {}
    for n in names:
        a, b = reference.get(n), estimate.get(n)
        if a is None or b is None:
            out[n] = None
            continue
        ok = np.isfinite(a) & np.isfinite(b)
        out[n] = float(_wrapped_abs_diff(b[ok], a[ok]).mean()) if ok.any() else None
    vals = [v for v in out.values() if v is not None]
    out["mean"] = float(np.mean(vals)) if vals else None
    return out


def opensim_comparison(
    views: Mapping[str, Mapping[str, np.ndarray]],
    references: Mapping[str, np.ndarray],
    time_s: Mapping[str, np.ndarray],
    outdir: str | Path,
    *,
    sources: Sequence[str] = SOURCES,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run OpenSim on each view's reference and estimates and tabulate the coordinate differences.

    Args:
        views: view → {source: (T, 33, 3) landmarks, camera axes}; references: view → (T, 33, 3);
        time_s: view → (T,) seconds; outdir: each run's files go to ``outdir/<view>/<source>/``.

    Returns:
        ``{"coordinates", "sources", "views": {view: {"mad_deg": {source: {coord: deg, "mean"}},
        "marker_error_rms_body_m": {source or "reference": m}, "ik_ms_per_frame": {...}}},
        "mean_of_views": {source: {coord: deg, "mean"}}, "note"}``.
    """
    from physiopose import opensim as pos

    out = Path(outdir)
    res: dict[str, Any] = {"coordinates": list(COORDINATES), "sources": list(sources), "views": {}, "note": NOTE}
    for view, est in views.items():
        t = np.asarray(time_s[view], dtype=float)
        runs = {}
        for src, lm in (("reference", references[view]), *((s, est[s]) for s in sources)):
            if log is not None:
                log(f"OpenSim: {view} {SOURCE_LABELS.get(src, src)}")
            folder = pos.folder_from_landmarks(lm, t, name=f"{view}-{src}")
            runs[src] = pos.opensim_on_folder(folder, out / view / src, geometry=False)
        ref = runs["reference"].coordinates
        res["views"][view] = {
            "mad_deg": {s: compare_coordinates(ref, runs[s].coordinates) for s in sources},
            "marker_error_rms_body_m": {s: r.info["marker_error_rms_body_m"]["mean"] for s, r in runs.items()},
            "ik_ms_per_frame": {s: r.ik_ms_per_frame for s, r in runs.items()},
        }
    res["mean_of_views"] = {}
    for s in sources:
        per = [res["views"][v]["mad_deg"][s] for v in res["views"]]
        res["mean_of_views"][s] = {
            c: (float(np.mean(vals)) if (vals := [p[c] for p in per if p[c] is not None]) else None)
            for c in (*COORDINATES, "mean")
        }
    return res


def markdown_table(res: Mapping[str, Any]) -> list[str]:
    """The report's section: mean of views per coordinate, then per view the mean and the marker RMS."""
    sources = res["sources"]
    lines = [
        "## OpenSim joint angles against the reference's",
        "",
        res.get("note", ""),
        "",
        "Mean absolute difference from the reference's OpenSim coordinate (degrees), mean of views:",
        "",
        "| coordinate | " + " | ".join(SOURCE_LABELS.get(s, s) for s in sources) + " |",
        "|---|" + "---|" * len(sources),
    ]
    mv = res["mean_of_views"]

    def f(v: Any) -> str:
        return "–" if v is None else f"{v:.1f}"

    for c in (*res["coordinates"], "mean"):
        cells = [f(mv[s].get(c)) for s in sources]
        name = "**mean**" if c == "mean" else f"`{c}`"
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Per view: mean over the coordinates (degrees) and marker error RMS of the body markers (cm):",
        "",
        "| view | "
        + " | ".join(f"{SOURCE_LABELS.get(s, s)} (°)" for s in sources)
        + " | marker RMS reference | "
        + " | ".join(f"marker RMS {SOURCE_LABELS.get(s, s)}" for s in sources)
        + " |",
        "|---|" + "---|" * (2 * len(sources) + 1),
    ]
    for v, d in res["views"].items():
        rms = {k: (None if x is None else 100 * x) for k, x in d["marker_error_rms_body_m"].items()}
        lines.append(
            f"| {v} | "
            + " | ".join(f(d["mad_deg"][s]["mean"]) for s in sources)
            + f" | {f(rms['reference'])} | "
            + " | ".join(f(rms[s]) for s in sources)
            + " |"
        )
    return lines + [""]
