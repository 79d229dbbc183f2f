import numpy as np
import pytest

from physiopose.engine.angles import ANGLE_NAMES, body_angle, body_angles


@pytest.fixture()
def standing():
    """Upright person, arms hanging, legs straight (y down)."""
    x = np.zeros((33, 3))
    x[11], x[12] = [0.2, -0.5, 0], [-0.2, -0.5, 0]
    x[13], x[14] = [0.2, -0.2, 0], [-0.2, -0.2, 0]
    x[15], x[16] = [0.2, 0.05, 0], [-0.2, 0.05, 0]
    x[23], x[24] = [0.1, 0, 0], [-0.1, 0, 0]
    x[25], x[26] = [0.1, 0.45, 0], [-0.1, 0.45, 0]
    x[27], x[28] = [0.1, 0.85, 0], [-0.1, 0.85, 0]
    return x


def test_standing_posture_has_straight_joints(standing):
    a = body_angles(standing)
    assert list(a) == list(ANGLE_NAMES)
    for name in ANGLE_NAMES:
        assert a[name] == pytest.approx(0.0, abs=1e-9), name


def test_right_angle_elbow_and_horizontal_arm(standing):
    x = standing.copy()
    x[15] = x[13] + [0, 0, -0.25]  # forearm forward: 90° flexion
    x[13] = x[11] + [0.3, 0, 0]  # upper arm horizontal sideways
    x[15] = x[13] + [0, 0, -0.25]
    assert body_angle(x, "left_elbow_flexion") == pytest.approx(90.0)
    assert body_angle(x, "left_shoulder_elevation") == pytest.approx(90.0)
    x[13] = x[11] + [0.0, -0.3, 0]  # overhead
    assert body_angle(x, "left_shoulder_elevation") == pytest.approx(180.0)


def test_knee_and_hip_flexion_sitting(standing):
    x = standing.copy()
    x[25] = x[23] + [0, 0, -0.45]  # thigh forward, horizontal
    x[27] = x[25] + [0, 0.4, 0]  # shank down
    assert body_angle(x, "left_knee_flexion") == pytest.approx(90.0)
    assert body_angle(x, "left_hip_flexion") == pytest.approx(90.0)
    assert body_angle(x, "right_hip_flexion") == pytest.approx(0.0)


def test_unknown_angle_is_rejected(standing):
    with pytest.raises(ValueError, match="unknown body angle"):
        body_angle(standing, "neck_flexion")


def test_vectorised_angles_equal_the_one_by_one_definitions(short_recording):
    x = short_recording.world
    all_at_once = body_angles(x)
    for name in ANGLE_NAMES:
        assert np.allclose(all_at_once[name], body_angle(x, name))
