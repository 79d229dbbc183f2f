"""Bone-ratio estimation: a Kalman filter that learns a person's bone ratios (paper, "Bone Ratio Adjustment").

State: the eight ratios of :data:`physiopose.engine.skeleton.BONE_TYPES`, each a bone length divided by the summed
fixed bone length ``S`` (pelvis + both sides' ulna, humerus, femur, tibia), initialised from the paper's
"Initial" column. For the torso segments the state is the *rest* ratio ``m*`` (arms hanging); the expected ratio
at elevation ``β`` is ``m*·u(β)`` (:mod:`physiopose.engine.scapulohumeral`).

Measurement of one bone in one frame (from the filtered BlazePose input):

* image-plane length ``l = ‖z_b·p_b − z_a·p_a‖`` with ``p = ((u−cx)/fx, (v−cy)/fy)`` the landmark's focal-plane
  coordinates and ``z`` its depth (the previous solution's, or 1 before there is one: weak perspective);
* inclination to the image plane from the world landmarks, ``φ = atan2(|Δz_W|, ‖Δxy_W‖)``; corrected length
  ``L = l / cos φ``; bones with ``φ > 50°`` are not measured;
* confidence ``c = min(v_a, v_b)·cos φ``; measurement std ``σ = σ_m·b₀ / c``; below ``c_min`` no update;
* scale ``Ŝ = Σ_j L_j / Σ_j b_j`` over the other measured fixed bones ``j`` (the bone's own type excluded, so a
  measurement is not pulled toward its own prior); ratio ``z = L / Ŝ``, divided by ``u(β)`` for torso segments;
* ratios more than 15 % from the initial value are rejected as outliers;
* the two sides of a symmetric bone are fused: ``z = Σ c_s z_s / Σ c_s`` with confidence ``Σ c_s² / Σ c_s``.

Each ratio is then a scalar Kalman filter with a random-walk model: ``P ← P + Q``; ``K = P / (P + σ²)``;
``b ← b + K (z − b)``; ``P ← (1 − K) P``. The state is then renormalised so that the fixed ratios sum to 1 (the
leave-one-type-out scale alone would leave a common factor of all ratios unobservable).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from physiopose.engine.config import DEFAULT_CONFIG, RefinementConfig
from physiopose.engine.skeleton import (
    BONE_TYPES,
    FIXED_BONES,
    INITIAL_RATIOS,
    J_L_HIP,
    J_L_SHOULDER,
    J_R_HIP,
    J_R_SHOULDER,
    LIMB_PAIRS,
    N_JOINTS,
    N_POINTS,
    P_HIP_MID,
    P_SHOULDER_MID,
    TORSO_LIMB,
    fill_mid_points,
)

INITIAL: np.ndarray = np.array([INITIAL_RATIOS[t] for t in BONE_TYPES])
N_TYPES = len(BONE_TYPES)

# The 13 measured segments: the 9 fixed bones then the 4 torso segments, as (type index, point a, point b).
_SEGMENTS: list[tuple[int, int, int]] = [(BONE_TYPES.index(t), a, b) for t, _, a, b in FIXED_BONES]
for _name, _limbs in TORSO_LIMB.items():
    for _l in _limbs:
        _SEGMENTS.append((BONE_TYPES.index(_name), int(LIMB_PAIRS[_l, 0]), int(LIMB_PAIRS[_l, 1])))
SEGMENT_TYPE = np.array([s[0] for s in _SEGMENTS])
SEGMENT_A = np.array([s[1] for s in _SEGMENTS])
SEGMENT_B = np.array([s[2] for s in _SEGMENTS])
N_FIXED_SEGMENTS = len(FIXED_BONES)
_PELVIS = BONE_TYPES.index("pelvis")
_LIMB_TYPES = np.array([BONE_TYPES.index(t) for t in ("ulna", "humerus", "femur", "tibia")])


@dataclass
class BoneRatioState:
    """A person's bone-ratio estimate: what is stored between videos ("reused" bone ratios).

    Attributes:
        ratios: ``(8,)`` ratios in :data:`BONE_TYPES` order (torso segments: rest ratios).
        variances: ``(8,)`` Kalman posterior variances.
        n_updates: ``(8,)`` number of accepted measurements so far.
    """

    ratios: np.ndarray = field(default_factory=lambda: INITIAL.copy())
    variances: np.ndarray = field(default_factory=lambda: (DEFAULT_CONFIG.ratio_prior_std * INITIAL) ** 2)
    n_updates: np.ndarray = field(default_factory=lambda: np.zeros(N_TYPES, dtype=np.int64))

    def __post_init__(self) -> None:
        self.ratios = np.array(self.ratios, dtype=float).reshape(-1)
        self.variances = np.array(self.variances, dtype=float).reshape(-1)
        self.n_updates = np.array(self.n_updates, dtype=np.int64).reshape(-1)
        for name in ("ratios", "variances", "n_updates"):
            if getattr(self, name).shape != (N_TYPES,):
                raise ValueError(f"BoneRatioState.{name} must have {N_TYPES} entries ({', '.join(BONE_TYPES)})")
        if not (np.all(np.isfinite(self.ratios)) and np.all(self.ratios > 0)):
            raise ValueError("BoneRatioState.ratios must be finite and positive")
        if not (np.all(np.isfinite(self.variances)) and np.all(self.variances > 0)):
            raise ValueError("BoneRatioState.variances must be finite and positive")

    @classmethod
    def initial(cls, config: RefinementConfig = DEFAULT_CONFIG) -> BoneRatioState:
        """The paper's initial ratios with the configured prior uncertainty."""
        return cls(INITIAL.copy(), (config.ratio_prior_std * INITIAL) ** 2, np.zeros(N_TYPES, dtype=np.int64))

    def to_dict(self) -> dict:
        """JSON-serialisable form: ``{"ratios": {type: value}, "std": {type: value}, "n_updates": {type: n}}``."""
        return {
            "ratios": {t: float(v) for t, v in zip(BONE_TYPES, self.ratios, strict=True)},
            "std": {t: float(np.sqrt(v)) for t, v in zip(BONE_TYPES, self.variances, strict=True)},
            "n_updates": {t: int(n) for t, n in zip(BONE_TYPES, self.n_updates, strict=True)},
        }

    @classmethod
    def from_dict(cls, d: dict) -> BoneRatioState:
        """Inverse of :meth:`to_dict`; raises ValueError naming a missing or unknown bone."""
        try:
            ratios, std = d["ratios"], d["std"]
        except (KeyError, TypeError):
            raise ValueError('bone-ratio state needs "ratios" and "std" mappings') from None
        for part, mapping in (("ratios", ratios), ("std", std)):
            missing = [t for t in BONE_TYPES if t not in mapping]
            unknown = [k for k in mapping if k not in BONE_TYPES]
            if missing or unknown:
                raise ValueError(f"bone-ratio state {part}: missing {missing or 'none'}, unknown {unknown or 'none'}")
        n = d.get("n_updates", {})
        return cls(
            np.array([ratios[t] for t in BONE_TYPES], dtype=float),
            np.array([std[t] for t in BONE_TYPES], dtype=float) ** 2,
            np.array([n.get(t, 0) for t in BONE_TYPES], dtype=np.int64),
        )

    def copy(self) -> BoneRatioState:
        return BoneRatioState(self.ratios.copy(), self.variances.copy(), self.n_updates.copy())


@dataclass
class RatioMeasurement:
    """One frame's fused measurements: ``(8,)`` ratio values and confidences (NaN / 0 where not measured)."""

    ratios: np.ndarray
    confidence: np.ndarray


def measure_ratios(
    focal_xy: np.ndarray,
    depth: np.ndarray,
    world: np.ndarray,
    visibility: np.ndarray,
    torso_factors: np.ndarray,
    current: np.ndarray,
    config: RefinementConfig = DEFAULT_CONFIG,
) -> RatioMeasurement:
    """Bone-ratio measurements of one frame (see the module docstring for the equations).

    Args:
        focal_xy: ``(12, 2)`` joints' focal-plane coordinates ``((u−cx)/fx, (v−cy)/fy)``.
        depth: ``(12,)`` joint depths (camera z) used to scale the image-plane lengths, or ones.
        world: ``(12, 3)`` world joints (for the inclination).
        visibility: ``(12,)`` joint visibilities.
        torso_factors: ``(4,)`` elevation factors u(β) of (shoulder width, spine, left/right lateral trunk).
        current: ``(8,)`` current ratio estimates (to turn the other bones into a scale).

    Returns:
        The fused per-type measurements.
    """
    ratios, confidence = measure_ratio_arrays(
        np.ascontiguousarray(focal_xy, dtype=np.float64),
        np.ascontiguousarray(depth, dtype=np.float64),
        np.ascontiguousarray(world, dtype=np.float64),
        np.ascontiguousarray(visibility, dtype=np.float64),
        np.ascontiguousarray(torso_factors, dtype=np.float64),
        np.ascontiguousarray(current, dtype=np.float64),
        np.radians(config.max_inclination_deg),
        config.min_confidence,
        config.max_ratio_deviation,
    )
    return RatioMeasurement(ratios, confidence)


@numba.njit(cache=True)
def measure_ratio_arrays(focal_xy, depth, world, visibility, torso_factors, current, max_incl, min_conf, max_dev):
    """:func:`measure_ratios` on plain arrays (compiled): returns ``(8,)`` ratios (NaN: not measured) and
    ``(8,)`` confidences; ``max_incl`` in radians."""
    n_seg = SEGMENT_A.shape[0]
    # the 14 points of physiopose.engine.skeleton.points_from_joints (a mid-point is as visible as its less visible
    # joint)
    img = np.empty((N_POINTS, 2))
    wpt = np.empty((N_POINTS, 3))
    vis = np.empty(N_POINTS)
    for j in range(N_JOINTS):
        img[j, 0] = focal_xy[j, 0] * depth[j]
        img[j, 1] = focal_xy[j, 1] * depth[j]
        wpt[j] = world[j]
        vis[j] = visibility[j]
    fill_mid_points(img)
    fill_mid_points(wpt)
    vis[P_SHOULDER_MID] = min(vis[J_L_SHOULDER], vis[J_R_SHOULDER])
    vis[P_HIP_MID] = min(vis[J_L_HIP], vis[J_R_HIP])

    length = np.zeros(n_seg)
    conf = np.zeros(n_seg)
    ok = np.zeros(n_seg, dtype=np.bool_)
    for q in range(n_seg):
        a, b = SEGMENT_A[q], SEGMENT_B[q]
        l_xy = np.hypot(img[b, 0] - img[a, 0], img[b, 1] - img[a, 1])
        dwx, dwy, dwz = wpt[b, 0] - wpt[a, 0], wpt[b, 1] - wpt[a, 1], wpt[b, 2] - wpt[a, 2]
        incl = np.arctan2(abs(dwz), np.hypot(dwx, dwy))
        cos_i = np.cos(incl)
        length[q] = l_xy / cos_i
        conf[q] = min(vis[a], vis[b]) * cos_i
        ok[q] = incl <= max_incl and conf[q] >= min_conf and l_xy > 0.0

    n_types = current.shape[0]
    ratios = np.full(n_types, np.nan)
    confidence = np.zeros(n_types)
    for k in range(n_types):
        len_sum = 0.0
        b_sum = 0.0
        for q in range(N_FIXED_SEGMENTS):
            if ok[q] and SEGMENT_TYPE[q] != k:
                len_sum += length[q]
                b_sum += current[SEGMENT_TYPE[q]]
        if b_sum < 0.3:  # the other measured fixed bones must cover at least 30 % of S to give a scale
            continue
        scale = len_sum / b_sum
        cz = 0.0
        cc = 0.0
        c_sum = 0.0
        for q in range(n_seg):
            if SEGMENT_TYPE[q] != k or not ok[q]:
                continue
            z = length[q] / scale
            if q >= N_FIXED_SEGMENTS:
                z /= torso_factors[q - N_FIXED_SEGMENTS]
            if abs(z / INITIAL[k] - 1.0) > max_dev:
                continue
            cz += conf[q] * z
            cc += conf[q] * conf[q]
            c_sum += conf[q]
        if c_sum > 0.0:
            ratios[k] = cz / c_sum
            confidence[k] = cc / c_sum
    return ratios, confidence


class BoneRatioEstimator:
    """Per-person Kalman filter over the eight bone ratios, with ``update`` per frame (filterpy style).

    Args:
        state: starting state (a person's stored ratios, "reused"), or None for the paper's initial ratios.
        config: the refinement parameters (noise levels, gates).
    """

    def __init__(self, state: BoneRatioState | None = None, config: RefinementConfig = DEFAULT_CONFIG):
        self.config = config
        self.state = state.copy() if state is not None else BoneRatioState.initial(config)
        self.process_variance = (config.ratio_process_std * INITIAL) ** 2
        """(8,) the random walk's variance per frame, Q."""
        self.prior_std = config.ratio_prior_std * INITIAL
        """(8,) σ0 of the consistency gains."""

    @property
    def ratios(self) -> np.ndarray:
        return self.state.ratios

    def update(self, measurement: RatioMeasurement) -> np.ndarray:
        """Predict (random walk) and correct with the measured ratios whose confidence passed the threshold.

        Returns:
            ``(8,)`` bool: which ratios were updated.
        """
        s = self.state
        return kalman_update(
            s.ratios,
            s.variances,
            s.n_updates,
            self.process_variance,
            np.ascontiguousarray(measurement.ratios, dtype=np.float64),
            np.ascontiguousarray(measurement.confidence, dtype=np.float64),
            self.config.min_confidence,
            self.config.ratio_measurement_std,
        )

    def consistency_gains(self) -> np.ndarray:
        """``(8,)`` weight multipliers ``1 + g·(1 − σ/σ0)`` (≥ 1): ratio terms grow as the ratios become certain."""
        return ratio_consistency_gains(self.state.variances, self.prior_std, self.config.consistency_gain)


@numba.njit(cache=True)
def kalman_update(
    ratios, variances, n_updates, process_variance, measured, confidence, min_confidence, measurement_std
):
    """One predict-and-correct step of the per-ratio Kalman filters (module docstring), in place on the state's
    ``(8,)`` ``ratios``, ``variances`` and ``n_updates``: ``P ← P + Q``; for each measured ratio with confidence
    ``c ≥ c_min``: ``σ = σ_m·b₀/c``, ``K = P / (P + σ²)``, ``b ← b + K (z − b)``, ``P ← (1 − K) P``; then the
    state is divided by the fixed ratios' sum (pelvis + 2·limbs, which must stay 1; variances by its square).

    Returns:
        ``(8,)`` bool: which ratios were updated.
    """
    n = ratios.shape[0]
    use = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        variances[k] += process_variance[k]
        if np.isfinite(measured[k]) and confidence[k] >= min_confidence:
            use[k] = True
            r = (measurement_std * INITIAL[k] / confidence[k]) ** 2
            gain = variances[k] / (variances[k] + r)
            ratios[k] = ratios[k] + gain * (measured[k] - ratios[k])
            variances[k] = (1.0 - gain) * variances[k]
            n_updates[k] += 1
    if use.any():
        limbs = 0.0
        for k in _LIMB_TYPES:
            limbs += ratios[k]
        total = ratios[_PELVIS] + 2.0 * limbs
        for k in range(n):
            ratios[k] /= total
            variances[k] /= total * total
    return use


@numba.njit(cache=True)
def ratio_consistency_gains(variances, prior_std, consistency_gain):
    """``(8,)`` weight multipliers ``1 + g·clip(1 − σ/σ0, 0, 1)`` from the posterior ``variances`` and prior stds."""
    out = np.empty(variances.shape[0])
    for k in range(variances.shape[0]):
        frac = 1.0 - np.sqrt(variances[k]) / prior_std[k]
        out[k] = 1.0 + consistency_gain * min(max(frac, 0.0), 1.0)
    return out
