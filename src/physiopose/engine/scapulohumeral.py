"""Torso segments that follow arm elevation (paper, "Torso Segment Lengths Depending on Humerothoracic Elevation").

The shoulder landmarks (glenohumeral centres) move with the clavicle and scapula as the arm is raised, so the
shoulder width, the spine (hip mid-point → shoulder mid-point) and the lateral trunk (hip → shoulder, per side)
are not rigid. Their expected ratios are the person's rest ratios ``m*`` times relative factors ``u(β)`` of
humerothoracic elevation ``β`` (radians, :func:`physiopose.engine.angles.body_angle` "…_shoulder_elevation")::

    u(β) = c3·β³ + c2·β² + c1·β + c0                 (cubic, coefficients in RHYTHM_COEFFICIENTS)
    shoulder width:   m_sw  = m*_sw  · (u_sw(β_L)  + u_sw(β_R)) / 2
    spine:            m_sp  = m*_sp  · (u_sp(β_L)  + u_sp(β_R)) / 2    (average of both arms' adjustments)
    lateral trunk:    m_lt,s = m*_lt · u_lt(β_s)   for side s ∈ {L, R}

**Where the coefficients come from.** The paper does not publish its polynomials. Ours are fitted by
``scripts/derive_rhythm.py`` to a clavicle kinematic model: the glenohumeral centre rides on a clavicle of
0.085·stature that, above 20° of humerothoracic elevation, elevates 0.10° and retracts 0.16° per degree
(Ludewig et al. 2009, J Bone Joint Surg Am 91:378–389), with rest geometry from the paper's initial ratios. The
factors are 1 at rest (β ≈ 10°); at 90° the shoulder width is 7.5 % narrower and spine/lateral trunk ~3 % longer.
Replace :data:`RHYTHM_COEFFICIENTS` (one place) to use coefficients measured on your own data.
"""

from __future__ import annotations

import numba
import numpy as np

RHYTHM_COEFFICIENTS: dict[str, tuple[float, float, float, float]] = {
    # highest power first, β in radians; from scripts/derive_rhythm.py
    "shoulder_width": (+0.003189, -0.027084, -0.015877, +1.004480),
    "spine": (-0.001550, +0.008589, +0.012226, +0.997181),
    "lateral_trunk": (-0.001293, +0.007249, +0.011121, +0.997464),
}


def rhythm_factor(segment: str, beta: np.ndarray | float) -> np.ndarray:
    """Relative length factor ``u(β)`` of a torso segment for one arm's elevation ``beta`` (radians)."""
    try:
        c = RHYTHM_COEFFICIENTS[segment]
    except KeyError:
        raise ValueError(f"unknown torso segment {segment!r}; known: {', '.join(RHYTHM_COEFFICIENTS)}") from None
    return np.polyval(c, np.asarray(beta, dtype=float))


_COEFFICIENTS = np.array([RHYTHM_COEFFICIENTS[k] for k in ("shoulder_width", "spine", "lateral_trunk")])
"""(3, 4) :data:`RHYTHM_COEFFICIENTS` of shoulder width, spine and lateral trunk, for compiled code."""


@numba.njit(cache=True)
def _u(segment: int, b: float) -> float:
    c = _COEFFICIENTS[segment]
    return ((c[0] * b + c[1]) * b + c[2]) * b + c[3]  # Horner


@numba.njit(cache=True)
def torso_factors(beta_left: float, beta_right: float) -> np.ndarray:
    """Expected-ratio factors of the four torso terms of J_M for the current arm elevations (radians); compiled,
    as it runs in every frame's step (:mod:`physiopose.engine.step`).

    Returns:
        ``(4,)`` factors for (shoulder width, spine, left lateral trunk, right lateral trunk).
    """
    out = np.empty(4)
    out[0] = 0.5 * (_u(0, beta_left) + _u(0, beta_right))
    out[1] = 0.5 * (_u(1, beta_left) + _u(1, beta_right))
    out[2] = _u(2, beta_left)
    out[3] = _u(2, beta_right)
    return out
