import numpy as np
import pytest

from physiopose.engine import skeleton


def test_initial_fixed_ratios_sum_to_one():
    r = skeleton.INITIAL_RATIOS
    total = r["pelvis"] + 2 * (r["ulna"] + r["humerus"] + r["femur"] + r["tibia"])
    assert total == pytest.approx(1.0, abs=1e-12)


def test_left_is_odd_for_modelled_joints():
    for name, idx in skeleton.LANDMARK_INDEX.items():
        if name.startswith("left_") and idx >= 11:
            assert idx % 2 == 1, name
        if name.startswith("right_") and idx >= 11:
            assert idx % 2 == 0, name


def test_swap_labels_exchanges_sides_and_is_an_involution():
    x = np.arange(33 * 3, dtype=float).reshape(33, 3)
    up = skeleton.swap_labels(x, upper=True, lower=False)
    assert np.array_equal(up[11], x[12]) and np.array_equal(up[12], x[11])
    assert np.array_equal(up[2], x[5])  # left eye <- right eye
    assert np.array_equal(up[23], x[23])  # hips untouched
    lo = skeleton.swap_labels(x, upper=False, lower=True)
    assert np.array_equal(lo[27], x[28]) and np.array_equal(lo[11], x[11])
    both = skeleton.swap_labels(skeleton.swap_labels(x, True, True), True, True)
    assert np.array_equal(both, x)


def test_bone_lengths_of_a_hand_built_skeleton():
    x = np.zeros((33, 3))
    x[23], x[24] = [0.1, 0, 0], [-0.1, 0, 0]  # pelvis 0.2
    x[25], x[27] = [0.1, 0.4, 0], [0.1, 0.4, 0.3]  # femur 0.4, tibia 0.3 (along z)
    x[11], x[12] = [0.2, -0.5, 0], [-0.2, -0.5, 0]  # shoulder width 0.4, spine 0.5
    b = skeleton.bone_lengths(x)
    assert b["pelvis"] == pytest.approx(0.2)
    assert b["left_femur"] == pytest.approx(0.4)
    assert b["left_tibia"] == pytest.approx(0.3)
    assert b["shoulder_width"] == pytest.approx(0.4)
    assert b["spine"] == pytest.approx(0.5)
    assert b["left_lateral_trunk"] == pytest.approx(np.hypot(0.1, 0.5))


def test_hip_mid_and_hip_centred_on_hand_values():
    from physiopose.engine.skeleton import L_HIP, R_HIP, hip_centred, hip_mid

    p = np.zeros((2, 33, 3))
    p[:, L_HIP] = [[0.2, 1.0, 3.0], [1.0, 1.0, 1.0]]
    p[:, R_HIP] = [[-0.4, 1.0, 5.0], [3.0, -1.0, 1.0]]
    np.testing.assert_allclose(hip_mid(p), [[-0.1, 1.0, 4.0], [2.0, 0.0, 1.0]])
    c = hip_centred(p)
    np.testing.assert_allclose(c[:, 0], [[0.1, -1.0, -4.0], [-2.0, 0.0, -1.0]])  # the nose was at the origin
    np.testing.assert_allclose(hip_mid(c), 0.0, atol=1e-15)
