"""What a clinician reads from an angle's time course: range of motion, repetitions, left/right asymmetry.

Pure functions over arrays (degrees, seconds; NaN where nobody is seen), used by ``summary.json``
(``summary.range_of_motion``, ``summary.repetitions``, ``summary.asymmetry``), the report and the PDF.

* :func:`range_of_motion` — minimum, maximum, range and where (frame, time) each occurs.
* :func:`repetitions` — the peaks of a repeated flexion–extension cycle (:func:`scipy.signal.find_peaks`), their
  count and mean ± SD. A peak counts when it rises at least ``max(min_prominence_deg, prominence_fraction ×
  range)`` above the troughs on both sides (its *prominence*): a fixed threshold alone counts noise on a still
  joint as repetitions, a relative one alone counts the tremor of a 3° range; with both a sine of any amplitude
  above 15° counts once per cycle. Peaks closer than ``min_period_s`` are one peak. NaN gaps split the recording:
  no peak is found across a gap, where the curve is unknown.
* :func:`asymmetry` — left minus right of the range and of the peak, and the symmetry index
  ``|L − R| / max(L, R)`` of the ranges (0 % symmetric), the figure physiotherapists compare sides with.

Every angle of :data:`physiopose.ANGLE_NAMES` grows with flexion/elevation, so a repetition's *peak* is its most
flexed (elevated) moment and its *trough* the most extended.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

MIN_PROMINENCE_DEG = 15.0
"""A repetition's peak rises at least this much above its troughs (and :data:`PROMINENCE_FRACTION` of the
range)."""
PROMINENCE_FRACTION = 0.5
"""… and at least this fraction of the angle's range over the recording."""
MIN_PERIOD_S = 0.4
"""Two peaks closer in time than this are one repetition (no joint repeats a full cycle faster)."""


def _as_arrays(time_s: Any, values: Any) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(time_s, dtype=float)
    v = np.asarray(values, dtype=float)
    if t.ndim != 1 or v.shape != t.shape:
        raise ValueError(f"time_s and values must be 1-D arrays of one length, got shapes {t.shape} and {v.shape}")
    return t, v


@dataclass(frozen=True)
class RangeOfMotion:
    """An angle's extremes over a recording (degrees; frames are 0-based rows, times from ``time_s``)."""

    min_deg: float
    max_deg: float
    range_deg: float
    mean_deg: float
    min_frame: int
    max_frame: int
    min_time_s: float
    max_time_s: float
    frames: int
    """Frames with a value (a person)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def range_of_motion(time_s: Any, values: Any) -> RangeOfMotion | None:
    """Minimum, maximum, range, mean of ``values`` and the first frame/time of each extreme; None when no frame has
    a value."""
    t, v = _as_arrays(time_s, values)
    ok = np.isfinite(v)
    if not ok.any():
        return None
    masked_lo = np.where(ok, v, np.inf)
    masked_hi = np.where(ok, v, -np.inf)
    i_min, i_max = int(np.argmin(masked_lo)), int(np.argmax(masked_hi))
    return RangeOfMotion(
        min_deg=float(v[i_min]),
        max_deg=float(v[i_max]),
        range_deg=float(v[i_max] - v[i_min]),
        mean_deg=float(v[ok].mean()),
        min_frame=i_min,
        max_frame=i_max,
        min_time_s=float(t[i_min]),
        max_time_s=float(t[i_max]),
        frames=int(ok.sum()),
    )


@dataclass(frozen=True)
class Repetitions:
    """The repetitions of one angle: one entry per peak, in time order."""

    count: int
    peak_frames: list[int]
    peak_times_s: list[float]
    peak_deg: list[float]
    prominence_deg: list[float]
    """How far each peak rises above the higher of its two troughs (scipy's prominence)."""
    trough_deg: list[float]
    """The lowest value between the previous peak (or the start) and this one: where the repetition began."""
    mean_peak_deg: float | None
    sd_peak_deg: float | None
    """Sample standard deviation (``ddof=1``) of the peaks; None with fewer than two."""
    mean_period_s: float | None
    """Mean time from one peak to the next; None with fewer than two peaks."""
    threshold_deg: float
    """The prominence a peak needed (``max(min_prominence_deg, prominence_fraction × range)``)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _runs(ok: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of each stretch of True in ``ok``."""
    edges = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def repetitions(
    time_s: Any,
    values: Any,
    *,
    min_prominence_deg: float = MIN_PROMINENCE_DEG,
    prominence_fraction: float = PROMINENCE_FRACTION,
    min_period_s: float = MIN_PERIOD_S,
) -> Repetitions:
    """The peaks of a repeated movement of one angle (see the module docstring for the rule)."""
    from scipy.signal import find_peaks

    t, v = _as_arrays(time_s, values)
    if min_prominence_deg < 0 or not 0 <= prominence_fraction <= 1 or min_period_s < 0:
        raise ValueError("min_prominence_deg and min_period_s must be >= 0, prominence_fraction in [0, 1]")
    ok = np.isfinite(v)
    rng = float(np.ptp(v[ok])) if ok.any() else 0.0
    threshold = max(min_prominence_deg, prominence_fraction * rng)
    steps = np.diff(t[np.isfinite(t)])
    dt = float(np.median(steps)) if steps.size else 0.0
    distance = max(1, int(math.floor(min_period_s / dt))) if dt > 0 else 1
    peaks: list[int] = []
    prominences: list[float] = []
    for a, b in _runs(ok):
        seg = v[a:b]
        if seg.size < 3:
            continue
        idx, props = find_peaks(seg, prominence=threshold, distance=distance)
        peaks += (idx + a).tolist()
        prominences += props["prominences"].tolist()
    troughs = []
    prev = 0
    for p in peaks:
        before = v[prev : p + 1]
        troughs.append(float(np.nanmin(before)))
        prev = p
    pv = [float(v[p]) for p in peaks]
    pt = [float(t[p]) for p in peaks]
    return Repetitions(
        count=len(peaks),
        peak_frames=[int(p) for p in peaks],
        peak_times_s=pt,
        peak_deg=pv,
        prominence_deg=[float(x) for x in prominences],
        trough_deg=troughs,
        mean_peak_deg=float(np.mean(pv)) if pv else None,
        sd_peak_deg=float(np.std(pv, ddof=1)) if len(pv) >= 2 else None,
        mean_period_s=float(np.mean(np.diff(pt))) if len(pt) >= 2 else None,
        threshold_deg=float(threshold),
    )


def asymmetry(left: RangeOfMotion | None, right: RangeOfMotion | None) -> dict[str, float | None]:
    """Left minus right (degrees) of the range and of the maximum, and the symmetry index of the ranges,
    ``100 × |L − R| / max(L, R)`` percent (0 % when both sides move alike; None when a side has no value or
    neither moves)."""
    if left is None or right is None:
        return {"range_diff_deg": None, "max_diff_deg": None, "symmetry_index_pct": None}
    bigger = max(left.range_deg, right.range_deg)
    return {
        "range_diff_deg": left.range_deg - right.range_deg,
        "max_diff_deg": left.max_deg - right.max_deg,
        "symmetry_index_pct": 100.0 * abs(left.range_deg - right.range_deg) / bigger if bigger > 0 else None,
    }


def side_pairs(names: Sequence[str]) -> list[tuple[str, str, str]]:
    """``(joint, left name, right name)`` for every ``left_X`` with a ``right_X`` in ``names``."""
    out = []
    for n in names:
        if n.startswith("left_") and "right_" + n[5:] in names:
            out.append((n[5:], n, "right_" + n[5:]))
    return out


def motion_summary(time_s: Any, angles: Mapping[str, Any]) -> dict[str, Any]:
    """``summary.json``'s ``range_of_motion`` (per angle :meth:`RangeOfMotion.to_dict`, None without a value),
    ``repetitions`` (per angle :meth:`Repetitions.to_dict`) and ``asymmetry`` (per joint, :func:`asymmetry`)."""
    roms = {k: range_of_motion(time_s, v) for k, v in angles.items()}
    return {
        "range_of_motion": {k: (r.to_dict() if r is not None else None) for k, r in roms.items()},
        "repetitions": {k: repetitions(time_s, v).to_dict() for k, v in angles.items()},
        "asymmetry": {joint: asymmetry(roms[a], roms[b]) for joint, a, b in side_pairs(list(angles))},
        "repetition_rule": (
            f"a peak rising at least max({MIN_PROMINENCE_DEG:g}°, {PROMINENCE_FRACTION:g} × the angle's range) above "
            f"the troughs on both sides, peaks at least {MIN_PERIOD_S:g} s apart; none across a gap without a person"
        ),
    }
