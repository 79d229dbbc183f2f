import numpy as np
import pytest

from physiopose.evaluation import accuracy as metrics


@pytest.fixture()
def gt(short_recording):
    return short_recording.true_world


def test_rigid_offset_and_scale_give_zero_mpjpe(gt):
    moved = 0.8 * gt + np.array([0.3, -0.2, 1.0])
    assert metrics.mpjpe(moved, gt) == pytest.approx(0.0, abs=1e-12)
    assert metrics.mpjpe(moved, gt, plane="xy") == pytest.approx(0.0, abs=1e-12)


def test_known_joint_offset(gt):
    est = gt.copy()
    est[:, 15, 2] += 0.12  # left wrist 12 cm deeper
    # the least-squares scale moves all joints slightly; compute the exact expectation by hand
    e = est - 0.5 * (est[:, 23:24] + est[:, 24:25])
    g = gt - 0.5 * (gt[:, 23:24] + gt[:, 24:25])
    j = metrics.EVAL_JOINTS
    s = np.sum(e[:, j] * g[:, j], axis=(1, 2)) / np.sum(e[:, j] ** 2, axis=(1, 2))
    expected = np.mean(np.linalg.norm(s[:, None, None] * e[:, j] - g[:, j], axis=-1))
    assert metrics.mpjpe(est, gt) == pytest.approx(expected)
    assert 0.12 / 12 * 0.8 < metrics.mpjpe(est, gt) < 0.12 / 12 * 1.2
    assert metrics.mpjpe(est, gt, plane="xy") < metrics.mpjpe(est, gt)


def test_pa_mpjpe_removes_rotation(gt):
    a = np.radians(30)
    r = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rotated = gt @ r.T * 1.3
    assert metrics.pa_mpjpe(rotated, gt) == pytest.approx(0.0, abs=1e-9)
    assert metrics.mpjpe(rotated, gt) > 0.01


def test_angle_error_of_a_known_bend(gt):
    # only frames where the elbow is clearly bent (the bending plane is defined)
    from physiopose.engine.angles import body_angle

    gt = gt[body_angle(gt, "left_elbow_flexion") > 10.0]
    est = gt.copy()
    # rotate the left forearm about the elbow by 20° in a plane containing it: elbow flexion changes by 20°
    el, wr, sh = est[:, 13], est[:, 15], est[:, 11]
    fore, upper = wr - el, sh - el
    n = np.cross(upper, fore)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    a = np.radians(-20)  # towards extension, staying within (0°, 180°)
    rot = fore * np.cos(a) + np.cross(n, fore) * np.sin(a) + n * np.sum(n * fore, 1, keepdims=True) * (1 - np.cos(a))
    est[:, 15] = el + rot
    err = metrics.angle_errors(est, gt)
    assert np.allclose(err["left_elbow_flexion"], 20.0, atol=1e-6)
    assert np.allclose(err["right_elbow_flexion"], 0.0, atol=1e-9)
    assert metrics.share_below({"x": np.array([5.0, 11.9, 12.1, 30.0])}) == pytest.approx(0.5)


def test_bone_length_variance_in_mm2_after_one_scale(gt):
    est = gt.copy() * 2.0  # different overall scale: removed by the one scale per sequence
    rng = np.random.default_rng(0)
    est[:, 27] = est[:, 25] + (est[:, 27] - est[:, 25]) * (1 + rng.normal(0, 0.05, (gt.shape[0], 1)))
    v = metrics.bone_length_variance(est, reference=gt)
    assert v["right_tibia"] == pytest.approx(0.0, abs=1e-9)  # untouched bone of the rigid synthetic person
    assert v["left_tibia"] > 10.0
    assert v["left_femur"] < 1e-6


def test_bone_length_stats_mean_and_spread_of_a_known_bone(gt):
    est = gt[:4].copy()
    # left tibia (knee 25 → ankle 27) stretched to 0.3, 0.4, 0.5, 0.4 m along its own direction
    d = est[:, 27] - est[:, 25]
    lengths = np.array([0.3, 0.4, 0.5, 0.4])
    est[:, 27] = est[:, 25] + d / np.linalg.norm(d, axis=1, keepdims=True) * lengths[:, None]
    est[2] = np.nan  # a missing frame is ignored
    stats = metrics.bone_length_stats(est)
    mean, std = stats["left_tibia"]
    assert mean == pytest.approx((0.3 + 0.4 + 0.4) / 3)
    assert std == pytest.approx(np.sqrt(((0.3 - 11 / 30) ** 2 + 2 * (0.4 - 11 / 30) ** 2) / 3))
    assert stats["right_tibia"][1] == pytest.approx(0.0, abs=1e-12)  # a rigid synthetic bone


def test_mismatched_shapes_are_rejected(gt):
    with pytest.raises(ValueError, match="T, 33, 3"):
        metrics.mpjpe(gt[:, :20], gt)


# --- 95th percentile, share under 12°, spikes (hand-built arrays) -------------------------------------------------
def test_angle_error_percentile_pools_the_angles():
    # 0, 1, …, 100 split over two angles, NaN ignored: the 95th percentile of 101 values 0..100 is 95
    errs = {"a": np.r_[np.arange(0.0, 50.0), np.nan], "b": np.arange(50.0, 101.0)}
    assert metrics.angle_error_percentile(errs) == pytest.approx(95.0)
    assert metrics.angle_error_percentile({"a": np.array([1.0, 3.0])}, 50) == pytest.approx(2.0)
    assert np.isnan(metrics.angle_error_percentile({"a": np.array([np.nan])}))


def test_share_below_on_hand_values():
    errs = {"a": np.array([5.0, 11.9, np.nan]), "b": np.array([12.0, 30.0])}
    assert metrics.share_below(errs) == pytest.approx(0.5)  # 12.0 itself is not below 12


@pytest.mark.parametrize(
    "x, expected",
    [
        ([10, 10, 60, 10, 10], [2]),  # one frame up by 50 and back
        ([10, 10, 50, 10, 10], []),  # exactly 40: not more than 40
        ([100, 100, 40, 100, 100], [2]),  # downwards
        ([0, 0, 50, 55, 50, 0, 0], [2, 3, 4]),  # a three-frame run
        ([0, 0, 50, 50, 50, 50, 0, 0], []),  # four frames: a movement, not a spike
        ([0, 0, 50, 50, 50], []),  # a step that does not come back
        ([0, 45, 0, 0], [1]),
        ([0, 45, 30, 0], []),  # as a two-frame run its lower frame is only 30 above the neighbours
        ([60, 10, 10], []),  # no frame before the first one
        ([10, 10, 60], []),  # no frame after the last one
        ([10, np.nan, 60, 10], []),  # a NaN neighbour
        ([10, 10, 60, 80, 10, 10], [2, 3]),  # nested: the 80 alone is only 20 above the 60, but the pair is a spike
        ([0, 0, 50, 0, 0, 10, 70, 10], [2, 6]),  # two separate spikes
    ],
)
def test_spike_frames_on_hand_built_series(x, expected):
    got = metrics.spike_frames(np.array(x, dtype=float))
    assert np.flatnonzero(got).tolist() == expected


def test_spike_frames_against_the_reference():
    x = np.array([10, 10, 60, 10, 10], dtype=float)
    assert metrics.spike_frames(x, np.full(5, 20.0)).sum() == 1  # the reference is flat: a spike
    assert metrics.spike_frames(x, x + 5).sum() == 0  # the reference makes the same jump: not a spike
    assert metrics.spike_frames(x, 200 - x).sum() == 1  # the reference jumps the other way: still a spike
    ref = np.full(5, 20.0)
    ref[3] = np.nan
    assert metrics.spike_frames(x, ref).sum() == 0  # nothing to judge against
    with pytest.raises(ValueError, match="same length"):
        metrics.spike_frames(x, x[:4])


def test_angle_spikes_on_landmarks(gt):
    from physiopose.engine.angles import ANGLE_NAMES, body_angles

    est = gt.copy()
    t = 20
    # fold the left forearm back on the upper arm in one frame: left elbow flexion jumps by far more than 40°
    sh, el, wr = est[t, 11], est[t, 13], est[t, 15]
    est[t, 15] = el + (sh - el) / np.linalg.norm(sh - el) * np.linalg.norm(wr - el) * 0.9 + [0.0, 0.0, 0.02]
    jump = body_angles(est)["left_elbow_flexion"][t] - body_angles(gt)["left_elbow_flexion"][t - 1 : t + 2 : 2]
    assert np.all(jump > 40)
    sp = metrics.angle_spikes(est, gt)
    assert set(sp) == set(ANGLE_NAMES)
    assert np.flatnonzero(sp["left_elbow_flexion"]).tolist() == [t]
    assert sum(int(v.sum()) for k, v in sp.items() if k != "left_elbow_flexion") == 0
    assert sum(int(v.sum()) for v in metrics.angle_spikes(gt, gt).values()) == 0
