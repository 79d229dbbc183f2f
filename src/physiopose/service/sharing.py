"""What wins when several sessions of one participant store their bone ratios at once (docs/SERVICE.md, "Several
sessions of one participant").

Every participant row carries a ``version`` that each write increments. A session (a stream, or a ``POST
/v1/refine`` job) remembers a :class:`Snapshot` of what it last wrote, or read when it resumed: the row's version
then, and its own state and frame count. When it stores again:

* the row is still at that version (nobody else wrote since): its new state replaces the row exactly;
* someone else wrote since: what this session learnt since its snapshot is *added* to the row
  (:func:`merge_learnt`), never written over it. Each ratio is a scalar Kalman filter; in information form
  (precision ``i = 1/P``, ``η = i·x``) a filter's measurements add ``Δi`` and ``Δη`` to its prior, so the row gets
  ``i = i_row + i_new − i_snap`` and ``η = η_row + η_new − η_snap`` (the exact fusion of two filters sharing a prior
  when the ratios do not drift; with the engine's small random-walk noise it is the usual approximation). A bone
  the session did not measure keeps the row's estimate, with the variance the session's random walk added. The
  fixed ratios are then renormalised to sum to 1 as the engine does. Measurement counts and frame counts add the same
  way (``n_row + n_new − n_snap``).

The write is a compare-and-set on the version (``UPDATE ... WHERE version = :read``), retried on a conflict, so
it is atomic on SQLite and on PostgreSQL alike, and no session's learning or counts are lost whatever the order.
An explicit ``PUT /v1/participants/{id}`` is a plain set: it replaces the state (and leaves the counts), and
sessions still running add what they learn after it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from physiopose.engine.skeleton import BONE_TYPES

MAX_UPDATES = 2**53 - 1  # as physiopose.service.models.MAX_UPDATES: exact in JSON


@dataclass(frozen=True)
class Snapshot:
    """What one session last put in (or read from) a participant's row."""

    version: int | None
    """The row's version when it held exactly :attr:`state`; None once the row holds more than this session's
    own state (after a merge), so that the next store merges too."""
    state: dict[str, Any]
    """This session's own state then (``BoneRatioState.to_dict()``)."""
    frames_total: int
    """This session's frame count then (including the frames of the state it resumed)."""


def _arrays(d: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.array([float(d["ratios"][t]) for t in BONE_TYPES])
    v = np.array([float(d["std"][t]) for t in BONE_TYPES]) ** 2
    n = np.array([int(d.get("n_updates", {}).get(t, 0)) for t in BONE_TYPES], dtype=np.int64)
    return x, v, n


def merge_learnt(row: dict[str, Any], new: dict[str, Any], since: dict[str, Any]) -> dict[str, Any]:
    """``row`` plus what a session learnt from ``since`` to ``new`` (all three ``BoneRatioState.to_dict()``)."""
    if new == since:
        return row
    x_r, v_r, n_r = _arrays(row)
    x_n, v_n, n_n = _arrays(new)
    x_s, v_s, n_s = _arrays(since)
    gained = 1.0 / v_n - 1.0 / v_s  # information this session added (negative: its random walk forgot more)
    measured = (n_n > n_s) & (gained > 0)
    i = 1.0 / v_r + np.where(measured, gained, 0.0)
    x = np.where(measured, (x_r / v_r + x_n / v_n - x_s / v_s) / i, x_r)
    # a bone this session did not measure (or measured less than it forgot): the row's estimate, with the
    # uncertainty the session's random walk added
    var = np.where(measured, 1.0 / i, v_r + np.maximum(v_n - v_s, 0.0))
    bad = ~(np.isfinite(x) & (x > 0) & np.isfinite(var) & (var > 0))
    x[bad], var[bad] = x_r[bad], v_r[bad]
    # the engine keeps the fixed ratios (pelvis + both sides' ulna, humerus, femur, tibia) summing to 1
    k = {t: BONE_TYPES.index(t) for t in ("pelvis", "ulna", "humerus", "femur", "tibia")}
    total = x[k["pelvis"]] + 2.0 * (x[k["ulna"]] + x[k["humerus"]] + x[k["femur"]] + x[k["tibia"]])
    x, var = x / total, var / (total * total)
    n = np.clip(n_r + n_n - n_s, 0, MAX_UPDATES)
    return {
        "ratios": {t: float(v) for t, v in zip(BONE_TYPES, x, strict=True)},
        "std": {t: float(np.sqrt(v)) for t, v in zip(BONE_TYPES, var, strict=True)},
        "n_updates": {t: int(v) for t, v in zip(BONE_TYPES, n, strict=True)},
    }
