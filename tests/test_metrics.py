import numpy as np
import pytest

from physiopose import metrics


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
    from physiopose.angles import body_angle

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


def test_mismatched_shapes_are_rejected(gt):
    with pytest.raises(ValueError, match="T, 33, 3"):
        metrics.mpjpe(gt[:, :20], gt)
