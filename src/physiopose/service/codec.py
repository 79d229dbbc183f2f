"""NumPy <-> JSON helpers of the service (NaN travels as ``null``): physiopose's one codec, :mod:`physiopose.io`'s."""

from __future__ import annotations

from physiopose.io import to_json_list, to_json_scalar

__all__ = ["to_json_list", "to_json_scalar"]
