"""The refinement pipeline: BlazePose landmarks in, anatomically consistent 3D posture out.

Per frame (:meth:`Refiner.step`; :func:`refine_sequence` runs the same steps over a recording):

1. **Left/right relabelling** (beyond the paper): the four labellings (as given, upper body swapped, lower body
   swapped, both) are compared with the previous frame's input as relabelled (2D positions and world limb
   directions); a relabelling is adopted only when it agrees clearly better (``swap_margin``), frame by frame or,
   with the prior on, by a forward recursion that keeps the previous frame's four labellings as hypotheses
   (:func:`physiopose.engine.step.forward_labelling`, ``prior_forward_relabel``). Done on the raw input so that the
   filter never blends two labellings. BlazePose's
   swaps last well under a second on our recordings, so a relabelling that persists longer than
   ``max_relabel_s`` is taken as the track having taken the wrong side: the track restarts on BlazePose's labels.
   **Posture prior** (beyond the paper, :mod:`physiopose.engine.posture_prior`; trained by
   :mod:`physiopose.prior`): the relabelled 2D of this frame joins the stream's ring buffer, and the network
   predicts each limb's inclination out of the image plane, with its uncertainty, from the taps of the last 0.4 s
   (``J_P`` of step 5; ``prior="none"``: skipped).
2. **Filtering**: causal Butterworth on normalized x, y and world x, y, z (:mod:`physiopose.engine.filtering`; 4th
   order, 2nd with the prior: ``prior_filter_order``); a gap
   (frame with no person) resets it and the next frame restarts it at steady state.
3. **Lines of sight** from the filtered normalized landmarks (:class:`physiopose.engine.camera.Camera`). The world
   landmarks are turned to face the hip mid-point's line of sight (``world_faces_hip_ray``: BlazePose estimates
   them from a crop around the person), and each world limb keeps only its inclination out of the image plane,
   its direction within the image plane coming from the 2D (``world_inclination_only``, :func:`inclination_dirs`).
4. **Bone ratios**: one Kalman update from this frame's measurements (:mod:`physiopose.engine.bones`).
5. **Solve** the frame cost (:mod:`physiopose.engine.cost`) with L-BFGS (:mod:`physiopose.engine.solver`), warm-started
   from the previous frame; the first frame (and the first after a gap) starts from the world landmarks placed on
   the hip mid-point's line of sight at the depth that best explains their 2D extent.
   Low-visibility joints (below ``visibility_floor``, off by default) lose line-of-sight and world-direction
   weight ∝ (v/floor)² and follow the bone model and the previous frame instead of their noise. The clinical-angle
   trust region (:mod:`physiopose.engine.cost`, ``J_H``) keeps each body angle within ``angle_trust_deg`` of the world
   landmarks' own unless the rest of the evidence pays for more, and the angle-rate band (``J_R``) lets it change
   from the previous frame only by what the filtered and the raw world landmarks agree on, plus ``angle_rate_deg``.
6. **Gauge and units**: the cost is invariant to a scale about the camera centre. A penalty
   ``w_G (S/S_target − 1)²`` on the summed fixed bone length ``S`` fixes it during the solve, and the solution is
   then scaled exactly to ``S = S_target`` about the camera centre (which leaves every other term unchanged).
   ``S_target = 1.775 · height`` when the person's height is given (Winter's segment proportions with the paper's
   ratios: the fixed bones sum to 1.646·height on both sides, 92.72 % of S), otherwise the running mean of the
   world landmarks' own summed fixed bones (BlazePose's metric scale), each frame weighted by its mean joint
   visibility to the 4th power (BlazePose's skeleton is markedly smaller in frames it is unsure of, e.g. while
   the person enters the image) and started from a prior (``world_scale_prior``: BlazePose's world skeletons
   measure S ≈ 2.5–2.7 m on every development recording) worth ``world_scale_prior_weight`` frames. Output is
   therefore in metres.
7. **Carried landmarks**: face (0–10) follows the shoulder mid-point, hands (17–22) their wrist, feet (29–32)
   their ankle, each keeping its filtered world offset from that parent (scaled to the output's scale).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numba
import numpy as np

from physiopose.engine.angles import ANGLE_NAMES, body_angles, frame_angles
from physiopose.engine.bones import BoneRatioEstimator, BoneRatioState
from physiopose.engine.camera import Camera, estimate_aspect_ratio
from physiopose.engine.config import DEFAULT_CONFIG, RefinementConfig
from physiopose.engine.cost import LIMB_A, LIMB_B, FrameProblem, cost_weights, limb_vectors
from physiopose.engine.posture_prior.features import tap_offsets
from physiopose.engine.posture_prior.model import PosturePrior, load_prior
from physiopose.engine.skeleton import (
    BONE_TYPES,
    JOINTS,
    LIMBS,
    N_JOINTS,
    N_LANDMARKS,
    N_POINTS,
    fill_mid_points,
    points_from_joints,
)
from physiopose.engine.solver import solve_scipy
from physiopose.engine.step import (
    FIXED_SUM_PER_HEIGHT,
    PriorNetwork,
    SequenceOutput,
    StepOptions,
    StepState,
    fixed_bone_sum_joints,
    frame_finish,
    frame_missing,
    frame_setup,
    frame_step,
    inclination_dirs,
    sequence_steps,
    step_options,
    swapped_of,
)

__all__ = [
    "FIXED_SUM_PER_HEIGHT",
    "FrameResult",
    "RefinementResult",
    "Refiner",
    "fixed_bone_sum_joints",
    "inclination_dirs",
    "refine_sequence",
]

PriorSpec = PosturePrior | str | Path | None
"""A posture prior: a loaded :class:`physiopose.prior.PosturePrior`, a file, ``"default"`` (the shipped one),
``"none"`` (no prior: the engine of the paper's terms alone), or None (the configuration's ``prior``)."""

_PROGRESS_CHUNK = 32
"""Frames per compiled call in :func:`refine_sequence` when a progress callback is given."""


@dataclass
class FrameResult:
    """Refinement of one frame. Arrays are NaN when no person was detected."""

    world: np.ndarray
    """(33, 3) metres, hip-centred, BlazePose world axes."""
    camera_frame: np.ndarray
    """(33, 3) metres, camera frame (origin at the camera centre, x right, y down, z forward)."""
    angles: dict[str, float]
    bone_ratios: np.ndarray
    """(8,) current Kalman ratio estimates, :data:`physiopose.engine.skeleton.BONE_TYPES` order."""
    detected: bool
    swapped: tuple[bool, bool] = (False, False)
    """(upper, lower): left/right relabelling applied to this frame's input."""
    cost: float = float("nan")
    iterations: int = 0


@dataclass
class RefinementResult:
    """Refinement of a recording; T frames."""

    world: np.ndarray
    """(T, 33, 3) metres, hip-centred, BlazePose world axes."""
    camera_frame: np.ndarray
    """(T, 33, 3) metres, camera frame."""
    angles: dict[str, np.ndarray]
    """name → (T,) degrees, :data:`physiopose.ANGLE_NAMES`."""
    bone_ratios: BoneRatioState
    """Final Kalman state; pass it back as ``bone_ratios=`` to reuse a person's ratios."""
    ratio_history: np.ndarray
    """(T, 8) ratio estimates after each frame."""
    detected: np.ndarray
    """(T,) bool."""
    swapped: np.ndarray
    """(T, 2) bool: upper/lower relabelling applied."""
    cost: np.ndarray
    iterations: np.ndarray
    fps: float
    camera: Camera
    config: RefinementConfig = field(default=DEFAULT_CONFIG)


def _as_state(bone_ratios: BoneRatioState | dict | None) -> BoneRatioState | None:
    if bone_ratios is None or isinstance(bone_ratios, BoneRatioState):
        return bone_ratios
    if isinstance(bone_ratios, dict):
        return BoneRatioState.from_dict(bone_ratios)
    raise TypeError(
        f"bone_ratios must be a BoneRatioState, its to_dict() form or None, not {type(bone_ratios).__name__}"
    )


def check_frame_arrays(normalized: np.ndarray, world: np.ndarray, visibility: np.ndarray) -> np.ndarray:
    """Validate (…,33,2|3), (…,33,3), (…,33) arrays; return a (…,) bool "person detected" mask."""
    lead = visibility.shape[:-1]
    if (  # fast path for the common case (one frame, everything finite and in range), compiled
        normalized.ndim == 2
        and normalized.shape[0] == N_LANDMARKS
        and normalized.shape[1] in (2, 3)
        and world.shape == (N_LANDMARKS, 3)
        and visibility.shape == (N_LANDMARKS,)
        and _refinable_frame(normalized, world, visibility)
    ):
        return np.array(True)
    if (
        normalized.ndim != len(lead) + 2
        or normalized.shape[-2:-1] != (N_LANDMARKS,)
        or normalized.shape[-1] not in (2, 3)
    ):
        raise ValueError(f"normalized landmarks must have shape {(*lead, 33)} x 2 or 3, got {normalized.shape}")
    if world.shape != (*lead, N_LANDMARKS, 3):
        raise ValueError(f"world landmarks must have shape {(*lead, 33, 3)}, got {world.shape}")
    if visibility.shape[-1] != N_LANDMARKS:
        raise ValueError(f"visibility must have shape {(*lead, 33)}, got {visibility.shape}")
    for name, arr in (("normalized", normalized), ("world", world), ("visibility", visibility)):
        if np.isinf(arr).any():
            raise ValueError(f"{name} landmarks contain infinite values")
    nan_n = np.isnan(normalized[..., :2]).reshape(*lead, -1)
    nan_w = np.isnan(world).reshape(*lead, -1)
    nan_v = np.isnan(visibility)
    missing = nan_n.all(-1) & nan_w.all(-1)
    partial = (nan_n.any(-1) | nan_w.any(-1) | nan_v.any(-1)) & ~missing
    if partial.any():
        idx = np.argwhere(np.atleast_1d(partial))[:5].ravel().tolist()
        raise ValueError(
            f"frame(s) {idx} have NaN in some landmarks but not all: mark a frame without a person by "
            "setting all its normalized and world landmarks to NaN"
        )
    vis = visibility[~missing]
    if vis.size and ((vis < 0).any() or (vis > 1).any()):
        raise ValueError(f"visibility must lie in [0, 1], got values in [{vis.min():g}, {vis.max():g}]")
    detected = np.atleast_1d(~missing)
    bad, problem = _degenerate(
        normalized.reshape(-1, *normalized.shape[-2:])[detected], world.reshape(-1, N_LANDMARKS, 3)[detected]
    )
    if bad is not None:
        idx = np.flatnonzero(detected)[bad][:5].tolist()
        raise ValueError(f"frame(s) {idx}: {problem}")
    return ~missing


MAX_ABS_COORDINATE = 1e3
"""Largest ``|coordinate|`` of a detected frame: normalized landmarks in image sizes, world landmarks in metres
(BlazePose's lie within a few units; far beyond, the frame is not BlazePose output and squares overflow)."""
MIN_LIMB_M = 1e-4
"""Shortest world limb of a detected frame (0.1 mm): a modelled limb without length has no direction, and the
cost (which divides by limb lengths) is undefined at the initial guess built from it."""


@numba.njit(cache=True)
def _refinable_frame(normalized: np.ndarray, world: np.ndarray, visibility: np.ndarray) -> bool:
    """One frame ``(33, 2|3)``, ``(33, 3)``, ``(33,)`` that :func:`check_frame_arrays` accepts as detected: every
    value finite, visibility in [0, 1], no coordinate beyond :data:`MAX_ABS_COORDINATE` (normalized x, y and world)
    and every modelled world limb at least :data:`MIN_LIMB_M` long. False sends the frame to the full check, which
    says what is wrong (or that it is a frame without a person)."""
    for i in range(normalized.shape[0]):
        if not (0.0 <= visibility[i] <= 1.0):
            return False
        for d in range(normalized.shape[1]):
            x = normalized[i, d]
            if not np.isfinite(x) or (d < 2 and abs(x) > MAX_ABS_COORDINATE):
                return False
        for d in range(3):
            x = world[i, d]
            if not np.isfinite(x) or abs(x) > MAX_ABS_COORDINATE:
                return False
    pts = np.empty((N_POINTS, 3))
    for j in range(N_JOINTS):
        pts[j] = world[JOINTS[j]]
    fill_mid_points(pts)
    for k in range(LIMB_A.shape[0]):
        d2 = 0.0
        for d in range(3):
            e = pts[LIMB_B[k], d] - pts[LIMB_A[k], d]
            d2 += e * e
        if d2 < MIN_LIMB_M**2:
            return False
    return True


def _degenerate(normalized: np.ndarray, world: np.ndarray) -> tuple[np.ndarray | None, str]:
    """``(K,33,2|3)``, ``(K,33,3)`` finite frames → (indices of frames the engine cannot refine, why) or (None, "")."""
    if normalized.shape[0] == 0:
        return None, ""
    big = (np.abs(normalized[..., :2]).max(axis=(1, 2)) > MAX_ABS_COORDINATE) | (
        np.abs(world).max(axis=(1, 2)) > MAX_ABS_COORDINATE
    )
    if big.any():
        return np.flatnonzero(big), (
            f"landmarks beyond ±{MAX_ABS_COORDINATE:g} (normalized: image sizes, world: "
            "metres) are not BlazePose output"
        )
    k = limb_vectors(points_from_joints(world[:, JOINTS]))
    short = np.einsum("kld,kld->kl", k, k) < MIN_LIMB_M**2
    if short.any():
        frames = np.flatnonzero(short.any(axis=1))
        limb = int(np.argmax(short[frames[0]]))
        return frames, (
            f"the world landmarks give the {LIMBS[limb][0]} a length under {MIN_LIMB_M * 1e3:g} mm "
            "(coinciding landmarks: a degenerate skeleton; world landmarks are metres)"
        )
    return None, ""


@lru_cache(maxsize=8)
def _load_prior_cached(path: str) -> PosturePrior:
    return load_prior(path)


def resolve_prior(prior: PriorSpec, config: RefinementConfig = DEFAULT_CONFIG) -> PosturePrior | None:
    """A :data:`PriorSpec` → the loaded prior, or None for no prior (files are read once per process)."""
    if config.w_prior <= 0:
        return None
    if prior is None:
        prior = config.prior
    if isinstance(prior, str) and prior.lower() == "none":
        return None
    if isinstance(prior, PosturePrior):
        return prior
    if isinstance(prior, str | Path):
        return _load_prior_cached(str(prior))
    raise TypeError(f"prior must be a PosturePrior, a file, 'default' or None, not {type(prior).__name__}")


def _disabled_prior(n_layers: int) -> PriorNetwork:
    """Placeholder arrays of the compiled step's prior argument when there is no prior (same numba types as a
    prior with ``n_layers`` layers, so no second compilation)."""
    w = tuple(np.zeros((1, 1), dtype=np.float32) for _ in range(n_layers))
    b = tuple(np.zeros(1, dtype=np.float32) for _ in range(n_layers))
    return PriorNetwork(w, b, np.zeros(1), np.ones(1), np.zeros(1, dtype=np.int64))


def prior_arrays(prior: PosturePrior | None, fps: float) -> PriorNetwork:
    """The compiled step's ``prior`` argument (tap offsets in frames at ``fps``)."""
    if prior is None:
        return _disabled_prior(4)
    return PriorNetwork(prior.weights, prior.biases, prior.mean, prior.std, tap_offsets(prior.taps_s, fps))


class Refiner:
    """Streaming refinement of one person's landmark stream; constant memory, one :meth:`step` per frame.

    Args:
        camera: intrinsics of the video; None estimates the aspect ratio from the first detected frame and
            assumes :data:`physiopose.engine.camera.DEFAULT_LONG_SIDE_FOV_DEG`.
        fps: frame rate of the stream (must exceed twice the filter cutoff, 20 frames/s by default).
        bone_ratios: a person's stored ratios (:class:`BoneRatioState` or its dict) to start from, or None.
        height_m: the person's height for metric output; None uses the world landmarks' scale.
        config: refinement parameters.
        solver: ``"lbfgs"`` (compiled, default), ``"scipy"`` (SciPy's L-BFGS-B on the same cost and gradient) or
            ``"scipy-fd"`` (SciPy's L-BFGS-B with finite differences on the plain NumPy cost: the reference).
        prior: the learnt posture prior (:data:`PriorSpec`); None takes ``config.prior`` (by default the shipped
            one). ``"none"``, ``config.prior = "none"`` or ``config.w_prior = 0`` refine without it, exactly as the
            engine did before it existed.
    """

    def __init__(
        self,
        camera: Camera | None = None,
        fps: float = 30.0,
        bone_ratios: BoneRatioState | dict | None = None,
        height_m: float | None = None,
        config: RefinementConfig = DEFAULT_CONFIG,
        solver: str = "lbfgs",
        prior: PriorSpec = None,
    ):
        if camera is not None and not isinstance(camera, Camera):
            raise TypeError(f"camera must be a physiopose.Camera or None, not {type(camera).__name__}")
        if height_m is not None and not (np.isfinite(height_m) and 0.5 <= height_m <= 2.8):
            raise ValueError(f"height_m must be a person's height in metres (0.5–2.8), got {height_m!r}")
        if solver not in ("lbfgs", "scipy", "scipy-fd"):
            raise ValueError(f"solver must be 'lbfgs', 'scipy' or 'scipy-fd', got {solver!r}")
        self.config = config
        self.fps = float(fps)
        self.camera = camera
        self.height_m = height_m
        self.solver = solver
        self.estimator = BoneRatioEstimator(_as_state(bone_ratios), config)
        self.prior = resolve_prior(prior, config)
        self._prior = prior_arrays(self.prior, self.fps)
        self._state = StepState.new(
            config,
            self.fps,
            self.estimator,
            int(self._prior.tap_offsets.max()) + 1,
            config.filter_order if self.prior is None else config.prior_filter_order,
        )
        weights = cost_weights(config)
        if self.prior is None:
            self._weights = weights._replace(w_prior=0.0)
        else:
            self._weights = weights._replace(
                w_world=weights.w_world * config.prior_world_factor, w_bone=weights.w_bone * config.prior_bone_factor
            )
        self._options: StepOptions | None = None  # set once the camera is known

    @property
    def bone_ratios(self) -> BoneRatioState:
        """The current Kalman state (a copy)."""
        return self.estimator.state.copy()

    # ----------------------------------------------------------------------------------------------------------
    def step(
        self, normalized: np.ndarray | None, world: np.ndarray | None = None, visibility: np.ndarray | None = None
    ) -> FrameResult:
        """Refine one frame.

        Args:
            normalized: ``(33, 2|3)`` normalized landmarks, or None / all-NaN for "no person this frame".
            world: ``(33, 3)`` world landmarks (metres, hip-centred).
            visibility: ``(33,)`` in [0, 1].
        """
        if normalized is None or world is None or visibility is None:
            return self.missing()
        n = np.asarray(normalized, dtype=float)
        w = np.asarray(world, dtype=float)
        v = np.asarray(visibility, dtype=float)
        detected = check_frame_arrays(n, w, v)
        if not bool(detected):
            return self.missing()
        out_world = np.empty((N_LANDMARKS, 3))
        out_cam = np.empty((N_LANDMARKS, 3))
        c = np.ascontiguousarray  # one compiled specialisation: C-contiguous float64 arrays
        option, cost, iterations = self._detected(c(n[:, :2]), c(w), c(v), out_world, out_cam)
        angles = dict(zip(ANGLE_NAMES, frame_angles(out_world).tolist(), strict=True))
        return FrameResult(
            out_world,
            out_cam,
            angles,
            self.estimator.ratios.copy(),
            True,
            swapped_of(option),
            float(cost),
            int(iterations),
        )

    def missing(self) -> FrameResult:
        """A frame with no person: the stream restarts at the next detected frame (bone ratios are kept)."""
        frame_missing(self._state.scalars)
        nan = np.full((N_LANDMARKS, 3), np.nan)
        return FrameResult(nan, nan.copy(), {k: float("nan") for k in ANGLE_NAMES}, self.estimator.ratios.copy(), False)

    def options(self, n: np.ndarray, w: np.ndarray) -> StepOptions:
        """The step's options (:func:`physiopose.engine.step.step_options`); without a camera, its aspect ratio
        is estimated from this first detected frame (``(33, 2)``, ``(33, 3)``)."""
        if self._options is None:
            if self.camera is None:
                aspect = estimate_aspect_ratio(n[None], w[None])
                width = 1000
                self.camera = Camera.from_fov(width, max(1, int(round(width / aspect))))
            self._options = step_options(
                self.config, self.fps, self.camera, self.height_m, prior_on=self.prior is not None
            )
        return self._options

    def setup(
        self, normalized: np.ndarray, world: np.ndarray, visibility: np.ndarray
    ) -> tuple[FrameProblem, np.ndarray]:
        """The frame problem and the starting point (36,) with which :meth:`step` would solve this detected frame.

        The stream's state advances as in :meth:`step` up to the solve (filter, relabelling, bone ratios), so this
        is for inspection and tests: continue with a new :class:`Refiner`, not with this one.
        """
        n = np.ascontiguousarray(np.asarray(normalized, dtype=float)[:, :2])
        w = np.asarray(world, dtype=float)
        v = np.asarray(visibility, dtype=float)
        problem, x0, _, _ = frame_setup(n, w, v, self.options(n, w), self._weights, self._state, self._prior)
        return problem, x0

    def _detected(self, n: np.ndarray, w: np.ndarray, v: np.ndarray, out_world, out_cam) -> tuple[int, float, int]:
        """One detected frame (validated ``(33, 2)``, ``(33, 3)``, ``(33,)``) into ``out_world``/``out_cam``."""
        opts = self.options(n, w)
        state = self._state
        if self.solver == "lbfgs":
            return frame_step(n, w, v, opts, self._weights, state, self._prior, out_world, out_cam)
        cfg = self.config
        problem, x0, _, carry = frame_setup(n, w, v, opts, self._weights, state, self._prior)
        sol = solve_scipy(x0, problem, self.solver == "scipy", cfg.history, cfg.max_iterations, cfg.gtol, cfg.ftol)
        frame_finish(np.ascontiguousarray(sol.x), carry, state, out_world, out_cam)
        return carry.option, sol.cost, sol.iterations

    def run(self, normalized: np.ndarray, world: np.ndarray, visibility: np.ndarray, detected: np.ndarray, out):
        """Frames ``(T, 33, 2)``, ``(T, 33, 3)``, ``(T, 33)`` with ``detected`` (T,) bool, validated, in one compiled
        loop (the compiled solver) or frame by frame; writes ``out``, a :class:`physiopose.engine.step.SequenceOutput`
        or a tuple in its order (world, camera frame (T, 33, 3), ratio history (T, 8), relabelling option (T,),
        cost (T,), iterations (T,))."""
        out = SequenceOutput(*out)
        out_world, out_cam, history, option, cost, iterations = out
        first = int(np.argmax(detected))
        opts = self.options(normalized[first], world[first])
        if self.solver == "lbfgs":
            sequence_steps(normalized, world, visibility, detected, opts, self._weights, self._state, self._prior, out)
            return
        for t in range(normalized.shape[0]):
            if detected[t]:
                option[t], cost[t], iterations[t] = self._detected(
                    normalized[t], world[t], visibility[t], out_world[t], out_cam[t]
                )
            else:
                frame_missing(self._state.scalars)
            history[t] = self.estimator.ratios


def refine_sequence(
    normalized: np.ndarray,
    world: np.ndarray,
    visibility: np.ndarray,
    fps: float,
    camera: Camera | None = None,
    bone_ratios: BoneRatioState | dict | None = None,
    height_m: float | None = None,
    config: RefinementConfig = DEFAULT_CONFIG,
    solver: str = "lbfgs",
    progress: Callable[[], object] | None = None,
    prior: PriorSpec = None,
) -> RefinementResult:
    """Refine a recording of BlazePose landmarks (one person).

    Args:
        normalized: ``(T, 33, 2|3)`` normalized landmarks (image fractions; BlazePose's z is ignored).
        world: ``(T, 33, 3)`` world landmarks (metres, hip-centred, x right, y down, z away from the camera).
        visibility: ``(T, 33)`` visibility in [0, 1].
        fps: frame rate (frames/s); must exceed twice the filter cutoff (20 frames/s by default).
        camera: intrinsics; None estimates the aspect ratio from the landmarks and assumes the default field of
            view (:data:`physiopose.engine.camera.DEFAULT_LONG_SIDE_FOV_DEG`).
        bone_ratios: a person's stored ratios to start from (``result.bone_ratios`` of an earlier video).
        height_m: the person's height for metric output; None keeps BlazePose's metric scale.
        config, solver, prior: see :class:`Refiner`.
        progress: called once after each frame (e.g. a progress bar's ``advance``).

    Rows of NaN (all normalized and world values of a frame) mean "no person": they come out as NaN rows and the
    stream restarts after them.

    Returns:
        :class:`RefinementResult`.
    """
    normalized = np.asarray(normalized, dtype=float)
    world = np.asarray(world, dtype=float)
    visibility = np.asarray(visibility, dtype=float)
    if visibility.ndim != 2:
        raise ValueError(f"visibility must have shape (T, 33), got {visibility.shape}")
    detected = check_frame_arrays(normalized, world, visibility)
    if not detected.any():
        raise ValueError("no frame has a person (every frame is NaN): nothing to refine")
    if camera is None:
        aspect = estimate_aspect_ratio(normalized[detected], world[detected])
        camera = Camera.from_fov(1000, max(1, int(round(1000 / aspect))))
    refiner = Refiner(camera, fps, bone_ratios, height_m, config, solver, prior)
    t_total = visibility.shape[0]
    out_world = np.full((t_total, N_LANDMARKS, 3), np.nan)
    out_cam = np.full((t_total, N_LANDMARKS, 3), np.nan)
    history = np.empty((t_total, len(BONE_TYPES)))
    option = np.zeros(t_total, dtype=np.int64)
    cost = np.full(t_total, np.nan)
    iterations = np.zeros(t_total, dtype=np.int64)
    n2 = np.ascontiguousarray(normalized[..., :2])
    world = np.ascontiguousarray(world)
    visibility = np.ascontiguousarray(visibility)
    chunk = _PROGRESS_CHUNK if progress is not None else t_total
    for t0 in range(0, t_total, chunk):
        part = slice(t0, min(t0 + chunk, t_total))
        outs = (out_world[part], out_cam[part], history[part], option[part], cost[part], iterations[part])
        refiner.run(n2[part], world[part], visibility[part], detected[part], outs)
        if progress is not None:
            for _ in range(part.stop - part.start):
                progress()
    swapped = np.stack([(option & 1) != 0, (option & 2) != 0], axis=1)
    return RefinementResult(
        world=out_world,
        camera_frame=out_cam,
        angles=body_angles(out_world),
        bone_ratios=refiner.bone_ratios,
        ratio_history=history,
        detected=detected,
        swapped=swapped,
        cost=cost,
        iterations=iterations,
        fps=float(fps),
        camera=camera,
        config=config,
    )
