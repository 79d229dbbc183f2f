"""Paired significance tests for the evaluation (the paper's p-value tables).

* :func:`paired_wilcoxon`: two-sided Wilcoxon signed-rank test on paired per-frame errors (the errors are
  non-negative and skewed, so a rank test rather than a paired t-test), via :func:`scipy.stats.wilcoxon` with
  ``zero_method="wilcox"`` (zero differences dropped). Pairs with a NaN on either side are dropped; identical
  inputs (all differences zero) give ``p = 1``.
* :func:`holm`: Holm–Bonferroni step-down adjustment of a family of p-values (controls the family-wise error rate).
* :func:`paired_block_means`: the unit of a test can be a **block** of frames instead of a frame: the mean error
  of each method over non-overlapping blocks (e.g. 2 s) of one sequence, on the frames where both methods have a
  value, blocks with too few such frames dropped. The TotalCapture route tests on 2 s blocks; the multi-view and
  reference-file routes (100-frame clips, shorter than one block) still test on frames.

Caveat, stated in every report: consecutive video frames are not independent, so per-frame tests over-state the
evidence (the effective sample size is smaller than the number of frames); treat the p-values as descriptive.
Blocks reduce the autocorrelation but do not remove it (neighbouring blocks share slow errors, and the camera
views of one take share its motion), so block p-values are descriptive too, if less over-confident.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats

TEST_NAME = (
    "two-sided Wilcoxon signed-rank test on paired per-frame absolute errors (scipy.stats.wilcoxon, zero differences "
    "dropped)"
)
CORRECTION_NAME = "Holm–Bonferroni step-down over all tests of one table (family-wise error rate)"
INDEPENDENCE_CAVEAT = (
    "frames of a video are autocorrelated, so per-frame tests over-state the evidence; p-values are descriptive"
)
BLOCK_MIN_SHARE = 0.5
"""A block enters a test only when at least this share of its frames has a value for both methods."""


def block_test_name(block_s: float) -> str:
    return (
        f"two-sided Wilcoxon signed-rank test on paired block means: mean absolute error of each method over "
        f"non-overlapping {block_s:g} s blocks of frames within each sequence (frames where either method has "
        f"no value dropped; blocks with fewer than {BLOCK_MIN_SHARE:.0%} of their frames dropped); "
        "scipy.stats.wilcoxon, zero differences dropped"
    )


def block_caveat(block_s: float) -> str:
    return (
        f"the unit of each test is a {block_s:g} s block of frames, not a frame (frames are strongly "
        "autocorrelated); neighbouring blocks still share slow errors and the camera views of one take share "
        "its motion, so the blocks are not independent either: p-values are descriptive, if less "
        "over-confident than per-frame ones"
    )


def paired_block_means(
    a: np.ndarray, b: np.ndarray, block: int, min_frames: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Paired per-frame values of one sequence → paired block means.

    Frames ``k·block … (k+1)·block − 1`` form block ``k`` (the last block may be shorter). Frames where ``a`` or
    ``b`` is NaN are dropped from both; a block with fewer than ``min_frames`` remaining frames (default
    ``ceil(BLOCK_MIN_SHARE · block)``) is dropped.

    Returns:
        ``(a_means, b_means)``, one value per kept block, in time order.
    """
    a = np.asarray(a, dtype=float).ravel()
    b = np.asarray(b, dtype=float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired samples must have the same length, got {a.shape} and {b.shape}")
    if block < 1:
        raise ValueError(f"block must be at least 1 frame, got {block}")
    need = int(np.ceil(BLOCK_MIN_SHARE * block)) if min_frames is None else int(min_frames)
    need = max(need, 1)
    ok = np.isfinite(a) & np.isfinite(b)
    idx = np.arange(a.size) // block
    nb = int(idx[-1]) + 1 if a.size else 0
    cnt = np.bincount(idx[ok], minlength=nb)
    sa = np.bincount(idx[ok], weights=a[ok], minlength=nb)
    sb = np.bincount(idx[ok], weights=b[ok], minlength=nb)
    keep = cnt >= need
    return sa[keep] / cnt[keep], sb[keep] / cnt[keep]


def paired_wilcoxon(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Paired two-sided Wilcoxon signed-rank test of ``a`` vs ``b``.

    Returns:
        ``{"p", "statistic", "n", "median_diff", "mean_diff"}`` with differences ``a − b`` (negative: ``a`` lower);
        ``p`` is NaN with fewer than 2 usable pairs and 1.0 when every difference is zero.
    """
    a = np.asarray(a, dtype=float).ravel()
    b = np.asarray(b, dtype=float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired samples must have the same length, got {a.shape} and {b.shape}")
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    n = int(d.size)
    out = {
        "n": n,
        "median_diff": float(np.median(d)) if n else float("nan"),
        "mean_diff": float(np.mean(d)) if n else float("nan"),
    }
    if n < 2:
        return {**out, "p": float("nan"), "statistic": float("nan")}
    if np.all(d == 0):
        return {**out, "p": 1.0, "statistic": 0.0}
    res = stats.wilcoxon(d, zero_method="wilcox", alternative="two-sided")
    return {**out, "p": float(res.pvalue), "statistic": float(res.statistic)}


def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm–Bonferroni adjusted p-values (same order as the input; NaN entries are ignored and stay NaN).

    With the m finite p-values sorted ascending ``p(1) ≤ … ≤ p(m)``:
    ``p̃(i) = min(1, max_{j ≤ i} (m − j + 1)·p(j))``.
    """
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    idx = np.flatnonzero(np.isfinite(p))
    m = idx.size
    if m == 0:
        return out
    order = idx[np.argsort(p[idx], kind="stable")]
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out[order] = adj
    return out


def significance_family(tests: dict[str, dict[str, float]], alpha: float = 0.05) -> dict[str, dict[str, float]]:
    """Add Holm-adjusted ``p_holm`` and ``significant`` (at ``alpha``) to a family ``{name: test result}``."""
    names = list(tests)
    adj = holm([tests[n]["p"] for n in names])
    out = {}
    for n, pa in zip(names, adj, strict=True):
        out[n] = {**tests[n], "p_holm": float(pa), "significant": bool(np.isfinite(pa) and pa < alpha)}
    return out
