"""The stream's frame checks, compiled: a whole batch of frames checked in one call (no validation model per frame).

The bounds are the JSON protocol's (:mod:`physiopose.service.models`): ``|normalized| <= 10`` (every coordinate
sent), ``|world| <= 5`` metres, visibility in [0, 1], ``seq`` in 0 ... 2**53, ``timestamp_s`` finite and >= 0. A
frame either has a person (every value finite) or none (every landmark and visibility NaN, the binary format's
way of saying so). :func:`check_batch` says which, or what is wrong and where; :func:`describe` turns that into
the one-line message of the ``invalid_frame`` error. The engine's own checks (a degenerate skeleton) still run in
``Refiner.step``.
"""

from __future__ import annotations

import numba
import numpy as np

from physiopose.service.models import MAX_SEQ

OK = 0
"""The frame has a person: every value finite and within its bounds."""
ABSENT = 1
"""No person: every landmark and visibility NaN."""
PARTIAL_NAN = 2
NOT_FINITE = 3
NORMALIZED_RANGE = 4
WORLD_RANGE = 5
VISIBILITY_RANGE = 6
BAD_SEQ = 7
BAD_TIMESTAMP = 8

MAX_NORMALIZED = 10.0
MAX_WORLD = 5.0
_FIELDS = ("normalized", "world", "visibility")


@numba.njit(cache=True, nogil=True)
def _check_frame(n: np.ndarray, w: np.ndarray, v: np.ndarray, where: np.ndarray) -> int:
    """One frame's code; ``where`` gets (field 0/1/2, landmark, coordinate) of the first bad value."""
    n_nan = 0
    total = n.size + w.size + v.size
    for i in range(n.shape[0]):
        for d in range(n.shape[1]):
            if np.isnan(n[i, d]):
                n_nan += 1
        for d in range(3):
            if np.isnan(w[i, d]):
                n_nan += 1
        if np.isnan(v[i]):
            n_nan += 1
    if n_nan == total:
        return ABSENT
    for i in range(n.shape[0]):
        for d in range(n.shape[1]):
            x = n[i, d]
            if not np.isfinite(x) or abs(x) > MAX_NORMALIZED:
                where[0], where[1], where[2] = 0, i, d
                return PARTIAL_NAN if np.isnan(x) else (NOT_FINITE if not np.isfinite(x) else NORMALIZED_RANGE)
        for d in range(3):
            x = w[i, d]
            if not np.isfinite(x) or abs(x) > MAX_WORLD:
                where[0], where[1], where[2] = 1, i, d
                return PARTIAL_NAN if np.isnan(x) else (NOT_FINITE if not np.isfinite(x) else WORLD_RANGE)
        x = v[i]
        if not (0.0 <= x <= 1.0):
            where[0], where[1], where[2] = 2, i, 0
            return PARTIAL_NAN if np.isnan(x) else (NOT_FINITE if not np.isfinite(x) else VISIBILITY_RANGE)
    return OK


@numba.njit(cache=True, nogil=True)
def _check_batch(
    seq: np.ndarray,
    ts: np.ndarray,
    n: np.ndarray,
    w: np.ndarray,
    v: np.ndarray,
    max_seq: int,
    codes: np.ndarray,
    where: np.ndarray,
) -> int:
    bad = 0
    for k in range(seq.shape[0]):
        s = seq[k]
        t = ts[k]
        if s != -1 and not (0 <= s <= max_seq):
            codes[k] = BAD_SEQ
        elif not np.isnan(t) and not (np.isfinite(t) and t >= 0.0):
            codes[k] = BAD_TIMESTAMP
        else:
            codes[k] = _check_frame(n[k], w[k], v[k], where[k])
        if codes[k] > ABSENT:
            bad += 1
    return bad


def check_batch(
    seq: np.ndarray, timestamp_s: np.ndarray, normalized: np.ndarray, world: np.ndarray, visibility: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """Codes (k,) (:data:`OK`, :data:`ABSENT` or an error), where (k, 3) and the number of bad frames, for the
    arrays ``(k,)`` int64, ``(k,)`` float64, ``(k, 33, 2|3)``, ``(k, 33, 3)``, ``(k, 33)`` (float32 or float64)."""
    k = seq.shape[0]
    codes = np.empty(k, np.int64)
    where = np.zeros((k, 3), np.int64)
    bad = _check_batch(seq, timestamp_s, normalized, world, visibility, MAX_SEQ, codes, where)
    return codes, where, bad


def describe(
    code: int, where: np.ndarray, values: tuple[np.ndarray, np.ndarray, np.ndarray], seq: int, ts: float
) -> str:
    """The message of a frame's error ``code`` (``values``: that frame's normalized, world, visibility)."""
    if code == BAD_SEQ:
        return f"seq={seq} is not in 0 ... 2**53 (-1: none)"
    if code == BAD_TIMESTAMP:
        return f"timestamp_s={float(ts)!r} must be finite and >= 0 (NaN: none)"
    field, i, d = (int(x) for x in where)
    name = _FIELDS[field]
    loc = f"{name}[{i}]" if field == 2 else f"{name}[{i}][{d}]"
    x = float(values[field][i] if field == 2 else values[field][i, d])
    if code == PARTIAL_NAN:
        return (
            f"{loc} is NaN but not every value is: a frame without a person has all its landmarks and "
            "visibilities NaN, a frame with one none"
        )
    if code == NOT_FINITE:
        return f"{loc}={x!r}: values must be finite"
    bound = {NORMALIZED_RANGE: "[-10, 10]", WORLD_RANGE: "[-5, 5] m", VISIBILITY_RANGE: "[0, 1]"}[code]
    return f"{loc}={x:.6g} is outside {bound}"


def warm_up() -> None:
    """Compile (or load from numba's cache) the specialisations the stream uses: float32 and float64 batches, and
    JSON's float64 frames with 2 or 3 normalized coordinates."""
    for dt, width in ((np.float32, 2), (np.float64, 2), (np.float64, 3)):
        check_batch(
            np.zeros(1, np.int64),
            np.zeros(1),
            np.zeros((1, 33, width), dt),
            np.zeros((1, 33, 3), dt),
            np.zeros((1, 33), dt),
        )
