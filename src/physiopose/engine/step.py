"""The compiled per-frame step of the refinement: one function from a frame's landmarks to its refined skeleton.

:class:`physiopose.engine.pipeline.Refiner` (one :meth:`~physiopose.engine.pipeline.Refiner.step` per frame) and
:func:`physiopose.engine.pipeline.refine_sequence` (a compiled loop over a recording) both run :func:`frame_step`, so
that there is one definition of what a frame does (the steps are listed in :mod:`physiopose.engine.pipeline`'s
docstring). Everything a stream remembers between frames lives in the arrays of a :class:`StepState`, which the compiled
code updates in place; the parameters it reads per frame are the named entries of :func:`step_options`' vector.

The whole step (relabelling, filter, lines of sight, bone-ratio Kalman update, the frame problem, the L-BFGS
solve and the carried landmarks) is compiled with numba, because calling a dozen small compiled functions and
NumPy operations from Python per frame cost more than the solve itself (``benchmarks/bench_refine.py``).
:func:`frame_setup` and :func:`frame_finish` are the parts before and after the solve, for the SciPy solvers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from physiopose.engine.angles import angle_between
from physiopose.engine.bones import BoneRatioEstimator, kalman_update, measure_ratio_arrays, ratio_consistency_gains
from physiopose.engine.cost import (
    ANGLE_LIMB_PAIRS,
    FIXED_A,
    FIXED_B,
    LIMB_A,
    LIMB_B,
    S_TARGET,
    TORSO_LIMBS,
    W_PRIOR,
    FrameProblem,
    pairwise_angles,
)
from physiopose.engine.filtering import StreamingLowpass, sos_restart, sos_step
from physiopose.engine.posture_prior.features import mlp_forward, prior_features
from physiopose.engine.scapulohumeral import torso_factors
from physiopose.engine.skeleton import (
    BONE_TYPES,
    CARRIED,
    CARRIED_PARENTS,
    FIXED_BONE_TYPE_INDEX,
    J_L_HIP,
    J_L_SHOULDER,
    J_R_HIP,
    J_R_SHOULDER,
    JOINT_OF_LANDMARK,
    JOINTS,
    L_ELBOW,
    LIMBS,
    N_JOINTS,
    N_LANDMARKS,
    N_POINTS,
    P_HIP_MID,
    P_SHOULDER_MID,
    R_ELBOW,
    fill_mid_points,
    swap_labels,
)
from physiopose.engine.solver import _lbfgs, _to_z, ray_basis

FIXED_SUM_PER_HEIGHT = 1.775
"""Summed fixed bone length S per metre of stature (step 6 of :mod:`physiopose.engine.pipeline`'s docstring)."""

_SWAP_OPTIONS = ((False, False), (True, False), (False, True), (True, True))
"""(upper, lower) relabellings; option ``o`` swaps the upper body if ``o & 1`` and the lower body if ``o & 2``."""
SWAP_PERMS = np.stack([swap_labels(np.arange(N_LANDMARKS), up, lo, axis=-1)[JOINTS] for up, lo in _SWAP_OPTIONS])
"""(4, 12): landmark index of each joint under the four labellings."""
_LANDMARK_PERMS = np.stack([swap_labels(np.arange(N_LANDMARKS), up, lo, axis=-1) for up, lo in _SWAP_OPTIONS])
"""(4, 33): landmark permutation of each labelling."""
_TORSO_STATE = np.array([BONE_TYPES.index(t) for t in ("shoulder_width", "spine", "lateral_trunk", "lateral_trunk")])
_L_EL, _R_EL = JOINT_OF_LANDMARK[L_ELBOW], JOINT_OF_LANDMARK[R_ELBOW]
_SPINE_LIMB = [name for name, _, _ in LIMBS].index("spine")
_PELVIS_LIMB = [name for name, _, _ in LIMBS].index("pelvis")

# Named entries of the options vector (a flat array, so that compiled code can take it; filled by step_options).
(
    O_SWAP_CHECK,
    O_SWAP_MARGIN,
    O_MAX_RELABEL_FRAMES,
    O_FACES_HIP_RAY,
    O_INCLINATION_ONLY,
    O_VISIBILITY_FLOOR,
    O_LAMBDA3,
    O_LAMBDA4,
    O_W_SIGHT,
    O_PRECONDITION_DEPTH,
    O_HISTORY,
    O_MAX_ITERATIONS,
    O_GTOL,
    O_FTOL,
    O_MAX_INCLINATION,
    O_MIN_CONFIDENCE,
    O_MAX_RATIO_DEVIATION,
    O_RATIO_MEASUREMENT_STD,
    O_CONSISTENCY_GAIN,
    O_S_HEIGHT,
    O_FX,
    O_FY,
    O_CX,
    O_CY,
    O_WIDTH,
    O_HEIGHT,
    O_PRIOR_SIGMA,
    O_PRIOR_TORSO,
) = range(28)
N_OPTIONS = 28

# Named entries of StepState.scalars.
(
    S_HAS_PREV,
    S_FILTER_STARTED,
    S_RUN_UPPER,
    S_RUN_LOWER,
    S_WORLD_SUM,
    S_WORLD_W,
    S_HAS_PAIRS,
    S_PRIOR_COUNT,
    S_PRIOR_HEAD,
) = range(9)
N_SCALARS = 9


def step_options(config, fps: float, camera, height_m: float | None) -> np.ndarray:
    """``(28,)`` options vector of :func:`frame_step` from a :class:`physiopose.engine.config.RefinementConfig`, the
    stream's frame rate, its :class:`physiopose.engine.camera.Camera` and the person's height (None: BlazePose's
    scale)."""
    o = np.zeros(N_OPTIONS)
    o[O_SWAP_CHECK] = float(config.swap_check)
    o[O_SWAP_MARGIN] = config.swap_margin
    o[O_MAX_RELABEL_FRAMES] = config.max_relabel_s * fps
    o[O_FACES_HIP_RAY] = float(config.world_faces_hip_ray)
    o[O_INCLINATION_ONLY] = float(config.world_inclination_only)
    o[O_VISIBILITY_FLOOR] = config.visibility_floor
    o[O_LAMBDA3], o[O_LAMBDA4] = config.lambda3, config.lambda4
    o[O_W_SIGHT] = config.w_sight
    o[O_PRECONDITION_DEPTH] = config.precondition_depth
    o[O_HISTORY], o[O_MAX_ITERATIONS] = config.history, config.max_iterations
    o[O_GTOL], o[O_FTOL] = config.gtol, config.ftol
    o[O_MAX_INCLINATION] = np.radians(config.max_inclination_deg)
    o[O_MIN_CONFIDENCE] = config.min_confidence
    o[O_MAX_RATIO_DEVIATION] = config.max_ratio_deviation
    o[O_RATIO_MEASUREMENT_STD] = config.ratio_measurement_std
    o[O_CONSISTENCY_GAIN] = config.consistency_gain
    o[O_S_HEIGHT] = FIXED_SUM_PER_HEIGHT * height_m if height_m else 0.0
    o[O_FX], o[O_FY], o[O_CX], o[O_CY] = camera.fx, camera.fy, camera.cx, camera.cy
    o[O_WIDTH], o[O_HEIGHT] = camera.width, camera.height
    o[O_PRIOR_SIGMA] = config.prior_sigma
    o[O_PRIOR_TORSO] = {"all": 2.0, "spine": 1.0, "none": 0.0}[config.prior_torso]
    return o


@dataclass
class StepState:
    """What a stream remembers between frames (arrays updated in place by the compiled step).

    The bone-ratio Kalman state is the estimator's own :class:`physiopose.engine.bones.BoneRatioState` arrays.
    """

    filter: StreamingLowpass
    estimator: BoneRatioEstimator
    scalars: np.ndarray
    """(9,) the S_* entries: previous solution valid, filter started, relabelled-run lengths, scale running sums,
    previous pair angles valid, frames in the prior's buffer since the last gap and the buffer's newest slot."""
    prev_x: np.ndarray
    """(36,) previous frame's solution (camera frame, metres)."""
    prev_pairs: np.ndarray
    """(3, 8) previous frame's body-angle limb-pair angles: solution's, filtered world's, raw world's (radians)."""
    ref_2d: np.ndarray
    """(12, 2) previous frame's input joints as relabelled (normalized)."""
    ref_dirs: np.ndarray
    """(13, 3) previous frame's input world limb directions as relabelled."""
    prior_buf: np.ndarray
    """(L, 12, 2) ring buffer of the last L frames' relabelled joints in focal-plane coordinates (the posture
    prior's input taps; L = the longest tap + 1)."""

    @classmethod
    def new(cls, config, fps: float, estimator: BoneRatioEstimator, prior_len: int = 1) -> StepState:
        lowpass = StreamingLowpass(fps, N_LANDMARKS * 5, config.cutoff_hz, config.filter_order)
        scalars = np.zeros(N_SCALARS)
        # visibility-weighted running mean of the world landmarks' summed fixed bones, started from a prior
        scalars[S_WORLD_SUM] = config.world_scale_prior * config.world_scale_prior_weight
        scalars[S_WORLD_W] = config.world_scale_prior_weight
        return cls(
            lowpass,
            estimator,
            scalars,
            np.zeros(3 * N_JOINTS),
            np.zeros((3, ANGLE_LIMB_PAIRS.shape[0])),
            np.zeros((N_JOINTS, 2)),
            np.zeros((LIMB_A.shape[0], 3)),
            np.zeros((max(1, int(prior_len)), N_JOINTS, 2)),
        )

    def arrays(self) -> tuple:
        """The ``state`` tuple of :func:`frame_setup` and :func:`frame_step`: (filter sections, steady state,
        delays, ratios, variances, n_updates, process variance, prior std, scalars, prev_x, prev_pairs, ref_2d,
        ref_dirs, prior buffer)."""
        s = self.estimator.state
        e = self.estimator
        return (
            self.filter.sos,
            self.filter.zi,
            self.filter.state,
            s.ratios,
            s.variances,
            s.n_updates,
            e.process_variance,
            e.prior_std,
            self.scalars,
            self.prev_x,
            self.prev_pairs,
            self.ref_2d,
            self.ref_dirs,
            self.prior_buf,
        )


# ---------------------------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def frame_missing(scalars: np.ndarray) -> None:
    """A frame with no person: the filter restarts at the next frame, the solve starts again from the world
    landmarks, and relabelling starts over."""
    scalars[S_FILTER_STARTED] = 0.0
    scalars[S_HAS_PREV] = 0.0
    scalars[S_RUN_UPPER] = 0.0
    scalars[S_RUN_LOWER] = 0.0
    scalars[S_PRIOR_COUNT] = 0.0


@numba.njit(cache=True)
def frame_setup(n_raw, w_raw, v, opts, weights_base, state, prior):
    """Steps 1–5 of :mod:`physiopose.engine.pipeline` up to the solve: ``(33, 2)`` normalized, ``(33, 3)`` world and
    ``(33,)`` visibility of a detected frame → (problem, x0 (36,), basis (12, 3, 3), carry) with carry =
    (option index of the relabelling, s_target, s_world_mean, filtered world (33, 3), its points (14, 3),
    filtered and raw pair angles (8,) each). Updates the state arrays in place. ``prior`` is the posture prior's
    (weights, biases, mean, std, tap offsets in frames) (:func:`physiopose.engine.pipeline.prior_arrays`)."""
    sos, zi, fstate, ratios, variances, n_updates, q, prior_std, scalars, prev_x, prev_pairs, ref_2d, ref_dirs = state[
        :13
    ]
    prior_buf = state[13]
    option, n, w, vis = _relabel(n_raw, w_raw, v, opts, scalars, ref_2d, ref_dirs)
    prior_mu, prior_sigma = _posture_prior(n, opts, scalars, prior_buf, prior, weights_base[W_PRIOR] > 0.0)
    n_f, w_f = _lowpass(n, w, sos, zi, fstate, scalars)
    rays, w_f = _lines_of_sight(n_f, w_f, opts)
    wj = np.empty((N_JOINTS, 3))
    w_raw_j = np.empty((N_JOINTS, 3))
    vj = np.empty(N_JOINTS)
    for j in range(N_JOINTS):
        wj[j] = w_f[JOINTS[j]]
        w_raw_j[j] = w[JOINTS[j]]
        vj[j] = vis[JOINTS[j]]
    factors, gains = _bone_ratio_update(wj, vj, rays, prev_x, scalars, opts, ratios, variances, n_updates, q, prior_std)
    s_target, s_world_mean = _scale_target(wj, vj, scalars, opts)
    problem, wpts, filt_pairs, raw_pairs = _problem(
        rays, wj, w_raw_j, vj, factors, ratios, gains, s_target, opts, weights_base, scalars, prev_pairs, prior_mu,
        prior_sigma,
    )  # fmt: skip
    x0 = prev_x.copy() if scalars[S_HAS_PREV] != 0.0 else initial_guess(rays, wj)
    basis = _preconditioner(x0, problem, opts)
    return problem, x0, basis, (option, s_target, s_world_mean, w_f, wpts, filt_pairs, raw_pairs)


@numba.njit(cache=True)
def _relabel(n_raw, w_raw, v, opts, scalars, ref_2d, ref_dirs):
    """Step 1: the left/right labelling of the raw input that agrees best with the previous frame's input as
    relabelled (:func:`_label_scores`), adopted only if its disagreement is below ``swap_margin`` × the given
    labels'. BlazePose's own swaps are short-lived: a relabelling that persists beyond ``max_relabel_s`` means that
    the track itself took the wrong side (e.g. while the person turned sideways), so the track restarts on
    BlazePose's labels. Returns (option, relabelled (33, 2), (33, 3), (33,)); ``ref_2d``/``ref_dirs`` become this
    frame's."""
    option = 0
    if opts[O_SWAP_CHECK] != 0.0 and scalars[S_HAS_PREV] != 0.0:
        scores = _label_scores(n_raw, w_raw, v, ref_2d, ref_dirs, SWAP_PERMS)
        best = int(np.argmin(scores))
        if best != 0 and scores[best] < opts[O_SWAP_MARGIN] * scores[0]:
            option = best
        scalars[S_RUN_UPPER] = scalars[S_RUN_UPPER] + 1.0 if option & 1 else 0.0
        scalars[S_RUN_LOWER] = scalars[S_RUN_LOWER] + 1.0 if option & 2 else 0.0
        if max(scalars[S_RUN_UPPER], scalars[S_RUN_LOWER]) > opts[O_MAX_RELABEL_FRAMES]:
            option = 0
            scalars[S_RUN_UPPER] = 0.0
            scalars[S_RUN_LOWER] = 0.0
            scalars[S_FILTER_STARTED] = 0.0
            scalars[S_HAS_PREV] = 0.0
    perm = _LANDMARK_PERMS[option]
    n = np.empty((N_LANDMARKS, 2))
    w = np.empty((N_LANDMARKS, 3))
    vis = np.empty(N_LANDMARKS)
    for i in range(N_LANDMARKS):
        n[i] = n_raw[perm[i]]
        w[i] = w_raw[perm[i]]
        vis[i] = v[perm[i]]
    w_j = np.empty((N_JOINTS, 3))
    for j in range(N_JOINTS):
        ref_2d[j] = n[JOINTS[j]]
        w_j[j] = w[JOINTS[j]]
    ref_dirs[:] = _unit_limbs(w_j)
    return option, n, w, vis


@numba.njit(cache=True)
def _posture_prior(n, opts, scalars, buf, prior, active):
    """Step 1b: this frame's relabelled joints, in focal-plane coordinates ``((x·W − c_x)/f_x, (y·H − c_y)/f_y)``,
    into the ring buffer; with the prior ``active``, its taps (``t − offset_k`` frames, held at the oldest frame
    since the last gap) through the network (:mod:`physiopose.engine.posture_prior.features`). Returns the limbs'
    predicted inclinations μ and uncertainties σ (13,) each (σ = ∞ when inactive)."""
    weights, biases, mean, std, offsets = prior
    size = buf.shape[0]
    head = (int(scalars[S_PRIOR_HEAD]) + 1) % size
    for j in range(N_JOINTS):
        buf[head, j, 0] = (n[JOINTS[j], 0] * opts[O_WIDTH] - opts[O_CX]) / opts[O_FX]
        buf[head, j, 1] = (n[JOINTS[j], 1] * opts[O_HEIGHT] - opts[O_CY]) / opts[O_FY]
    scalars[S_PRIOR_HEAD] = head
    count = min(scalars[S_PRIOR_COUNT] + 1.0, size)
    scalars[S_PRIOR_COUNT] = count
    n_limbs = LIMB_A.shape[0]
    if not active:
        return np.zeros(n_limbs), np.full(n_limbs, np.inf)
    taps = np.empty((1, offsets.shape[0], N_JOINTS, 2))
    for k in range(offsets.shape[0]):
        back = min(offsets[k], int(count) - 1)
        taps[0, k] = buf[(head - back) % size]
    mu, sigma = mlp_forward(prior_features(taps), weights, biases, mean, std)
    return mu[0], sigma[0]


@numba.njit(cache=True)
def _lowpass(n, w, sos, zi, fstate, scalars):
    """Step 2: one sample of the causal low-pass (:mod:`physiopose.engine.filtering`) on normalized x, y and world x,
    y, z; the first sample of a stream or after a gap starts it at steady state. Returns filtered (33, 2), (33, 3)."""
    x = np.empty(N_LANDMARKS * 5)
    x[: 2 * N_LANDMARKS] = n.reshape(-1)
    x[2 * N_LANDMARKS :] = w.reshape(-1)
    if scalars[S_FILTER_STARTED] == 0.0:
        sos_restart(zi, fstate, x)
        scalars[S_FILTER_STARTED] = 1.0
    y = np.empty_like(x)
    sos_step(sos, fstate, x, y)
    n_f = np.empty((N_LANDMARKS, 2))
    w_f = np.empty((N_LANDMARKS, 3))
    for i in range(N_LANDMARKS):
        n_f[i, 0], n_f[i, 1] = y[2 * i], y[2 * i + 1]
        for d in range(3):
            w_f[i, d] = y[2 * N_LANDMARKS + 3 * i + d]
    return n_f, w_f


@numba.njit(cache=True)
def _lines_of_sight(n_f, w_f, opts):
    """Step 3: unit lines of sight of the 12 joints, ``r ∝ ((x·W − cx)/fx, (y·H − cy)/fy, 1)``
    (:meth:`physiopose.engine.camera.Camera.rays`), and the world landmarks turned by the rotation that takes the
    optical axis to the hip mid-point's line of sight (``world_faces_hip_ray``). Returns rays (12, 3), world (33, 3)."""
    rays = np.empty((N_JOINTS, 3))
    for j in range(N_JOINTS):
        rx = (n_f[JOINTS[j], 0] * opts[O_WIDTH] - opts[O_CX]) / opts[O_FX]
        ry = (n_f[JOINTS[j], 1] * opts[O_HEIGHT] - opts[O_CY]) / opts[O_FY]
        rn = np.sqrt(rx * rx + ry * ry + 1.0)
        rays[j, 0], rays[j, 1], rays[j, 2] = rx / rn, ry / rn, 1.0 / rn
    if opts[O_FACES_HIP_RAY] == 0.0:
        return rays, w_f
    rot = _look_at(0.5 * (rays[J_L_HIP] + rays[J_R_HIP]))
    turned = np.empty((N_LANDMARKS, 3))
    for i in range(N_LANDMARKS):
        for r in range(3):
            turned[i, r] = rot[r, 0] * w_f[i, 0] + rot[r, 1] * w_f[i, 1] + rot[r, 2] * w_f[i, 2]
    return rays, turned


@numba.njit(cache=True)
def _bone_ratio_update(wj, vj, rays, prev_x, scalars, opts, ratios, variances, n_updates, q, prior_std):
    """Step 4: arm elevations from the world joints (humerothoracic, as :mod:`physiopose.engine.angles` defines them) →
    torso factors u(β) (:mod:`physiopose.engine.scapulohumeral`); this frame's ratio measurements at the previous
    solution's depths (ones before there is one) and one Kalman update (:mod:`physiopose.engine.bones`).
    Returns factors (4,), consistency gains (8,)."""
    down = 0.5 * (wj[J_L_HIP] + wj[J_R_HIP] - wj[J_L_SHOULDER] - wj[J_R_SHOULDER])
    factors = torso_factors(
        angle_between(wj[_L_EL] - wj[J_L_SHOULDER], down), angle_between(wj[_R_EL] - wj[J_R_SHOULDER], down)
    )
    depth = np.ones(N_JOINTS)
    if scalars[S_HAS_PREV] != 0.0:
        for j in range(N_JOINTS):
            depth[j] = prev_x[3 * j + 2]
    focal = np.empty((N_JOINTS, 2))
    for j in range(N_JOINTS):
        focal[j, 0] = rays[j, 0] / rays[j, 2]
        focal[j, 1] = rays[j, 1] / rays[j, 2]
    m_ratios, m_conf = measure_ratio_arrays(
        focal, depth, wj, vj, factors, ratios, opts[O_MAX_INCLINATION], opts[O_MIN_CONFIDENCE],
        opts[O_MAX_RATIO_DEVIATION],
    )  # fmt: skip
    kalman_update(
        ratios, variances, n_updates, q, m_ratios, m_conf, opts[O_MIN_CONFIDENCE], opts[O_RATIO_MEASUREMENT_STD]
    )
    return factors, ratio_consistency_gains(variances, prior_std, opts[O_CONSISTENCY_GAIN])


@numba.njit(cache=True)
def _scale_target(wj, vj, scalars, opts):
    """Step 6's target: ``S_target = 1.775·height`` if the height is given, else the running mean of the world
    joints' summed fixed bones weighted by (mean joint visibility)⁴ (BlazePose shrinks the skeleton it is unsure
    of), started from a prior. Returns (S_target, running mean)."""
    weight = (vj.sum() / N_JOINTS) ** 4
    scalars[S_WORLD_SUM] += weight * fixed_bone_sum_joints(wj)
    scalars[S_WORLD_W] += weight
    s_world_mean = scalars[S_WORLD_SUM] / scalars[S_WORLD_W]
    return (opts[O_S_HEIGHT] if opts[O_S_HEIGHT] > 0.0 else s_world_mean), s_world_mean


@numba.njit(cache=True)
def _problem(
    rays, wj, w_raw_j, vj, factors, ratios, gains, s_target, opts, weights_base, scalars, prev_pairs, prior_mu,
    prior_sigma,
):  # fmt: skip
    """Step 5: the frame's :class:`physiopose.engine.cost.FrameProblem` — line-of-sight weights ``λ3·f(v)`` and ``ρ``,
    world limb directions (their inclinations only, with ``world_inclination_only``) and weights, the world
    limbs' pairwise angles (the trust region's targets), the angle-rate band's targets ``α' + agreed change``
    (NaN without a previous solution), bone and torso targets and gains, the weights with ``S_target``, and the
    posture prior's limb directions (inclinations μ, 2D directions from the rays) with weights
    ``c = ω / (1 + σ²/σ_P²)`` (zeros without a prior).
    Returns (problem, world points (14, 3), filtered and raw pair angles (8,))."""
    rho = np.ones(N_JOINTS)
    if opts[O_VISIBILITY_FLOOR] > 0.0:
        for j in range(N_JOINTS):
            rho[j] = min(1.0, (vj[j] / opts[O_VISIBILITY_FLOOR]) ** 2)
    rho_pts = np.empty(N_POINTS)
    rho_pts[:N_JOINTS] = rho
    rho_pts[P_SHOULDER_MID] = min(rho[J_L_SHOULDER], rho[J_R_SHOULDER])
    rho_pts[P_HIP_MID] = min(rho[J_L_HIP], rho[J_R_HIP])
    wpts = _points(wj)
    n_limbs = LIMB_A.shape[0]
    kw = np.empty((n_limbs, 3))
    kw_u = np.empty((n_limbs, 3))
    kw_n = np.empty(n_limbs)
    limb_w = np.empty(n_limbs)
    for li in range(n_limbs):
        kw[li] = wpts[LIMB_B[li]] - wpts[LIMB_A[li]]
        kw_n[li] = np.sqrt(kw[li, 0] ** 2 + kw[li, 1] ** 2 + kw[li, 2] ** 2)
        kw_u[li] = kw[li] / kw_n[li]
        limb_w[li] = min(rho_pts[LIMB_A[li]], rho_pts[LIMB_B[li]])
    if opts[O_INCLINATION_ONLY] != 0.0:
        kw_u = inclination_dirs(kw_u, rays)
        for li in range(n_limbs):
            kw[li] = kw_u[li] * kw_n[li]
    filt_pairs = _pair_angles(wj)
    raw_pairs = _pair_angles(w_raw_j)
    n_pairs = ANGLE_LIMB_PAIRS.shape[0]
    rate_targets = np.full(n_pairs, np.nan)
    if scalars[S_HAS_PAIRS] != 0.0 and scalars[S_HAS_PREV] != 0.0:
        for k in range(n_pairs):
            rate_targets[k] = prev_pairs[0, k] + _agreed_change_one(
                filt_pairs[k] - prev_pairs[1, k], raw_pairs[k] - prev_pairs[2, k]
            )
    weights = weights_base.copy()
    weights[S_TARGET] = s_target
    sight_a = np.empty(N_JOINTS)
    for j in range(N_JOINTS):
        sight_a[j] = opts[O_LAMBDA3] * (0.5 + 0.5 * np.exp(-opts[O_LAMBDA4] * (1.0 - vj[j])))
    n_fixed = FIXED_BONE_TYPE_INDEX.shape[0]
    bone_target = np.empty(n_fixed)
    bone_gain = np.empty(n_fixed)
    for b in range(n_fixed):
        bone_target[b] = ratios[FIXED_BONE_TYPE_INDEX[b]]
        bone_gain[b] = gains[FIXED_BONE_TYPE_INDEX[b]]
    torso_target = np.empty(_TORSO_STATE.shape[0])
    torso_gain = np.empty(_TORSO_STATE.shape[0])
    for t in range(_TORSO_STATE.shape[0]):
        torso_target[t] = ratios[_TORSO_STATE[t]] * factors[t]
        torso_gain[t] = gains[_TORSO_STATE[t]]
    prior_dirs, prior_w = _prior_targets(prior_mu, prior_sigma, rays, kw_u, limb_w, opts, weights_base[W_PRIOR] > 0.0)
    problem = FrameProblem(
        rays, sight_a, rho, kw_u, limb_w, pairwise_angles(kw), bone_target, bone_gain, torso_target, torso_gain,
        weights, rate_targets, prior_dirs, prior_w,
    )  # fmt: skip
    return problem, wpts, filt_pairs, raw_pairs


@numba.njit(cache=True)
def _prior_targets(prior_mu, prior_sigma, rays, world_dirs, limb_w, opts, active):
    """J_P's limb directions (the predicted inclinations μ with the 2D limbs' directions) and weights
    ``c = ω / (1 + σ²/σ_P²)`` (13, 3) and (13,); zeros when the prior is not ``active``. With ``prior_torso`` not
    "all", the torso segments but (for "spine") the spine get no weight."""
    n_limbs = LIMB_A.shape[0]
    prior_w = np.zeros(n_limbs)
    if not active:
        return np.zeros((n_limbs, 3)), prior_w
    prior_dirs = directions_with_inclinations(prior_mu, rays, world_dirs)
    s2 = opts[O_PRIOR_SIGMA] ** 2
    for li in range(n_limbs):
        prior_w[li] = limb_w[li] / (1.0 + prior_sigma[li] ** 2 / s2)
    if opts[O_PRIOR_TORSO] < 2.0:
        for t in range(TORSO_LIMBS.shape[0]):
            if not (opts[O_PRIOR_TORSO] == 1.0 and TORSO_LIMBS[t] == _SPINE_LIMB):
                prior_w[TORSO_LIMBS[t]] = 0.0
        prior_w[_PELVIS_LIMB] = 0.0
    return prior_dirs, prior_w


@numba.njit(cache=True)
def _preconditioner(x0, problem, opts):
    """The solver's per-joint bases (:func:`physiopose.engine.solver.ray_basis`): the line-of-sight term's curvature
    across each ray, ``2·w_S·ρ·max(a(1 − a), 0.05) / (K·‖x0‖²)`` plus the nominal ``precondition_depth``, and the
    nominal one along it."""
    h_lat = np.empty(N_JOINTS)
    for j in range(N_JOINTS):
        d2 = x0[3 * j] ** 2 + x0[3 * j + 1] ** 2 + x0[3 * j + 2] ** 2
        a = problem.sight_a[j]
        h_lat[j] = (
            2 * opts[O_W_SIGHT] * problem.sight_rho[j] * max(a * (1 - a), 0.05) / (N_JOINTS * d2)
            + opts[O_PRECONDITION_DEPTH]
        )
    return ray_basis(problem.rays, h_lat, opts[O_PRECONDITION_DEPTH])


@numba.njit(cache=True)
def frame_finish(x, carry, state, out_world, out_cam):
    """Steps 6–7 of :mod:`physiopose.engine.pipeline` after the solve: scale ``x`` (36,) to S = S_target about the
    camera centre, remember it, and write all 33 landmarks (camera frame and hip-centred world) into ``out_cam`` and
    ``out_world`` (33, 3)."""
    option, s_target, s_world_mean, w_f, wpts, filt_pairs, raw_pairs = carry
    scalars, prev_x, prev_pairs = state[8], state[9], state[10]
    joints = x.reshape(N_JOINTS, 3) * (s_target / fixed_bone_sum_joints(x.reshape(N_JOINTS, 3)))
    prev_x[:] = joints.reshape(-1)
    scalars[S_HAS_PREV] = 1.0
    prev_pairs[0] = _pair_angles(joints)
    prev_pairs[1] = filt_pairs
    prev_pairs[2] = raw_pairs
    scalars[S_HAS_PAIRS] = 1.0
    pts = _points(joints)
    for j in range(N_JOINTS):
        out_cam[JOINTS[j]] = joints[j]
    carry_scale = s_target / s_world_mean
    for c in range(CARRIED.shape[0]):
        par = CARRIED_PARENTS[c]
        out_cam[CARRIED[c]] = pts[par] + carry_scale * (w_f[CARRIED[c]] - wpts[par])
    for i in range(N_LANDMARKS):
        out_world[i] = out_cam[i] - pts[P_HIP_MID]


@numba.njit(cache=True)
def frame_step(n_raw, w_raw, v, opts, weights_base, state, prior, out_world, out_cam):
    """One detected frame with the compiled L-BFGS: :func:`frame_setup`, solve, :func:`frame_finish`.

    Returns:
        (relabelling option: 0 none, bit 0 upper, bit 1 lower body; converged cost; iterations).
    """
    problem, x0, basis, carry = frame_setup(n_raw, w_raw, v, opts, weights_base, state, prior)
    z0 = _to_z(x0, basis)
    x, f, it, _, _ = _lbfgs(
        z0, problem, basis, int(opts[O_HISTORY]), int(opts[O_MAX_ITERATIONS]), opts[O_GTOL], opts[O_FTOL]
    )
    frame_finish(x, carry, state, out_world, out_cam)
    return carry[0], f, it


@numba.njit(cache=True)
def sequence_steps(normalized, world, visibility, detected, opts, weights_base, state, prior, out):
    """:func:`frame_step` over frames ``(T, 33, 2)``, ``(T, 33, 3)``, ``(T, 33)`` with ``detected`` (T,) bool;
    writes ``out`` = (world, camera frame (T, 33, 3), ratio history (T, 8), relabelling option (T,), cost (T,),
    iterations (T,)) of each frame (undetected frames' landmarks, cost and iterations are left as they are)."""
    out_world, out_cam, history, option, cost, iterations = out
    scalars, ratios = state[8], state[3]
    for t in range(normalized.shape[0]):
        if detected[t]:
            option[t], cost[t], iterations[t] = frame_step(
                normalized[t], world[t], visibility[t], opts, weights_base, state, prior, out_world[t], out_cam[t]
            )
        else:
            frame_missing(scalars)
        history[t] = ratios


def swapped_of(option: int) -> tuple[bool, bool]:
    """(upper, lower) relabelling of a :func:`frame_step` option."""
    return _SWAP_OPTIONS[int(option)]


# --- the pieces ------------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def _points(joints: np.ndarray) -> np.ndarray:
    """``(12, 3)`` joints → ``(14, 3)`` with the shoulder and hip mid-points
    (:func:`physiopose.engine.skeleton.points_from_joints`)."""
    pts = np.empty((N_POINTS, 3))
    pts[:N_JOINTS] = joints
    fill_mid_points(pts)
    return pts


@numba.njit(cache=True)
def fixed_bone_sum_joints(joints: np.ndarray) -> float:
    """Summed fixed bone length of ``(12, 3)`` joints (solver order)."""
    s = 0.0
    for q in range(FIXED_A.shape[0]):
        a, b = FIXED_A[q], FIXED_B[q]
        s += np.sqrt(
            (joints[b, 0] - joints[a, 0]) ** 2 + (joints[b, 1] - joints[a, 1]) ** 2 + (joints[b, 2] - joints[a, 2]) ** 2
        )
    return s


@numba.njit(cache=True)
def initial_guess(rays: np.ndarray, world_joints: np.ndarray) -> np.ndarray:
    """World joints placed on the hip mid-point's line of sight at the depth that best fits their 2D extent.

    With focal-plane coordinates ``p_j = r_j,xy / r_j,z``, hip offsets ``o_j = W_j − W_hip`` and the hip's ``p_h``:
    ``depth = Σ_j (p_j − p_h) · (o_j,xy − p_j o_j,z) / Σ_j ‖p_j − p_h‖²`` (least squares of the projection), clipped
    to [0.3, 50] m (3 m if undefined). Returns ``(36,)``.
    """
    n = rays.shape[0]
    focal = np.empty((n, 2))
    for j in range(n):
        focal[j, 0] = rays[j, 0] / rays[j, 2]
        focal[j, 1] = rays[j, 1] / rays[j, 2]
    hip_f = 0.5 * (focal[J_L_HIP] + focal[J_R_HIP])
    hip_w = 0.5 * (world_joints[J_L_HIP] + world_joints[J_R_HIP])
    num = 0.0
    denom = 0.0
    for j in range(n):
        for d in range(2):
            dp = focal[j, d] - hip_f[d]
            off_d = world_joints[j, d] - hip_w[d]
            off_z = world_joints[j, 2] - hip_w[2]
            num += dp * (off_d - focal[j, d] * off_z)
            denom += dp * dp
    depth = num / denom if denom > 1e-12 else 3.0
    depth = min(max(depth, 0.3), 50.0) if np.isfinite(depth) else 3.0
    out = np.empty(3 * n)
    for j in range(n):
        out[3 * j] = hip_f[0] * depth + world_joints[j, 0] - hip_w[0]
        out[3 * j + 1] = hip_f[1] * depth + world_joints[j, 1] - hip_w[1]
        out[3 * j + 2] = depth + world_joints[j, 2] - hip_w[2]
    return out


@numba.njit(cache=True)
def _pair_angles(joints: np.ndarray) -> np.ndarray:
    """``(12, 3)`` joints → ``(8,)`` angles ∠(k_i, k_j) (radians) between the limb pairs of the body angles
    (:data:`physiopose.engine.cost.ANGLE_LIMB_PAIRS`)."""
    k = _unit_limbs(joints)
    out = np.empty(ANGLE_LIMB_PAIRS.shape[0])
    for q in range(ANGLE_LIMB_PAIRS.shape[0]):
        a, b = k[ANGLE_LIMB_PAIRS[q, 0]], k[ANGLE_LIMB_PAIRS[q, 1]]
        cx = a[1] * b[2] - a[2] * b[1]
        cy = a[2] * b[0] - a[0] * b[2]
        cz = a[0] * b[1] - a[1] * b[0]
        out[q] = np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
    return out


@numba.njit(cache=True)
def _agreed_change_one(filtered: float, raw: float) -> float:
    """The change of a body angle that the filtered and the raw world landmarks agree on: the smaller of the two
    where they have the same sign, else 0. A single-frame outlier of BlazePose moves the raw angle only; the filter's
    response to a jump (it blends two postures into one that neither shows) moves the filtered one only."""
    if np.sign(filtered) != np.sign(raw):
        return 0.0
    return np.sign(raw) * min(abs(filtered), abs(raw))


def agreed_change(filtered: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """Element-wise :func:`_agreed_change_one` of two arrays of angle changes."""
    return np.array([_agreed_change_one(float(f), float(r)) for f, r in zip(filtered, raw, strict=True)])


@numba.njit(cache=True)
def _label_scores(n, w, v, ref_2d, ref_dirs, perms):
    """Disagreement of each labelling (rows of ``perms``: joint → landmark index) with the reference frame.

    Visibility-weighted mean squared 2D distance of the labelling's joints to the reference (relative to the
    reference skeleton's squared image size), plus 0.1 × the mean (1 − cos) between its world limb directions and
    the reference's.
    """
    n_opt, n_j = perms.shape
    lo0 = np.full(2, np.inf)
    hi0 = np.full(2, -np.inf)
    for j in range(n_j):
        for d in range(2):
            lo0[d] = min(lo0[d], ref_2d[j, d])
            hi0[d] = max(hi0[d], ref_2d[j, d])
    size2 = (hi0[0] - lo0[0]) ** 2 + (hi0[1] - lo0[1]) ** 2 + 1e-12
    scores = np.empty(n_opt)
    joints = np.empty((n_j, 3))
    for o in range(n_opt):
        num = 0.0
        den = 0.0
        for j in range(n_j):
            lm = perms[o, j]
            num += v[lm] * ((n[lm, 0] - ref_2d[j, 0]) ** 2 + (n[lm, 1] - ref_2d[j, 1]) ** 2)
            den += v[lm]
            for d in range(3):
                joints[j, d] = w[lm, d]
        d2 = num / (den + 1e-9) / size2
        dirs = _unit_limbs(joints)
        dw = 0.0
        for li in range(dirs.shape[0]):
            dw += 1.0 - (dirs[li, 0] * ref_dirs[li, 0] + dirs[li, 1] * ref_dirs[li, 1] + dirs[li, 2] * ref_dirs[li, 2])
        scores[o] = d2 + 0.1 * dw / dirs.shape[0]
    return scores


@numba.njit(cache=True)
def _unit_limbs(joints):
    """``(12, 3)`` joints → ``(13, 3)`` unit limb vectors of :data:`physiopose.engine.skeleton.LIMBS`."""
    pts = _points(joints)
    out = np.empty((LIMB_A.shape[0], 3))
    for li in range(LIMB_A.shape[0]):
        k = pts[LIMB_B[li]] - pts[LIMB_A[li]]
        out[li] = k / (np.sqrt(k[0] ** 2 + k[1] ** 2 + k[2] ** 2) + 1e-12)
    return out


@numba.njit(cache=True)
def inclination_dirs(world_dirs: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """World limb directions with their image-plane part replaced by the 2D landmarks' (13, 3).

    For limb a → b with unit line of sight r_a at its start: keep the world direction's component along r_a,
    ``w_z = ŵ · r_a`` (its inclination out of the image plane: the depth evidence), and give it the 2D limb's
    direction (:func:`directions_with_inclinations`).

    Args:
        world_dirs: ``(13, 3)`` unit world limb directions (:data:`physiopose.engine.skeleton.LIMBS`).
        rays: ``(12, 3)`` unit lines of sight of the joints.
    """
    pts = _ray_points(rays)
    wz = np.empty(LIMB_A.shape[0])
    for li in range(LIMB_A.shape[0]):
        ra = pts[LIMB_A[li]]
        wz[li] = world_dirs[li, 0] * ra[0] + world_dirs[li, 1] * ra[1] + world_dirs[li, 2] * ra[2]
    return directions_with_inclinations(wz, rays, world_dirs)


@numba.njit(cache=True)
def _ray_points(rays: np.ndarray) -> np.ndarray:
    """``(12, 3)`` unit rays → ``(14, 3)`` with the shoulder and hip mid-points' lines of sight, the normalised
    means of the two joints' (exact when both joints are at the same depth)."""
    pts = _points(rays)
    for q in (P_SHOULDER_MID, P_HIP_MID):
        n = np.sqrt(pts[q, 0] ** 2 + pts[q, 1] ** 2 + pts[q, 2] ** 2)
        for d in range(3):
            pts[q, d] /= n
    return pts


@numba.njit(cache=True)
def directions_with_inclinations(wz: np.ndarray, rays: np.ndarray, fallback_dirs: np.ndarray) -> np.ndarray:
    """Unit limb directions (13, 3) with inclinations ``wz`` (13,) whose image is the 2D limb.

    For limb a → b with unit line of sight r_a at its start, point the part perpendicular to r_a along the 2D limb
    ``d = r_b / (r_b · r_a) − r_a`` (the limb's image, made perpendicular to r_a)::

        out = √(1 − w_z²) · d / ‖d‖ + w_z · r_a

    Where the 2D limb is a point, ``fallback_dirs``' own perpendicular part is kept. Used for the world limbs
    (:func:`inclination_dirs`) and the posture prior's (:mod:`physiopose.engine.cost`, ``J_P``).
    """
    pts = _ray_points(rays)
    out = np.empty((LIMB_A.shape[0], 3))
    for li in range(LIMB_A.shape[0]):
        ra = pts[LIMB_A[li]]
        rb = pts[LIMB_B[li]]
        rab = rb[0] * ra[0] + rb[1] * ra[1] + rb[2] * ra[2]
        dv = rb / rab - ra
        dv -= (dv[0] * ra[0] + dv[1] * ra[1] + dv[2] * ra[2]) * ra
        w_z = wz[li]
        n2 = np.sqrt(dv[0] ** 2 + dv[1] ** 2 + dv[2] ** 2)
        if n2 <= 1e-9:  # the 2D limb is (nearly) a point: keep the fallback's own perpendicular direction
            fz = fallback_dirs[li, 0] * ra[0] + fallback_dirs[li, 1] * ra[1] + fallback_dirs[li, 2] * ra[2]
            dv = fallback_dirs[li] - fz * ra
            n2 = np.sqrt(dv[0] ** 2 + dv[1] ** 2 + dv[2] ** 2) + 1e-300
        perp = np.sqrt(max(0.0, 1.0 - w_z * w_z))
        vv = perp * dv / n2 + w_z * ra
        out[li] = vv / np.sqrt(vv[0] ** 2 + vv[1] ** 2 + vv[2] ** 2)
    return out


@numba.njit(cache=True)
def _look_at(direction: np.ndarray) -> np.ndarray:
    """Rotation taking the optical axis (0, 0, 1) to ``direction`` by the shortest arc (Rodrigues)."""
    d = direction / np.sqrt(direction[0] ** 2 + direction[1] ** 2 + direction[2] ** 2)
    s = np.sqrt(d[0] ** 2 + d[1] ** 2)  # ‖(0,0,1) × d‖, the axis being (−d_y, d_x, 0)
    c = d[2]
    out = np.eye(3)
    if s < 1e-12:
        return out
    kx = np.zeros((3, 3))
    k0, k1 = -d[1] / s, d[0] / s
    kx[0, 2] = k1
    kx[1, 2] = -k0
    kx[2, 0] = -k1
    kx[2, 1] = k0
    return out + s * kx + (1 - c) * (kx @ kx)
