"""Markdown + PNG report of an :class:`physiopose.evaluation.core.Evaluation` (the paper's Results tables/figures)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from physiopose.angles import ANGLE_NAMES
from physiopose.evaluation.core import JOINT_LABELS, METHOD_LABELS, METHODS, Evaluation

COLORS = {
    "blazepose": "#4d4d4d", "butterworth": "#1f77b4", "one_euro": "#17becf",
    "bone_length_only": "#ff7f0e", "refined_reset": "#2ca02c", "refined_reused": "#98df8a",
}
_ANGLE_SHORT = {k: k.replace("_flexion", " flex.").replace("_elevation", " elev.").replace("left_", "L ")
                .replace("right_", "R ") for k in ANGLE_NAMES}
_ANGLE_FIG = {k: v.replace(" flex.", "\nflex.").replace(" elev.", "\nelev.") for k, v in _ANGLE_SHORT.items()}
_JOINT_SHORT = {j: j.replace("left_", "L ").replace("right_", "R ") for j in JOINT_LABELS}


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
    return {"all": "all views", "tuning": "tuning views", "held-out": "held-out views"}.get(g, g)


# ---------------------------------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------------------------------
def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 10, "axes.titlesize": 11, "figure.dpi": 110})
    return plt


def _bars(ax: Any, cats: list[str], series: dict[str, list[float]], errs: dict[str, list[float]] | None = None,
          ylabel: str = "", annotate: str | None = None) -> None:
    n = len(series)
    width = 0.8 / n
    x = np.arange(len(cats))
    for i, (m, vals) in enumerate(series.items()):
        e = None if errs is None else errs[m]
        bars = ax.bar(x + (i - (n - 1) / 2) * width, vals, width, yerr=e, capsize=2, label=METHOD_LABELS[m],
                      color=COLORS[m], edgecolor="white", linewidth=0.5, error_kw={"elinewidth": 0.8, "alpha": 0.7})
        if annotate:
            for b, v in zip(bars, vals):
                if np.isfinite(v):
                    ax.annotate(format(v, annotate), (b.get_x() + b.get_width() / 2, b.get_height()),
                                xytext=(0, 2), textcoords="offset points", ha="center", va="bottom",
                                rotation=90, fontsize=6.5)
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
    groups = views + [g for g in _groups(res) if g not in views]
    cats = [_col(res, g).replace(" (", "\n(").replace(" views", "\nviews") for g in groups]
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
        _bars(ax, cats, {m: [val(g, m, key, "mean") for g in groups] for m in methods}, None, "mean (mm)",
              annotate=".0f")
        ax.set_title(f"{title}: hip-centred, least-squares scaled, 12 joints (std in the tables)")
        ax.set_ylim(0, ax.get_ylim()[1] * 1.3)
    axes[0].legend(ncol=3, fontsize=9, loc="upper left")
    fig.tight_layout()
    files["mpjpe"] = "fig_mpjpe.png"
    fig.savefig(outdir / files["mpjpe"])
    plt.close(fig)

    # 2. angle errors per angle (all views pooled)
    fig, ax = plt.subplots(figsize=(11, 4.2))
    _bars(ax, [_ANGLE_FIG[k] for k in ANGLE_NAMES] + ["mean"],
          {m: [val("all", m, "angle_error_deg", k, "mean") for k in ANGLE_NAMES]
           + [val("all", m, "angle_error_deg", "mean")] for m in methods}, None, "mean absolute error (°)",
          annotate=".1f")
    ax.set_title("Body-angle errors, all views pooled")
    ax.legend(ncol=3, fontsize=9, loc="upper left")
    ax.set_ylim(0, ax.get_ylim()[1] * 1.3)
    fig.tight_layout()
    files["angles"] = "fig_angles.png"
    fig.savefig(outdir / files["angles"])
    plt.close(fig)

    # 3. angle error and share < 12° per sequence
    fig, axes = plt.subplots(2, 1, figsize=(11, 7.5), sharex=True)
    _bars(axes[0], cats, {m: [val(g, m, "angle_error_deg", "mean") for g in groups] for m in methods}, None,
          "mean of the 8 angle errors (°)", annotate=".1f")
    axes[0].set_title("Mean body-angle error per sequence")
    axes[0].set_ylim(0, axes[0].get_ylim()[1] * 1.35)
    _bars(axes[1], cats, {m: [100 * val(g, m, "share_below_12deg") for g in groups] for m in methods}, None,
          "% of (frame, angle) errors < 12°", annotate=".0f")
    axes[1].set_title("Share of angle errors under the 12° clinical threshold")
    axes[1].set_ylim(0, 100)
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
    _bars(ax, [b.replace("left_", "L ").replace("right_", "R ").replace("_", " ") for b in bones] + ["mean"], ser,
          None, "variance over frames (mm², log)")
    n_m = len(methods)
    for i, m in enumerate(methods):  # mark bars that are (numerically) zero
        for k, v in enumerate(raw[m]):
            if v < floor:
                ax.text(k + (i - (n_m - 1) / 2) * 0.8 / n_m, floor * 1.15, "0", ha="center", va="bottom",
                        fontsize=7, color=COLORS[m])
    ref_var = [np.mean([res["views"][v]["reference_bone_length_variance_mm2"][b] for v in views])
               for b in bones + ["mean"]]
    ax.scatter(np.arange(len(bones) + 1), ref_var, marker="_", s=300, color="crimson", zorder=5,
               label="reference's own")
    ax.set_yscale("log")
    ax.set_title("Bone-length variance per bone (mean over views; one scale per sequence)")
    ax.legend(ncol=4, fontsize=8, loc="upper left")
    ax.tick_params(axis="x", labelsize=8, rotation=30)
    ax.set_ylim(floor, ax.get_ylim()[1] * 8)
    fig.tight_layout()
    files["bones"] = "fig_bone_variance.png"
    fig.savefig(outdir / files["bones"])
    plt.close(fig)

    # 5. per-frame MPJPE over time
    n = len(views)
    fig, axes = plt.subplots(n, 1, figsize=(11, 2.3 * n + 0.6), sharex=False, squeeze=False)
    for ax, v in zip(axes[:, 0], views):
        fps = res["views"][v]["fps"]
        for m in ("blazepose", "butterworth", "bone_length_only", "refined_reset"):
            y = ev.scores[v][m].frame_3d
            ax.plot(np.arange(len(y)) / fps, y, color=COLORS[m], lw=1.4 if m == "refined_reset" else 1.0,
                    label=METHOD_LABELS[m])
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


# ---------------------------------------------------------------------------------------------------------------
# markdown
# ---------------------------------------------------------------------------------------------------------------
def markdown(ev: Evaluation, files: dict[str, str]) -> str:
    res = ev.results
    views = res["sequences"]
    groups = views + [g for g in _groups(res) if g not in views]
    methods = list(METHODS)

    def M(g: str, m: str) -> dict[str, Any]:
        return res["views"][g]["methods"][m] if g in res["views"] else res["summary"][g][m]

    L: list[str] = []
    L.append(f"# Evaluation: {res['recording'] or 'recording'}\n")
    L.append(f"physiopose {res['physiopose_version']}, {res['created']}. Command: `{res['command'] or '(API)'}`\n")
    ref = res["reference"]
    L.append(f"**Reference**: {ref.get('kind', '?')}. {ref.get('note', '')}\n")
    split_txt = ", ".join(f"{v}: **{res['views'][v]['split']}**" for v in views)
    L.append(f"**Tuning discipline**: {split_txt}. 'tuning' views were used to tune the engine's weights "
             "(`scripts/tune.py`); only 'held-out' views measure generalisation.\n")
    L.append("Methods: " + "; ".join(f"**{METHOD_LABELS[m]}**: {d}" for m, d in METHODS.items()) + ".\n")
    L.append("Conventions: " + " ".join(f"*{k}*: {v}." for k, v in res["conventions"].items()) + "\n")

    # MPJPE
    L.append("## MPJPE\n")
    L.append(f"![MPJPE]({files['mpjpe']})\n")
    for key, title in (("mpjpe_3d_mm", "MPJPE 3D (mm, mean ± std)"), ("mpjpe_xy_mm", "MPJPE XY (mm, mean ± std)"),
                       ("pa_mpjpe_mm", "PA-MPJPE (mm, mean ± std; Procrustes-aligned, the field's second convention)")):
        L.append(f"**{title}**\n")
        rows = [[METHOD_LABELS[m]] + [f"{_f(M(g, m)[key]['mean'])} ± {_f(M(g, m)[key]['std'])}" for g in groups]
                for m in methods]
        L.append(_table(["method"] + [_col(res, g) for g in groups], rows))
    L.append("**MPJPE 3D per joint (mm, all views pooled)**\n")
    rows = [[METHOD_LABELS[m]] + [_f(M("all", m)["mpjpe_3d_mm"]["per_joint"][j]) for j in JOINT_LABELS]
            for m in methods]
    L.append(_table(["method"] + [_JOINT_SHORT[j] for j in JOINT_LABELS], rows))
    L.append(f"![MPJPE over time]({files['timeline']})\n")

    # angles
    L.append("## Body-angle errors\n")
    L.append(f"![angles]({files['angles']})\n")
    L.append("**Mean absolute angle error per angle (°, all views pooled)**\n")
    rows = [[METHOD_LABELS[m]] + [_f(M("all", m)["angle_error_deg"][k]["mean"]) for k in ANGLE_NAMES]
            + [_f(M("all", m)["angle_error_deg"]["mean"]), _f(100 * M("all", m)["share_below_12deg"], 0) + " %"]
            for m in methods]
    L.append(_table(["method"] + [_ANGLE_SHORT[k] for k in ANGLE_NAMES] + ["mean", "< 12°"], rows))
    L.append(f"![angles per sequence]({files['angles_per_sequence']})\n")
    L.append("**Mean angle error per sequence (°) / share of (frame, angle) errors under 12°**\n")
    rows = [[METHOD_LABELS[m]] + [f"{_f(M(g, m)['angle_error_deg']['mean'])} / "
                                  f"{_f(100 * M(g, m)['share_below_12deg'], 0)} %" for g in groups] for m in methods]
    L.append(_table(["method"] + [_col(res, g) for g in groups], rows))
    for v in views:
        L.append(f"<details><summary>{v}: per-angle errors (°)</summary>\n")
        rows = [[METHOD_LABELS[m]] + [_f(M(v, m)["angle_error_deg"][k]["mean"]) for k in ANGLE_NAMES]
                for m in methods]
        L.append(_table(["method"] + [_ANGLE_SHORT[k] for k in ANGLE_NAMES], rows))
        L.append("</details>\n")

    # bones
    L.append("## Bone-length consistency\n")
    L.append(f"![bone variance]({files['bones']})\n")
    bones = [b for b in M("all", "blazepose")["bone_length_variance_mm2"] if b != "mean"]
    L.append("**Bone-length variance (mm², mean over views)**; last row: the reference's own variance\n")
    rows = [[METHOD_LABELS[m]] + [_f(M("all", m)["bone_length_variance_mm2"][b], 0) for b in bones + ["mean"]]
            for m in methods]
    rows.append(["reference"] + [_f(np.mean([res["views"][v]["reference_bone_length_variance_mm2"][b]
                                             for v in views]), 0) for b in bones + ["mean"]])
    L.append(_table(["method"] + [b.replace("left_", "L ").replace("right_", "R ") for b in bones] + ["mean"], rows))
    L.append("**Bone-length bias (mm, mean length after one scale per sequence minus the reference's)**\n")
    rows = [[METHOD_LABELS[m]] + [_f(M("all", m)["bone_length_bias_mm"][b], 0) for b in bones] for m in methods]
    L.append(_table(["method"] + [b.replace("left_", "L ").replace("right_", "R ") for b in bones], rows))

    # statistics
    st = res["statistics"]
    L.append("## Statistical significance\n")
    L.append(f"Test: {st['test']}. Correction: {st['correction']} (α = {st['alpha']}). "
             f"Caveat: {st['caveat']}. Primary comparison: {st['primary_comparison']}. "
             "Cells: Holm-adjusted p (median per-frame difference, mm or °); **bold** = significant.\n")
    for key, title, lab, unit in (("per_landmark", "per landmark (MPJPE 3D)", _JOINT_SHORT, "mm"),
                                  ("per_angle", "per angle", _ANGLE_SHORT, "°")):
        tab = st[key]
        gs = list(tab["groups"])
        names = list(tab["groups"][gs[0]])
        L.append(f"**p-values {title}, refined (reset) vs BlazePose** (Holm family of {tab['family_size']} tests)\n")
        rows = []
        for n in names:
            row = [lab.get(n, n)]
            for g in gs:
                c = tab["groups"][g][n]
                s = f"{_p(c['p_holm'])} ({c['median_diff']:+.1f})" if c["median_diff"] is not None else "–"
                row.append(f"**{s}**" if c["significant"] else s)
            rows.append(row)
        L.append(_table([""] + [_col(res, g) for g in gs], rows))
    sm = st["summary"]
    L.append(f"**Summary tests over all views** (Holm family of {sm['family_size']} tests; cells: Holm p "
             "(median per-frame difference))\n")
    rows = []
    for comp, d in sm["groups"].items():
        a, b = comp.split(" vs ")
        row = [f"{METHOD_LABELS[a]} vs {METHOD_LABELS[b]}"]
        for metric in ("mpjpe_3d", "mpjpe_xy", "angle_mean"):
            c = d[metric]
            s = f"{_p(c['p_holm'])} ({c['median_diff']:+.1f})"
            row.append(f"**{s}**" if c["significant"] else s)
        rows.append(row)
    L.append(_table(["comparison", "MPJPE 3D (mm)", "MPJPE XY (mm)", "mean angle (°)"], rows))

    # ablation
    ab = res["ablation"]
    L.append("## Ablation: bone ratios reset per video vs reused\n")
    L.append(f"{ab['description']}. The first video has nothing to reuse (identical results).\n")
    rows = []
    for v, d in ab["views"].items():
        rows.append([f"{v} ({d['split']})", "yes" if d["reused_from_previous_video"] else "no (first)",
                     f"{_f(d['mpjpe_3d_mm']['reset']['mean'])} → {_f(d['mpjpe_3d_mm']['reused']['mean'])}",
                     f"{_f(d['mpjpe_xy_mm']['reset']['mean'])} → {_f(d['mpjpe_xy_mm']['reused']['mean'])}",
                     f"{_f(d['angle_error_mean_deg']['reset'])} → {_f(d['angle_error_mean_deg']['reused'])}",
                     f"{_f(100 * d['share_below_12deg']['reset'], 0)} → "
                     f"{_f(100 * d['share_below_12deg']['reused'], 0)} %",
                     f"{_f(d['bone_length_variance_mean_mm2']['reset'], 0)} → "
                     f"{_f(d['bone_length_variance_mean_mm2']['reused'], 0)}"])
    for g, d in ab["summary"].items():
        if g in res["views"]:
            continue
        rows.append([_col(res, g), "mean of views"]
                    + [f"{_f(d['reset'][k], nd)} → {_f(d['reused'][k], nd)}" for k, nd in
                       (("mpjpe_3d_mm", 1), ("mpjpe_xy_mm", 1), ("angle_error_mean_deg", 1))]
                    + [f"{_f(100 * d['reset']['share_below_12deg'], 0)} → {_f(100 * d['reused']['share_below_12deg'], 0)} %",
                       f"{_f(d['reset']['bone_length_variance_mean_mm2'], 0)} → "
                       f"{_f(d['reused']['bone_length_variance_mean_mm2'], 0)}"])
    L.append(_table(["sequence", "ratios reused", "MPJPE 3D (mm)", "MPJPE XY (mm)", "mean angle (°)", "< 12°",
                     "bone var. (mm²)"], rows))

    # reference noise
    noise = ref.get("noise")
    if noise:
        L.append("## Reference noise\n")
        rows = [[v, _f(noise["median_reproj_px"].get(v)), _f(noise["median_loo_reproj_px"].get(v)),
                 str(noise["swaps"][v]["upper"]), str(noise["swaps"][v]["lower"]), str(noise["outliers"][v])]
                for v in noise["median_reproj_px"]]
        L.append(_table(["view", "median reprojection (px, all-view triangulation)",
                         "median distance to leave-one-out reprojection (px)", "upper-body swaps (frames)",
                         "lower-body swaps (frames)", "outlier observations"], rows))
        rows = [[b, _f(1000 * m, 0), _f(1000 * s, 1)] for b, (m, s) in noise["bones"].items()]
        L.append("**Bone lengths of the all-view triangulation (mm, mean / std over frames)**\n")
        L.append(_table(["bone", "mean", "std"], rows))
    for k in ("time_offset_s", "time_offset", "frame", "mapping", "warning"):
        if k in ref:
            L.append(f"- reference {k}: `{ref[k]}`\n")
    return "\n".join(L)


def write_report(ev: Evaluation, outdir: str | Path) -> Path:
    """Write ``OUTDIR/report.md`` and its PNG figures."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    files = figures(ev, out)
    p = out / "report.md"
    p.write_text(markdown(ev, files), encoding="utf-8")
    return p
