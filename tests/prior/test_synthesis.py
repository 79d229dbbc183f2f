"""physiopose.prior.synthesis: virtual cameras, segment frames, the error model's fit, the samples."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine.posture_prior.features import TAPS_S, n_features
from physiopose.engine.skeleton import N_JOINTS, N_LIMBS
from physiopose.prior.synthesis import ErrorModel, fit_error_model, focal, random_cameras, segment_frames, synthesize


def test_random_cameras_look_at_the_person_from_all_round():
    rng = np.random.default_rng(0)
    root = np.tile([[1.0, 0.9, -2.0]], (2000, 1))
    rot, t = random_cameras(rng, root)
    np.testing.assert_allclose(rot @ np.transpose(rot, (0, 2, 1)), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    cam = np.einsum("nij,nj->ni", rot, root) + t
    assert (cam[:, 2] > 1.0).all()  # in front, at least a metre away
    centre = -np.einsum("nji,nj->ni", rot, t)  # camera centres in the lab
    yaw = np.degrees(np.arctan2(centre[:, 2] - root[0, 2], centre[:, 0] - root[0, 0]))
    assert np.histogram(yaw, bins=8, range=(-180, 180))[0].min() > 150  # all round the person
    assert 0.3 <= centre[:, 1].min() and centre[:, 1].max() <= 2.3
    assert (np.abs(focal(cam[:, None])[:, 0]) < 0.6).all()  # the person is in view


def test_segment_frames_are_rotations(synthetic_mocap):
    b = segment_frames(synthetic_mocap[:20])
    eye = np.broadcast_to(np.eye(3), b.shape)
    np.testing.assert_allclose(np.swapaxes(b, -1, -2) @ b, eye, atol=1e-9)


def test_error_model_fit_recovers_known_offsets(synthetic_mocap):
    """BlazePose-like 2D made with known segment-frame offsets (and no noise) gives those offsets back."""
    rng = np.random.default_rng(1)
    truth = rng.normal(0, 0.03, (N_JOINTS, 3))
    pairs = []
    for yaw in (0.0, 1.3, 2.6, 4.0):
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, 0, s], [0, -1, 0], [s, 0, -c]])  # y down; the person ~4 m in front
        cam = synthetic_mocap @ rot.T + np.array([0.0, 1.0, 4.0])
        blaze = focal(cam + np.einsum("tjab,jb->tja", segment_frames(cam), truth))
        pairs.append((blaze, cam))
    em = fit_error_model(pairs)
    # hip-centred residuals cannot see a common shift of the hips, so compare relative to the hips' mean offset
    got = np.asarray(em.offsets_m)
    assert np.abs(got - truth).max() < 0.006
    assert max(em.noise_std) < 0.02


def test_error_model_needs_data():
    with pytest.raises(ValueError, match="no BlazePose/ground-truth pair"):
        fit_error_model([(np.full((5, N_JOINTS, 2), np.nan), np.full((5, N_JOINTS, 3), np.nan))])


def test_error_model_round_trips_through_its_dict():
    em = ErrorModel.none()
    assert ErrorModel.from_dict(em.to_dict()) == em


def test_synthesize_gives_features_and_targets(synthetic_mocap):
    x, y = synthesize(np.random.default_rng(2), [synthetic_mocap], [30.0], 500, ErrorModel.none(), TAPS_S)
    assert x.shape[1] == n_features(len(TAPS_S)) and y.shape[1] == N_LIMBS
    assert 450 <= len(x) == len(y)
    assert np.isfinite(x).all() and (np.abs(y) <= 1.0).all()
    assert y.std(axis=0).min() > 0.05  # inclinations vary with the cameras


def test_augmented_bodies_keep_the_motion_and_change_the_segments(synthetic_mocap):
    from physiopose.engine.skeleton import FIXED_BONE_PAIRS
    from physiopose.prior.synthesis import augment_bodies

    x = synthetic_mocap[:40].reshape(8, 5, 12, 3)

    def total_length(a):
        return np.linalg.norm(a[..., FIXED_BONE_PAIRS[:, 1], :] - a[..., FIXED_BONE_PAIRS[:, 0], :], axis=-1).sum(-1)

    same = augment_bodies(np.random.default_rng(4), x, scale_std=0.0)  # mirrored or not, the same body
    np.testing.assert_allclose(total_length(same), total_length(x), rtol=1e-12)
    hip_x = lambda a: 0.5 * (a[..., 6, 0] + a[..., 7, 0])  # noqa: E731
    np.testing.assert_allclose(np.abs(hip_x(same)), np.abs(hip_x(x)), atol=1e-12)
    other = augment_bodies(np.random.default_rng(4), x, scale_std=0.05)
    ratio = total_length(other) / total_length(x)
    assert np.allclose(ratio, ratio[:, :1], rtol=0.02)  # one body per sample, on all its taps
    assert ratio[:, 0].std() > 0.005  # … and a different one per sample


def test_recombined_arms_keep_the_trunk_legs_and_arm_lengths(synthetic_mocap):
    """Another frame's arms on a sample's trunk: trunk and legs untouched, arm segments as long as the donor's,
    and the donor's elbow angle (a shape within the arm) kept."""
    from physiopose.engine.skeleton import J_L_SHOULDER, JOINT_OF_LANDMARK, L_ELBOW, L_WRIST
    from physiopose.prior.synthesis import recombine_arms

    x = synthetic_mocap[:40].reshape(8, 5, 12, 3)
    donors = synthetic_mocap[100:140].reshape(8, 5, 12, 3)
    mask = np.array([True, False] * 4)
    mixed = recombine_arms(x, donors, mask)
    el, wr = JOINT_OF_LANDMARK[L_ELBOW], JOINT_OF_LANDMARK[L_WRIST]
    arms = [el, wr, JOINT_OF_LANDMARK[L_ELBOW + 1], JOINT_OF_LANDMARK[L_WRIST + 1]]
    rest = [j for j in range(N_JOINTS) if j not in arms]
    np.testing.assert_array_equal(mixed[:, :, rest], x[:, :, rest])
    np.testing.assert_array_equal(mixed[~mask], x[~mask])

    def upper_arm(a):
        return np.linalg.norm(a[..., el, :] - a[..., J_L_SHOULDER, :], axis=-1)

    def elbow_cos(a):
        u, f = a[..., J_L_SHOULDER, :] - a[..., el, :], a[..., wr, :] - a[..., el, :]
        return np.sum(u * f, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(f, axis=-1)

    np.testing.assert_allclose(upper_arm(mixed[mask]), upper_arm(donors[mask]), rtol=1e-9)
    np.testing.assert_allclose(elbow_cos(mixed[mask]), elbow_cos(donors[mask]), atol=1e-9)
    assert np.abs(mixed[mask][:, :, arms] - x[mask][:, :, arms]).max() > 0.01  # the arms did change


def test_recombining_a_sample_with_itself_changes_nothing(synthetic_mocap):
    from physiopose.prior.synthesis import recombine_arms

    x = synthetic_mocap[:40].reshape(8, 5, 12, 3)
    np.testing.assert_allclose(recombine_arms(x, x, np.ones(8, bool)), x, atol=1e-12)


def test_synthesize_without_mixing_draws_as_before(synthetic_mocap):
    """mix_arms=0 draws no extra random numbers: priors trained before it existed are reproducible."""
    a = synthesize(np.random.default_rng(5), [synthetic_mocap], [30.0], 200, ErrorModel.none(), TAPS_S)
    b = synthesize(np.random.default_rng(5), [synthetic_mocap], [30.0], 200, ErrorModel.none(), TAPS_S, mix_arms=0.0)
    np.testing.assert_array_equal(a[0], b[0])
    c = synthesize(np.random.default_rng(5), [synthetic_mocap], [30.0], 200, ErrorModel.none(), TAPS_S, mix_arms=1.0)
    assert not np.array_equal(a[1], c[1])


def test_one_arm_recombined_leaves_the_other_as_it_was(synthetic_mocap):
    """``sides=(1,)``: the right arm is the donor's (its elbow angle), the left arm and the rest untouched; both
    sides one after the other are both sides at once."""
    from physiopose.engine.skeleton import J_R_SHOULDER, JOINT_OF_LANDMARK, R_ELBOW, R_WRIST
    from physiopose.prior.synthesis import recombine_arms

    x = synthetic_mocap[:40].reshape(8, 5, 12, 3)
    donors = synthetic_mocap[100:140].reshape(8, 5, 12, 3)
    mask = np.ones(8, bool)
    right = recombine_arms(x, donors, mask, (1,))
    r_el, r_wr = JOINT_OF_LANDMARK[R_ELBOW], JOINT_OF_LANDMARK[R_WRIST]
    others = [j for j in range(N_JOINTS) if j not in (r_el, r_wr)]
    np.testing.assert_array_equal(right[:, :, others], x[:, :, others])
    assert np.abs(right[:, :, [r_el, r_wr]] - x[:, :, [r_el, r_wr]]).max() > 0.01

    def elbow_cos(a):
        u, f = a[..., J_R_SHOULDER, :] - a[..., r_el, :], a[..., r_wr, :] - a[..., r_el, :]
        return np.sum(u * f, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(f, axis=-1)

    np.testing.assert_allclose(elbow_cos(right), elbow_cos(donors), atol=1e-9)
    both = recombine_arms(recombine_arms(x, donors, mask, (0,)), donors, mask, (1,))
    np.testing.assert_allclose(both, recombine_arms(x, donors, mask), atol=1e-12)


def test_split_arms_combine_two_donors_and_draw_nothing_without_it(synthetic_mocap):
    """``split_arms=0`` draws exactly as before; with ``split_arms=1`` every recombined sample's right arm comes
    from a second donor, so the samples change."""
    args = (np.random.default_rng(5), [synthetic_mocap], [30.0], 200, ErrorModel.none(), TAPS_S)
    a = synthesize(*args, mix_arms=1.0)
    b = synthesize(np.random.default_rng(5), *args[1:], mix_arms=1.0, split_arms=0.0)
    np.testing.assert_array_equal(a[0], b[0])
    c = synthesize(np.random.default_rng(5), *args[1:], mix_arms=1.0, split_arms=1.0)
    assert not np.array_equal(a[0], c[0])


def test_with_segment_lengths_sets_the_lengths_and_keeps_the_directions(synthetic_mocap):
    from physiopose.prior.synthesis import _CHAINS, J_L_HIP, J_R_HIP, segment_lengths, with_segment_lengths

    target = segment_lengths(synthetic_mocap) * np.r_[0.9, 0.9, np.linspace(0.8, 1.2, 10)]  # hips: one scale
    out = with_segment_lengths(synthetic_mocap, target)
    np.testing.assert_allclose(segment_lengths(out), target, rtol=1e-9)

    def directions(x):
        hip_mid = 0.5 * (x[:, J_L_HIP] + x[:, J_R_HIP])
        d = np.stack([x[:, c] - (hip_mid if p == -1 else x[:, p]) for p, c, _ in _CHAINS], axis=1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    np.testing.assert_allclose(directions(out), directions(synthetic_mocap), atol=1e-12)
    np.testing.assert_allclose(  # rebuilt from the hip mid-point: it stays where it was
        out[:, [J_L_HIP, J_R_HIP]].mean(axis=1), synthetic_mocap[:, [J_L_HIP, J_R_HIP]].mean(axis=1), atol=1e-12
    )


def test_arm_donors_change_the_arms_only(synthetic_mocap):
    """Recombined arms from other motion (``arm_donors``): the same draws, the trunk's and legs' targets unchanged."""
    own = synthesize(np.random.default_rng(8), [synthetic_mocap], [30.0], 300, ErrorModel.none(), TAPS_S, False, 1.0)
    same = synthesize(
        np.random.default_rng(8), [synthetic_mocap], [30.0], 300, ErrorModel.none(), TAPS_S, False, 1.0,
        ([synthetic_mocap], [30.0]),
    )  # fmt: skip
    np.testing.assert_array_equal(own[1], same[1])  # donors given as the sequences themselves: nothing changes
    other = synthetic_mocap[::-1].copy()  # another motion of the same length: the same random draws
    mixed = synthesize(
        np.random.default_rng(8), [synthetic_mocap], [30.0], 300, ErrorModel.none(), TAPS_S, False, 1.0,
        ([other], [30.0]),
    )  # fmt: skip
    assert len(mixed[1]) == len(own[1])
    np.testing.assert_allclose(mixed[1][:, 4:], own[1][:, 4:], atol=1e-12)  # limbs 4–12: legs, pelvis, trunk
    assert np.abs(mixed[1][:, :4] - own[1][:, :4]).max() > 0.1  # forearms and upper arms: the donors'


def test_flex_hinges_bends_about_the_hinge_axis_by_hand():
    """An arm bent at 90° in the x–y plane, flexed by +30°: the wrist at 120°, on the same circle about the elbow
    in the same plane; the shoulder, the elbow and every other joint stay."""
    from physiopose.engine.skeleton import J_L_SHOULDER, JOINT_OF_LANDMARK, L_ELBOW, L_WRIST
    from physiopose.prior.synthesis import flex_hinges, hinge_flexions

    x = np.zeros((1, 1, N_JOINTS, 3))
    x[0, 0, :, 2] = np.arange(N_JOINTS)  # distinct points for the other joints
    sh, el, wr = J_L_SHOULDER, JOINT_OF_LANDMARK[L_ELBOW], JOINT_OF_LANDMARK[L_WRIST]
    x[0, 0, sh], x[0, 0, el], x[0, 0, wr] = [0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.25, 0.0]  # u = +x, f = +y
    out = flex_hinges(x, np.array([[30.0, 0.0]]))
    # f' = f·cos 30° + (n × f)·sin 30°, n = z: 0.25·(cos 30°·y − sin 30°·x)
    np.testing.assert_allclose(out[0, 0, wr], [0.3 - 0.125, 0.25 * np.cos(np.radians(30)), 0.0], atol=1e-12)
    np.testing.assert_allclose(hinge_flexions(out)[0, 0, 0], 120.0, atol=1e-9)
    others = [j for j in range(N_JOINTS) if j != wr]
    np.testing.assert_array_equal(out[:, :, others], x[:, :, others])


def test_flex_hinges_clips_to_the_range_and_leaves_straight_arms(synthetic_mocap):
    """Flexions stay within [0, 150°], forearms keep their length and the arm its plane; an arm straight on one
    tap (no hinge axis) is left as it was."""
    from physiopose.engine.skeleton import J_L_SHOULDER, JOINT_OF_LANDMARK, L_ELBOW, L_WRIST
    from physiopose.prior.synthesis import FLEXION_MAX_DEG, flex_hinges, hinge_flexions

    x = synthetic_mocap[:40].reshape(8, 5, 12, 3).copy()
    sh, el, wr = J_L_SHOULDER, JOINT_OF_LANDMARK[L_ELBOW], JOINT_OF_LANDMARK[L_WRIST]
    x[0, 2, wr] = x[0, 2, el] + 0.25 * (x[0, 2, el] - x[0, 2, sh]) / np.linalg.norm(x[0, 2, el] - x[0, 2, sh])
    delta = np.full((8, 2), 200.0)
    delta[1::2] = -200.0
    out = flex_hinges(x, delta)
    t_in, t_out = hinge_flexions(x), hinge_flexions(out)
    bent = np.repeat((t_in >= 10.0).all(axis=1)[:, None, :], 5, axis=1)  # (8, 5, 2): has a hinge axis
    assert not bent[0, 0, 0] and bent[2::2].sum() > 10 and bent[1::2].sum() > 10
    np.testing.assert_array_equal(out[0, :, wr], x[0, :, wr])
    np.testing.assert_array_equal(t_out[~bent], t_in[~bent])
    up = np.zeros((8, 1, 1), bool)
    up[::2] = True
    np.testing.assert_allclose(t_out[bent & up], FLEXION_MAX_DEG, atol=1e-6)
    np.testing.assert_allclose(t_out[bent & ~up], 0.0, atol=1e-3)  # (arccos of a cosine 1 − 1e-11: 3e-4°)
    np.testing.assert_allclose(
        np.linalg.norm(out[:, :, wr] - out[:, :, el], axis=-1), np.linalg.norm(x[:, :, wr] - x[:, :, el], axis=-1)
    )
    k = bent[:, 0, 0] & up[:, 0, 0]  # left arms bent to 150°: still in their plane
    n_in = np.cross(x[k][:, :, el] - x[k][:, :, sh], x[k][:, :, wr] - x[k][:, :, el])
    n_out = np.cross(out[k][:, :, el] - out[k][:, :, sh], out[k][:, :, wr] - out[k][:, :, el])
    cos = np.sum(n_in * n_out, -1) / np.linalg.norm(n_in, axis=-1) / np.linalg.norm(n_out, axis=-1)
    np.testing.assert_allclose(cos, 1.0, atol=1e-9)  # the arm's plane (the hinge axis) kept


def test_flex_hinges_share_draws_nothing_without_it(synthetic_mocap):
    """``flex_elbows_share=0`` gives exactly the samples as before; with it, only arm limbs' targets change."""
    args = (np.random.default_rng(6), [synthetic_mocap], [30.0], 200, ErrorModel.none(), TAPS_S, False)
    a = synthesize(*args)
    b = synthesize(np.random.default_rng(6), *args[1:], flex_elbows_share=0.0)
    np.testing.assert_array_equal(a[0], b[0])
    c = synthesize(np.random.default_rng(6), *args[1:], flex_elbows_share=1.0)
    assert not np.array_equal(a[0], c[0])


def test_flex_hinges_of_the_knees_move_the_ankles_only(synthetic_mocap):
    """``hinges=KNEES``: the knees' flexions change by the given amount (where bent), only the ankles move."""
    from physiopose.engine.skeleton import JOINT_OF_LANDMARK, L_ANKLE, R_ANKLE
    from physiopose.prior.synthesis import KNEES, flex_hinges, hinge_flexions

    x = synthetic_mocap[:40].reshape(8, 5, 12, 3)
    delta = np.tile([[20.0, -5.0]], (8, 1))
    out = flex_hinges(x, delta, KNEES)
    ankles = [JOINT_OF_LANDMARK[L_ANKLE], JOINT_OF_LANDMARK[R_ANKLE]]
    others = [j for j in range(N_JOINTS) if j not in ankles]
    np.testing.assert_array_equal(out[:, :, others], x[:, :, others])
    t_in, t_out = hinge_flexions(x, KNEES), hinge_flexions(out, KNEES)
    bent = np.repeat((t_in >= 10.0).all(axis=1)[:, None, :], 5, axis=1)
    assert bent.sum() > 10
    np.testing.assert_allclose((t_out - t_in)[bent], np.broadcast_to(delta[:, None, :], bent.shape)[bent], atol=1e-6)
