"""The compiled per-frame step of the refinement: one function from a frame's landmarks to its refined skeleton.

:class:`physiopose.engine.pipeline.Refiner` (one :meth:`~physiopose.engine.pipeline.Refiner.step` per frame) and
:func:`physiopose.engine.pipeline.refine_sequence` (a compiled loop over a recording) both run :func:`frame_step`, so
that there is one definition of what a frame does (the steps are listed in :mod:`physiopose.engine.pipeline`'s
docstring). Everything a stream remembers between frames lives in the arrays of a :class:`StepState`, which the compiled
code updates in place; the parameters it reads per frame are a :class:`StepOptions` (:func:`step_options`), the cost's
weights a :class:`physiopose.engine.cost.CostWeights`, the posture prior a :class:`PriorNetwork`: named fields, also in
compiled code.

The whole step (relabelling, filter, lines of sight, bone-ratio Kalman update, the frame problem, the L-BFGS
solve and the carried landmarks) is compiled with numba, because calling a dozen small compiled functions and
NumPy operations from Python per frame cost more than the solve itself (``benchmarks/bench_refine.py``).
:func:`frame_setup` and :func:`frame_finish` are the parts before and after the solve, for the SciPy solvers.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Protocol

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
    TORSO_LIMBS,
    CostWeights,
    FrameProblem,
    pairwise_angles,
    visibility_weight,
)
from physiopose.engine.filtering import StreamingLowpass, sos_restart, sos_step
from physiopose.engine.posture_prior.features import read_prior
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
from physiopose.engine.solver import lbfgs, ray_basis, to_z

if TYPE_CHECKING:
    from physiopose.engine.camera import Camera
    from physiopose.engine.config import RefinementConfig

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
_TRACK_START_COSTS = np.array([0.0, np.inf, np.inf, np.inf])
"""The forward labelling's path costs at a track's start (:func:`forward_labelling`): BlazePose's labels."""
_SPINE_LIMB = [name for name, _, _ in LIMBS].index("spine")
_PELVIS_LIMB = [name for name, _, _ in LIMBS].index("pelvis")


class StepOptions(NamedTuple):
    """The per-stream parameters :func:`frame_step` reads (a NamedTuple, so that compiled code reads them by name),
    from :func:`step_options`. Angles in radians, lengths in metres, camera in pixels."""

    swap_check: bool
    """Relabel left/right where that agrees better with the previous frame (``RefinementConfig.swap_check``)."""
    swap_margin: float
    """A relabelling is adopted below this fraction of the given labels' disagreement."""
    max_relabel_frames: float
    """A relabelling that lasts longer than this many frames restarts the track (``max_relabel_s`` × fps)."""
    forward_relabel: bool
    """Choose the labelling by :func:`forward_labelling` (``prior_forward_relabel`` with the prior on), else frame by
    frame (:func:`greedy_labelling`)."""
    faces_hip_ray: bool
    """Turn the world landmarks to face the hip mid-point's line of sight."""
    inclination_only: bool
    """Keep only the world limbs' inclinations out of the image plane."""
    visibility_floor: float
    """ρ = min(1, (v / floor)²) below it (0: off)."""
    lambda3: float
    """λ3 of the lines of sight' weights ``λ3·f(v)``."""
    lambda4: float
    """λ4 of ``f(v) = ½ + ½·exp(−λ4·(1 − v))``."""
    precondition_depth: float
    """The preconditioner's nominal stiffness along the lines of sight."""
    history: int
    """L-BFGS memory."""
    max_iterations: int
    """L-BFGS iteration cap."""
    gtol: float
    """L-BFGS gradient tolerance."""
    ftol: float
    """L-BFGS relative cost-decrease tolerance."""
    max_inclination: float
    """Bones inclined more than this out of the image plane are not measured (radians)."""
    min_confidence: float
    """Ratio measurements below this confidence are not used."""
    max_ratio_deviation: float
    """Ratio measurements farther than this fraction from the initial ratio are rejected."""
    ratio_measurement_std: float
    """The Kalman filter's measurement noise (relative)."""
    consistency_gain: float
    """g of the ratio terms' gains ``1 + g·(1 − σ/σ0)``."""
    s_height: float
    """``S_target = 1.775·height`` when the height is given, else 0 (BlazePose's scale)."""
    fx: float
    fy: float
    cx: float
    cy: float
    width: float
    height: float
    prior_sigma: float
    """σ_P of the posture prior's weights ``c = ω / (1 + σ²/σ_P²)``."""
    prior_torso: int
    """Posture prior on the torso segments: 2 all, 1 the spine only, 0 none."""
    prior_mirror: bool
    """Read the prior on the frame and on its mirror image and combine the two (``RefinementConfig.prior_mirror``)."""


PRIOR_TORSO = {"all": 2, "spine": 1, "none": 0}
"""``RefinementConfig.prior_torso`` → :attr:`StepOptions.prior_torso`."""


def step_options(
    config: RefinementConfig, fps: float, camera: Camera, height_m: float | None, *, prior_on: bool
) -> StepOptions:
    """:class:`StepOptions` from a :class:`physiopose.engine.config.RefinementConfig`, the stream's frame rate, its
    :class:`physiopose.engine.camera.Camera`, the person's height (None: BlazePose's scale) and whether the posture
    prior is on (the ``prior_*`` settings apply only then). Every field has one type whatever the inputs' (one
    compiled specialisation)."""
    return StepOptions(
        swap_check=bool(config.swap_check),
        swap_margin=float(config.swap_margin),
        max_relabel_frames=float(config.max_relabel_s * fps),
        forward_relabel=bool(prior_on and config.prior_forward_relabel),
        faces_hip_ray=bool(config.world_faces_hip_ray),
        inclination_only=bool(config.world_inclination_only),
        visibility_floor=float(config.visibility_floor),
        lambda3=float(config.lambda3),
        lambda4=float(config.lambda4),
        precondition_depth=float(config.precondition_depth),
        history=int(config.history),
        max_iterations=int(config.max_iterations),
        gtol=float(config.gtol),
        ftol=float(config.ftol),
        max_inclination=float(np.radians(config.max_inclination_deg)),
        min_confidence=float(config.min_confidence),
        max_ratio_deviation=float(config.max_ratio_deviation),
        ratio_measurement_std=float(config.ratio_measurement_std),
        consistency_gain=float(config.consistency_gain),
        s_height=float(FIXED_SUM_PER_HEIGHT * height_m) if height_m else 0.0,
        fx=float(camera.fx),
        fy=float(camera.fy),
        cx=float(camera.cx),
        cy=float(camera.cy),
        width=float(camera.width),
        height=float(camera.height),
        prior_sigma=float(config.prior_sigma),
        prior_torso=PRIOR_TORSO[config.prior_torso],
        prior_mirror=bool(config.prior_mirror),
    )


STREAM_SCALARS = np.dtype(
    [
        ("has_prev", np.float64),  # the previous frame's solution is valid (1) or not (0)
        ("filter_started", np.float64),  # the low-pass has been started since the last gap
        ("run_upper", np.float64),  # frames the upper body has been relabelled in a row
        ("run_lower", np.float64),  # … the lower body
        ("world_sum", np.float64),  # the world scale's running weighted sum of summed fixed bones
        ("world_w", np.float64),  # … and of weights
        ("has_pairs", np.float64),  # the previous frame's limb-pair angles are valid
        ("prior_count", np.float64),  # frames in the prior's ring buffer since the last gap
        ("prior_head", np.float64),  # the ring buffer's newest slot
        ("prev_option", np.float64),  # the previous frame's labelling (0–3, as ``_relabel``'s option)
    ]
)
"""The named scalars a stream carries between frames (one record of :attr:`StepState.scalars`, read and written by
name in compiled code)."""


class StreamScalars(Protocol):
    """One record of :data:`STREAM_SCALARS` as the compiled step reads and writes it (``sc.has_prev = 1.0``); the
    type of the ``sc`` arguments below."""

    has_prev: float
    filter_started: float
    run_upper: float
    run_lower: float
    world_sum: float
    world_w: float
    has_pairs: float
    prior_count: float
    prior_head: float
    prev_option: float


class PriorNetwork(NamedTuple):
    """The posture prior as the compiled step takes it (:func:`physiopose.engine.pipeline.prior_arrays`)."""

    weights: tuple
    """Per layer ``(in, out)`` float32."""
    biases: tuple
    """Per layer ``(out,)`` float32."""
    mean: np.ndarray
    """(F,) input standardisation."""
    std: np.ndarray
    """(F,)."""
    tap_offsets: np.ndarray
    """(K,) int64 delays of the input taps in frames."""


class StepState(NamedTuple):
    """What a stream remembers between frames: arrays that the compiled step updates in place.

    The filter's arrays are a :class:`physiopose.engine.filtering.StreamingLowpass`'s; the bone-ratio Kalman state
    is the estimator's own :class:`physiopose.engine.bones.BoneRatioState` arrays (shared, so the estimator sees
    every update).
    """

    filter_sos: np.ndarray
    """(S, 6) the low-pass's second-order sections."""
    filter_zi: np.ndarray
    """(S, 2) their steady state for a unit input."""
    filter_state: np.ndarray
    """(S, 2, 165) their delays."""
    ratios: np.ndarray
    """(8,) bone-length ratios (Kalman means)."""
    variances: np.ndarray
    """(8,) their variances."""
    n_updates: np.ndarray
    """(8,) measurements taken per ratio."""
    process_variance: np.ndarray
    """(8,) the random walk's variance per frame."""
    prior_std: np.ndarray
    """(8,) the anthropometric prior's standard deviation."""
    scalars: np.ndarray
    """(1,) record of :data:`STREAM_SCALARS`."""
    prev_x: np.ndarray
    """(36,) previous frame's solution (camera frame, metres)."""
    prev_pairs: np.ndarray
    """(3, 8) previous frame's body-angle limb-pair angles: solution's, filtered world's, raw world's (radians)."""
    ref_2d: np.ndarray
    """(12, 2) previous frame's input joints as relabelled (normalized)."""
    ref_dirs: np.ndarray
    """(13, 3) previous frame's input world limb directions as relabelled."""
    label_costs: np.ndarray
    """(4,) the forward recursion's path cost of each labelling of the current frame (:func:`forward_labelling`)."""
    prior_buf: np.ndarray
    """(L, 12, 2) ring buffer of the last L frames' relabelled joints in focal-plane coordinates (the posture
    prior's input taps; L = the longest tap + 1)."""

    @classmethod
    def new(
        cls, config, fps: float, estimator: BoneRatioEstimator, prior_len: int = 1, filter_order: int | None = None
    ) -> StepState:
        """A stream's start: filter delays zero, the world scale's running mean started from its prior. The low-pass
        has ``filter_order`` (None: ``config.filter_order``)."""
        order = config.filter_order if filter_order is None else filter_order
        lowpass = StreamingLowpass(fps, N_LANDMARKS * 5, config.cutoff_hz, order)
        scalars = np.zeros(1, dtype=STREAM_SCALARS)
        # visibility-weighted running mean of the world landmarks' summed fixed bones, started from a prior
        scalars["world_sum"] = config.world_scale_prior * config.world_scale_prior_weight
        scalars["world_w"] = config.world_scale_prior_weight
        s = estimator.state
        return cls(
            lowpass.sos,
            lowpass.zi,
            lowpass.state,
            s.ratios,
            s.variances,
            s.n_updates,
            estimator.process_variance,
            estimator.prior_std,
            scalars,
            np.zeros(3 * N_JOINTS),
            np.zeros((3, ANGLE_LIMB_PAIRS.shape[0])),
            np.zeros((N_JOINTS, 2)),
            np.zeros((LIMB_A.shape[0], 3)),
            np.array(_TRACK_START_COSTS),
            np.zeros((max(1, int(prior_len)), N_JOINTS, 2)),
        )


class StepCarry(NamedTuple):
    """What :func:`frame_setup` hands to :func:`frame_finish` around the solve."""

    option: int
    """The relabelling (0 none, bit 0 upper, bit 1 lower body)."""
    s_target: float
    """The gauge's summed fixed bones (metres)."""
    s_world_mean: float
    """The world landmarks' running summed fixed bones."""
    world_filtered: np.ndarray
    """(33, 3) the filtered (and turned) world landmarks."""
    world_points: np.ndarray
    """(14, 3) their joints and mid-points."""
    filtered_pairs: np.ndarray
    """(8,) the filtered world's body-angle limb-pair angles."""
    raw_pairs: np.ndarray
    """(8,) the raw world's."""


class SequenceOutput(NamedTuple):
    """:func:`sequence_steps`' outputs, written per frame."""

    world: np.ndarray
    """(T, 33, 3) hip-centred refined landmarks."""
    camera_frame: np.ndarray
    """(T, 33, 3) camera-frame refined landmarks."""
    ratio_history: np.ndarray
    """(T, 8) bone ratios after each frame."""
    option: np.ndarray
    """(T,) relabelling option."""
    cost: np.ndarray
    """(T,) converged cost."""
    iterations: np.ndarray
    """(T,) solver iterations."""


# ---------------------------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def frame_missing(scalars: np.ndarray) -> None:
    """A frame with no person: the filter restarts at the next frame, the solve starts again from the world
    landmarks, and relabelling starts over. ``scalars``: :attr:`StepState.scalars`."""
    sc = scalars[0]
    sc.filter_started = 0.0
    sc.has_prev = 0.0
    sc.run_upper = 0.0
    sc.run_lower = 0.0
    sc.prior_count = 0.0


@numba.njit(cache=True)
def frame_setup(
    n_raw: np.ndarray,
    w_raw: np.ndarray,
    v: np.ndarray,
    opts: StepOptions,
    weights: CostWeights,
    state: StepState,
    prior: PriorNetwork,
) -> tuple[FrameProblem, np.ndarray, np.ndarray, StepCarry]:
    """Steps 1–5 of :mod:`physiopose.engine.pipeline` up to the solve: ``(33, 2)`` normalized, ``(33, 3)`` world and
    ``(33,)`` visibility of a detected frame → (problem, x0 (36,), basis (12, 3, 3), carry). Updates ``state`` in
    place. ``weights.w_prior`` 0 switches the posture prior off."""
    sc = state.scalars[0]
    ratios, prev_x = state.ratios, state.prev_x
    option, n, w, vis = _relabel(n_raw, w_raw, v, opts, sc, state.ref_2d, state.ref_dirs, state.label_costs)
    prior_mu, prior_sigma = _posture_prior(n, opts, sc, state.prior_buf, prior, weights.w_prior > 0.0)
    n_f, w_f = _lowpass(n, w, state.filter_sos, state.filter_zi, state.filter_state, sc)
    rays, w_f = _lines_of_sight(n_f, w_f, opts)
    wj = np.empty((N_JOINTS, 3))
    w_raw_j = np.empty((N_JOINTS, 3))
    vj = np.empty(N_JOINTS)
    for j in range(N_JOINTS):
        wj[j] = w_f[JOINTS[j]]
        w_raw_j[j] = w[JOINTS[j]]
        vj[j] = vis[JOINTS[j]]
    factors, gains = _bone_ratio_update(wj, vj, rays, sc, opts, state)
    s_target, s_world_mean = _scale_target(wj, vj, sc, opts)
    problem, wpts, filt_pairs, raw_pairs = _problem(
        rays, wj, w_raw_j, vj, factors, ratios, gains, s_target, opts, weights, sc, state.prev_pairs, prior_mu,
        prior_sigma,
    )  # fmt: skip
    x0 = prev_x.copy() if sc.has_prev != 0.0 else initial_guess(rays, wj)
    basis = preconditioner(x0, problem, opts)
    return problem, x0, basis, StepCarry(option, s_target, s_world_mean, w_f, wpts, filt_pairs, raw_pairs)


@numba.njit(cache=True)
def _relabel(
    n_raw: np.ndarray,
    w_raw: np.ndarray,
    v: np.ndarray,
    opts: StepOptions,
    sc: StreamScalars,
    ref_2d: np.ndarray,
    ref_dirs: np.ndarray,
    costs: np.ndarray,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Step 1: the left/right labelling of the raw input, from its four labellings' disagreement with the previous
    frame's input as relabelled (:func:`_label_scores`): frame by frame (:func:`greedy_labelling`) or by the forward
    recursion (:func:`forward_labelling`, path costs ``costs`` (4,), restarted with the track). BlazePose's own
    swaps are short-lived: a relabelling that persists beyond ``max_relabel_s`` means that the track itself took the
    wrong side (e.g. while the person turned sideways), so the track restarts on BlazePose's labels. Returns
    (option, relabelled (33, 2), (33, 3), (33,)); ``ref_2d``/``ref_dirs`` become this frame's."""
    option = 0
    if opts.swap_check and sc.has_prev != 0.0:
        scores = _label_scores(n_raw, w_raw, v, ref_2d, ref_dirs, SWAP_PERMS)
        if opts.forward_relabel:
            option = forward_labelling(scores, costs, int(sc.prev_option), opts.swap_margin)
        else:
            option = greedy_labelling(scores, opts.swap_margin)
        sc.run_upper = sc.run_upper + 1.0 if option & 1 else 0.0
        sc.run_lower = sc.run_lower + 1.0 if option & 2 else 0.0
        if max(sc.run_upper, sc.run_lower) > opts.max_relabel_frames:
            option = 0
            sc.run_upper = 0.0
            sc.run_lower = 0.0
            sc.filter_started = 0.0
            sc.has_prev = 0.0
    if sc.has_prev == 0.0:  # a track starts (or restarts) on BlazePose's labels
        costs[:] = _TRACK_START_COSTS
    sc.prev_option = option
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
def _posture_prior(
    n: np.ndarray, opts: StepOptions, sc: StreamScalars, buf: np.ndarray, prior: PriorNetwork, active: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Step 1b: this frame's relabelled joints, in focal-plane coordinates ``((x·W − c_x)/f_x, (y·H − c_y)/f_y)``,
    into the ring buffer; with the prior ``active``, its taps (``t − offset_k`` frames, held at the oldest frame
    since the last gap) through the network (:mod:`physiopose.engine.posture_prior.features`). Returns the limbs'
    predicted inclinations μ and uncertainties σ (13,) each (σ = ∞ when inactive), read as seen and, with
    ``prior_mirror``, mirrored (:func:`physiopose.engine.posture_prior.features.read_prior`)."""
    offsets = prior.tap_offsets
    size = buf.shape[0]
    head = (int(sc.prior_head) + 1) % size
    for j in range(N_JOINTS):
        buf[head, j, 0] = (n[JOINTS[j], 0] * opts.width - opts.cx) / opts.fx
        buf[head, j, 1] = (n[JOINTS[j], 1] * opts.height - opts.cy) / opts.fy
    sc.prior_head = head
    count = min(sc.prior_count + 1.0, size)
    sc.prior_count = count
    n_limbs = LIMB_A.shape[0]
    if not active:
        return np.zeros(n_limbs), np.full(n_limbs, np.inf)
    taps = np.empty((1, offsets.shape[0], N_JOINTS, 2))
    for k in range(offsets.shape[0]):
        back = min(offsets[k], int(count) - 1)
        taps[0, k] = buf[(head - back) % size]
    mu, sigma = read_prior(taps, prior.weights, prior.biases, prior.mean, prior.std, opts.prior_mirror)
    return mu[0], sigma[0]


@numba.njit(cache=True)
def _lowpass(
    n: np.ndarray, w: np.ndarray, sos: np.ndarray, zi: np.ndarray, fstate: np.ndarray, sc: StreamScalars
) -> tuple[np.ndarray, np.ndarray]:
    """Step 2: one sample of the causal low-pass (:mod:`physiopose.engine.filtering`) on normalized x, y and world x,
    y, z; the first sample of a stream or after a gap starts it at steady state. Returns filtered (33, 2), (33, 3)."""
    x = np.empty(N_LANDMARKS * 5)
    x[: 2 * N_LANDMARKS] = n.reshape(-1)
    x[2 * N_LANDMARKS :] = w.reshape(-1)
    if sc.filter_started == 0.0:
        sos_restart(zi, fstate, x)
        sc.filter_started = 1.0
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
def _lines_of_sight(n_f: np.ndarray, w_f: np.ndarray, opts: StepOptions) -> tuple[np.ndarray, np.ndarray]:
    """Step 3: unit lines of sight of the 12 joints, ``r ∝ ((x·W − cx)/fx, (y·H − cy)/fy, 1)``
    (:meth:`physiopose.engine.camera.Camera.rays`), and the world landmarks turned by the rotation that takes the
    optical axis to the hip mid-point's line of sight (``world_faces_hip_ray``). Returns rays (12, 3), world (33, 3)."""
    rays = np.empty((N_JOINTS, 3))
    for j in range(N_JOINTS):
        rx = (n_f[JOINTS[j], 0] * opts.width - opts.cx) / opts.fx
        ry = (n_f[JOINTS[j], 1] * opts.height - opts.cy) / opts.fy
        rn = np.sqrt(rx * rx + ry * ry + 1.0)
        rays[j, 0], rays[j, 1], rays[j, 2] = rx / rn, ry / rn, 1.0 / rn
    if not opts.faces_hip_ray:
        return rays, w_f
    rot = look_at(0.5 * (rays[J_L_HIP] + rays[J_R_HIP]))
    turned = np.empty((N_LANDMARKS, 3))
    for i in range(N_LANDMARKS):
        for r in range(3):
            turned[i, r] = rot[r, 0] * w_f[i, 0] + rot[r, 1] * w_f[i, 1] + rot[r, 2] * w_f[i, 2]
    return rays, turned


@numba.njit(cache=True)
def _bone_ratio_update(
    wj: np.ndarray, vj: np.ndarray, rays: np.ndarray, sc: StreamScalars, opts: StepOptions, state: StepState
) -> tuple[np.ndarray, np.ndarray]:
    """Step 4: arm elevations from the world joints (humerothoracic, as :mod:`physiopose.engine.angles` defines them) →
    torso factors u(β) (:mod:`physiopose.engine.scapulohumeral`); this frame's ratio measurements at the previous
    solution's depths (ones before there is one) and one Kalman update (:mod:`physiopose.engine.bones`).
    Returns factors (4,), consistency gains (8,)."""
    down = 0.5 * (wj[J_L_HIP] + wj[J_R_HIP] - wj[J_L_SHOULDER] - wj[J_R_SHOULDER])
    factors = torso_factors(
        angle_between(wj[_L_EL] - wj[J_L_SHOULDER], down), angle_between(wj[_R_EL] - wj[J_R_SHOULDER], down)
    )
    depth = np.ones(N_JOINTS)
    if sc.has_prev != 0.0:
        for j in range(N_JOINTS):
            depth[j] = state.prev_x[3 * j + 2]
    focal = np.empty((N_JOINTS, 2))
    for j in range(N_JOINTS):
        focal[j, 0] = rays[j, 0] / rays[j, 2]
        focal[j, 1] = rays[j, 1] / rays[j, 2]
    m_ratios, m_conf = measure_ratio_arrays(
        focal, depth, wj, vj, factors, state.ratios, opts.max_inclination, opts.min_confidence,
        opts.max_ratio_deviation,
    )  # fmt: skip
    kalman_update(
        state.ratios, state.variances, state.n_updates, state.process_variance, m_ratios, m_conf,
        opts.min_confidence, opts.ratio_measurement_std,
    )  # fmt: skip
    return factors, ratio_consistency_gains(state.variances, state.prior_std, opts.consistency_gain)


@numba.njit(cache=True)
def _scale_target(wj: np.ndarray, vj: np.ndarray, sc: StreamScalars, opts: StepOptions) -> tuple[float, float]:
    """Step 6's target: ``S_target = 1.775·height`` if the height is given, else the running mean of the world
    joints' summed fixed bones weighted by (mean joint visibility)⁴ (BlazePose shrinks the skeleton it is unsure
    of), started from a prior. Returns (S_target, running mean)."""
    weight = float(vj.sum() / N_JOINTS) ** 4
    sc.world_sum += weight * fixed_bone_sum_joints(wj)
    sc.world_w += weight
    s_world_mean = sc.world_sum / sc.world_w
    return (opts.s_height if opts.s_height > 0.0 else s_world_mean), s_world_mean


@numba.njit(cache=True)
def _problem(
    rays: np.ndarray,
    wj: np.ndarray,
    w_raw_j: np.ndarray,
    vj: np.ndarray,
    factors: np.ndarray,
    ratios: np.ndarray,
    gains: np.ndarray,
    s_target: float,
    opts: StepOptions,
    weights: CostWeights,
    sc: StreamScalars,
    prev_pairs: np.ndarray,
    prior_mu: np.ndarray,
    prior_sigma: np.ndarray,
) -> tuple[FrameProblem, np.ndarray, np.ndarray, np.ndarray]:
    """Step 5: the frame's :class:`physiopose.engine.cost.FrameProblem` — line-of-sight weights ``λ3·f(v)`` and ``ρ``,
    world limb directions (their inclinations only, with ``world_inclination_only``) and weights, the world
    limbs' pairwise angles (the trust region's targets), the angle-rate band's targets ``α' + agreed change``
    (NaN without a previous solution), bone and torso targets and gains, the weights with ``S_target``, and the
    posture prior's limb directions (inclinations μ, 2D directions from the rays) with weights
    ``c = ω / (1 + σ²/σ_P²)`` (zeros without a prior).
    Returns (problem, world points (14, 3), filtered and raw pair angles (8,))."""
    rho = np.ones(N_JOINTS)
    if opts.visibility_floor > 0.0:
        for j in range(N_JOINTS):
            rho[j] = min(1.0, (vj[j] / opts.visibility_floor) ** 2)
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
    if opts.inclination_only:
        kw_u = inclination_dirs(kw_u, rays)
        for li in range(n_limbs):
            kw[li] = kw_u[li] * kw_n[li]
    filt_pairs = _pair_angles(wj)
    raw_pairs = _pair_angles(w_raw_j)
    n_pairs = ANGLE_LIMB_PAIRS.shape[0]
    rate_targets = np.full(n_pairs, np.nan)
    if sc.has_pairs != 0.0 and sc.has_prev != 0.0:
        for k in range(n_pairs):
            target = prev_pairs[0, k] + agreed_change(filt_pairs[k] - prev_pairs[1, k], raw_pairs[k] - prev_pairs[2, k])
            # an angle between two limbs lies in [0, π]: a target beyond would pin it to 0 (or π), where it is not
            # differentiable (a straight knee held straight by J_R, a kink the solver cannot converge at)
            rate_targets[k] = min(max(target, 0.0), np.pi)
    sight_a = np.empty(N_JOINTS)
    for j in range(N_JOINTS):
        sight_a[j] = opts.lambda3 * visibility_weight(vj[j], opts.lambda4)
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
    prior_dirs, prior_w = _prior_targets(prior_mu, prior_sigma, rays, kw_u, limb_w, opts, weights.w_prior > 0.0)
    problem = FrameProblem(
        rays, sight_a, rho, kw_u, limb_w, pairwise_angles(kw), bone_target, bone_gain, torso_target, torso_gain,
        rate_targets, prior_dirs, prior_w, weights, s_target,
    )  # fmt: skip
    return problem, wpts, filt_pairs, raw_pairs


@numba.njit(cache=True)
def _prior_targets(
    prior_mu: np.ndarray,
    prior_sigma: np.ndarray,
    rays: np.ndarray,
    world_dirs: np.ndarray,
    limb_w: np.ndarray,
    opts: StepOptions,
    active: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """J_P's limb directions (the predicted inclinations μ with the 2D limbs' directions) and weights
    ``c = ω / (1 + σ²/σ_P²)`` (13, 3) and (13,); zeros when the prior is not ``active``. With ``prior_torso`` not
    "all", the torso segments but (for "spine") the spine get no weight."""
    n_limbs = LIMB_A.shape[0]
    prior_w = np.zeros(n_limbs)
    if not active:
        return np.zeros((n_limbs, 3)), prior_w
    prior_dirs = directions_with_inclinations(prior_mu, rays, world_dirs)
    s2 = opts.prior_sigma**2
    for li in range(n_limbs):
        prior_w[li] = limb_w[li] / (1.0 + prior_sigma[li] ** 2 / s2)
    if opts.prior_torso < 2:
        for t in range(TORSO_LIMBS.shape[0]):
            if not (opts.prior_torso == 1 and TORSO_LIMBS[t] == _SPINE_LIMB):
                prior_w[TORSO_LIMBS[t]] = 0.0
        prior_w[_PELVIS_LIMB] = 0.0
    return prior_dirs, prior_w


@numba.njit(cache=True)
def preconditioner(x0: np.ndarray, problem: FrameProblem, opts: StepOptions) -> np.ndarray:
    """The solver's per-joint bases (:func:`physiopose.engine.solver.ray_basis`): the line-of-sight term's curvature
    across each ray, ``2·w_S·ρ·max(a(1 − a), 0.05) / (K·‖x0‖²)`` plus the nominal ``precondition_depth``, and the
    nominal one along it."""
    h_lat = np.empty(N_JOINTS)
    for j in range(N_JOINTS):
        d2 = x0[3 * j] ** 2 + x0[3 * j + 1] ** 2 + x0[3 * j + 2] ** 2
        a = problem.sight_a[j]
        h_lat[j] = (
            2 * problem.weights.w_sight * problem.sight_rho[j] * max(a * (1 - a), 0.05) / (N_JOINTS * d2)
            + opts.precondition_depth
        )
    return ray_basis(problem.rays, h_lat, opts.precondition_depth)


@numba.njit(cache=True)
def frame_finish(x: np.ndarray, carry: StepCarry, state: StepState, out_world: np.ndarray, out_cam: np.ndarray) -> None:
    """Steps 6–7 of :mod:`physiopose.engine.pipeline` after the solve: scale ``x`` (36,) to S = S_target about the
    camera centre, remember it, and write all 33 landmarks (camera frame and hip-centred world) into ``out_cam`` and
    ``out_world`` (33, 3)."""
    s_target, w_f, wpts = carry.s_target, carry.world_filtered, carry.world_points
    sc, prev_x, prev_pairs = state.scalars[0], state.prev_x, state.prev_pairs
    joints = x.reshape(N_JOINTS, 3) * (s_target / fixed_bone_sum_joints(x.reshape(N_JOINTS, 3)))
    prev_x[:] = joints.reshape(-1)
    sc.has_prev = 1.0
    prev_pairs[0] = _pair_angles(joints)
    prev_pairs[1] = carry.filtered_pairs
    prev_pairs[2] = carry.raw_pairs
    sc.has_pairs = 1.0
    pts = _points(joints)
    for j in range(N_JOINTS):
        out_cam[JOINTS[j]] = joints[j]
    carry_scale = s_target / carry.s_world_mean
    for c in range(CARRIED.shape[0]):
        par = CARRIED_PARENTS[c]
        out_cam[CARRIED[c]] = pts[par] + carry_scale * (w_f[CARRIED[c]] - wpts[par])
    for i in range(N_LANDMARKS):
        out_world[i] = out_cam[i] - pts[P_HIP_MID]


@numba.njit(cache=True)
def frame_step(
    n_raw: np.ndarray,
    w_raw: np.ndarray,
    v: np.ndarray,
    opts: StepOptions,
    weights: CostWeights,
    state: StepState,
    prior: PriorNetwork,
    out_world: np.ndarray,
    out_cam: np.ndarray,
) -> tuple[int, float, int]:
    """One detected frame with the compiled L-BFGS: :func:`frame_setup`, solve, :func:`frame_finish`.

    Returns:
        (relabelling option: 0 none, bit 0 upper, bit 1 lower body; converged cost; iterations).
    """
    problem, x0, basis, carry = frame_setup(n_raw, w_raw, v, opts, weights, state, prior)
    z0 = to_z(x0, basis)
    x, f, it, _, _ = lbfgs(z0, problem, basis, opts.history, opts.max_iterations, opts.gtol, opts.ftol)
    frame_finish(x, carry, state, out_world, out_cam)
    return carry.option, f, it


@numba.njit(cache=True)
def sequence_steps(
    normalized: np.ndarray,
    world: np.ndarray,
    visibility: np.ndarray,
    detected: np.ndarray,
    opts: StepOptions,
    weights: CostWeights,
    state: StepState,
    prior: PriorNetwork,
    out: SequenceOutput,
) -> None:
    """:func:`frame_step` over frames ``(T, 33, 2)``, ``(T, 33, 3)``, ``(T, 33)`` with ``detected`` (T,) bool; writes
    ``out`` for each frame (undetected frames' landmarks, cost and iterations are left as they are)."""
    for t in range(normalized.shape[0]):
        if detected[t]:
            out.option[t], out.cost[t], out.iterations[t] = frame_step(
                normalized[t], world[t], visibility[t], opts, weights, state, prior, out.world[t], out.camera_frame[t]
            )
        else:
            frame_missing(state.scalars)
        out.ratio_history[t] = state.ratios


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
def agreed_change(filtered: float, raw: float) -> float:
    """The change of a body angle that the filtered and the raw world landmarks agree on: the smaller of the two
    where they have the same sign, else 0. A single-frame outlier of BlazePose moves the raw angle only; the filter's
    response to a jump (it blends two postures into one that neither shows) moves the filtered one only."""
    if np.sign(filtered) != np.sign(raw):
        return 0.0
    return np.sign(raw) * min(abs(filtered), abs(raw))


@numba.njit(cache=True)
def greedy_labelling(scores: np.ndarray, margin: float) -> int:
    """The labelling (0 as given, bit 0 upper body swapped, bit 1 lower) whose disagreement ``scores`` (4,) with the
    previous frame as relabelled is least, if it is below ``margin`` × that of the labels as given, else 0."""
    best = int(np.argmin(scores))
    return best if best != 0 and scores[best] < margin * scores[0] else 0


@numba.njit(cache=True)
def forward_labelling(scores: np.ndarray, costs: np.ndarray, prev: int, margin: float) -> int:
    r"""The labelling of the current frame by the causal forward (min-sum) recursion over the four labellings
    ``s`` (0 as given, bit 0 upper body swapped, bit 1 lower; ``⊕`` is exclusive or)::

        A_t(s) = min_s' [ A_{t−1}(s') + ln D_t(s ⊕ s' ⊕ o_{t−1}) + κ·[s ⊄ s'] ],   κ = −ln margin,
        o_t = argmin_s A_t(s)

    ``scores`` (4,) are D_t, frame t's labellings' disagreement with frame t − 1 as relabelled (labelling
    ``prev`` = o_{t−1}), so ``D_t(s ⊕ s' ⊕ o_{t−1})`` is that of frame t labelled s with frame t − 1 labelled s'
    (a disagreement is a sum over joints and limbs, unchanged when both frames are relabelled alike). Swapping a
    half that was not swapped costs κ, ending a swap nothing. ``costs`` (4,): A_{t−1} in, A_t − min A_t out
    (``(0, ∞, ∞, ∞)`` at a track's start: BlazePose's labels).

    Unlike :func:`greedy_labelling` (the previous frame's choice only), every labelling of the previous frame
    stays a hypothesis: when a swap of BlazePose's began too smoothly to be taken (its D ratio above ``margin``), its
    end still looks like a swap frame by frame, but here the path through the swapped labelling explains both frames
    better, and BlazePose's labels are kept. With one previous labelling (the others at ∞) the first swap is taken
    exactly as :func:`greedy_labelling` would take it.
    """
    kappa = -np.log(margin)
    new = np.full(4, np.inf)
    for st in range(4):
        for sp in range(4):
            if not np.isfinite(costs[sp]):
                continue
            c = costs[sp] + np.log(scores[st ^ sp ^ prev] + 1e-12) + (kappa if (st & ~sp) != 0 else 0.0)
            if c < new[st]:
                new[st] = c
    best = int(np.argmin(new))
    for st in range(4):
        costs[st] = new[st] - new[best]
    return best


@numba.njit(cache=True)
def _label_scores(
    n: np.ndarray, w: np.ndarray, v: np.ndarray, ref_2d: np.ndarray, ref_dirs: np.ndarray, perms: np.ndarray
) -> np.ndarray:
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
def _unit_limbs(joints: np.ndarray) -> np.ndarray:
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
def look_at(direction: np.ndarray) -> np.ndarray:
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
