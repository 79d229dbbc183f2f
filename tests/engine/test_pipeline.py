"""End-to-end behaviour of the refinement on a synthetic person with known bones and a known camera.

The accuracy checks on the synthetic person run the engine without the posture prior (``NO_PRIOR``): the prior
learnt BlazePose's landmark definitions (its hips ~3 cm above the joint centres, its knees higher along the
thigh: docs/PRIOR.md), which the synthetic person's 2D does not have, so with it the synthetic MPJPE is hardly
better than the noisy input's (0.99× at ``w_prior`` 3, 0.75× at 1, 0.83× without), while its angles still improve
(0.69×). The prior's accuracy is measured on motion capture with real BlazePose output (README, "Accuracy");
its behaviour in the step is tested below and in ``tests/prior``.
"""

import numpy as np
import pytest

import physiopose as pp
from physiopose.engine import angles, bones, config, pipeline, skeleton
from physiopose.engine.pipeline import FIXED_SUM_PER_HEIGHT
from physiopose.engine.skeleton import JOINTS, fixed_bone_sum, swap_labels
from physiopose.evaluation import accuracy as metrics
from physiopose.synthetic import synthetic_recording

NO_PRIOR = pp.RefinementConfig(prior="none")


@pytest.fixture(scope="module")
def refined(recording):
    rec = recording
    return pp.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera, config=NO_PRIOR)


def test_refinement_recovers_the_posture_better_than_blazepose(recording, refined):
    rec = recording
    before = metrics.mpjpe(rec.world, rec.true_world)
    after = metrics.mpjpe(refined.world, rec.true_world)
    assert after < 0.88 * before, (before, after)
    assert metrics.mean_angle_error(refined.world, rec.true_world) < 0.85 * metrics.mean_angle_error(
        rec.world, rec.true_world
    )


def test_refinement_makes_bone_lengths_consistent(recording, refined):
    rec = recording
    before = metrics.bone_length_variance(rec.world, rec.true_world)["mean"]
    after = metrics.bone_length_variance(refined.world, rec.true_world)["mean"]
    assert after < 0.1 * before, (before, after)


def test_output_keeps_all_33_landmarks_and_the_line_of_sight(recording, refined):
    rec = recording
    assert refined.world.shape == (rec.world.shape[0], 33, 3)
    assert np.isfinite(refined.world).all() and np.isfinite(refined.camera_frame).all()
    hips = 0.5 * (refined.world[:, 23] + refined.world[:, 24])
    assert np.allclose(hips, 0.0, atol=1e-12)
    # refined joints project closer to the true 2D positions than the noisy input does
    proj = rec.camera.project(refined.camera_frame[:, JOINTS])
    truth = rec.camera.project(rec.true_camera[:, JOINTS])
    err_refined = np.linalg.norm((proj - truth) * [rec.camera.width, rec.camera.height], axis=-1).mean()
    err_input = np.linalg.norm(
        (rec.normalized[:, JOINTS, :2] - truth) * [rec.camera.width, rec.camera.height], axis=-1
    ).mean()
    assert err_refined < err_input


def test_scale_gauge_gives_metres_from_height(short_recording):
    rec = short_recording
    res = pp.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera, height_m=1.8)
    assert np.allclose(fixed_bone_sum(res.world), FIXED_SUM_PER_HEIGHT * 1.8, rtol=1e-9)
    # without a height, the world landmarks' own (running mean) scale
    res2 = pp.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
    running = np.cumsum(fixed_bone_sum(rec.world * 1.0)) / np.arange(1, rec.world.shape[0] + 1)
    assert fixed_bone_sum(res2.world)[-1] == pytest.approx(running[-1], rel=0.02)


def test_streaming_steps_equal_refine_sequence(short_recording):
    rec = short_recording
    normalized = rec.normalized.copy()
    world = rec.world.copy()
    normalized[20:23] = np.nan
    world[20:23] = np.nan
    seq = pp.refine_sequence(normalized, world, rec.visibility, rec.fps, rec.camera)
    refiner = pp.Refiner(rec.camera, rec.fps)
    steps = [refiner.step(normalized[t], world[t], rec.visibility[t]) for t in range(rec.world.shape[0])]
    assert np.array_equal(np.array([s.world for s in steps]), seq.world, equal_nan=True)
    assert np.array_equal(np.array([s.camera_frame for s in steps]), seq.camera_frame, equal_nan=True)
    for name in pp.ANGLE_NAMES:
        assert np.allclose([s.angles[name] for s in steps], seq.angles[name], equal_nan=True)
    assert np.allclose(refiner.bone_ratios.ratios, seq.bone_ratios.ratios)


def test_missing_frames_come_out_nan_and_the_stream_continues(short_recording):
    rec = short_recording
    n, w = rec.normalized.copy(), rec.world.copy()
    n[10:15] = np.nan
    w[10:15] = np.nan
    res = pp.refine_sequence(n, w, rec.visibility, rec.fps, rec.camera, config=NO_PRIOR)
    assert np.isnan(res.world[10:15]).all() and not res.detected[10:15].any()
    assert np.isfinite(res.world[15:]).all()
    assert metrics.mpjpe(res.world[15:], rec.true_world[15:]) < metrics.mpjpe(rec.world[15:], rec.true_world[15:])
    assert np.isnan(res.angles["left_knee_flexion"][12])


def test_the_prior_improves_the_synthetic_persons_angles(recording):
    """With the prior the body angles still improve on the synthetic person (the MPJPE hardly does: docstring)."""
    rec = recording
    res = pp.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
    assert metrics.mean_angle_error(res.world, rec.true_world) < 0.8 * metrics.mean_angle_error(
        rec.world, rec.true_world
    )


def test_learnt_ratios_are_accepted_back(recording, refined):
    rec = recording
    again = pp.refine_sequence(
        rec.normalized[:30],
        rec.world[:30],
        rec.visibility[:30],
        rec.fps,
        rec.camera,
        bone_ratios=refined.bone_ratios.to_dict(),
    )
    truth = np.array([rec.ratios[k] for k in skeleton.BONE_TYPES])
    start_err = np.abs(again.ratio_history[0, :5] / truth[:5] - 1).mean()
    initial_err = np.abs(bones.INITIAL[:5] / truth[:5] - 1).mean()
    assert start_err < initial_err


def test_swapped_frames_do_not_wreck_the_track(recording):
    rec = recording
    n, w, v = rec.normalized.copy(), rec.world.copy(), rec.visibility.copy()
    # BlazePose-style: the upper body's left/right labels swapped for 25 frames, the legs for 25 (< 1 s each)
    n[100:125] = swap_labels(n[100:125], True, False)
    w[100:125] = swap_labels(w[100:125], True, False)
    v[100:125] = swap_labels(v[100:125], True, False, axis=-1)
    n[200:225] = swap_labels(n[200:225], False, True)
    w[200:225] = swap_labels(w[200:225], False, True)
    checked = pp.refine_sequence(n, w, v, rec.fps, rec.camera)
    unchecked = pp.refine_sequence(n, w, v, rec.fps, rec.camera, config=pipeline.DEFAULT_CONFIG.with_(swap_check=False))
    assert checked.swapped[100:125, 0].mean() > 0.9 and checked.swapped[200:225, 1].mean() > 0.9
    assert checked.swapped[:100].sum() == 0
    e_checked = metrics.mpjpe(checked.world, rec.true_world)
    e_unchecked = metrics.mpjpe(unchecked.world, rec.true_world)
    assert e_checked < 0.8 * e_unchecked, (e_checked, e_unchecked)


def test_a_relabelling_that_persists_restarts_on_blazeposes_labels(short_recording):
    """If the track itself took the wrong side, BlazePose's (correct) labels look swapped for ever: after
    max_relabel_s the track restarts on them."""
    rec = short_recording
    n, w, v = rec.normalized.copy(), rec.world.copy(), rec.visibility.copy()
    # the first 5 frames come with swapped labels, the rest right: the track starts on the wrong side
    n[:5], w[:5], v[:5] = (
        swap_labels(n[:5], True, True),
        swap_labels(w[:5], True, True),
        swap_labels(v[:5], True, True, axis=-1),
    )
    res = pp.refine_sequence(n, w, v, rec.fps, rec.camera, config=NO_PRIOR)
    run = int(pipeline.DEFAULT_CONFIG.max_relabel_s * rec.fps)
    assert res.swapped[5 : 5 + run].all()  # consistent with its (wrong) start ...
    assert not res.swapped[6 + run :].any()  # ... until it restarts on BlazePose's labels
    tail = slice(10 + run, None)
    assert metrics.mpjpe(res.world[tail], rec.true_world[tail]) < metrics.mpjpe(rec.world[tail], rec.true_world[tail])


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda n, w, v: (n[:, :20], w, v), "normalized landmarks must have shape"),
        (lambda n, w, v: (n, w[..., :2], v), "world landmarks must have shape"),
        (lambda n, w, v: (n, w, v * 2.0), r"visibility must lie in \[0, 1\]"),
        (lambda n, w, v: (n, np.where(np.arange(33)[None, :, None] == 5, np.inf, w), v), "infinite"),
        (lambda n, w, v: (n, np.where(np.arange(33)[None, :, None] == 5, np.nan, w), v), "NaN in some landmarks"),
    ],
)
def test_bad_input_is_rejected_with_a_clear_message(short_recording, mutate, message):
    rec = short_recording
    n, w, v = mutate(rec.normalized, rec.world, rec.visibility)
    with pytest.raises(ValueError, match=message):
        pp.refine_sequence(n, w, v, rec.fps, rec.camera)


@pytest.mark.parametrize("fps", [0.0, -30.0, 15.0])
def test_bad_frame_rates_are_rejected(short_recording, fps):
    rec = short_recording
    with pytest.raises(ValueError, match="fps"):
        pp.refine_sequence(rec.normalized, rec.world, rec.visibility, fps, rec.camera)


def test_all_missing_recording_is_rejected(short_recording):
    rec = short_recording
    nan = np.full_like(rec.world, np.nan)
    with pytest.raises(ValueError, match="no frame has a person"):
        pp.refine_sequence(nan, nan, rec.visibility, rec.fps, rec.camera)


def test_default_camera_when_none_is_given(short_recording):
    rec = short_recording
    res = pp.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps)
    assert res.camera.width / res.camera.height == pytest.approx(16 / 9, rel=0.01)


def test_default_camera_refinement_beats_blazepose_over_recordings():
    """Without intrinsics (the default 65° field of view; the recordings' camera has 60°) the refinement is closer
    to the truth than BlazePose, pooled over 16 synthetic recordings. Not per recording: with the default field of
    view a few of them lock into a wrong depth branch and end worse than BlazePose (seeds 1 and 7 with the solver's
    ftol at 1e-7; also 4 and 12 at 1e-6, from frame ~30 on; which ones depends on where the solver stops), which is
    why this test pools. Pooled: BlazePose 97.3 mm, the refinement 84.5 mm (ftol 1e-7), 88.4 mm (1e-6)."""
    blazepose, refined = [], []
    for seed in range(16):
        rec = synthetic_recording(n_frames=60, fps=30.0, seed=seed)
        res = pp.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, config=NO_PRIOR)
        blazepose.append(metrics.mpjpe(rec.world, rec.true_world))
        refined.append(metrics.mpjpe(res.world, rec.true_world))
    assert np.mean(refined) < 0.95 * np.mean(blazepose)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda n, w, v: (n, w, np.full(33, 1.5)), r"visibility must lie in \[0, 1\]"),
        (lambda n, w, v: (n[:30], w, v), "normalized landmarks must have shape"),
        (lambda n, w, v: (n, np.where(np.arange(33)[:, None] == 3, np.inf, w), v), "infinite"),
    ],
)
def test_refiner_step_rejects_a_bad_frame(short_recording, mutate, message):
    rec = short_recording
    refiner = pp.Refiner(rec.camera, rec.fps)
    n, w, v = mutate(rec.normalized[0], rec.world[0], rec.visibility[0])
    with pytest.raises(ValueError, match=message):
        refiner.step(n, w, v)


def test_inclination_dirs_keep_the_world_inclination_and_take_the_2d_direction():
    """Hand-built: the left forearm's start on the optical axis, its end's 2D to the right (+x) of it."""
    from physiopose.engine.cost import LIMB_A, LIMB_B
    from physiopose.engine.pipeline import inclination_dirs

    cam = pp.Camera.from_fov(1000, 1000, 60.0)
    joints = np.tile([0.0, 0.0, 3.0], (12, 1)) + np.random.default_rng(0).normal(0, 0.3, (12, 3))
    joints[2] = [0.0, 0.0, 3.0]  # left elbow (solver index 2) on the optical axis
    joints[4] = [0.2, 0.0, 3.4]  # left wrist: right of it in the image, and further away
    rays = cam.rays(cam.project(joints))
    world = np.random.default_rng(1).normal(size=(13, 3))
    world /= np.linalg.norm(world, axis=1, keepdims=True)
    world[0] = [0.0, 0.6, 0.8]  # left forearm (limb 0): inclination 0.8 along the elbow's ray, 2D part along +y
    out = inclination_dirs(world, rays)
    assert LIMB_A[0] == 2 and LIMB_B[0] == 4
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0)
    # the component along the start's line of sight is the world's; the rest points along the 2D limb (+x)
    assert out[0] == pytest.approx([0.6, 0.0, 0.8], abs=1e-12)
    # every limb keeps its world component along its start's ray
    pts = np.vstack([rays, 0.5 * (rays[0] + rays[1]), 0.5 * (rays[6] + rays[7])])
    ra = pts[LIMB_A] / np.linalg.norm(pts[LIMB_A], axis=1, keepdims=True)
    assert np.allclose(np.sum(out * ra, axis=1), np.sum(world * ra, axis=1), atol=1e-12)


def test_inclination_dirs_leave_a_direction_that_agrees_with_the_2d_unchanged():
    from physiopose.engine.cost import limb_vectors
    from physiopose.engine.pipeline import inclination_dirs
    from physiopose.engine.skeleton import points_from_joints

    cam = pp.Camera.from_fov(1000, 800)
    joints = np.array([0.0, 0.0, 3.0]) + np.random.default_rng(2).normal(0, 0.4, (12, 3))
    k = limb_vectors(points_from_joints(joints))
    k /= np.linalg.norm(k, axis=1, keepdims=True)
    out = inclination_dirs(k, cam.rays(cam.project(joints)))
    exact = [limb for limb in range(13) if limb != 10]  # all but the spine, whose ends are mid-points (see below)
    assert np.allclose(out[exact], k[exact], atol=1e-9)
    # the spine's ends are shoulder and hip mid-points, whose lines of sight are taken as the mean of the two
    # joints' (exact only at equal depths): close, not equal
    assert np.degrees(np.arccos(np.clip(out[10] @ k[10], -1, 1))) < 3.0


def test_agreed_change_is_the_smaller_change_of_the_same_sign():
    from physiopose.engine.step import agreed_change

    filtered = [0.3, -0.2, 0.5, 0.1, 0.0, -0.4]
    raw = [0.1, -0.6, -0.5, 0.1, 0.2, -0.1]
    got = [agreed_change(f, r) for f, r in zip(filtered, raw, strict=True)]
    assert got == pytest.approx([0.1, -0.2, 0.0, 0.1, 0.0, -0.1])


def test_rate_band_removes_a_single_frame_elbow_jump_that_the_world_does_not_make(short_recording):
    """A 2D glitch of one wrist in one frame: without J_R the elbow angle may jump; with it the jump is bounded."""
    from physiopose.engine.config import RefinementConfig

    rec = short_recording
    n = rec.normalized.copy()
    n[30, 15, :2] += [0.06, -0.06]  # left wrist, one frame
    off = pp.refine_sequence(
        n, rec.world, rec.visibility, rec.fps, rec.camera, config=RefinementConfig(w_angle_rate=0.0)
    )
    on = pp.refine_sequence(n, rec.world, rec.visibility, rec.fps, rec.camera)
    jump = lambda r: np.abs(np.diff(r.angles["left_elbow_flexion"][27:34])).max()  # noqa: E731
    world = np.abs(np.diff(angles.body_angles(rec.world)["left_elbow_flexion"][27:34])).max()
    assert jump(on) < jump(off)
    assert jump(on) <= world + config.DEFAULT_CONFIG.angle_rate_deg + 5.0, (jump(on), world)


def test_no_prior_is_the_engine_without_the_prior_term(short_recording):
    """``prior="none"`` and ``w_prior = 0`` give the same results bit for bit; the shipped prior changes them."""
    rec = short_recording
    args = (rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
    none = pp.refine_sequence(*args, config=pp.RefinementConfig(prior="none"))
    zero = pp.refine_sequence(*args, config=pp.RefinementConfig(w_prior=0.0))
    with_prior = pp.refine_sequence(*args)
    assert np.array_equal(none.camera_frame, zero.camera_frame)
    assert not np.allclose(none.camera_frame, with_prior.camera_frame, atol=1e-4)


@pytest.mark.parametrize(
    ("weight", "factor", "value", "f"),
    [("w_world", "prior_world_factor", 0.8, 0.5), ("w_bone", "prior_bone_factor", 80.0, 2.0)],
)
def test_a_prior_factor_scales_its_weight_only_while_the_prior_is_on(short_recording, weight, factor, value, f):
    """``prior_world_factor`` / ``prior_bone_factor`` f with the prior is ``w_world`` / ``w_bone`` × f (bit for bit);
    without the prior it does nothing."""
    rec = short_recording
    args = (rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
    cfg = pp.RefinementConfig
    scaled = pp.refine_sequence(*args, config=cfg(**{weight: value, factor: f}))
    product = pp.refine_sequence(*args, config=cfg(**{weight: value * f, factor: 1.0}))
    assert np.array_equal(scaled.camera_frame, product.camera_frame)
    off = [pp.refine_sequence(*args, config=cfg(prior="none", **{factor: g})) for g in (f, 1.0)]
    assert np.array_equal(off[0].camera_frame, off[1].camera_frame)
    assert not np.allclose(scaled.camera_frame, off[0].camera_frame, atol=1e-4)
    unscaled = pp.refine_sequence(*args, config=cfg(**{weight: value, factor: 1.0}))
    assert not np.allclose(scaled.camera_frame, unscaled.camera_frame, atol=1e-6)


@pytest.mark.parametrize(("prior", "sections"), [("default", 1), ("none", 2)])
def test_the_low_pass_has_the_prior_filter_order_only_while_the_prior_is_on(short_recording, prior, sections):
    """With the prior the stream's low-pass is ``prior_filter_order``'s Butterworth (2nd order: one second-order
    section), without it ``filter_order``'s (the paper's 4th: two), designed for the stream's fps and cutoff."""
    from physiopose.engine.filtering import design_lowpass

    rec = short_recording
    cfg = pp.RefinementConfig(prior=prior)
    refiner = pp.Refiner(rec.camera, rec.fps, config=cfg)
    order = cfg.prior_filter_order if prior != "none" else cfg.filter_order
    assert refiner._state.filter_sos.shape[0] == sections
    np.testing.assert_array_equal(refiner._state.filter_sos, design_lowpass(rec.fps, cfg.cutoff_hz, order))


def test_the_unused_filter_order_changes_nothing(short_recording):
    """With the prior ``filter_order`` does nothing (bit for bit), without it ``prior_filter_order`` does nothing;
    the order in use changes the results."""
    rec = short_recording
    args = (rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
    cfg = pp.RefinementConfig
    run = lambda **kw: pp.refine_sequence(*args, config=cfg(**kw)).camera_frame  # noqa: E731
    assert np.array_equal(run(filter_order=3), run(filter_order=5))
    assert not np.allclose(run(prior_filter_order=3), run(prior_filter_order=5), atol=1e-4)
    assert np.array_equal(run(prior="none", prior_filter_order=3), run(prior="none", prior_filter_order=5))
    assert not np.allclose(run(prior="none", filter_order=3), run(prior="none", filter_order=5), atol=1e-4)


@pytest.mark.parametrize("t", [3, 17, 27], ids=["warm-up", "steady", "after-gap"])
def test_streamed_prior_sees_the_causal_taps_of_the_recording(short_recording, t):
    """The compiled step's ring buffer feeds the network the same taps as the offline
    :func:`physiopose.engine.posture_prior.features.sequence_taps` (held at the first frame after a gap)."""
    from physiopose.engine.posture_prior.features import sequence_taps, tap_offsets
    from physiopose.engine.step import directions_with_inclinations
    from physiopose.prior import load_prior
    from physiopose.prior.validation import focal_of

    rec = short_recording
    normalized = rec.normalized.copy()
    world = rec.world.copy()
    normalized[20:23] = np.nan
    world[20:23] = np.nan
    refiner = pp.Refiner(rec.camera, rec.fps)
    for k in range(t):
        refiner.step(normalized[k], world[k], rec.visibility[k])
    problem, _ = refiner.setup(normalized[t], world[t], rec.visibility[t])
    prior = load_prior()
    focal = focal_of(rec.camera, normalized[:, JOINTS, :2])
    valid = np.isfinite(focal).all(axis=(1, 2))
    taps = sequence_taps(focal, valid, tap_offsets(prior.taps_s, rec.fps))[t : t + 1]
    mu, sigma = prior.predict(taps, mirror=True)  # as RefinementConfig.prior_mirror reads it
    expected = directions_with_inclinations(mu[0], problem.rays, problem.world_dirs)
    np.testing.assert_allclose(problem.prior_dirs, expected, atol=1e-9)
    c = pp.RefinementConfig().prior_sigma
    np.testing.assert_allclose(problem.prior_w, problem.limb_w / (1 + sigma[0] ** 2 / c**2), rtol=1e-9)


def test_prior_mirror_off_reads_the_network_once(short_recording):
    """``prior_mirror=False``: the step's inclinations are the network's single reading of the taps."""
    from physiopose.engine.posture_prior.features import sequence_taps, tap_offsets
    from physiopose.engine.step import directions_with_inclinations
    from physiopose.prior import load_prior
    from physiopose.prior.validation import focal_of

    rec, t = short_recording, 12
    refiner = pp.Refiner(rec.camera, rec.fps, config=pp.RefinementConfig(prior_mirror=False))
    for k in range(t):
        refiner.step(rec.normalized[k], rec.world[k], rec.visibility[k])
    problem, _ = refiner.setup(rec.normalized[t], rec.world[t], rec.visibility[t])
    prior = load_prior()
    focal = focal_of(rec.camera, rec.normalized[:, JOINTS, :2])
    taps = sequence_taps(focal, np.isfinite(focal).all(axis=(1, 2)), tap_offsets(prior.taps_s, rec.fps))[t : t + 1]
    single, _ = prior.predict(taps)
    mirrored, _ = prior.predict(taps, mirror=True)
    np.testing.assert_allclose(
        problem.prior_dirs, directions_with_inclinations(single[0], problem.rays, problem.world_dirs), atol=1e-9
    )
    assert not np.allclose(single, mirrored, atol=1e-4)


def test_an_unreadable_prior_fails_when_the_refiner_is_made(tmp_path, short_recording):
    bad = tmp_path / "p.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a posture-prior file"):
        pp.Refiner(short_recording.camera, 30.0, config=pp.RefinementConfig(prior=str(bad)))
