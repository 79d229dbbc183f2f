"""A stream's frame as the session handles it, whichever way it came (a JSON message or one of a binary batch).

:func:`parse_json_frame` is the JSON protocol's hot path: orjson and the compiled checks of
:mod:`physiopose.service.framecheck` instead of the pydantic model (38 µs of validation and 26 µs of arrays from
the parsed lists per frame). It accepts exactly the frames the model accepts, and *only* decides "valid": for
anything else it returns None and the session validates the text with the model, whose error message names the
problem. So the JSON protocol's answers to bad input are unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from physiopose.service import framecheck
from physiopose.service.models import MAX_SEQ, FrameMessage, N

_FRAME_KEYS = frozenset(("type", "seq", "timestamp_s", "normalized", "world", "visibility"))
_NO_SEQ = np.full(1, -1, np.int64)
_NO_TS = np.full(1, np.nan)


@dataclass(frozen=True)
class FrameInput:
    """One frame: ``normalized`` ``(33, 2|3)``, ``world`` ``(33, 3)``, ``visibility`` ``(33,)``, all None when no
    person is in it (the attribute names of :class:`~physiopose.service.models.FrameMessage`: session records
    read either)."""

    seq: int | None
    timestamp_s: float | None
    normalized: np.ndarray | None
    world: np.ndarray | None
    visibility: np.ndarray | None

    @classmethod
    def from_model(cls, m: FrameMessage) -> FrameInput:
        if m.normalized is None:
            return cls(m.seq, m.timestamp_s, None, None, None)
        return cls(
            m.seq,
            m.timestamp_s,
            np.array([p[:2] for p in m.normalized], dtype=float),
            np.array(m.world, dtype=float),
            np.array(m.visibility, dtype=float),
        )


def _array(value: Any, shape: tuple[int, ...] | None, widths: tuple[int, ...] = ()) -> np.ndarray | None:
    """``value`` (parsed JSON lists) as a float64 array of ``shape`` (or ``(33, w)`` for w in ``widths``), or None
    if it is not a list of numbers of that shape (strings and nulls give other dtypes, ragged lists an error)."""
    if type(value) is not list:
        return None
    try:
        a = np.array(value)
    except ValueError:
        return None
    if a.dtype.kind not in "fi":
        return None
    if shape is not None and a.shape != shape:
        return None
    if widths and (a.ndim != 2 or a.shape[0] != N or a.shape[1] not in widths):
        return None
    return a.astype(np.float64, copy=False)


def parse_json_frame(text: str) -> FrameInput | None:
    """The frame of a valid JSON ``frame`` message, or None: not a frame, or not a valid one (the caller then
    validates with the model for the error message)."""
    # no frame field is a boolean, and NumPy would read a boolean among numbers as 0/1: such a text goes to the model
    if "true" in text or "false" in text:
        return None
    try:
        d = orjson.loads(text)
    except orjson.JSONDecodeError:
        return None
    if type(d) is not dict or d.get("type") != "frame" or not d.keys() <= _FRAME_KEYS:
        return None
    seq = d.get("seq")
    if seq is not None and (type(seq) is not int or not 0 <= seq <= MAX_SEQ):
        return None
    ts = d.get("timestamp_s")
    if ts is not None:
        if type(ts) not in (float, int) or not (math.isfinite(ts) and ts >= 0):
            return None
        ts = float(ts)
    raw_n, raw_w, raw_v = d.get("normalized"), d.get("world"), d.get("visibility")
    if raw_n is None and raw_w is None and raw_v is None:
        return FrameInput(seq, ts, None, None, None)
    n = _array(raw_n, None, (2, 3))
    w = _array(raw_w, (N, 3))
    v = _array(raw_v, (N,))
    if n is None or w is None or v is None:
        return None
    codes, _, _ = framecheck.check_batch(_NO_SEQ, _NO_TS, n[None], w[None], v[None])
    if codes[0] != framecheck.OK:
        return None
    return FrameInput(seq, ts, n if n.shape[1] == 2 else np.ascontiguousarray(n[:, :2]), w, v)
