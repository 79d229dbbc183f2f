"""NumPy <-> JSON helpers shared by the service and :mod:`physiopose.client` (NaN travels as ``null``)."""

from __future__ import annotations

from typing import Any

import numpy as np


def to_json_list(a: Any) -> Any:
    """Nested lists of floats with every non-finite value as None (strict JSON has no NaN)."""
    arr = np.asarray(a, dtype=float)
    finite = np.isfinite(arr)
    if finite.all():
        return arr.tolist()
    obj = arr.astype(object)
    obj[~finite] = None
    return obj.tolist()


def to_json_scalar(x: float) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def from_json_array(value: Any, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    """Inverse of :func:`to_json_list`: None becomes NaN; ``None`` for the whole array gives NaNs of ``shape_tail``."""
    if value is None:
        return np.full(shape_tail, np.nan)
    return np.array(value, dtype=float)
