"""Markdown + PNG report of an :class:`physiopose.evaluation.core.Evaluation` (the paper's Results tables/figures).

With few sequences (the multi-view and reference-file routes) every table has a column per sequence and per
pooled group. With many (more than :data:`COMPACT_ABOVE`, e.g. TotalCapture's 30 camera-sequences) the tables
show the pooled groups (all / tuning / held-out) only, one compact table has a row per sequence, and the figures
are pooled (no figure or panel per sequence).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.angles import ANGLE_NAMES
from physiopose.evaluation.core import JOINT_LABELS, METHOD_LABELS, METHODS, Evaluation

COLORS = {
    "blazepose": "#4d4d4d",
    "butterworth": "#1f77b4",
    "one_euro": "#17becf",
    "bone_length_only": "#ff7f0e",
    "refined_reset": "#2ca02c",
    "refined_reused": "#98df8a",
    "refined_no_prior": "#8c564b",
}
_ANGLE_SHORT = {
    k: k.replace("_flexion", " flex.").replace("_elevation", " elev.").replace("left_", "L ").replace("right_", "R ")
    for k in ANGLE_NAMES
}
_ANGLE_FIG = {k: v.replace(" flex.", "\nflex.").replace(" elev.", "\nelev.") for k, v in _ANGLE_SHORT.items()}
_JOINT_SHORT = {j: j.replace("left_", "L ").replace("right_", "R ") for j in JOINT_LABELS}
COMPACT_ABOVE = 6
"""More sequences than this: pooled tables and figures, one row per sequence (see the module docstring)."""


def _compact(res: dict[str, Any]) -> bool:
    return len(res["sequences"]) > COMPACT_ABOVE


def _columns(res: dict[str, Any]) -> list[str]:
    """Columns of the per-group tables: every sequence and pooled group, or the pooled groups only (compact)."""
    views = res["sequences"]
    pooled = [g for g in _groups(res) if g not in views]
    return pooled if _compact(res) else views + pooled


def _f(v: Any, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{nd}f}"


def _p(v: Any) -> str:
    if v is None or not np.isfinite(v):
        return "–"
    return f"{v:.1e}" if v < 1e-3 else f"{v:.3f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _groups(res: dict[str, Any]) -> list[str]:
    return list(res["summary"])


def _col(res: dict[str, Any], g: str) -> str:
    if g in res["views"]:
        return f"{g} ({res['views'][g]['split']})"
    unit = "sequences" if res.get("dataset") == "totalcapture" else "views"
    return {"all": f"all {unit}", "tuning": f"tuning {unit}", "held-out": f"held-out {unit}"}.get(g, g)


# ---------------------------------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------------------------------
def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 10, "axes.titlesize": 11, "figure.dpi": 110})
    return plt


def _bars(
    ax: Any,
    cats: list[str],
    series: dict[str, list[float]],
    errs: dict[str, list[float]] | None = None,
    ylabel: str = "",
    annotate: str | None = None,
) -> None:
    n = len(series)
    width = 0.8 / n
    x = np.arange(len(cats))
    for i, (m, vals) in enumerate(series.items()):
        e = None if errs is None else errs[m]
        bars = ax.bar(
            x + (i - (n - 1) / 2) * width,
            vals,
            width,
            yerr=e,
            capsize=2,
            label=METHOD_LABELS[m],
            color=COLORS[m],
            edgecolor="white",
            linewidth=0.5,
            error_kw={"elinewidth": 0.8, "alpha": 0.7},
        )
        if annotate:
            for b, v in zip(bars, vals, strict=True):
                if np.isfinite(v):
                    ax.annotate(
                        format(v, annotate),
                        (b.get_x() + b.get_width() / 2, b.get_height()),
                        xytext=(0, 2),
                        textcoords="offset points",
                        ha="center",
                        va="bottom",
                        rotation=90,
                        fontsize=6.5,
                    )
    ax.set_xticks(x)
    ax.set_xticklabels(cats)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)


def figures(ev: Evaluation, outdir: Path) -> dict[str, str]:
    """Write the PNG figures; returns {key: file name}."""
    plt = _plt()
    res = ev.results
    views = res["sequences"]
    groups = _columns(res)
    cats = [
        _col(res, g).replace(" (", "\n(").replace(" views", "\nviews").replace(" sequences", "\nsequences")
        for g in groups
    ]
    methods = list(METHODS)

    def val(g: str, m: str, *keys: str) -> float:
        d = res["views"][g]["methods"][m] if g in res["views"] else res["summary"][g][m]
        for k in keys:
            d = d[k]
        return np.nan if d is None else float(d)

    files: dict[str, str] = {}
    # 1. MPJPE 3D / XY
    fig, axes = plt.subplots(2, 1, figsize=(11, 7.5), sharex=True)
    for ax, key, title in ((axes[0], "mpjpe_3d_mm", "MPJPE 3D"), (axes[1], "mpjpe_xy_mm", "MPJPE XY (image plane)")):
        _bars(
            ax, cats, {m: [val(g, m, key, "mean") for g in groups] for m in methods}, None, "mean (mm)", annotate=".0f"
        )
        ax.set_title(f"{title}: hip-centred, least-squares scaled, 12 joints (std in the tables)")
        ax.set_ylim(0, ax.get_ylim()[1] * 1.3)
    axes[0].legend(ncol=3, fontsize=9, loc="upper left")
    fig.tight_layout()
    files["mpjpe"] = "fig_mpjpe.png"
    fig.savefig(outdir / files["mpjpe"])
    plt.close(fig)

    # 2. angle errors per angle (all views pooled)
    fig, ax = plt.subplots(figsize=(11, 4.2))
    _bars(
        ax,
        [_ANGLE_FIG[k] for k in ANGLE_NAMES] + ["mean"],
        {
            m: [val("all", m, "angle_error_deg", k, "mean") for k in ANGLE_NAMES]
            + [val("all", m, "angle_error_deg", "mean")]
            for m in methods
        },
        None,
        "mean absolute error (°)",
        annotate=".1f",
    )
    ax.set_title(
        "Body-angle errors, all " + ("sequences" if res.get("dataset") == "totalcapture" else "views") + " pooled"
    )
    ax.legend(ncol=3, fontsize=9, loc="upper left")
    ax.set_ylim(0, ax.get_ylim()[1] * 1.3)
    fig.tight_layout()
    files["angles"] = "fig_angles.png"
    fig.savefig(outdir / files["angles"])
    plt.close(fig)

    # 3. angle error, 95th percentile and share < 12° per sequence (compact: per pooled group)
    fig, axes = plt.subplots(3, 1, figsize=(11, 10.5), sharex=True)
    per = "pooled group" if _compact(res) else "sequence"
    _bars(
        axes[0],
        cats,
        {m: [val(g, m, "angle_error_deg", "mean") for g in groups] for m in methods},
        None,
        "mean of the 8 angle errors (°)",
        annotate=".1f",
    )
    axes[0].set_title(f"Mean body-angle error per {per}")
    axes[0].set_ylim(0, axes[0].get_ylim()[1] * 1.35)
    _bars(
        axes[1],
        cats,
        {m: [val(g, m, "angle_error_p95_deg") for g in groups] for m in methods},
        None,
        "95th percentile (°)",
        annotate=".0f",
    )
    axes[1].set_title("95th percentile of the (frame, angle) errors")
    axes[1].set_ylim(0, axes[1].get_ylim()[1] * 1.35)
    _bars(
        axes[2],
        cats,
        {m: [100 * val(g, m, "share_below_12deg") for g in groups] for m in methods},
        None,
        "% of (frame, angle) errors < 12°",
        annotate=".0f",
    )
    axes[2].set_title("Share of angle errors under the 12° clinical threshold")
    axes[2].set_ylim(0, 100)
    axes[0].legend(ncol=3, fontsize=9, loc="upper left")
    fig.tight_layout()
    files["angles_per_sequence"] = "fig_angles_per_sequence.png"
    fig.savefig(outdir / files["angles_per_sequence"])
    plt.close(fig)

    # 4. bone-length variance per bone (mean over views), log scale
    bones = [b for b in res["summary"]["all"]["blazepose"]["bone_length_variance_mm2"] if b != "mean"]
    fig, ax = plt.subplots(figsize=(12, 4.5))
    floor = 1.0
    raw = {m: [val("all", m, "bone_length_variance_mm2", b) for b in bones + ["mean"]] for m in methods}
    ser = {m: [max(v, floor) for v in vals] for m, vals in raw.items()}
    _bars(
        ax,
        [b.replace("left_", "L ").replace("right_", "R ").replace("_", " ") for b in bones] + ["mean"],
        ser,
        None,
        "variance over frames (mm², log)",
    )
    n_m = len(methods)
    for i, m in enumerate(methods):  # mark bars that are (numerically) zero
        for k, v in enumerate(raw[m]):
            if v < floor:
                ax.text(
                    k + (i - (n_m - 1) / 2) * 0.8 / n_m,
                    floor * 1.15,
                    "0",
                    ha="center",
                    va="bottom",
                    fontsize=7,
                    color=COLORS[m],
                )
    ref_var = [
        np.mean([res["views"][v]["reference_bone_length_variance_mm2"][b] for v in views]) for b in bones + ["mean"]
    ]
    ax.scatter(
        np.arange(len(bones) + 1), ref_var, marker="_", s=300, color="crimson", zorder=5, label="reference's own"
    )
    ax.set_yscale("log")
    ax.set_title("Bone-length variance per bone (mean over sequences; one scale per sequence)")
    ax.legend(ncol=4, fontsize=8, loc="upper left")
    ax.tick_params(axis="x", labelsize=8, rotation=30)
    ax.set_ylim(floor, ax.get_ylim()[1] * 8)
    fig.tight_layout()
    files["bones"] = "fig_bone_variance.png"
    fig.savefig(outdir / files["bones"])
    plt.close(fig)

    if _compact(res):
        files.update(_per_sequence_figure(plt, ev, outdir))
        return files

    # 5. per-frame MPJPE over time
    n = len(views)
    fig, axes = plt.subplots(n, 1, figsize=(11, 2.3 * n + 0.6), sharex=False, squeeze=False)
    for ax, v in zip(axes[:, 0], views, strict=True):
        fps = res["views"][v]["fps"]
        for m in ("blazepose", "butterworth", "bone_length_only", "refined_reset"):
            y = ev.scores[v][m].frame_3d
            ax.plot(
                np.arange(len(y)) / fps,
                y,
                color=COLORS[m],
                lw=1.4 if m == "refined_reset" else 1.0,
                label=METHOD_LABELS[m],
            )
        ax.set_ylabel("MPJPE 3D (mm)")
        ax.set_title(f"{v} ({res['views'][v]['split']}): per-frame MPJPE 3D", loc="left")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    axes[-1, 0].set_xlabel("time (s)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, ncol=4, fontsize=9, loc="upper center", frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.3 / (2.3 * n + 0.6)))
    files["timeline"] = "fig_mpjpe_time.png"
    fig.savefig(outdir / files["timeline"])
    plt.close(fig)
    return files


def _per_sequence_figure(plt: Any, ev: Evaluation, outdir: Path) -> dict[str, str]:
    """Compact mode: MPJPE 3D and mean angle error of BlazePose and the refinement, one bar pair per sequence."""
    res = ev.results
    views = res["sequences"]
    ms = ("blazepose", "refined_reset")
    fig, axes = plt.subplots(2, 1, figsize=(max(11, 0.42 * len(views) + 2), 7.5), sharex=True)
    labels = [v + (" *" if res["views"][v]["split"] == "tuning" else "") for v in views]
    for ax, keys, ylabel in (
        (axes[0], ("mpjpe_3d_mm", "mean"), "MPJPE 3D (mm)"),
        (axes[1], ("angle_error_deg", "mean"), "mean angle error (°)"),
    ):
        ser = {}
        for m in ms:
            vals = []
            for v in views:
                d = res["views"][v]["methods"][m]
                for k in keys:
                    d = d[k]
                vals.append(np.nan if d is None else float(d))
            ser[m] = vals
        _bars(ax, labels, ser, None, ylabel)
        ax.set_ylim(bottom=0)
    axes[0].set_title("Per sequence (* = tuning take)")
    axes[0].legend(ncol=2, fontsize=9, loc="upper left")
    axes[1].tick_params(axis="x", labelsize=7, rotation=90)
    fig.tight_layout()
    name = "fig_per_sequence.png"
    fig.savefig(outdir / name)
    plt.close(fig)
    return {"per_sequence": name}


# ---------------------------------------------------------------------------------------------------------------
# markdown
# ---------------------------------------------------------------------------------------------------------------
def _pooled_tables(res: dict[str, Any], methods: list[str]) -> list[str]:
    """One table per pooled group: every method with all headline metrics."""
    L = []
    views = res["sequences"]
    for g in [g for g in _groups(res) if g not in views]:
        per = res["summary"][g]
        n_seq = sum(1 for v in views if g == "all" or res["views"][v]["split"] == g)
        L.append(f"**{_col(res, g)}** ({n_seq} sequences, {per['blazepose']['n_frames']} frames pooled)\n")
        rows = []
        for m in methods:
            d = per[m]
            rows.append(
                [
                    METHOD_LABELS[m],
                    _f(d["mpjpe_3d_mm"]["mean"]),
                    _f(d["mpjpe_xy_mm"]["mean"]),
                    _f(d["pa_mpjpe_mm"]["mean"]),
                    _f(d["angle_error_deg"]["mean"], 2),
                    _f(d["angle_error_p95_deg"]),
                    _f(100 * d["share_below_12deg"], 1) + " %",
                    str(d["spikes"]["total"]),
                    _f(d["bone_length_variance_mm2"]["mean"], 0),
                ]
            )
        L.append(
            _table(
                [
                    "method",
                    "MPJPE 3D (mm)",
                    "MPJPE XY (mm)",
                    "PA-MPJPE (mm)",
                    "mean angle (°)",
                    "p95 angle (°)",
                    "angles < 12°",
                    "spikes (frames)",
                    "bone var. (mm²)",
                ],
                rows,
            )
        )
    return L


def _before_after(a: dict[str, Any], b: dict[str, Any], key: tuple[str, ...], nd: int = 1, scale: float = 1.0) -> str:
    """``"a → b"`` of the metric at ``key`` in two methods' results (scaled, ``nd`` decimals)."""
    x: Any = a
    y: Any = b
    for k in key:
        x, y = x[k], y[k]
    fx = None if x is None else scale * x
    fy = None if y is None else scale * y
    return f"{_f(fx, nd)} → {_f(fy, nd)}"


def _per_sequence_table(res: dict[str, Any]) -> str:
    """One row per sequence: split, frames, lag, reprojection, BlazePose → Refined (reset) on the headline metrics."""
    rows = []
    for v in res["sequences"]:
        d = res["views"][v]
        ab = functools.partial(_before_after, d["methods"]["blazepose"], d["methods"]["refined_reset"])

        rows.append(
            [
                v,
                d["split"],
                f"{d['methods']['blazepose']['n_frames']} / {d['n_frames']}",
                str(d.get("lag_frames", "–")),
                _f(d.get("reprojection_px")),
                ab(("mpjpe_3d_mm", "mean")),
                ab(("mpjpe_xy_mm", "mean")),
                ab(("angle_error_deg", "mean")),
                ab(("angle_error_p95_deg",), 0),
                ab(("share_below_12deg",), 0, 100.0),
                ab(("spikes", "total"), 0),
                ab(("bone_length_variance_mm2", "mean"), 0),
            ]
        )
    return _table(
        [
            "sequence",
            "split",
            "frames scored / total",
            "lag (frames)",
            "reproj. (px)",
            "MPJPE 3D (mm)",
            "MPJPE XY (mm)",
            "mean angle (°)",
            "p95 angle (°)",
            "< 12° (%)",
            "spikes",
            "bone var. (mm²)",
        ],
        rows,
    )


@dataclass
class _Doc:
    """What every section of :func:`markdown` reads: the results, the figure files and derived choices."""

    res: dict[str, Any]
    files: dict[str, str]
    views: list[str]
    groups: list[str]
    pooled: list[str]
    compact: bool
    tc: bool
    methods: list[str]
    unit: str

    @classmethod
    def of(cls, ev: Evaluation, files: dict[str, str]) -> _Doc:
        res = ev.results
        views = res["sequences"]
        tc = res.get("dataset") == "totalcapture"
        return cls(
            res=res,
            files=files,
            views=views,
            groups=_columns(res),
            pooled=[g for g in _groups(res) if g not in views],
            compact=_compact(res),
            tc=tc,
            methods=list(METHODS),
            unit="sequences" if tc else "views",
        )

    def M(self, g: str, m: str) -> dict[str, Any]:
        """Method ``m``'s figures for a sequence or a pooled group ``g``."""
        return self.res["views"][g]["methods"][m] if g in self.res["views"] else self.res["summary"][g][m]

    def label_rows(self, cells: Any) -> list[list[str]]:
        """One row per method: its label, then ``cells(method)``."""
        return [[METHOD_LABELS[m]] + cells(m) for m in self.methods]


def _md_header(d: _Doc) -> list[str]:
    res = d.res
    L = [
        f"# Evaluation: {res['recording'] or 'recording'}\n",
        f"physiopose {res['physiopose_version']}, {res['created']}. Command: `{res['command'] or '(API)'}`\n",
    ]
    ref = res["reference"]
    L.append(f"**Reference**: {ref.get('kind', '?')}. {ref.get('note', '')}\n")
    if d.compact:
        n_t = sum(1 for v in d.views if res["views"][v]["split"] == "tuning")
        split_txt = f"{n_t} tuning and {len(d.views) - n_t} held-out {d.unit} (listed below)"
    else:
        split_txt = ", ".join(f"{v}: **{res['views'][v]['split']}**" for v in d.views)
    if d.tc:
        L.append(
            f"**Tuning discipline**: {split_txt}. {res['conventions'].get('splits', '')}; only 'held-out' "
            "sequences measure generalisation.\n"
        )
    else:
        L.append(
            f"**Tuning discipline**: {split_txt}. 'tuning' views were used to tune the engine's weights "
            "(`scripts/tune.py`); only 'held-out' views measure generalisation.\n"
        )
    L.append("Methods: " + "; ".join(f"**{METHOD_LABELS[m]}**: {t}" for m, t in METHODS.items()) + ".\n")
    L.append("Conventions: " + " ".join(f"*{k}*: {v}." for k, v in res["conventions"].items()) + "\n")
    L.append("## Summary (frames pooled per group)\n")
    L.append(
        "Mean angle = mean of the eight angles' mean absolute errors; p95 = 95th percentile of all (frame, "
        "angle) errors; spikes = frames of an angle in a 1–3-frame jump of more than 40° and back that the "
        "reference does not make (summed over angles and sequences); bone variance averaged over sequences.\n"
    )
    L.extend(_pooled_tables(res, d.methods))
    return L


def _md_sequences(d: _Doc) -> list[str]:
    res = d.res
    rejected = res.get("rejected")
    if not (d.tc or rejected):
        return []
    L = ["## Sequences\n"]
    lags = [res["views"][v].get("lag_frames") for v in d.views]
    lags = [x for x in lags if x is not None]
    if lags:
        hist = ", ".join(f"{k} frames: {lags.count(k)}" for k in sorted(set(lags)))
        L.append(
            f"**Lag** of BlazePose behind the reference, per scored camera-sequence ({hist}); every method "
            "is scored with its sequence's lag. BlazePose → Refined (reset) per sequence:\n"
        )
    L.append(_per_sequence_table(res))
    L.append(f"![per sequence]({d.files['per_sequence']})\n" if "per_sequence" in d.files else "")
    L.append("### Rejected (not scored)\n")
    if rejected:
        rows = [
            [r["name"], _f(r.get("median_reprojection_px")), str(r.get("lag_frames", "–")), r["reason"]]
            for r in rejected
        ]
        L.append(_table(["sequence", "median reprojection (px)", "lag (frames)", "reason"], rows))
    else:
        L.append("None.\n")
    excluded = res.get("excluded_frames")
    if excluded:
        how = "scored all the same (--score-off-subject)" if excluded[0]["scored"] else "not scored"
        L.append(f"### Frames off the subject ({how})\n")
        L.append(
            _table(["sequence", "frames", "reason"], [[e["name"], str(e["frames"]), e["reason"]] for e in excluded])
        )
    return L


def _md_mpjpe(d: _Doc) -> list[str]:
    L = ["## MPJPE\n", f"![MPJPE]({d.files['mpjpe']})\n"]
    for key, title in (
        ("mpjpe_3d_mm", "MPJPE 3D (mm, mean ± std)"),
        ("mpjpe_xy_mm", "MPJPE XY (mm, mean ± std)"),
        ("pa_mpjpe_mm", "PA-MPJPE (mm, mean ± std; Procrustes-aligned, the field's second convention)"),
    ):
        L.append(f"**{title}**\n")
        rows = d.label_rows(
            lambda m, key=key: [f"{_f(d.M(g, m)[key]['mean'])} ± {_f(d.M(g, m)[key]['std'])}" for g in d.groups]
        )
        L.append(_table(["method"] + [_col(d.res, g) for g in d.groups], rows))
    L.append(f"**MPJPE 3D per joint (mm, all {d.unit} pooled)**\n")
    rows = d.label_rows(lambda m: [_f(d.M("all", m)["mpjpe_3d_mm"]["per_joint"][j]) for j in JOINT_LABELS])
    L.append(_table(["method"] + [_JOINT_SHORT[j] for j in JOINT_LABELS], rows))
    if "timeline" in d.files:
        L.append(f"![MPJPE over time]({d.files['timeline']})\n")
    return L


def _md_angles(d: _Doc) -> list[str]:
    L = ["## Body-angle errors\n", f"![angles]({d.files['angles']})\n"]
    for g in d.pooled:
        L.append(
            f"**Mean absolute angle error per angle (°, {_col(d.res, g)} pooled)**; p95 and < 12° over all "
            "(frame, angle) errors of the group\n"
        )
        rows = d.label_rows(
            lambda m, g=g: (
                [_f(d.M(g, m)["angle_error_deg"][k]["mean"]) for k in ANGLE_NAMES]
                + [
                    _f(d.M(g, m)["angle_error_deg"]["mean"]),
                    _f(d.M(g, m)["angle_error_p95_deg"]),
                    _f(100 * d.M(g, m)["share_below_12deg"], 0) + " %",
                ]
            )
        )
        L.append(_table(["method"] + [_ANGLE_SHORT[k] for k in ANGLE_NAMES] + ["mean", "p95", "< 12°"], rows))
    L.append(
        f"**Spikes per angle (frames, all {d.unit})**: a run of 1–3 frames more than 40° away (same sign) from "
        "the frames on both sides, where the reference does not do the same "
        "(`physiopose.evaluation.accuracy.spike_frames`)\n"
    )
    rows = d.label_rows(
        lambda m: [str(d.M("all", m)["spikes"][k]) for k in ANGLE_NAMES] + [str(d.M("all", m)["spikes"]["total"])]
    )
    L.append(_table(["method"] + [_ANGLE_SHORT[k] for k in ANGLE_NAMES] + ["total"], rows))
    L.append(f"![angles per sequence]({d.files['angles_per_sequence']})\n")
    if d.compact:
        L.append(
            "Per-sequence, per-angle errors: `results.json` → `views.<sequence>.methods.<method>.angle_error_deg`.\n"
        )
        return L
    L.append("**Mean angle error per sequence (°) / 95th percentile (°) / share of (frame, angle) errors under 12°**\n")
    rows = d.label_rows(
        lambda m: [
            f"{_f(d.M(g, m)['angle_error_deg']['mean'])} / "
            f"{_f(d.M(g, m)['angle_error_p95_deg'])} / "
            f"{_f(100 * d.M(g, m)['share_below_12deg'], 0)} %"
            for g in d.groups
        ]
    )
    L.append(_table(["method"] + [_col(d.res, g) for g in d.groups], rows))
    for v in d.views:
        L.append(f"<details><summary>{v}: per-angle errors (°)</summary>\n")
        rows = d.label_rows(lambda m, v=v: [_f(d.M(v, m)["angle_error_deg"][k]["mean"]) for k in ANGLE_NAMES])
        L.append(_table(["method"] + [_ANGLE_SHORT[k] for k in ANGLE_NAMES], rows))
        L.append("</details>\n")
    return L


def _md_bones(d: _Doc) -> list[str]:
    L = ["## Bone-length consistency\n", f"![bone variance]({d.files['bones']})\n"]
    bones = [b for b in d.M("all", "blazepose")["bone_length_variance_mm2"] if b != "mean"]
    short = [b.replace("left_", "L ").replace("right_", "R ") for b in bones]
    L.append(f"**Bone-length variance (mm², mean over {d.unit})**; last row: the reference's own variance\n")
    rows = d.label_rows(lambda m: [_f(d.M("all", m)["bone_length_variance_mm2"][b], 0) for b in bones + ["mean"]])
    ref_var = [d.res["views"][v]["reference_bone_length_variance_mm2"] for v in d.views]
    rows.append(["reference"] + [_f(np.mean([r[b] for r in ref_var]), 0) for b in bones + ["mean"]])
    L.append(_table(["method"] + short + ["mean"], rows))
    L.append("**Bone-length bias (mm, mean length after one scale per sequence minus the reference's)**\n")
    rows = d.label_rows(lambda m: [_f(d.M("all", m)["bone_length_bias_mm"][b], 0) for b in bones])
    L.append(_table(["method"] + short, rows))
    return L


def _p_cell(c: dict[str, Any]) -> str:
    """A significance-table cell: Holm p (median difference; n), bold when significant."""
    if c["median_diff"] is None:
        return "–"
    s_ = f"{_p(c['p_holm'])} ({c['median_diff']:+.1f}; n = {c['n']})"
    return f"**{s_}**" if c["significant"] else s_


def _md_statistics(d: _Doc) -> list[str]:
    res = d.res
    st = res["statistics"]
    per = "block" if st.get("unit") == "block" else "frame"
    L = [
        "## Statistical significance\n",
        f"Test: {st['test']}. Correction: {st['correction']} (α = {st['alpha']}). "
        f"Caveat: {st['caveat']}. Primary comparison: {st['primary_comparison']}. "
        f"Cells: Holm-adjusted p (median per-{per} difference, mm or °; n = {per}s); **bold** = significant.\n",
    ]
    if d.compact:
        L.append(
            "Tables show the pooled groups; the per-sequence tests (in the same Holm families) are in "
            "`results.json` → `statistics`.\n"
        )
    for key, title, lab in (
        ("per_landmark", "per landmark (MPJPE 3D)", _JOINT_SHORT),
        ("per_angle", "per angle", _ANGLE_SHORT),
    ):
        tab = st[key]
        gs = [g for g in tab["groups"] if not d.compact or g not in res["views"]]
        names = list(tab["groups"][gs[0]])
        L.append(f"**p-values {title}, refined (reset) vs BlazePose** (Holm family of {tab['family_size']} tests)\n")
        rows = [[lab.get(n, n)] + [_p_cell(tab["groups"][g][n]) for g in gs] for n in names]
        L.append(_table([""] + [_col(res, g) for g in gs], rows))
    sm = st["summary"]
    L.append(
        f"**Summary tests over all {d.unit}** (Holm family of {sm['family_size']} tests; cells: Holm p "
        f"(median per-{per} difference))\n"
    )
    rows = []
    for comp, c in sm["groups"].items():
        a, b = comp.split(" vs ")
        rows.append(
            [f"{METHOD_LABELS[a]} vs {METHOD_LABELS[b]}"]
            + [_p_cell(c[metric]) for metric in ("mpjpe_3d", "mpjpe_xy", "angle_mean")]
        )
    L.append(_table(["comparison", "MPJPE 3D (mm)", "MPJPE XY (mm)", "mean angle (°)"], rows))
    return L


def _arrow(a: Any, b: Any, nd: int = 1, suffix: str = "") -> str:
    """``a → b`` with ``nd`` decimals (the ablation table's cells)."""
    return f"{_f(a, nd)} → {_f(b, nd)}{suffix}"


def _md_ablation(d: _Doc) -> list[str]:
    ab = d.res["ablation"]
    L = [
        "## Ablation: bone ratios reset per video vs reused\n",
        f"{ab['description']}. The first video has nothing to reuse (identical results).\n",
    ]
    rows = []
    for v, a in ab["views"].items():
        rows.append(
            [
                f"{v} ({a['split']})",
                "yes" if a["reused_from_previous_video"] else "no (first)",
                _arrow(a["mpjpe_3d_mm"]["reset"]["mean"], a["mpjpe_3d_mm"]["reused"]["mean"]),
                _arrow(a["mpjpe_xy_mm"]["reset"]["mean"], a["mpjpe_xy_mm"]["reused"]["mean"]),
                _arrow(a["angle_error_mean_deg"]["reset"], a["angle_error_mean_deg"]["reused"]),
                _arrow(100 * a["share_below_12deg"]["reset"], 100 * a["share_below_12deg"]["reused"], 0, " %"),
                _arrow(a["bone_length_variance_mean_mm2"]["reset"], a["bone_length_variance_mean_mm2"]["reused"], 0),
            ]
        )
    for g, a in ab["summary"].items():
        if g in d.res["views"]:
            continue
        rows.append(
            [_col(d.res, g), f"mean of {d.unit}"]
            + [_arrow(a["reset"][k], a["reused"][k]) for k in ("mpjpe_3d_mm", "mpjpe_xy_mm", "angle_error_mean_deg")]
            + [
                _arrow(100 * a["reset"]["share_below_12deg"], 100 * a["reused"]["share_below_12deg"], 0, " %"),
                _arrow(a["reset"]["bone_length_variance_mean_mm2"], a["reused"]["bone_length_variance_mean_mm2"], 0),
            ]
        )
    header = ["sequence", "ratios reused", "MPJPE 3D (mm)", "MPJPE XY (mm)", "mean angle (°)", "< 12°"]
    L.append(_table(header + ["bone var. (mm²)"], rows))
    return L


def _md_reference(d: _Doc) -> list[str]:
    ref = d.res["reference"]
    noise = ref.get("noise")
    L: list[str] = []
    if noise:
        L.append("## Reference noise\n")
        rows = [
            [
                v,
                _f(noise["median_reproj_px"].get(v)),
                _f(noise["median_loo_reproj_px"].get(v)),
                str(noise["swaps"][v]["upper"]),
                str(noise["swaps"][v]["lower"]),
                str(noise["outliers"][v]),
            ]
            for v in noise["median_reproj_px"]
        ]
        header = [
            "view",
            "median reprojection (px, all-view triangulation)",
            "median distance to leave-one-out reprojection (px)",
            "upper-body swaps (frames)",
            "lower-body swaps (frames)",
            "outlier observations",
        ]
        L.append(_table(header, rows))
        rows = [[b, _f(1000 * m, 0), _f(1000 * s, 1)] for b, (m, s) in noise["bones"].items()]
        L.append("**Bone lengths of the all-view triangulation (mm, mean / std over frames)**\n")
        L.append(_table(["bone", "mean", "std"], rows))
    for k in ("time_offset_s", "time_offset", "frame", "mapping", "intrinsics", "max_reprojection_px", "warning"):
        if k in ref:
            L.append(f"- reference {k}: `{ref[k]}`\n")
    if d.res.get("opensim"):
        from physiopose.evaluation.opensim_angles import markdown_table

        L.append("\n".join(markdown_table(d.res["opensim"])))
    return L


_SECTIONS = (_md_header, _md_sequences, _md_mpjpe, _md_angles, _md_bones, _md_statistics, _md_ablation, _md_reference)


def markdown(ev: Evaluation, files: dict[str, str]) -> str:
    """The report's Markdown: its sections in order (:data:`_SECTIONS`), from ``ev.results`` and the figures."""
    d = _Doc.of(ev, files)
    return "\n".join(line for section in _SECTIONS for line in section(d))


def write_report(ev: Evaluation, outdir: str | Path) -> Path:
    """Write ``OUTDIR/report.md`` and its PNG figures."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    files = figures(ev, out)
    p = out / "report.md"
    p.write_text(markdown(ev, files), encoding="utf-8")
    return p
