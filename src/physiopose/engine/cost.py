r"""The per-frame cost of the paper (section "Cost Function"), its analytic gradient, and a plain reference.

Variables: ``X`` — the twelve modelled joints (:data:`physiopose.engine.skeleton.JOINTS` order) in the camera frame,
metres, flattened to ``(36,)``. Derived points: shoulder and hip mid-points. Limb vectors ``k_i`` are the 13
segments of :data:`physiopose.engine.skeleton.LIMBS`; ``^W k_i`` the same from the (filtered) BlazePose world landmarks.
With ``ξ(y, z) = y·z / (‖y‖‖z‖)`` and ``∠(y, z) = atan2(‖y × z‖, y·z)``::

    J = w_W·J_W + w_S·J_S + w_B·J_B + w_M·J_M + w_G·J_G + w_H·J_H + w_R·J_R + w_P·J_P

    J_W   = Σ_i [ J_W,i^rel + J_W,i^abs ]                                          (world likeness)
    J_W,i^rel = Σ_{j≠i} λ1·ω_i·ω_j·(^W α_ij − α_ij)²,   α_ij = ∠(k_i, k_j)           (inter-limb angles)
    J_W,i^abs = ω_i·(1 − λ2·ξ(^W k_i, k_i))²                                        (limb directions)
    J_S   = 1/K Σ_i ρ_i·(1 − λ3·f(v_i)·ξ(x_i, r_i))²,  f(v) = ½ + ½·exp(−λ4 (1 − v))  (line of sight, K = 12)
    J_B   = 1/R Σ_i g_i·(λ5·(b_i − b_i*))²,  b_i = L_i / S,  S = Σ_fixed L            (R = 9 fixed bones)
    J_M   = 1/M Σ_i g_i·(m_i − m_i*·u_i(β_L, β_R))²,  m_i = L_i / S                    (M = 4 torso segments)
    J_G   = (S / S_target − 1)²                                                       (scale gauge)
    J_H   = Σ_(i,j)∈A ω_i·ω_j·max(0, |^W α_ij − α_ij| − δ)²                            (clinical-angle trust region)
    J_R   = Σ_(i,j)∈A ω_i·ω_j·max(0, |α'_ij + Δ^W α_ij − α_ij| − ε)²                        (angle-rate band)
    J_P   = Σ_i c_i·[(1 − λ2·ξ(^P k_i, k_i))² − (1 − λ2)²],  c_i = ω_i / (1 + σ_i²/σ_P²)          (posture prior)

``J_H`` goes beyond the paper: ``A`` are the limb pairs of the eight body angles (:data:`ANGLE_LIMB_PAIRS`: upper
arm–forearm, thigh–shank, upper arm–spine, thigh–spine). Within ``δ`` of the world landmarks' own angle it is zero,
so it leaves the solution alone; beyond, it stops the solve from trading a joint angle far away from BlazePose's for
a slightly better fit elsewhere. That happens when a limb's two depth branches (towards or away from the camera,
both on the line of sight with the same length) are nearly equally good: limbs then cross from one branch to the
other on different frames, and a 40–100° single-frame spike of an elbow or knee angle appears that neither
BlazePose nor the person made (measured on TotalCapture, see the README).

``J_R`` (also beyond the paper; weights ``w_R = w_angle_rate``, ``ε``) limits the same thing from frame to frame:
``α'`` is the previous frame's solution and ``Δ^W α`` the change since the previous frame that the filtered and the
raw world landmarks agree on (the smaller of their two changes when both have the same sign, else 0:
:func:`physiopose.engine.step.agreed_change`), so a body angle may change by that much, plus ``ε``, for free. The
targets ``α' + Δ^W α`` come in ``FrameProblem.rate_targets``. It is causal (only the previous frame) and does not
choose a depth branch by continuity: the branch may still change, at most ``ε`` faster than the evidence.

``J_P`` (beyond the paper; weight ``w_P = w_prior``) is the learnt posture prior (:mod:`physiopose.prior`): from the
2D of the last 0.4 s, a network trained on motion capture predicts each limb's inclination out of the image plane
``μ_i`` with its uncertainty ``σ_i``; ``^P k_i`` is the direction with that inclination whose image is the 2D limb
(:func:`physiopose.engine.step.directions_with_inclinations`, as the world limbs' are made), and ``c_i`` weights it by
the network's confidence (``σ_P = prior_sigma``) and the limb's visibility weight. Its gradient has the form of
``J_W^abs``'s. With ``w_P = 0`` the term is skipped, and the cost is the one without a prior, bit for bit.

``r_i`` is joint i's unit line of sight. The paper's terms are recovered with ``ω = ρ = 1`` and gains ``g = 1``;
``ω, ρ`` ∈ [0, 1] down-weight landmarks below the visibility floor, and ``g ≥ 1`` is the weight increase once bone
ratios are consistent (:meth:`physiopose.engine.bones.BoneRatioEstimator.consistency_gains`).
The constants ``(1 − λ2)²`` and ``(1 − λ3·f(v_i))²`` (each term's value at a perfect fit, ξ = 1) are subtracted, so
that ``J = 0`` for a perfect fit: this changes no minimiser but makes the solver's relative-decrease stopping test
meaningful (with the constants, J ≈ 100 at the optimum and the test stopped centimetres early). The elevations ``β``
are taken from the world landmarks, so ``u_i`` is a constant of the frame. Every term but ``J_G`` is invariant to a
scale about the camera centre; ``J_G`` fixes that gauge, and the solution is afterwards rescaled to exactly
``S = S_target``.

:func:`cost_grad` is the compiled cost with its hand-derived gradient (used by the solver);
:func:`cost_reference` evaluates the same cost in plain NumPy (the benchmark's finite-difference reference and a
test oracle).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from physiopose.engine.bones import N_FIXED_SEGMENTS, SEGMENT_A, SEGMENT_B
from physiopose.engine.skeleton import (
    J_L_HIP,
    J_L_SHOULDER,
    J_R_HIP,
    J_R_SHOULDER,
    LIMB_PAIRS,
    LIMBS,
    N_JOINTS,
    N_LIMBS,
    N_POINTS,
    P_HIP_MID,
    P_SHOULDER_MID,
    TORSO_LIMB,
    fill_mid_points,
    points_from_joints,
)

TORSO_LIMBS = np.array([li for limbs in TORSO_LIMB.values() for li in limbs], dtype=np.int64)
FIXED_A = np.ascontiguousarray(SEGMENT_A[:N_FIXED_SEGMENTS])
FIXED_B = np.ascontiguousarray(SEGMENT_B[:N_FIXED_SEGMENTS])
LIMB_A = np.ascontiguousarray(LIMB_PAIRS[:, 0])
LIMB_B = np.ascontiguousarray(LIMB_PAIRS[:, 1])

_LIMB_INDEX = {name: i for i, (name, _, _) in enumerate(LIMBS)}
ANGLE_LIMB_PAIRS = np.array(
    [
        (_LIMB_INDEX[a], _LIMB_INDEX[b])
        for a, b in (
            ("left_upper_arm", "left_forearm"),
            ("right_upper_arm", "right_forearm"),  # elbow flexion
            ("left_upper_arm", "spine"),
            ("right_upper_arm", "spine"),  # shoulder elevation
            ("left_thigh", "left_shank"),
            ("right_thigh", "right_shank"),  # knee flexion
            ("left_thigh", "spine"),
            ("right_thigh", "spine"),  # hip flexion
        )
    ],
    dtype=np.int64,
)
"""(8, 2) limb indices whose angle defines each body angle (:data:`physiopose.engine.angles.ANGLE_NAMES` order): the
body angle is that angle or 180° minus it, so both deviate from the world landmarks' by the same amount."""


class CostWeights(NamedTuple):
    """The weights and margins of the frame cost ``J`` (a NamedTuple of floats, so that compiled code reads them by
    name): built once per stream from a :class:`physiopose.engine.config.RefinementConfig` by
    :func:`cost_weights`. ``w_sight`` is read here only (the solver's preconditioner takes it from here too)."""

    w_world: float
    """w_W, the world landmarks' limb directions (J_W)."""
    w_sight: float
    """w_S, the lines of sight (J_S)."""
    w_bone: float
    """w_B, the bone-length ratios (J_B)."""
    w_multi: float
    """w_M, the relative limb angles (J_M)."""
    w_gauge: float
    """w_G, the summed fixed bones' gauge ``S = S_target`` (J_G)."""
    lambda1: float
    """λ1 of J_S."""
    lambda2: float
    """λ2 of J_W and J_P."""
    lambda5: float
    """λ5 of J_M."""
    w_trust: float
    """w_H, the clinical-angle trust region (J_H)."""
    trust_margin: float
    """δ of J_H, radians."""
    w_rate: float
    """w_R, the angle-rate band (J_R)."""
    rate_margin: float
    """ε of J_R, radians."""
    w_prior: float
    """w_P, the posture prior (J_P); 0 without a prior."""


def cost_weights(config) -> CostWeights:
    """:class:`CostWeights` of a :class:`physiopose.engine.config.RefinementConfig` (margins in radians)."""
    return CostWeights(
        w_world=float(config.w_world),
        w_sight=float(config.w_sight),
        w_bone=float(config.w_bone),
        w_multi=float(config.w_multi),
        w_gauge=float(config.w_gauge),
        lambda1=float(config.lambda1),
        lambda2=float(config.lambda2),
        lambda5=float(config.lambda5),
        w_trust=float(config.w_angle_trust),
        trust_margin=float(np.radians(config.angle_trust_deg)),
        w_rate=float(config.w_angle_rate),
        rate_margin=float(np.radians(config.angle_rate_deg)),
        w_prior=float(config.w_prior),
    )


class FrameProblem(NamedTuple):
    """Everything the cost of one frame needs (a NamedTuple so that compiled code can take it).

    Shapes: rays (12,3) unit; sight_a (12,) = λ3·f(v); sight_rho (12,); world_dirs (13,3) unit;
    limb_w (13,); world_angles (13,13) radians; bone_target (9,); bone_gain (9,); torso_target (4,);
    torso_gain (4,); rate_targets (8,) radians, α' + (^Wα − ^Wα') per body angle, clipped to [0, π] (NaN: none,
    e.g. a first frame);
    prior_dirs (13,3) unit, the posture prior's limb directions ^P k; prior_w (13,) their weights c_i (zeros
    without a prior); weights the stream's :class:`CostWeights`; s_target the gauge's ``S_target`` (metres).
    """

    rays: np.ndarray
    sight_a: np.ndarray
    sight_rho: np.ndarray
    world_dirs: np.ndarray
    limb_w: np.ndarray
    world_angles: np.ndarray
    bone_target: np.ndarray
    bone_gain: np.ndarray
    torso_target: np.ndarray
    torso_gain: np.ndarray
    rate_targets: np.ndarray
    prior_dirs: np.ndarray
    prior_w: np.ndarray
    weights: CostWeights
    s_target: float


@numba.njit(cache=True)
def visibility_weight(v: float, lambda4: float) -> float:
    """The paper's f(v) = ½ + ½·exp(−λ4·(1 − v)) of a landmark's visibility ``v`` (the lines of sight' weights
    ``λ3·f(v)``, built per frame by :mod:`physiopose.engine.step`)."""
    return 0.5 + 0.5 * np.exp(-lambda4 * (1.0 - v))


def limb_vectors(points: np.ndarray) -> np.ndarray:
    """``(..., 14, 3)`` points → ``(..., 13, 3)`` limb vectors of :data:`physiopose.engine.skeleton.LIMBS`."""
    return points[..., LIMB_B, :] - points[..., LIMB_A, :]


@numba.njit(cache=True)
def pairwise_angles(dirs: np.ndarray) -> np.ndarray:
    """``(N, 3)`` vectors → ``(N, N)`` angles ∠(k_i, k_j) = atan2(‖k_i × k_j‖, k_i · k_j) in radians."""
    n = dirs.shape[0]
    out = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            a, b = dirs[i], dirs[j]
            cx = a[1] * b[2] - a[2] * b[1]
            cy = a[2] * b[0] - a[0] * b[2]
            cz = a[0] * b[1] - a[1] * b[0]
            ang = np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
            out[i, j] = ang
            out[j, i] = ang
    return out


@numba.njit(cache=True)
def _angle_band(ku, kn, gk, targets, margin, weight, limb_w):
    """Σ_q ω_i ω_j · weight · max(0, |target_q − α_q| − margin)² over :data:`ANGLE_LIMB_PAIRS` (NaN targets are
    skipped); adds its gradient with respect to the limb vectors into ``gk`` and returns its value.

    dα/dk_i = −(û_j − cos α · û_i) / (sin α · ‖k_i‖), the same derivative as the relative-angle term's.
    """
    f = 0.0
    for q in range(ANGLE_LIMB_PAIRS.shape[0]):
        if not np.isfinite(targets[q]):
            continue
        i, j = ANGLE_LIMB_PAIRS[q, 0], ANGLE_LIMB_PAIRS[q, 1]
        cij = ku[i, 0] * ku[j, 0] + ku[i, 1] * ku[j, 1] + ku[i, 2] * ku[j, 2]
        cx = ku[i, 1] * ku[j, 2] - ku[i, 2] * ku[j, 1]
        cy = ku[i, 2] * ku[j, 0] - ku[i, 0] * ku[j, 2]
        cz = ku[i, 0] * ku[j, 1] - ku[i, 1] * ku[j, 0]
        sij = np.sqrt(cx * cx + cy * cy + cz * cz)
        diff = targets[q] - np.arctan2(sij, cij)
        if diff > margin:
            excess = diff - margin
        elif diff < -margin:
            excess = diff + margin
        else:
            continue
        wt = weight * limb_w[i] * limb_w[j]
        f += wt * excess * excess
        if sij > 1e-12:
            c = 2.0 * wt * excess / sij
            for d in range(3):
                gk[i, d] += c * (ku[j, d] - cij * ku[i, d]) / kn[i]
                gk[j, d] += c * (ku[i, d] - cij * ku[j, d]) / kn[j]
    return f


@numba.njit(cache=True)
def cost_grad(x: np.ndarray, grad: np.ndarray, p: FrameProblem) -> float:  # noqa: C901
    """Cost J at ``x`` (36,); writes dJ/dx into ``grad`` (36,). See the module docstring for J."""
    cw = p.weights
    w_w, w_s, w_b, w_m, w_g = cw.w_world, cw.w_sight, cw.w_bone, cw.w_multi, cw.w_gauge
    lam1, lam2, lam5, s_target = cw.lambda1, cw.lambda2, cw.lambda5, p.s_target
    w_h, delta, w_r, eps = cw.w_trust, cw.trust_margin, cw.w_rate, cw.rate_margin
    nj = N_JOINTS
    pts = np.empty((N_POINTS, 3))
    for j in range(nj):
        for d in range(3):
            pts[j, d] = x[3 * j + d]
    fill_mid_points(pts)
    gp = np.zeros((N_POINTS, 3))
    f = 0.0

    # --- line of sight J_S ---
    for i in range(nj):
        xn = np.sqrt(pts[i, 0] ** 2 + pts[i, 1] ** 2 + pts[i, 2] ** 2)
        xi = (p.rays[i, 0] * pts[i, 0] + p.rays[i, 1] * pts[i, 1] + p.rays[i, 2] * pts[i, 2]) / xn
        res = 1.0 - p.sight_a[i] * xi
        wt = w_s * p.sight_rho[i] / nj
        f += wt * (res * res - (1.0 - p.sight_a[i]) ** 2)
        c = wt * 2.0 * res * (-p.sight_a[i]) / xn
        for d in range(3):
            gp[i, d] += c * (p.rays[i, d] - xi * pts[i, d] / xn)

    # --- limb vectors ---
    nl = N_LIMBS
    k = np.empty((nl, 3))
    kn = np.empty(nl)
    ku = np.empty((nl, 3))
    for li in range(nl):
        a, b = LIMB_A[li], LIMB_B[li]
        for d in range(3):
            k[li, d] = pts[b, d] - pts[a, d]
        kn[li] = np.sqrt(k[li, 0] ** 2 + k[li, 1] ** 2 + k[li, 2] ** 2)
        for d in range(3):
            ku[li, d] = k[li, d] / kn[li]
    gk = np.zeros((nl, 3))

    # --- absolute orientation J_W^abs ---
    for li in range(nl):
        xi = p.world_dirs[li, 0] * ku[li, 0] + p.world_dirs[li, 1] * ku[li, 1] + p.world_dirs[li, 2] * ku[li, 2]
        res = 1.0 - lam2 * xi
        wt = w_w * p.limb_w[li]
        f += wt * (res * res - (1.0 - lam2) ** 2)
        c = wt * 2.0 * res * (-lam2) / kn[li]
        for d in range(3):
            gk[li, d] += c * (p.world_dirs[li, d] - xi * ku[li, d])

    # --- posture prior J_P (skipped without a prior: w_P = 0) ---
    w_p = cw.w_prior
    for li in range(nl if w_p > 0.0 else 0):
        xi = p.prior_dirs[li, 0] * ku[li, 0] + p.prior_dirs[li, 1] * ku[li, 1] + p.prior_dirs[li, 2] * ku[li, 2]
        res = 1.0 - lam2 * xi
        wt = w_p * p.prior_w[li]
        f += wt * (res * res - (1.0 - lam2) ** 2)
        c = wt * 2.0 * res * (-lam2) / kn[li]
        for d in range(3):
            gk[li, d] += c * (p.prior_dirs[li, d] - xi * ku[li, d])

    # --- relative orientation J_W^rel (Σ_i Σ_{j≠i} = 2 Σ_{i<j}); off by default (λ1 = 0): skipped, not summed ---
    for i in range(nl if lam1 != 0.0 else 0):
        for j in range(i + 1, nl):
            cij = ku[i, 0] * ku[j, 0] + ku[i, 1] * ku[j, 1] + ku[i, 2] * ku[j, 2]
            cx = ku[i, 1] * ku[j, 2] - ku[i, 2] * ku[j, 1]
            cy = ku[i, 2] * ku[j, 0] - ku[i, 0] * ku[j, 2]
            cz = ku[i, 0] * ku[j, 1] - ku[i, 1] * ku[j, 0]
            sij = np.sqrt(cx * cx + cy * cy + cz * cz)
            alpha = np.arctan2(sij, cij)
            diff = p.world_angles[i, j] - alpha
            wt = w_w * 2.0 * lam1 * p.limb_w[i] * p.limb_w[j]
            f += wt * diff * diff
            if sij > 1e-12:
                # dα/dk_i = −(û_j − c û_i) / (s ‖k_i‖); dJ/dα = −2·wt·diff
                c = 2.0 * wt * diff / sij
                for d in range(3):
                    gk[i, d] += c * (ku[j, d] - cij * ku[i, d]) / kn[i]
                    gk[j, d] += c * (ku[i, d] - cij * ku[j, d]) / kn[j]

    # --- clinical-angle trust region J_H and angle-rate band J_R ---
    if w_h > 0.0:
        targets = np.empty(ANGLE_LIMB_PAIRS.shape[0])
        for q in range(ANGLE_LIMB_PAIRS.shape[0]):
            targets[q] = p.world_angles[ANGLE_LIMB_PAIRS[q, 0], ANGLE_LIMB_PAIRS[q, 1]]
        f += _angle_band(ku, kn, gk, targets, delta, w_h, p.limb_w)
    if w_r > 0.0:
        f += _angle_band(ku, kn, gk, p.rate_targets, eps, w_r, p.limb_w)

    # --- bone ratios J_B, torso J_M, gauge J_G ---
    nb = FIXED_A.shape[0]
    seg_len = np.empty(nb)
    s_sum = 0.0
    for q in range(nb):
        a, b = FIXED_A[q], FIXED_B[q]
        seg_len[q] = np.sqrt((pts[b, 0] - pts[a, 0]) ** 2 + (pts[b, 1] - pts[a, 1]) ** 2 + (pts[b, 2] - pts[a, 2]) ** 2)
        s_sum += seg_len[q]
    d_len = np.zeros(nb)
    d_s = 0.0
    for q in range(nb):
        r = seg_len[q] / s_sum
        e = lam5 * (r - p.bone_target[q])
        f += w_b * p.bone_gain[q] * e * e / nb
        c = w_b * p.bone_gain[q] * 2.0 * lam5 * e / nb
        d_len[q] += c / s_sum
        d_s -= c * r / s_sum
    nt = TORSO_LIMBS.shape[0]
    for t in range(nt):
        li = TORSO_LIMBS[t]
        m = kn[li] / s_sum
        e = m - p.torso_target[t]
        f += w_m * p.torso_gain[t] * e * e / nt
        c = w_m * p.torso_gain[t] * 2.0 * e / nt
        for d in range(3):
            gk[li, d] += c / s_sum * ku[li, d]
        d_s -= c * m / s_sum
    e = s_sum / s_target - 1.0
    f += w_g * e * e
    d_s += w_g * 2.0 * e / s_target
    for q in range(nb):
        a, b = FIXED_A[q], FIXED_B[q]
        c = (d_len[q] + d_s) / seg_len[q]
        for d in range(3):
            v = c * (pts[b, d] - pts[a, d])
            gp[b, d] += v
            gp[a, d] -= v

    # --- back to points, then to the joint variables ---
    for li in range(nl):
        a, b = LIMB_A[li], LIMB_B[li]
        for d in range(3):
            gp[b, d] += gk[li, d]
            gp[a, d] -= gk[li, d]
    for j in range(nj):
        for d in range(3):
            grad[3 * j + d] = gp[j, d]
    for d in range(3):
        grad[3 * J_L_SHOULDER + d] += 0.5 * gp[P_SHOULDER_MID, d]
        grad[3 * J_R_SHOULDER + d] += 0.5 * gp[P_SHOULDER_MID, d]
        grad[3 * J_L_HIP + d] += 0.5 * gp[P_HIP_MID, d]
        grad[3 * J_R_HIP + d] += 0.5 * gp[P_HIP_MID, d]
    return f


def cost_reference(x: np.ndarray, p: FrameProblem) -> float:
    """The same cost as :func:`cost_grad`, written directly from the equations in NumPy (no gradient)."""
    w_w, w_s, w_b, w_m, w_g, lam1, lam2, lam5, w_h, delta, w_r, eps, w_p = p.weights
    s_target = p.s_target
    joints = np.asarray(x, dtype=float).reshape(N_JOINTS, 3)
    pts = points_from_joints(joints)
    # J_S
    xi_s = np.sum(pts[:N_JOINTS] * p.rays, axis=1) / np.linalg.norm(pts[:N_JOINTS], axis=1)
    j_s = np.mean(p.sight_rho * ((1.0 - p.sight_a * xi_s) ** 2 - (1.0 - p.sight_a) ** 2))
    # J_W
    k = limb_vectors(pts)
    kn = np.linalg.norm(k, axis=1)
    xi_w = np.sum(k * p.world_dirs, axis=1) / kn
    j_abs = np.sum(p.limb_w * ((1.0 - lam2 * xi_w) ** 2 - (1.0 - lam2) ** 2))
    xi_p = np.sum(k * p.prior_dirs, axis=1) / kn
    j_p = np.sum(p.prior_w * ((1.0 - lam2 * xi_p) ** 2 - (1.0 - lam2) ** 2))
    alpha = pairwise_angles(k)
    off = ~np.eye(N_LIMBS, dtype=bool)
    ww = np.outer(p.limb_w, p.limb_w)
    j_rel = lam1 * np.sum((ww * (p.world_angles - alpha) ** 2)[off])
    ai, aj = ANGLE_LIMB_PAIRS[:, 0], ANGLE_LIMB_PAIRS[:, 1]
    excess = np.maximum(0.0, np.abs(p.world_angles[ai, aj] - alpha[ai, aj]) - delta)
    j_h = np.sum(p.limb_w[ai] * p.limb_w[aj] * excess**2)
    ok = np.isfinite(p.rate_targets)
    excess_r = np.maximum(0.0, np.abs(p.rate_targets[ok] - alpha[ai, aj][ok]) - eps)
    j_r = np.sum((p.limb_w[ai] * p.limb_w[aj])[ok] * excess_r**2)
    # J_B, J_M, J_G
    seg = np.linalg.norm(pts[FIXED_B] - pts[FIXED_A], axis=1)
    s = seg.sum()
    j_b = np.mean(p.bone_gain * (lam5 * (seg / s - p.bone_target)) ** 2)
    j_m = np.mean(p.torso_gain * (kn[TORSO_LIMBS] / s - p.torso_target) ** 2)
    j_g = (s / s_target - 1.0) ** 2
    j = w_w * (j_rel + j_abs) + w_s * j_s + w_b * j_b + w_m * j_m + w_g * j_g + w_h * j_h + w_r * j_r
    return float(j + w_p * j_p)
