"""physiopose.engine.step's named state: the structures the compiled step reads by name."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine.bones import BoneRatioEstimator
from physiopose.engine.camera import Camera
from physiopose.engine.config import DEFAULT_CONFIG
from physiopose.engine.step import (
    FIXED_SUM_PER_HEIGHT,
    STREAM_SCALARS,
    StepOptions,
    StepState,
    StreamScalars,
    forward_labelling,
    frame_missing,
    greedy_labelling,
    step_options,
)


def test_the_scalars_protocol_names_the_records_fields_in_order():
    assert tuple(StreamScalars.__annotations__) == STREAM_SCALARS.names


def test_step_options_have_one_type_per_field_whatever_the_inputs():
    """An int or a float camera size, a height or none: the same field types (one compiled specialisation)."""
    a = step_options(DEFAULT_CONFIG, 30, Camera.from_fov(1920, 1080), None, prior_on=False)
    cam = Camera.from_fov(1920, 1080)
    b = step_options(DEFAULT_CONFIG.with_(prior_torso="spine"), 60.0, cam, 1.8, prior_on=True)
    assert [type(v) for v in a] == [type(v) for v in b]
    assert {type(getattr(a, f)) for f in ("swap_check", "faces_hip_ray", "inclination_only")} == {bool}
    assert type(a.history) is int and type(a.width) is float and type(a.max_relabel_frames) is float


def test_step_options_carry_the_configuration_by_name():
    cam = Camera.from_fov(1280, 720)
    o = step_options(DEFAULT_CONFIG.with_(prior_torso="spine"), 60.0, cam, 1.8, prior_on=True)
    assert o.max_relabel_frames == pytest.approx(DEFAULT_CONFIG.max_relabel_s * 60.0)
    assert o.max_inclination == pytest.approx(np.radians(DEFAULT_CONFIG.max_inclination_deg))
    assert o.s_height == pytest.approx(FIXED_SUM_PER_HEIGHT * 1.8)
    assert step_options(DEFAULT_CONFIG, 60.0, cam, None, prior_on=True).s_height == 0.0
    assert (o.fx, o.cx, o.width, o.height) == (cam.fx, cam.cx, 1280.0, 720.0)
    assert o.prior_torso == 1 and step_options(DEFAULT_CONFIG, 60.0, cam, None, prior_on=True).prior_torso == 2
    assert set(StepOptions._fields) >= {"history", "gtol", "ftol", "prior_sigma"}


@pytest.mark.parametrize(("prior_on", "forward"), [(True, True), (False, False)])
def test_the_forward_relabelling_applies_only_while_the_prior_is_on(prior_on, forward):
    cam = Camera.from_fov(1280, 720)
    assert step_options(DEFAULT_CONFIG, 60.0, cam, None, prior_on=prior_on).forward_relabel is forward
    off = DEFAULT_CONFIG.with_(prior_forward_relabel=False)
    assert step_options(off, 60.0, cam, None, prior_on=prior_on).forward_relabel is False


def _start() -> np.ndarray:
    return np.array([0.0, np.inf, np.inf, np.inf])


def test_the_forward_labelling_takes_a_first_swap_as_the_frame_by_frame_rule_does():
    """From a track's start (BlazePose's labels) a labelling is taken iff its disagreement is below margin × that
    of the labels as given: ln 0.5 + κ < 0 for κ = −ln 0.65, ln 0.7 + κ > 0."""
    for scores, expected in (([1.0, 0.5, 0.9, 0.8], 1), ([1.0, 0.7, 0.9, 0.8], 0), ([1.0, 0.9, 0.9, 0.3], 3)):
        costs = _start()
        s = np.array(scores)
        assert forward_labelling(s, costs, 0, 0.65) == expected == greedy_labelling(s, 0.65)
        assert costs.min() == 0.0 and np.isfinite(costs).all()


def test_the_forward_labelling_costs_by_hand():
    """A(s) = min_s' A(s') + ln D(s ⊕ s' ⊕ prev) + κ·[s ⊄ s'], less its minimum."""
    kappa = -np.log(0.65)
    costs = np.array([0.0, 0.2, np.inf, np.inf])
    scores = np.array([1.0, 0.5, 0.25, 0.125])
    option = forward_labelling(scores, costs, 1, 0.65)
    # previous labelling 1: D(s ⊕ s' ⊕ 1); from s' = 0 and from s' = 1
    a = [
        min(
            0.0 + np.log(scores[s ^ 0 ^ 1]) + (kappa if s & ~0 else 0.0),
            0.2 + np.log(scores[s ^ 1 ^ 1]) + (kappa if s & ~1 else 0.0),
        )
        for s in range(4)
    ]
    assert option == int(np.argmin(a))
    np.testing.assert_allclose(costs, np.array(a) - min(a), rtol=0, atol=1e-9)  # ln(D + 1e-12)


def test_the_end_of_an_unnoticed_swap_is_not_taken_for_a_new_one():
    """BlazePose swaps the upper body for two frames too smoothly to be noticed (D ratio 0.8 > 0.65), then swaps
    back with a jump (ratio 0.5). Frame by frame the jump looks like a new swap and is taken; the forward recursion
    sees that the swapped path explains the three frames better and keeps BlazePose's (now right) labels."""
    costs = _start()
    frames = [
        np.array([1.0, 0.8, 1.0, 1.0]),  # the swap begins: not taken
        np.array([0.01, 1.0, 1.0, 1.0]),  # still swapped: continuous with the previous frame as given
        np.array([1.0, 0.5, 1.0, 1.0]),  # the swap ends: BlazePose's labels jump back
    ]
    options = [forward_labelling(s, costs, 0, 0.65) for s in frames]
    assert options == [0, 0, 0]
    assert greedy_labelling(frames[2], 0.65) == 1


def test_a_real_swap_is_taken_and_left_by_the_forward_labelling():
    """A clear swap (ratio 0.1) is taken, kept while BlazePose stays swapped, and left when it swaps back."""
    costs = _start()
    options, prev = [], 0
    for s in ([1.0, 0.1, 1.0, 1.0], [0.01, 1.0, 1.0, 1.0], [1.0, 0.1, 1.0, 1.0], [0.01, 1.0, 1.0, 1.0]):
        # scores against the previous frame as relabelled: once relabelled, continuing the swap is labelling 1
        # of the raw frame, whose disagreement with the relabelled previous frame is small
        raw = np.array(s)
        scores = raw[[i ^ prev for i in range(4)]]
        prev = forward_labelling(scores, costs, prev, 0.65)
        options.append(prev)
    assert options == [1, 1, 0, 0]


def test_a_new_stream_starts_its_world_scale_from_the_prior():
    state = StepState.new(DEFAULT_CONFIG, 30.0, BoneRatioEstimator())
    sc = state.scalars
    assert sc["world_sum"][0] == DEFAULT_CONFIG.world_scale_prior * DEFAULT_CONFIG.world_scale_prior_weight
    assert sc["world_w"][0] == DEFAULT_CONFIG.world_scale_prior_weight
    assert sc["has_prev"][0] == 0.0 and state.prior_buf.shape == (1, 12, 2)


def test_a_missing_frame_resets_the_streams_named_scalars_but_not_the_scale():
    state = StepState.new(DEFAULT_CONFIG, 30.0, BoneRatioEstimator(), prior_len=4)
    sc = state.scalars
    for name in STREAM_SCALARS.names:
        sc[name] = 3.0
    frame_missing(sc)
    reset = {"has_prev", "filter_started", "run_upper", "run_lower", "prior_count"}
    assert {n for n in STREAM_SCALARS.names if sc[n][0] == 0.0} == reset
    assert all(sc[n][0] == 3.0 for n in set(STREAM_SCALARS.names) - reset)  # the world scale, pairs, ring head kept


def test_rate_targets_are_angles_between_limbs(short_recording):
    """J_R's targets α' + Δ^W α are clipped to [0, π]: on the synthetic person's 10th frame the left knee's would be
    −11° (the world landmarks straighten it by more than it was bent), which pinned the knee straight at the angle's
    non-differentiable point and kept the solver from converging (tests/engine/test_solver.py)."""
    import physiopose as pp

    rec = short_recording
    refiner = pp.Refiner(rec.camera, rec.fps)
    targets = []
    for t in range(30):
        problem, _ = refiner.setup(rec.normalized[t], rec.world[t], rec.visibility[t])
        targets.append(problem.rate_targets)
        refiner.step(rec.normalized[t], rec.world[t], rec.visibility[t])
    targets = np.array(targets)
    finite = targets[np.isfinite(targets)]
    assert finite.size and finite.min() >= 0.0 and finite.max() <= np.pi
    assert targets[9, 4] == 0.0  # the left knee's (ANGLE_LIMB_PAIRS order: elbows, shoulders, knees, hips)
