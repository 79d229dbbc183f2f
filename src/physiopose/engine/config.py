"""All tunable parameters of the refinement in one place.

The weights ``w_*`` and ``λ1…λ5`` are the paper's (it publishes no values). They were first chosen by
``scripts/tune.py`` on the pose2sim development views, then revised on motion capture: a coordinate search on the
TotalCapture *tuning* takes of subject S1 (acting3, freestyle1; ``scripts/tune_totalcapture.py``), confirmed
on its held-out takes (freestyle2, freestyle3). Each revision of a default, with the figures that decided it and
its date, is in ``docs/DECISIONS.md``; the accuracy the defaults give is in ``docs/ACCURACY.md``.

Notes on the choices that the paper's equations force:

* ``(1 − λ·ξ)²`` with ``ξ = cos θ``: near ``θ = 0`` it is ``(1 − λ)² + λ(1 − λ)·θ² + O(θ⁴)``. With ``λ = 1`` the
  quadratic term vanishes and the penalty grows only with ``θ⁴`` (a flat, weak minimum); with ``λ > 1`` the
  minimum moves away from ``θ = 0``. ``λ·f ≤ 1/2`` gives the stiffest quadratic minimum at ``θ = 0``
  (``λ(1−λ) = 1/4`` at ``λ = 1/2``) and keeps the stiffness increasing with ``f``. We therefore use
  ``λ2 = λ3 = 0.5`` and set the strength with the weights ``w_W`` and ``w_S``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace


@dataclass(frozen=True)
class RefinementConfig:
    """Every weight, λ, gate and solver setting of the refinement (immutable; :data:`DEFAULT_CONFIG` is the default).

    ``RefinementConfig(prior="none")`` or ``DEFAULT_CONFIG.with_(w_bone=50.0)`` make variants; :meth:`to_dict` and
    :meth:`from_dict` round-trip it through JSON.
    """

    # --- cost weights (J = w_W·J_W + w_S·J_S + w_B·J_B + w_M·J_M, plus the scale gauge) -----------------------
    w_world: float = 1.0
    """w_W: world-likeness (relative inter-limb angles + absolute limb directions)."""
    w_sight: float = 30000.0
    """w_S: line of sight."""
    w_bone: float = 100.0
    """w_B: single-bone ratios (ulna, humerus, femur, tibia, pelvis)."""
    w_multi: float = 3000.0
    """w_M: torso segments following arm elevation (shoulder width, spine, lateral trunk)."""
    w_gauge: float = 1.0
    """Weight of the scale gauge (Σ fixed bones / S_target − 1)²; the rest of the cost is scale invariant."""
    lambda1: float = 0.0
    """λ1: relative orientation (inter-limb angle differences, radians²)."""
    lambda2: float = 0.5
    """λ2: absolute orientation, (1 − λ2·ξ)²."""
    lambda3: float = 0.5
    """λ3: line of sight, (1 − λ3·f(v)·ξ)²."""
    lambda4: float = 1.0
    """λ4: visibility weighting f(v) = 1/2 + 1/2·exp(−λ4·(1 − v))."""
    lambda5: float = 10.0
    """λ5: bone ratio, (λ5·(b − b*))²."""
    w_angle_trust: float = 10.0
    """w_H: weight of the clinical-angle trust region J_H (beyond the paper; see :mod:`physiopose.engine.cost`)."""
    angle_trust_deg: float = 40.0
    """δ: J_H is zero while each body angle stays within this many degrees of the world landmarks' angle."""
    w_angle_rate: float = 10.0
    """w_R: weight of the angle-rate band J_R (beyond the paper; see :mod:`physiopose.engine.cost`)."""
    angle_rate_deg: float = 10.0
    """ε: J_R is zero while each body angle changes from the previous frame by at most the change that the filtered
    and the raw world landmarks agree on (:func:`physiopose.engine.step.agreed_change`) plus this many degrees."""
    prior: str = "default"
    """The learnt posture prior (:mod:`physiopose.prior`): ``"default"`` (the one shipped in
    ``physiopose/data/prior/``), a ``.npz`` file of ``physiopose prior train``, or ``"none"`` (the engine without
    it, bit for bit as before the prior existed but for J_R's targets clipped to [0, π] on 2026-12-24; ``--prior none``
    on the command line)."""
    w_prior: float = 3.0
    """w_P: weight of the posture prior's term J_P (beyond the paper; :mod:`physiopose.engine.cost`). 0 switches it off,
    like ``prior="none"``."""
    prior_world_factor: float = 0.3
    """Factor on w_W while the prior is on: the prior's J_P takes over most of the world landmarks' J_W (the world
    landmarks add little beside the prior; docs/DECISIONS.md, docs/PRIOR.md). Without the prior w_W applies
    unchanged."""
    prior_bone_factor: float = 2.0
    """Factor on w_B while the prior is on: the prior pulls limbs out of the image plane, and the fixed bones' J_B
    holds their lengths against it (docs/DECISIONS.md). Without the prior w_B applies unchanged."""
    prior_torso: str = "all"
    """Which torso segments the prior's J_P acts on: ``"all"``, ``"spine"`` (the spine only; shoulder girdle,
    lateral trunk and pelvis left to the world landmarks), ``"none"``."""
    prior_mirror: bool = True
    """Read the prior on each frame and on its mirror image (left and right exchanged, ``x → −x``) and combine the
    two readings (:func:`physiopose.engine.posture_prior.features.combine_mirrored`): a test-time use of the
    body's symmetry that the network does not have exactly (docs/PRIOR.md). False: one reading."""
    prior_sigma: float = 0.2
    """σ_P: the prior's limb inclinations count with weight 1 / (1 + σ²/σ_P²), σ the network's own uncertainty of
    the inclination w_z ∈ [−1, 1]."""
    consistency_gain: float = 0.0
    """Extra factor on w_B and w_M once the bone ratios are consistent: the weight of each ratio term is
    multiplied by 1 + consistency_gain·(1 − σ/σ0), σ the ratio's Kalman posterior std, σ0 its prior std."""

    # --- bone-ratio Kalman filter ----------------------------------------------------------------------------
    ratio_prior_std: float = 0.06
    """Prior std of each ratio, relative to its initial value (anthropometric spread)."""
    ratio_measurement_std: float = 0.30
    """Std of a single full-confidence ratio measurement, relative to the initial value."""
    ratio_process_std: float = 0.0005
    """Per-frame random-walk std (relative): keeps the filter able to adapt slowly."""
    max_inclination_deg: float = 50.0
    """Limbs more inclined than this to the image plane are not measured (paper)."""
    max_ratio_deviation: float = 0.15
    """Ratio measurements further than this (relative) from the initial value are rejected (paper)."""
    min_confidence: float = 0.5
    """Measurements below this confidence (visibility · cos(inclination)) do not update the filter."""

    world_scale_prior: float = 2.65
    """Prior of the world landmarks' summed fixed bone length S (m) for the output scale without a height:
    BlazePose's world skeletons have S ≈ 2.5–2.7 m on all development recordings (its canonical body size)."""
    world_scale_prior_weight: float = 10.0
    """Weight of that prior, in full-visibility frames."""

    # --- robustness beyond the paper ------------------------------------------------------------------------
    swap_check: bool = True
    """Test the left/right relabellings of upper and lower body against the previous solution."""
    swap_margin: float = 0.65
    """A relabelling is adopted only if its disagreement is below swap_margin × that of the labels as given (frame
    by frame), or, with the forward recursion, entering one costs ``−ln swap_margin``."""
    prior_forward_relabel: bool = True
    """While the posture prior is on, choose the labelling by the causal forward recursion over the four labellings
    (:func:`physiopose.engine.step.forward_labelling`) instead of frame by frame: a swap of BlazePose's that began
    unnoticed is recognised when it ends, instead of being taken for a new swap and kept until ``max_relabel_s``
    (docs/DECISIONS.md). Without the prior the frame-by-frame rule applies unchanged."""
    max_relabel_s: float = 1.0
    """A relabelling kept for longer than this (s) restarts the track on BlazePose's own labels."""
    visibility_floor: float = 0.0
    """Landmarks below this visibility lose their line-of-sight and world-direction pull (weight ∝ (v/floor)²)
    and follow the bone model and the previous frame (0: off, the default since the motion-capture tuning)."""

    world_faces_hip_ray: bool = True
    """Treat the world landmarks' axes as those of a camera looking along the hip mid-point's line of sight
    (BlazePose estimates them from a crop around the person) rather than along the optical axis."""

    world_inclination_only: bool = True
    """Use only the world limbs' inclination out of the image plane (the depth evidence); their direction within
    the image plane comes from the 2D landmarks (:func:`physiopose.engine.step.inclination_dirs`)."""

    # --- solver ---------------------------------------------------------------------------------------------
    precondition_depth: float = 30.0
    """Assumed curvature of the cost along the lines of sight (for the solver's preconditioning only; it changes
    iterations, not the solution)."""
    max_iterations: int = 200
    """Most L-BFGS iterations per frame (:mod:`physiopose.engine.solver`)."""
    history: int = 10
    """L-BFGS memory: the number of recent (step, gradient change) pairs that form the inverse-Hessian estimate."""
    gtol: float = 1e-5
    """Stop when the largest gradient component ``max|∇J|`` is at most this."""
    ftol: float = 1e-6
    """Stop when an iteration lowers J by less than ftol of it: ``(J_k − J_{k+1}) / max(|J_k|, |J_{k+1}|, 1) ≤ ftol``
    (J ≈ 0.1 at the optimum). Where a limb's two depth branches are nearly equally good, where the solver stops can
    decide the branch; the figures behind 1e-6 are in docs/DECISIONS.md."""

    # --- input filtering ------------------------------------------------------------------------------------
    cutoff_hz: float = 10.0
    """Cut-off of the causal Butterworth low-pass on the input landmarks (paper: 10 Hz; the stream's fps must exceed
    twice it, :mod:`physiopose.engine.filtering`)."""
    filter_order: int = 4
    """Order of that filter (paper: 4th order) without the posture prior."""
    prior_filter_order: int = 2
    """Order of that filter while the posture prior is on. The prior reads each frame's own 2D and its past (its
    taps are not low-passed); beside it, the 4th-order filter's delay (~2.5 frames at 60 frames/s, its group delay at
    low frequencies) cost more than its smoothing gained: 2nd order gave 9.65° → 9.53° on TotalCapture S1 (both
    splits), 9.85° → 9.74° on the pose2sim views, a steadier Sports2D skeleton, no spikes (docs/DECISIONS.md).
    Without the prior ``filter_order`` applies unchanged."""

    def to_dict(self) -> dict:
        """Every field by name (JSON-able: floats, ints, bools, strings)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RefinementConfig:
        """The configuration of :meth:`to_dict`'s dictionary; fields it lacks keep their defaults.

        Raises:
            ValueError: a key that is not a field (named in the message).
        """
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown refinement parameters: {', '.join(sorted(unknown))}")
        return cls(**d)

    def with_(self, **changes) -> RefinementConfig:
        """A copy with the given fields changed (:func:`dataclasses.replace`)."""
        return replace(self, **changes)


DEFAULT_CONFIG = RefinementConfig()
"""The defaults, as ``refine_sequence`` and ``Refiner`` use them when no ``config`` is given."""
