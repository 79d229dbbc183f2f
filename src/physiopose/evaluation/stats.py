"""Paired significance tests for the evaluation (the paper's p-value tables).

* :func:`paired_wilcoxon`: two-sided Wilcoxon signed-rank test on paired per-frame errors (the errors are
  non-negative and skewed, so a rank test rather than a paired t-test), via :func:`scipy.stats.wilcoxon` with
  ``zero_method="wilcox"`` (zero differences dropped). Pairs with a NaN on either side are dropped; identical
  inputs (all differences zero) give ``p = 1``.
* :func:`holm`: Holm–Bonferroni step-down adjustment of a family of p-values (controls the family-wise error rate).

Caveat, stated in every report: consecutive video frames are not independent, so per-frame tests over-state the
evidence (the effective sample size is smaller than the number of frames); treat the p-values as descriptive.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats

TEST_NAME = "two-sided Wilcoxon signed-rank test on paired per-frame absolute errors (scipy.stats.wilcoxon, zero differences dropped)"
CORRECTION_NAME = "Holm–Bonferroni step-down over all tests of one table (family-wise error rate)"
INDEPENDENCE_CAVEAT = ("frames of a video are autocorrelated, so per-frame tests over-state the evidence; "
                       "p-values are descriptive")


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
    out = {"n": n, "median_diff": float(np.median(d)) if n else float("nan"),
           "mean_diff": float(np.mean(d)) if n else float("nan")}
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
    for n, pa in zip(names, adj):
        out[n] = {**tests[n], "p_holm": float(pa), "significant": bool(np.isfinite(pa) and pa < alpha)}
    return out
