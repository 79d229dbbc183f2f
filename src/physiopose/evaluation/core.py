"""Evaluation harness: run every method on each sequence, score it against its reference, pool, test, save.

A *sequence* is one video (a view of a multi-camera recording, or a recording with a file reference) with its
BlazePose landmarks, its camera intrinsics and a reference ``(T, 33, 3)`` in the camera frame (which shares the
axes of BlazePose's world landmarks). All metrics hip-centre both skeletons (:mod:`physiopose.evaluation.accuracy`), so
the reference may be camera-frame or hip-centred.

Methods, side by side (:data:`METHODS`): BlazePose world as-is, the causal 10 Hz Butterworth, one-euro smoothing,
bone-length-only, and the physiopose refinement with bone ratios reset at each video or reused from the previous
video of the same person (the paper's ablation; sequences are processed in the given order and the first one has
nothing to reuse, so its two refined results are identical).

Splits: :data:`TUNING_VIEWS` (multi-view recordings) and :data:`TOTALCAPTURE_TUNING_SEQUENCES` (TotalCapture
takes) name what the engine's weights are tuned on; everything else is held out (confirmation).
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.angles import ANGLE_NAMES
from physiopose.engine.camera import Camera
from physiopose.engine.config import DEFAULT_CONFIG
from physiopose.engine.skeleton import JOINTS, LANDMARK_NAMES, bone_lengths, fixed_bone_sum
from physiopose.evaluation import accuracy as metrics
from physiopose.evaluation import baselines, stats
from physiopose.io import to_jsonable

SCHEMA = "physiopose.evaluation/1"

METHODS: dict[str, str] = {
    "blazepose": "BlazePose world landmarks as they come",
    "butterworth": "BlazePose world through the causal 4th-order 10 Hz Butterworth (the paper's filter; the "
    "pipeline's without the prior)",
    "one_euro": "BlazePose world through a one-euro filter, MediaPipe's world parameters "
    "(min_cutoff 0.1 Hz, beta 40, d_cutoff 1 Hz)",
    "bone_length_only": "BlazePose world projected onto constant bone lengths (per-sequence medians, shared "
    "left/right, hips outwards), no 2D fusion",
    "refined_reset": "physiopose refinement, bone ratios reset at each video",
    "refined_reused": "physiopose refinement, bone ratios reused from the previous video of the same person",
    "refined_no_prior": "physiopose refinement without the learnt posture prior (--prior none), bone ratios reset",
}
METHOD_LABELS: dict[str, str] = {
    "blazepose": "BlazePose",
    "butterworth": "Butterworth",
    "one_euro": "One-euro",
    "bone_length_only": "Bone-length only",
    "refined_reset": "Refined (reset)",
    "refined_reused": "Refined (reused)",
    "refined_no_prior": "Refined, no prior",
}
PRIMARY = ("refined_reset", "blazepose")
JOINT_LABELS: tuple[str, ...] = tuple(LANDMARK_NAMES[i] for i in JOINTS)
SPLITS = ("tuning", "held-out")

TUNING_VIEWS: dict[str, tuple[str, ...]] = {
    "pose2sim-single": ("cam01", "cam03"),
    "pose2sim-multi": ("cam01", "cam03"),  # the man's take is pose2sim-single's, re-rendered
}
"""Views the engine's weights were tuned on (``scripts/tune.py``); every other view is held out."""

TOTALCAPTURE_TUNING_SEQUENCES: tuple[str, ...] = ("acting3", "freestyle1")
"""TotalCapture takes (every subject, every camera) the engine may be tuned on; every other take is held out
(confirmation). See :func:`physiopose.evaluation.procedures.evaluate_totalcapture`."""


@dataclass
class SequenceInput:
    """One video to evaluate.

    Attributes:
        name: e.g. ``"cam02"``; split: ``"tuning"`` or ``"held-out"``.
        normalized, world, visibility: BlazePose ``(T, 33, 3)``, ``(T, 33, 3)``, ``(T, 33)``.
        fps: frame rate; camera: intrinsics for the refinement (None: the engine's default field of view).
        reference: ``(T, 33, 3)`` metres, camera frame (or hip-centred with the same axes).
        person: sequences of the same person reuse bone ratios in order (``refined_reused``).
    """

    name: str
    split: str
    normalized: np.ndarray
    world: np.ndarray
    visibility: np.ndarray
    fps: float
    camera: Camera | None
    reference: np.ndarray
    person: str = "subject"
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class SequenceScores:
    """Per-frame errors of one method on one sequence (kept for pooling, tests and figures)."""

    joint_3d: np.ndarray  # (T, 12) mm
    joint_xy: np.ndarray  # (T, 12) mm
    pa: np.ndarray  # (T, 12) mm
    angles: dict[str, np.ndarray]  # name -> (T,) degrees
    bone_var: dict[str, float]  # bone -> mm², + "mean"
    bone_bias: dict[str, float]  # bone -> mm, mean length (one scale per sequence) minus the reference's
    spikes: dict[str, np.ndarray] = field(default_factory=dict)  # angle -> (T,) bool (metrics.spike_frames)

    @property
    def frame_3d(self) -> np.ndarray:
        return _row_mean(self.joint_3d)

    @property
    def frame_xy(self) -> np.ndarray:
        return _row_mean(self.joint_xy)

    @property
    def frame_angle(self) -> np.ndarray:
        return _row_mean(np.stack([self.angles[k] for k in ANGLE_NAMES], axis=1))


def _row_mean(x: np.ndarray) -> np.ndarray:
    """Mean of each row over its finite entries; NaN for a row with none (no warning)."""
    ok = np.isfinite(x)
    n = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(ok, x, 0.0).sum(axis=1) / n, np.nan)


@dataclass
class Evaluation:
    """Everything :func:`evaluate_sequences` computed; ``results`` is what goes to ``results.json``."""

    results: dict[str, Any]
    scores: dict[str, dict[str, SequenceScores]]  # view -> method -> scores
    estimates: dict[str, dict[str, np.ndarray]]  # view -> method -> (T, 33, 3)
    references: dict[str, np.ndarray]  # view -> (T, 33, 3)
    splits: dict[str, str]


# ---------------------------------------------------------------------------------------------------------------
# metrics of one estimate
# ---------------------------------------------------------------------------------------------------------------
def _mask_common(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NaN out frames where either skeleton lacks one of the 12 joints (so every metric uses the same frames)."""
    ok = np.all(np.isfinite(est[:, JOINTS]), axis=(1, 2)) & np.all(np.isfinite(ref[:, JOINTS]), axis=(1, 2))
    e, r = est.copy(), ref.copy()
    e[~ok] = np.nan
    r[~ok] = np.nan
    return e, r


def score_sequence(est: np.ndarray, ref: np.ndarray) -> SequenceScores:
    """Per-frame errors of an estimate against a reference (both metres, same axes)."""
    e, r = _mask_common(np.asarray(est, dtype=float), np.asarray(ref, dtype=float))
    with np.errstate(invalid="ignore"):
        var = metrics.bone_length_variance(e, reference=r)
        s = np.nanmean(fixed_bone_sum(r)) / np.nanmean(fixed_bone_sum(e))
    le, lr = bone_lengths(e * s), bone_lengths(r)
    bias = {k: float(1000 * (np.nanmean(le[k]) - np.nanmean(lr[k]))) for k in le}
    return SequenceScores(
        joint_3d=metrics.joint_errors(e, r, "3d") * 1000,
        joint_xy=metrics.joint_errors(e, r, "xy") * 1000,
        pa=metrics.pa_joint_errors(e, r) * 1000,
        angles=metrics.angle_errors(e, r),
        bone_var=var,
        bone_bias=bias,
        spikes=metrics.angle_spikes(e, r),
    )


def _stat(v: np.ndarray) -> dict[str, float]:
    v = np.asarray(v, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if not v.size:
        return {"mean": float("nan"), "std": float("nan"), "median": float("nan"), "p95": float("nan"), "n": 0}
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "n": int(v.size),
    }


def summarize(scores: Sequence[SequenceScores]) -> dict[str, Any]:
    """Metrics of one method pooled over the frames of one or more sequences.

    MPJPE/PA-MPJPE mean and std are over all (frame, joint) errors; angle errors over frames; the 95th
    percentile and the share under 12° over all (frame, angle) errors; spikes (frames,
    :func:`physiopose.evaluation.accuracy.spike_frames`) summed per angle and in total; bone-length variance is per
    sequence, so it is averaged over the sequences.
    """
    cat = lambda f: np.concatenate([f(s) for s in scores])  # noqa: E731
    j3 = cat(lambda s: s.joint_3d)
    jxy = cat(lambda s: s.joint_xy)
    pa = cat(lambda s: s.pa)
    ang = {k: cat(lambda s, k=k: s.angles[k]) for k in ANGLE_NAMES}
    out: dict[str, Any] = {
        "n_frames": int(np.isfinite(j3[:, 0]).sum()),
        "mpjpe_3d_mm": {**_stat(j3), "per_joint": {n: _stat(j3[:, i])["mean"] for i, n in enumerate(JOINT_LABELS)}},
        "mpjpe_xy_mm": {**_stat(jxy), "per_joint": {n: _stat(jxy[:, i])["mean"] for i, n in enumerate(JOINT_LABELS)}},
        "pa_mpjpe_mm": _stat(pa),
        "angle_error_deg": {k: _stat(v) for k, v in ang.items()},
    }
    out["angle_error_deg"]["mean"] = float(np.mean([out["angle_error_deg"][k]["mean"] for k in ANGLE_NAMES]))
    out["share_below_12deg"] = metrics.share_below(ang, metrics.CLINICAL_THRESHOLD_DEG)
    out["angle_error_p95_deg"] = metrics.angle_error_percentile(ang, 95.0)
    sp = {k: int(sum(int(np.sum(s.spikes[k])) for s in scores if k in s.spikes)) for k in ANGLE_NAMES}
    out["spikes"] = {**sp, "total": int(sum(sp.values()))}
    bones = list(scores[0].bone_var)
    out["bone_length_variance_mm2"] = {b: float(np.mean([s.bone_var[b] for s in scores])) for b in bones}
    out["bone_length_bias_mm"] = {b: float(np.mean([s.bone_bias[b] for s in scores])) for b in scores[0].bone_bias}
    return out


# ---------------------------------------------------------------------------------------------------------------
# methods
# ---------------------------------------------------------------------------------------------------------------
def run_methods(
    seq: SequenceInput, previous_ratios: Any = None, height_m: float | None = None, config: Any = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """All :data:`METHODS` on one sequence.

    Returns:
        ``({method: (T, 33, 3) hip-centred estimate}, info)`` where ``info`` holds the refinement results'
        ``bone_ratios`` (``"ratios_reset"``, ``"ratios_reused"``: :class:`physiopose.BoneRatioState`) and timings.
    """
    from physiopose import refine_sequence

    w = np.asarray(seq.world, dtype=float)
    out: dict[str, np.ndarray] = {}
    timing: dict[str, float] = {}

    def timed(name: str, fn: Any) -> Any:
        t0 = time.perf_counter()
        r = fn()
        timing[name] = time.perf_counter() - t0
        return r

    out["blazepose"] = timed("blazepose", lambda: baselines.blazepose_world(w))
    out["butterworth"] = timed("butterworth", lambda: baselines.butterworth(w, seq.fps))
    out["one_euro"] = timed("one_euro", lambda: baselines.one_euro(w, seq.fps))
    out["bone_length_only"] = timed("bone_length_only", lambda: baselines.bone_length_only(w))
    kw: dict[str, Any] = dict(fps=seq.fps, camera=seq.camera, height_m=height_m)
    if config is not None:
        kw["config"] = config
    res = timed("refined_reset", lambda: refine_sequence(seq.normalized, w, seq.visibility, **kw))
    out["refined_reset"] = res.world
    if previous_ratios is None:
        res2 = res
        timing["refined_reused"] = 0.0
    else:
        res2 = timed(
            "refined_reused",
            lambda: refine_sequence(seq.normalized, w, seq.visibility, bone_ratios=previous_ratios, **kw),
        )
    out["refined_reused"] = res2.world
    no_prior = (config or DEFAULT_CONFIG).with_(prior="none")
    out["refined_no_prior"] = timed(
        "refined_no_prior", lambda: refine_sequence(seq.normalized, w, seq.visibility, **{**kw, "config": no_prior})
    ).world
    info = {
        "ratios_reset": res.bone_ratios,
        "ratios_reused": res2.bone_ratios,
        "seconds": timing,
        "swapped_frames": {"upper": int(res.swapped[:, 0].sum()), "lower": int(res.swapped[:, 1].sum())},
    }
    return out, info


# ---------------------------------------------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------------------------------------------
def _p_table(pairs: dict[str, tuple[np.ndarray, np.ndarray]], alpha: float) -> dict[str, Any]:
    return stats.significance_family({k: stats.paired_wilcoxon(a, b) for k, (a, b) in pairs.items()}, alpha)


def significance(
    scores: dict[str, dict[str, SequenceScores]],
    groups: dict[str, list[str]],
    methods: Sequence[str],
    alpha: float = 0.05,
    block_frames: dict[str, int] | None = None,
    block_s: float | None = None,
) -> dict[str, Any]:
    """p-value tables (Wilcoxon signed-rank, Holm–Bonferroni within each table).

    * ``per_landmark`` / ``per_angle``: refined (reset) vs BlazePose, per joint / per angle, for every group
      (each sequence and the pooled groups); one Holm family per table.
    * ``summary``: every other method vs BlazePose and refined (reset) vs every baseline, on per-frame MPJPE 3D,
      MPJPE XY and mean angle error, over all sequences; one Holm family.

    The unit of a test is a frame, or, with ``block_frames`` (sequence → frames per block; ``block_s`` its
    duration, for the wording), a block: each sequence's paired per-frame errors are first reduced to block means
    (:func:`physiopose.evaluation.stats.paired_block_means`), then the blocks of a group's sequences are pooled.
    """
    a_m, b_m = PRIMARY

    def pair(
        views: Sequence[str], f: Callable[[SequenceScores], np.ndarray], a: str, b: str
    ) -> tuple[np.ndarray, np.ndarray]:
        xs, ys = [], []
        for v in views:
            x, y = f(scores[v][a]), f(scores[v][b])
            if block_frames is not None:
                x, y = stats.paired_block_means(x, y, block_frames[v])
            xs.append(x)
            ys.append(y)
        return np.concatenate(xs), np.concatenate(ys)

    def joint_of(i: int) -> Callable[[SequenceScores], np.ndarray]:
        return lambda s: s.joint_3d[:, i]

    def angle_of(k: str) -> Callable[[SequenceScores], np.ndarray]:
        return lambda s: s.angles[k]

    lm_pairs, an_pairs = {}, {}
    for g, views in groups.items():
        for i, j in enumerate(JOINT_LABELS):
            lm_pairs[f"{g}|{j}"] = pair(views, joint_of(i), a_m, b_m)
        for k in ANGLE_NAMES:
            an_pairs[f"{g}|{k}"] = pair(views, angle_of(k), a_m, b_m)
    lm, an = _p_table(lm_pairs, alpha), _p_table(an_pairs, alpha)

    def nest(t: dict[str, Any]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for key, v in t.items():
            g, n = key.split("|", 1)
            out.setdefault(g, {})[n] = v
        return out

    allv = [v for vs in groups.values() for v in vs]
    allv = list(dict.fromkeys(allv))
    comps = [(m, "blazepose") for m in methods if m != "blazepose"]
    comps += [("refined_reset", m) for m in methods if m not in ("blazepose", "refined_reset", "refined_reused")]
    comps += [("refined_reused", "refined_reset")]
    sm_pairs = {}
    for a, b in comps:
        for metric, f in (
            ("mpjpe_3d", lambda s: s.frame_3d),
            ("mpjpe_xy", lambda s: s.frame_xy),
            ("angle_mean", lambda s: s.frame_angle),
        ):
            sm_pairs[f"{a} vs {b}|{metric}"] = pair(allv, f, a, b)
    sm = _p_table(sm_pairs, alpha)
    blocks = block_frames is not None
    return {
        "test": stats.block_test_name(block_s or 0.0) if blocks else stats.TEST_NAME,
        "unit": "block" if blocks else "frame",
        "block_s": block_s if blocks else None,
        "correction": stats.CORRECTION_NAME,
        "alpha": alpha,
        "caveat": stats.block_caveat(block_s or 0.0) if blocks else stats.INDEPENDENCE_CAVEAT,
        "primary_comparison": f"{a_m} vs {b_m} (differences {a_m} − {b_m}: negative = refined better)",
        "per_landmark": {"family_size": len(lm), "groups": nest(lm)},
        "per_angle": {"family_size": len(an), "groups": nest(an)},
        "summary": {"family_size": len(sm), "groups": nest(sm)},
    }


# ---------------------------------------------------------------------------------------------------------------
# the whole evaluation
# ---------------------------------------------------------------------------------------------------------------
def split_of(recording: str, view: str, tuning_views: Sequence[str] | None = None) -> str:
    """``"tuning"`` if the engine was tuned on this view (:data:`TUNING_VIEWS` or ``tuning_views``), else
    ``"held-out"``."""
    tv = TUNING_VIEWS.get(recording, ()) if tuning_views is None else tuple(tuning_views)
    return "tuning" if view in tv else "held-out"


_CONVENTIONS = {
    "mpjpe": "12 joints; both skeletons hip-centred, estimate scaled per frame by the least-squares factor; "
    "mean/std over all (frame, joint) errors; XY = x, y components of the same aligned error",
    "pa_mpjpe": "per-frame similarity Procrustes (rotation, scale, translation); the field's second convention",
    "angle_error": "|theta - theta_ref| of the eight body angles; 'mean' = average of the eight angle means",
    "share_below_12deg": "share of (frame, angle) errors below the 12 degree clinical threshold",
    "angle_error_p95_deg": "95th percentile of all (frame, angle) errors, the eight angles pooled",
    "spikes": f"frames of an angle that belong to a run of 1-{metrics.SPIKE_MAX_FRAMES} frames differing by "
    f"more than {metrics.SPIKE_THRESHOLD_DEG:g} degrees, with the same sign, from both the frame "
    "before and the frame after the run, where the reference angle does not do the same "
    "(physiopose.evaluation.accuracy.spike_frames); per angle and total, summed over sequences",
    "bone_length_variance": "per bone, variance over frames after one scale per sequence matching the "
    "reference's mean summed fixed bone length",
    "bone_length_bias": "mean bone length (after that scale) minus the reference's mean bone length",
    "summary": "frames pooled over the sequences of a group; bone-length variance averaged over sequences",
    "splits": "'tuning': the engine's weights were tuned on this view (scripts/tune.py); 'held-out': not",
}
"""``results["conventions"]``: how each figure is computed (``evaluate_sequences(conventions=...)`` adds to it)."""

_UNITS = {"mpjpe": "mm", "angles": "degrees", "bone_length_variance": "mm^2", "bone_length_bias": "mm"}

_MEAN_OF_VIEWS = {
    "mpjpe_3d_mm": ("mpjpe_3d_mm", "mean"),
    "mpjpe_xy_mm": ("mpjpe_xy_mm", "mean"),
    "pa_mpjpe_mm": ("pa_mpjpe_mm", "mean"),
    "angle_error_mean_deg": ("angle_error_deg", "mean"),
    "share_below_12deg": ("share_below_12deg",),
    "angle_error_p95_deg": ("angle_error_p95_deg",),
    "spikes_total": ("spikes", "total"),
    "bone_length_variance_mean_mm2": ("bone_length_variance_mm2", "mean"),
}
"""``mean_of_views`` entries: name → path of the per-view summary figure averaged over a group's views."""


def _dig(d: Any, path: tuple[str, ...]) -> Any:
    for k in path:
        d = d[k]
    return d


def _view_record(
    seq: SequenceInput, ref: np.ndarray, info: dict[str, Any], reused: bool, scores: dict[str, SequenceScores]
) -> dict[str, Any]:
    """``results["views"][name]``: the sequence's facts, the refinement's and each method's summary."""
    _, rr = _mask_common(ref, ref)
    return {
        "split": seq.split,
        "person": seq.person,
        "n_frames": int(ref.shape[0]),
        "fps": float(seq.fps),
        "camera": None if seq.camera is None else seq.camera.to_dict(),
        "reference_bone_length_variance_mm2": metrics.bone_length_variance(rr),
        "refinement": {
            "seconds": info["seconds"],
            "swapped_frames": info["swapped_frames"],
            "bone_ratios_reset": info["ratios_reset"].to_dict(),
            "bone_ratios_reused": info["ratios_reused"].to_dict(),
            "reused_from_previous_video": reused,
        },
        **seq.info,
        "methods": {m: summarize([s]) for m, s in scores.items()},
    }


def _ablation_row(view: dict[str, Any], scores: dict[str, SequenceScores]) -> dict[str, Any]:
    """``results["ablation"]["views"][name]``: refined with reset vs reused bone ratios on one sequence."""
    a, b = view["methods"]["refined_reset"], view["methods"]["refined_reused"]
    row: dict[str, Any] = {
        "split": view["split"],
        "reused_from_previous_video": view["refinement"]["reused_from_previous_video"],
    }
    for key, path in (
        ("mpjpe_3d_mm", ("mpjpe_3d_mm",)),
        ("mpjpe_xy_mm", ("mpjpe_xy_mm",)),
        ("angle_error_mean_deg", ("angle_error_deg", "mean")),
        ("share_below_12deg", ("share_below_12deg",)),
        ("angle_error_p95_deg", ("angle_error_p95_deg",)),
    ):
        row[key] = {"reset": _dig(a, path), "reused": _dig(b, path)}
    row["bone_length_variance_mean_mm2"] = {
        "reset": scores["refined_reset"].bone_var["mean"],
        "reused": scores["refined_reused"].bone_var["mean"],
    }
    return row


def _summary_groups(names: list[str], splits: dict[str, str]) -> dict[str, list[str]]:
    """``{"all": names}`` plus one group per split that holds some but not all of the sequences."""
    groups = {"all": names}
    for sp in SPLITS:
        members = [n for n in names if splits[n] == sp]
        if members and len(members) < len(names):
            groups[sp] = members
    return groups


def _mean_of_views(
    views: dict[str, Any], summary_groups: dict[str, list[str]], methods: list[str]
) -> dict[str, dict[str, dict[str, float]]]:
    """Per group and method, the per-view summary figures of :data:`_MEAN_OF_VIEWS` averaged over the views."""
    return {
        g: {
            m: {
                key: float(np.mean([_dig(views[v]["methods"][m], path) for v in members]))
                for key, path in _MEAN_OF_VIEWS.items()
            }
            for m in methods
        }
        for g, members in summary_groups.items()
    }


def evaluate_sequences(
    sequences: Sequence[SequenceInput],
    *,
    recording: str = "",
    reference_info: dict[str, Any] | None = None,
    height_m: float | None = None,
    alpha: float = 0.05,
    command: str | None = None,
    block_s: float | None = None,
    conventions: dict[str, str] | None = None,
    extra: dict[str, Any] | None = None,
    on_sequence: Callable[[int, int, str], None] | None = None,
) -> Evaluation:
    """Run every method on every sequence (in order, for the bone-ratio reuse), score, pool and test.

    Args:
        block_s: when given, the Wilcoxon tests run on the means of non-overlapping blocks of this many seconds
            within each sequence instead of on single frames (:func:`significance`).
        conventions: entries added to (or replacing) ``results["conventions"]``.
        extra: top-level entries added to ``results`` (e.g. the TotalCapture route's ``rejected``).
        on_sequence: called as ``on_sequence(k, n, name)`` before sequence ``k`` (0-based) of ``n`` is processed.

    Returns:
        :class:`Evaluation` (``results`` is the JSON document, see ``docs/EVALUATION.md``).
    """
    import physiopose

    if not sequences:
        raise ValueError("nothing to evaluate")
    if block_s is not None and not block_s > 0:
        raise ValueError(f"block_s must be > 0, got {block_s}")
    scores: dict[str, dict[str, SequenceScores]] = {}
    estimates: dict[str, dict[str, np.ndarray]] = {}
    refs: dict[str, np.ndarray] = {}
    views: dict[str, Any] = {}
    previous: dict[str, Any] = {}
    for k_seq, seq in enumerate(sequences):
        if on_sequence is not None:
            on_sequence(k_seq, len(sequences), seq.name)
        prev = previous.get(seq.person)
        est, info = run_methods(seq, prev, height_m)
        previous[seq.person] = info["ratios_reused"]
        ref = np.asarray(seq.reference, dtype=float)
        if ref.shape != est["blazepose"].shape:
            raise ValueError(f"{seq.name}: reference {ref.shape} and landmarks {est['blazepose'].shape} differ")
        estimates[seq.name] = est
        refs[seq.name] = ref
        scores[seq.name] = {m: score_sequence(e, ref) for m, e in est.items()}
        views[seq.name] = _view_record(seq, ref, info, prev is not None, scores[seq.name])
    names = [s.name for s in sequences]
    splits = {s.name: s.split for s in sequences}
    summary_groups = _summary_groups(names, splits)
    methods = list(METHODS)
    summary = {
        g: {m: summarize([scores[v][m] for v in members]) for m in methods} for g, members in summary_groups.items()
    }
    mean_of_views = _mean_of_views(views, summary_groups, methods)
    block_frames = None if block_s is None else {s.name: max(1, int(round(block_s * s.fps))) for s in sequences}
    groups = {**{n: [n] for n in names}, **summary_groups}
    sig = significance(scores, groups, methods, alpha, block_frames, block_s)
    results = {
        "schema": SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "physiopose_version": physiopose.__version__,
        "python": platform.python_version(),
        "command": command,
        "recording": recording,
        "reference": reference_info or {},
        "units": dict(_UNITS),
        "conventions": {**_CONVENTIONS, **(conventions or {})},
        "methods": METHODS,
        "sequences": names,
        "splits": splits,
        "views": views,
        **(extra or {}),
        "summary": summary,
        "mean_of_views": mean_of_views,
        "statistics": sig,
        "ablation": {
            "description": "bone ratios reset at each video vs reused from the previous video of the same person, "
            "videos processed in the order " + " -> ".join(names),
            "views": {n: _ablation_row(views[n], scores[n]) for n in names},
            "summary": {
                g: {"reset": mean_of_views[g]["refined_reset"], "reused": mean_of_views[g]["refined_reused"]}
                for g in summary_groups
            },
        },
    }
    return Evaluation(to_jsonable(results), scores, estimates, refs, splits)


def write_results(evaluation: Evaluation, outdir: str | Path) -> Path:
    """Write ``OUTDIR/results.json``."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    p = out / "results.json"
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(evaluation.results, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(p)
    return p
