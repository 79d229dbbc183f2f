import math

import numpy as np
import pytest

from physiopose.engine.camera import DEFAULT_LONG_SIDE_FOV_DEG, Camera, estimate_aspect_ratio


def test_ray_passes_through_projected_point():
    cam = Camera.from_matrix(np.array([[1500.0, 0, 500], [0, 1400.0, 980], [0, 0, 1]]), 1080, 1920)
    point = np.array([0.4, -0.3, 3.0])
    u = 1500 * 0.4 / 3 + 500
    v = 1400 * -0.3 / 3 + 980
    ray = cam.rays(np.array([u / 1080, v / 1920]))
    assert np.allclose(ray, point / np.linalg.norm(point))
    assert np.allclose(cam.project(point), [u / 1080, v / 1920])


def test_aspect_ratio_matters_for_rays():
    """Normalized coordinates are fractions of width and height: the same (x, y) differs by aspect."""
    portrait = Camera.from_fov(1080, 1920, 40.0).rays(np.array([0.9, 0.5]))
    landscape = Camera.from_fov(1920, 1080, 40.0).rays(np.array([0.9, 0.5]))
    # horizontal angle from the axis = atan(0.4 * width / f); f = 0.5 width / tan(20°) in both
    expected = math.atan(0.8 * math.tan(math.radians(20)))
    assert math.atan2(portrait[0], portrait[2]) == pytest.approx(expected)
    assert math.atan2(landscape[0], landscape[2]) == pytest.approx(expected)


def test_default_fov_is_across_the_long_side():
    cam = Camera.from_fov(1080, 1920)
    assert 2 * math.degrees(math.atan(960 / cam.fy)) == pytest.approx(DEFAULT_LONG_SIDE_FOV_DEG)
    assert cam.cx == 540 and cam.cy == 960


@pytest.mark.parametrize(
    "kwargs, message",
    [({"K": np.eye(2)}, "3x3"), ({"K": np.array([[1.0, 0.5, 1], [0, 1, 1], [0, 0, 1]])}, "no skew")],
)
def test_from_matrix_rejects_bad_matrices(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Camera.from_matrix(kwargs["K"], 640, 480)


def test_bad_camera_values_are_rejected():
    with pytest.raises(ValueError, match="focal"):
        Camera(-1.0, 1.0, 0, 0, 10, 10)
    with pytest.raises(ValueError, match="hfov"):
        Camera.from_fov(640, 480, 190.0)


def test_aspect_ratio_is_estimated_from_landmarks(short_recording):
    rec = short_recording
    assert estimate_aspect_ratio(rec.normalized, rec.world) == pytest.approx(1280 / 720)


@pytest.mark.parametrize(
    "intrinsics",
    [(1e-300, 1e-300, 640.0, 360.0), (1108.0, 1e-3, 640.0, 360.0), (1108.0, 1108.0, 1e308, 360.0)],
    ids=["tiny-focal", "tiny-fy", "huge-cx"],
)
def test_finite_but_absurd_intrinsics_are_rejected(intrinsics):
    """Issue 22: they overflowed the lines of sight and the engine divided by zero (a ZeroDivisionError)."""
    with pytest.raises(ValueError, match="Camera intrinsics out of range for a 1280x720 image"):
        Camera(*intrinsics, 1280, 720)


def test_extreme_but_computable_intrinsics_are_kept(short_recording):
    import physiopose

    rec = short_recording
    for cam in (Camera(1.28, 1.28, 640.0, 360.0, 1280, 720), Camera(1108.0, 1108.0, -1.28e6, 1.28e6, 1280, 720)):
        res = physiopose.refine_sequence(rec.normalized[:3], rec.world[:3], rec.visibility[:3], rec.fps, cam)
        assert np.isfinite(res.world).all()
