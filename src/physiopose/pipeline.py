"""The refinement pipeline: BlazePose landmarks in, anatomically consistent 3D posture out.

Per frame (:meth:`Refiner.step`; :func:`refine_sequence` runs the same steps over a recording):

1. **Left/right relabelling** (beyond the paper): the four labellings (as given, upper body swapped, lower body
   swapped, both) are compared with the previous frame's input as relabelled (2D positions and world limb
   directions); a relabelling is adopted only when it agrees clearly better (``swap_margin``). Done on the raw
   input so that the filter never blends two labellings. BlazePose's
   swaps last well under a second on our recordings, so a relabelling that persists longer than
   ``max_relabel_s`` is taken as the track having taken the wrong side: the track restarts on BlazePose's labels.
2. **Filtering**: causal Butterworth on normalized x, y and world x, y, z (:mod:`physiopose.filtering`); a gap
   (frame with no person) resets it and the next frame restarts it at steady state.
3. **Lines of sight** from the filtered normalized landmarks (:class:`physiopose.camera.Camera`). The world
   landmarks are turned to face the hip mid-point's line of sight (``world_faces_hip_ray``: BlazePose estimates
   them from a crop around the person), and each world limb keeps only its inclination out of the image plane,
   its direction within the image plane coming from the 2D (``world_inclination_only``, :func:`inclination_dirs`).
4. **Bone ratios**: one Kalman update from this frame's measurements (:mod:`physiopose.bones`).
5. **Solve** the frame cost (:mod:`physiopose.cost`) with L-BFGS (:mod:`physiopose.solver`), warm-started from
   the previous frame; the first frame (and the first after a gap) starts from the world landmarks placed on
   the hip mid-point's line of sight at the depth that best explains their 2D extent.
   Low-visibility joints (below ``visibility_floor``, off by default) lose line-of-sight and world-direction
   weight ∝ (v/floor)² and follow the bone model and the previous frame instead of their noise. The clinical-angle
   trust region (:mod:`physiopose.cost`, ``J_H``) keeps each body angle within ``angle_trust_deg`` of the world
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

import numba
import numpy as np

from physiopose.angles import ANGLE_NAMES, body_angles
from physiopose.bones import BoneRatioEstimator, BoneRatioState, measure_ratios
from physiopose.camera import Camera, estimate_aspect_ratio
from physiopose.config import DEFAULT_CONFIG, RefinementConfig
from physiopose.cost import (
    ANGLE_LIMB_PAIRS,
    FIXED_A,
    FIXED_B,
    LIMB_A,
    LIMB_B,
    S_TARGET,
    FrameProblem,
    frame_weights,
    limb_vectors,
    pairwise_angles,
    visibility_weight,
)
from physiopose.filtering import StreamingLowpass
from physiopose.scapulohumeral import torso_factors
from physiopose.skeleton import (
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
    P_HIP_MID,
    P_SHOULDER_MID,
    R_ELBOW,
    points_from_joints,
    swap_labels,
)
from physiopose.solver import ray_basis, solve, solve_scipy

FIXED_SUM_PER_HEIGHT = 1.775
"""Summed fixed bone length S per metre of stature (see step 6 of the module docstring)."""

_SWAP_OPTIONS = ((False, False), (True, False), (False, True), (True, True))
_SWAP_PERMS = np.stack([swap_labels(np.arange(N_LANDMARKS), up, lo, axis=-1)[JOINTS] for up, lo in _SWAP_OPTIONS])
"""(4, 12): landmark index of each joint under the four labellings."""
_TORSO_STATE = np.array([BONE_TYPES.index(t) for t in ("shoulder_width", "spine", "lateral_trunk", "lateral_trunk")])
_L_SH, _R_SH, _L_HIP, _R_HIP = J_L_SHOULDER, J_R_SHOULDER, J_L_HIP, J_R_HIP  # joint indices (solver order)
_L_EL, _R_EL = JOINT_OF_LANDMARK[L_ELBOW], JOINT_OF_LANDMARK[R_ELBOW]


@dataclass
class FrameResult:
    """Refinement of one frame. Arrays are NaN when no person was detected."""

    world: np.ndarray
    """(33, 3) metres, hip-centred, BlazePose world axes."""
    camera_frame: np.ndarray
    """(33, 3) metres, camera frame (origin at the camera centre, x right, y down, z forward)."""
    angles: dict[str, float]
    bone_ratios: np.ndarray
    """(8,) current Kalman ratio estimates, :data:`physiopose.skeleton.BONE_TYPES` order."""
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


def _check_frame_arrays(normalized: np.ndarray, world: np.ndarray, visibility: np.ndarray, where: str) -> np.ndarray:
    """Validate (…,33,2|3), (…,33,3), (…,33) arrays; return a (…,) bool "person detected" mask."""
    lead = visibility.shape[:-1]
    if (  # fast path for the common case (one frame, everything finite and in range)
        normalized.ndim == 2
        and normalized.shape[0] == N_LANDMARKS
        and normalized.shape[1] in (2, 3)
        and world.shape == (N_LANDMARKS, 3)
        and visibility.shape == (N_LANDMARKS,)
        and np.isfinite(normalized).all()
        and np.isfinite(world).all()
        and 0.0 <= visibility.min()
        and visibility.max() <= 1.0
        and _degenerate(normalized[None], world[None])[0] is None
    ):
        return np.array(True)
    if (
        normalized.ndim != len(lead) + 2
        or normalized.shape[-2:-1] != (N_LANDMARKS,)
        or normalized.shape[-1] not in (2, 3)
    ):
        raise ValueError(f"{where}normalized landmarks must have shape {(*lead, 33)} x 2 or 3, got {normalized.shape}")
    if world.shape != (*lead, N_LANDMARKS, 3):
        raise ValueError(f"{where}world landmarks must have shape {(*lead, 33, 3)}, got {world.shape}")
    if visibility.shape[-1] != N_LANDMARKS:
        raise ValueError(f"{where}visibility must have shape {(*lead, 33)}, got {visibility.shape}")
    for name, arr in (("normalized", normalized), ("world", world), ("visibility", visibility)):
        if np.isinf(arr).any():
            raise ValueError(f"{where}{name} landmarks contain infinite values")
    nan_n = np.isnan(normalized[..., :2]).reshape(*lead, -1)
    nan_w = np.isnan(world).reshape(*lead, -1)
    nan_v = np.isnan(visibility)
    missing = nan_n.all(-1) & nan_w.all(-1)
    partial = (nan_n.any(-1) | nan_w.any(-1) | nan_v.any(-1)) & ~missing
    if partial.any():
        idx = np.argwhere(np.atleast_1d(partial))[:5].ravel().tolist()
        raise ValueError(
            f"{where}frame(s) {idx} have NaN in some landmarks but not all: mark a frame without a person by "
            "setting all its normalized and world landmarks to NaN"
        )
    vis = visibility[~missing]
    if vis.size and ((vis < 0).any() or (vis > 1).any()):
        raise ValueError(f"{where}visibility must lie in [0, 1], got values in [{vis.min():g}, {vis.max():g}]")
    detected = np.atleast_1d(~missing)
    bad, problem = _degenerate(
        normalized.reshape(-1, *normalized.shape[-2:])[detected], world.reshape(-1, N_LANDMARKS, 3)[detected]
    )
    if bad is not None:
        idx = np.flatnonzero(detected)[bad][:5].tolist()
        raise ValueError(f"{where}frame(s) {idx}: {problem}")
    return ~missing


MAX_ABS_COORDINATE = 1e3
"""Largest |coordinate| of a detected frame: normalized landmarks in image sizes, world landmarks in metres
(BlazePose's lie within a few units; far beyond, the frame is not BlazePose output and squares overflow)."""
MIN_LIMB_M = 1e-4
"""Shortest world limb of a detected frame (0.1 mm): a modelled limb without length has no direction, and the
cost (which divides by limb lengths) is undefined at the initial guess built from it."""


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


class Refiner:
    """Streaming refinement of one person's landmark stream; constant memory, one :meth:`step` per frame.

    Args:
        camera: intrinsics of the video; None estimates the aspect ratio from the first detected frame and
            assumes :data:`physiopose.camera.DEFAULT_LONG_SIDE_FOV_DEG`.
        fps: frame rate of the stream (must exceed twice the filter cutoff, 20 frames/s by default).
        bone_ratios: a person's stored ratios (:class:`BoneRatioState` or its dict) to start from, or None.
        height_m: the person's height for metric output; None uses the world landmarks' scale.
        config: refinement parameters.
        solver: ``"lbfgs"`` (compiled, default), ``"scipy"`` (SciPy's L-BFGS-B on the same cost and gradient) or
            ``"scipy-fd"`` (SciPy's L-BFGS-B with finite differences on the plain NumPy cost: the reference).
    """

    def __init__(
        self,
        camera: Camera | None = None,
        fps: float = 30.0,
        bone_ratios: BoneRatioState | dict | None = None,
        height_m: float | None = None,
        config: RefinementConfig = DEFAULT_CONFIG,
        solver: str = "lbfgs",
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
        self._filter = StreamingLowpass(self.fps, N_LANDMARKS * 5, config.cutoff_hz, config.filter_order)
        self.estimator = BoneRatioEstimator(_as_state(bone_ratios), config)
        self._prev_x: np.ndarray | None = None
        self._prev_pair_angles: np.ndarray | None = None  # (3, 8): previous solution's, filtered and raw world's
        self._relabel_run = [0, 0]  # consecutive frames with the upper / lower body relabelled
        self._prev_labels: tuple[np.ndarray, np.ndarray] | None = None  # previous input as relabelled (2D, dirs)
        # visibility-weighted running mean of the world landmarks' summed fixed bones, started from a prior
        self._world_sum = config.world_scale_prior * config.world_scale_prior_weight
        self._world_w = config.world_scale_prior_weight
        self._weights_base = frame_weights(config)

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
            return self._missing()
        n = np.asarray(normalized, dtype=float)
        w = np.asarray(world, dtype=float)
        v = np.asarray(visibility, dtype=float)
        detected = _check_frame_arrays(n, w, v, "")
        if not bool(detected):
            return self._missing()
        fr = self._step(n[:, :2], w, v)
        fr.angles = {k: float(a) for k, a in body_angles(fr.world).items()}
        return fr

    def _missing(self) -> FrameResult:
        self._filter.reset()
        self._prev_x = None
        self._relabel_run = [0, 0]
        nan = np.full((N_LANDMARKS, 3), np.nan)
        return FrameResult(nan, nan.copy(), {k: float("nan") for k in ANGLE_NAMES}, self.estimator.ratios.copy(), False)

    def _ensure_camera(self, n: np.ndarray, w: np.ndarray) -> Camera:
        if self.camera is None:
            aspect = estimate_aspect_ratio(n[None], w[None])
            width = 1000
            self.camera = Camera.from_fov(width, max(1, int(round(width / aspect))))
        return self.camera

    def _choose_labels(self, n: np.ndarray, w: np.ndarray, v: np.ndarray) -> tuple[bool, bool]:
        """Pick the left/right labelling of the raw input that agrees best with the previous frame.

        The reference is the previous frame's input as relabelled (not the filtered solution, which lags behind
        fast motion). Disagreement of a labelling = visibility-weighted mean squared 2D distance of its joints to
        the reference (relative to the skeleton's image size), plus 0.1 × the mean (1 − cos) between its world limb
        directions and the reference's (:func:`_label_scores`).
        """
        # only called with a previous frame (_prev_x), and every frame's _step sets _prev_labels with _prev_x
        assert self._prev_labels is not None
        ref_2d, ref_dirs = self._prev_labels
        scores = _label_scores(np.ascontiguousarray(n), np.ascontiguousarray(w), v, ref_2d, ref_dirs, _SWAP_PERMS)
        best = int(np.argmin(scores))
        if best != 0 and scores[best] < self.config.swap_margin * scores[0]:
            return _SWAP_OPTIONS[best]
        return (False, False)

    def _initial_guess(self, rays: np.ndarray, world_joints: np.ndarray) -> np.ndarray:
        """World joints placed on the hip mid-point's line of sight at the depth that best fits their 2D extent."""
        focal = rays[:, :2] / rays[:, 2:3]
        hip_f = 0.5 * (focal[_L_HIP] + focal[_R_HIP])
        offs = world_joints - 0.5 * (world_joints[_L_HIP] + world_joints[_R_HIP])
        dp = focal - hip_f
        rhs = offs[:, :2] - focal * offs[:, 2:3]
        denom = np.sum(dp * dp)
        depth = np.sum(dp * rhs) / denom if denom > 1e-12 else 3.0
        depth = float(np.clip(depth, 0.3, 50.0)) if np.isfinite(depth) else 3.0
        hip = np.array([hip_f[0] * depth, hip_f[1] * depth, depth])
        return (hip + offs).reshape(-1)

    def _step(self, n_raw: np.ndarray, w_raw: np.ndarray, v: np.ndarray) -> FrameResult:
        cfg = self.config
        cam = self._ensure_camera(n_raw, w_raw)
        swapped = (False, False)
        if cfg.swap_check and self._prev_x is not None:
            swapped = self._choose_labels(n_raw, w_raw, v)
            # BlazePose's own swaps are short-lived: a relabelling that persists means that the track itself
            # took the wrong side (e.g. while the person turned sideways); restart it on BlazePose's labels.
            self._relabel_run = [r + 1 if sw else 0 for r, sw in zip(self._relabel_run, swapped, strict=True)]
            if max(self._relabel_run) > cfg.max_relabel_s * self.fps:
                swapped = (False, False)
                self._relabel_run = [0, 0]
                self._filter.reset()
                self._prev_x = None
            if swapped != (False, False):
                n_raw = swap_labels(n_raw, *swapped)
                w_raw = swap_labels(w_raw, *swapped)
                v = swap_labels(v, *swapped, axis=-1)

        self._prev_labels = (n_raw[JOINTS], _unit_limbs(w_raw[JOINTS]))
        filtered = self._filter.step(np.concatenate([n_raw.reshape(-1), w_raw.reshape(-1)]))
        n_f = filtered[: N_LANDMARKS * 2].reshape(N_LANDMARKS, 2)
        w_f = filtered[N_LANDMARKS * 2 :].reshape(N_LANDMARKS, 3)
        rays = cam.rays(n_f[JOINTS])
        if cfg.world_faces_hip_ray:
            w_f = w_f @ _look_at(0.5 * (rays[_L_HIP] + rays[_R_HIP])).T
        wj = w_f[JOINTS]
        vj = v[JOINTS]

        # arm elevations (humerothoracic, as physiopose.angles defines them) from the world landmarks → u(β)
        down = 0.5 * (wj[_L_HIP] + wj[_R_HIP] - wj[_L_SH] - wj[_R_SH])
        factors = torso_factors(_angle(wj[_L_EL] - wj[_L_SH], down), _angle(wj[_R_EL] - wj[_R_SH], down))

        # Kalman update of the bone ratios
        depth = self._prev_x.reshape(N_JOINTS, 3)[:, 2] if self._prev_x is not None else np.ones(N_JOINTS)
        focal = rays[:, :2] / rays[:, 2:3]
        est = self.estimator
        est.update(measure_ratios(focal, depth, wj, vj, factors, est.ratios, cfg))
        gains = est.consistency_gains()
        ratios = est.ratios

        # scale gauge target
        s_world = fixed_bone_sum_joints(wj)
        weight = (float(vj.sum()) / N_JOINTS) ** 4  # BlazePose shrinks the skeleton it is unsure of (low visibility)
        self._world_sum += weight * s_world
        self._world_w += weight
        s_world_mean = self._world_sum / self._world_w
        s_target = FIXED_SUM_PER_HEIGHT * self.height_m if self.height_m else s_world_mean

        # the frame problem
        rho = np.minimum(1.0, (vj / cfg.visibility_floor) ** 2) if cfg.visibility_floor > 0 else np.ones(N_JOINTS)
        rho_pts = np.concatenate([rho, [min(rho[0], rho[1]), min(rho[6], rho[7])]])
        wpts = points_from_joints(wj)
        kw = limb_vectors(wpts)
        kw_u = kw / np.linalg.norm(kw, axis=1, keepdims=True)
        if cfg.world_inclination_only:
            kw_u = inclination_dirs(kw_u, rays)
            kw = kw_u * np.linalg.norm(kw, axis=1, keepdims=True)
        limb_w = np.minimum(rho_pts[LIMB_A], rho_pts[LIMB_B])
        world_angles = pairwise_angles(kw)
        filt_pairs = _pair_angles(np.ascontiguousarray(wj))
        raw_pairs = _pair_angles(np.ascontiguousarray(w_raw[JOINTS]))
        if self._prev_pair_angles is not None and self._prev_x is not None:
            rate_targets = self._prev_pair_angles[0] + _agreed_change(
                filt_pairs - self._prev_pair_angles[1], raw_pairs - self._prev_pair_angles[2]
            )
        else:
            rate_targets = np.full(len(ANGLE_LIMB_PAIRS), np.nan)
        weights = self._weights_base.copy()
        weights[S_TARGET] = s_target
        problem = FrameProblem(
            rays=np.ascontiguousarray(rays),
            sight_a=cfg.lambda3 * visibility_weight(vj, cfg.lambda4),
            sight_rho=rho,
            world_dirs=np.ascontiguousarray(kw_u),
            limb_w=limb_w,
            world_angles=world_angles,
            bone_target=np.ascontiguousarray(ratios[FIXED_BONE_TYPE_INDEX]),
            bone_gain=np.ascontiguousarray(gains[FIXED_BONE_TYPE_INDEX]),
            torso_target=ratios[_TORSO_STATE] * factors,
            torso_gain=np.ascontiguousarray(gains[_TORSO_STATE]),
            weights=weights,
            rate_targets=rate_targets,
        )
        x0 = self._prev_x if self._prev_x is not None else self._initial_guess(rays, wj)
        if self.solver == "lbfgs":
            depth = np.linalg.norm(x0.reshape(N_JOINTS, 3), axis=1)
            a = problem.sight_a
            h_lat = 2 * cfg.w_sight * rho * np.maximum(a * (1 - a), 0.05) / (N_JOINTS * depth**2)
            basis = ray_basis(rays, h_lat + cfg.precondition_depth, cfg.precondition_depth)
            sol = solve(x0, problem, cfg.history, cfg.max_iterations, cfg.gtol, cfg.ftol, basis)
        else:
            sol = solve_scipy(x0, problem, self.solver == "scipy", cfg.history, cfg.max_iterations, cfg.gtol, cfg.ftol)
        joints = sol.x.reshape(N_JOINTS, 3)
        joints = joints * (s_target / float(fixed_bone_sum_joints(joints)))
        self._prev_x = joints.reshape(-1).copy()
        self._prev_pair_angles = np.stack([_pair_angles(joints), filt_pairs, raw_pairs])

        # all 33 landmarks: joints + carried landmarks
        pts = points_from_joints(joints)
        cam_frame = np.empty((N_LANDMARKS, 3))
        cam_frame[JOINTS] = joints
        carry_scale = s_target / s_world_mean
        cam_frame[CARRIED] = pts[CARRIED_PARENTS] + carry_scale * (w_f[CARRIED] - wpts[CARRIED_PARENTS])
        world_out = cam_frame - pts[-1]
        # angles are filled in by step() (refine_sequence computes them for the whole recording at once)
        return FrameResult(world_out, cam_frame, {}, ratios.copy(), True, swapped, sol.cost, sol.iterations)


@numba.njit(cache=True)
def _pair_angles(joints: np.ndarray) -> np.ndarray:
    """``(12, 3)`` joints → ``(8,)`` angles ∠(k_i, k_j) (radians) between the limb pairs of the body angles
    (:data:`physiopose.cost.ANGLE_LIMB_PAIRS`)."""
    k = _unit_limbs(joints)
    out = np.empty(ANGLE_LIMB_PAIRS.shape[0])
    for q in range(ANGLE_LIMB_PAIRS.shape[0]):
        a, b = k[ANGLE_LIMB_PAIRS[q, 0]], k[ANGLE_LIMB_PAIRS[q, 1]]
        cx = a[1] * b[2] - a[2] * b[1]
        cy = a[2] * b[0] - a[0] * b[2]
        cz = a[0] * b[1] - a[1] * b[0]
        out[q] = np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
    return out


def _agreed_change(filtered: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """The change of a body angle that the filtered and the raw world landmarks agree on: the smaller of the two
    where they have the same sign, else 0. A single-frame outlier of BlazePose moves the raw angle only; the filter's
    response to a jump (it blends two postures into one that neither shows) moves the filtered one only."""
    same = np.sign(filtered) == np.sign(raw)
    return np.where(same, np.sign(raw) * np.minimum(np.abs(filtered), np.abs(raw)), 0.0)


@numba.njit(cache=True)
def _label_scores(n, w, v, ref_2d, ref_dirs, perms):
    """Disagreement of each labelling (rows of ``perms``: joint → landmark index) with the reference frame."""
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
    """``(12, 3)`` joints → ``(13, 3)`` unit limb vectors of :data:`physiopose.skeleton.LIMBS`."""
    pts = np.empty((14, 3))
    pts[:12] = joints
    pts[P_SHOULDER_MID] = 0.5 * (joints[J_L_SHOULDER] + joints[J_R_SHOULDER])
    pts[P_HIP_MID] = 0.5 * (joints[J_L_HIP] + joints[J_R_HIP])
    out = np.empty((LIMB_A.shape[0], 3))
    for li in range(LIMB_A.shape[0]):
        k = pts[LIMB_B[li]] - pts[LIMB_A[li]]
        out[li] = k / (np.sqrt(k[0] ** 2 + k[1] ** 2 + k[2] ** 2) + 1e-12)
    return out


@numba.njit(cache=True)
def inclination_dirs(world_dirs: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """World limb directions with their image-plane part replaced by the 2D landmarks' (13, 3).

    For limb a → b with unit line of sight r_a at its start: keep the world direction's component along r_a,
    ``w_z = ŵ · r_a`` (its inclination out of the image plane: the depth evidence), and point its perpendicular part
    along the 2D limb ``d = r_b / (r_b · r_a) − r_a`` (the limb's image, made perpendicular to r_a)::

        out = √(1 − w_z²) · d / ‖d‖ + w_z · r_a

    The shoulder and hip mid-points' lines of sight are the normalised means of the two joints' (exact when both
    joints are at the same depth). Where the 2D limb is a point, the world's own perpendicular part is kept.

    Args:
        world_dirs: ``(13, 3)`` unit world limb directions (:data:`physiopose.skeleton.LIMBS`).
        rays: ``(12, 3)`` unit lines of sight of the joints.
    """
    pts = np.empty((14, 3))
    pts[:12] = rays
    for d in range(3):
        pts[P_SHOULDER_MID, d] = 0.5 * (rays[J_L_SHOULDER, d] + rays[J_R_SHOULDER, d])
        pts[P_HIP_MID, d] = 0.5 * (rays[J_L_HIP, d] + rays[J_R_HIP, d])
    for q in (P_SHOULDER_MID, P_HIP_MID):
        n = np.sqrt(pts[q, 0] ** 2 + pts[q, 1] ** 2 + pts[q, 2] ** 2)
        for d in range(3):
            pts[q, d] /= n
    out = np.empty((LIMB_A.shape[0], 3))
    for li in range(LIMB_A.shape[0]):
        ra = pts[LIMB_A[li]]
        rb = pts[LIMB_B[li]]
        rab = rb[0] * ra[0] + rb[1] * ra[1] + rb[2] * ra[2]
        dv = rb / rab - ra
        dv -= (dv[0] * ra[0] + dv[1] * ra[1] + dv[2] * ra[2]) * ra
        wz = world_dirs[li, 0] * ra[0] + world_dirs[li, 1] * ra[1] + world_dirs[li, 2] * ra[2]
        n2 = np.sqrt(dv[0] ** 2 + dv[1] ** 2 + dv[2] ** 2)
        if n2 <= 1e-9:  # the 2D limb is (nearly) a point: keep the world's own perpendicular direction
            dv = world_dirs[li] - wz * ra
            n2 = np.sqrt(dv[0] ** 2 + dv[1] ** 2 + dv[2] ** 2) + 1e-300
        perp = np.sqrt(max(0.0, 1.0 - wz * wz))
        v = perp * dv / n2 + wz * ra
        out[li] = v / np.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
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


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two 3-vectors (radians), atan2(‖a × b‖, a · b)."""
    c = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    return float(np.arctan2(np.sqrt(c[0] ** 2 + c[1] ** 2 + c[2] ** 2), a @ b))


def fixed_bone_sum_joints(joints: np.ndarray) -> float:
    """Summed fixed bone length of ``(12, 3)`` joints (solver order)."""
    d = joints[FIXED_B] - joints[FIXED_A]
    return float(np.sqrt((d * d).sum(axis=1)).sum())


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
) -> RefinementResult:
    """Refine a recording of BlazePose landmarks (one person).

    Args:
        normalized: ``(T, 33, 2|3)`` normalized landmarks (image fractions; BlazePose's z is ignored).
        world: ``(T, 33, 3)`` world landmarks (metres, hip-centred, x right, y down, z away from the camera).
        visibility: ``(T, 33)`` visibility in [0, 1].
        fps: frame rate (frames/s); must exceed twice the filter cutoff (20 frames/s by default).
        camera: intrinsics; None estimates the aspect ratio from the landmarks and assumes the default field of
            view (:data:`physiopose.camera.DEFAULT_LONG_SIDE_FOV_DEG`).
        bone_ratios: a person's stored ratios to start from (``result.bone_ratios`` of an earlier video).
        height_m: the person's height for metric output; None keeps BlazePose's metric scale.
        config, solver: see :class:`Refiner`.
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
    detected = _check_frame_arrays(normalized, world, visibility, "")
    if not detected.any():
        raise ValueError("no frame has a person (every frame is NaN): nothing to refine")
    if camera is None:
        aspect = estimate_aspect_ratio(normalized[detected], world[detected])
        camera = Camera.from_fov(1000, max(1, int(round(1000 / aspect))))
    refiner = Refiner(camera, fps, bone_ratios, height_m, config, solver)
    t_total = visibility.shape[0]
    out_world = np.full((t_total, N_LANDMARKS, 3), np.nan)
    out_cam = np.full((t_total, N_LANDMARKS, 3), np.nan)
    history = np.empty((t_total, len(BONE_TYPES)))
    swapped = np.zeros((t_total, 2), dtype=bool)
    cost = np.full(t_total, np.nan)
    iterations = np.zeros(t_total, dtype=np.int64)
    n2 = normalized[..., :2]
    for t in range(t_total):
        if detected[t]:
            fr = refiner._step(n2[t], world[t], visibility[t])
            out_world[t] = fr.world
            out_cam[t] = fr.camera_frame
            swapped[t] = fr.swapped
            cost[t] = fr.cost
            iterations[t] = fr.iterations
            history[t] = fr.bone_ratios
        else:
            history[t] = refiner._missing().bone_ratios
        if progress is not None:
            progress()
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
