"""Per-frame quality figures and flags (physiopose.quality) on hand-built frames."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose import Camera, quality


@pytest.fixture()
def camera() -> Camera:
    return Camera.from_fov(640, 480, 60.0)


def _on_rays(camera: Camera, depth: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Two frames of 33 points at ``depth`` metres and their exact image positions."""
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (2, 33, 2)), np.full((2, 33, 1), depth)], axis=-1)
    return pts, camera.project(pts)


def test_ray_residual_is_zero_on_the_rays(camera):
    pts, img = _on_rays(camera)
    np.testing.assert_allclose(quality.ray_residual_mm(pts, img, camera), 0.0, atol=1e-9)


def test_ray_residual_is_the_sideways_offset_in_mm(camera):
    pts, img = _on_rays(camera)
    moved = pts.copy()
    moved[:, list(quality.LIMB_LANDMARKS), 0] += 0.05  # every limb joint 5 cm to the right
    res = quality.ray_residual_mm(moved, img, camera)
    # the distance to the ray is the 5 cm offset times the cosine of the ray's angle to the x axis's normal plane
    rays = camera.rays(img)[:, list(quality.LIMB_LANDMARKS)]
    expected = 50.0 * np.sqrt(1 - rays[..., 0] ** 2)
    np.testing.assert_allclose(res, np.median(expected, axis=1), rtol=1e-9)


def test_ray_residual_nan_without_a_person(camera):
    pts, img = _on_rays(camera)
    img[1] = np.nan
    res = quality.ray_residual_mm(pts, img, camera)
    assert np.isfinite(res[0]) and np.isnan(res[1])


def test_limb_visibility_is_the_mean_of_the_limb_landmarks():
    v = np.zeros((2, 33))
    v[:, list(quality.LIMB_LANDMARKS)] = 0.8
    v[0, 0] = 1.0  # the nose does not count
    v[1] = np.nan
    np.testing.assert_allclose(quality.limb_visibility(v), [0.8, np.nan])
    with pytest.raises(ValueError, match=r"\(T, 33\)"):
        quality.limb_visibility(np.zeros((2, 32)))


def _standing() -> np.ndarray:
    """World landmarks of a person facing the camera, arms and legs in the image plane (metres, y down)."""
    w = np.zeros((1, 33, 3))
    w[0, 11], w[0, 12] = (-0.2, -0.5, 0), (0.2, -0.5, 0)
    w[0, 13], w[0, 14] = (-0.25, -0.2, 0), (0.25, -0.2, 0)
    w[0, 15], w[0, 16] = (-0.3, 0.05, 0), (0.3, 0.05, 0)
    w[0, 23], w[0, 24] = (-0.1, 0, 0), (0.1, 0, 0)
    w[0, 25], w[0, 26] = (-0.12, 0.45, 0), (0.12, 0.45, 0)
    w[0, 27], w[0, 28] = (-0.12, 0.9, 0), (0.12, 0.9, 0)
    return w


def test_disagreement_zero_when_image_and_world_agree():
    w = _standing()
    img = 0.5 + 0.3 * w[..., :2] * np.array([1.0, 640 / 480])  # same directions in pixels (a 640x480 image)
    np.testing.assert_allclose(quality.blazepose_disagreement_deg(img, w, 640, 480), 0.0, atol=1e-9)


def test_disagreement_is_the_median_bone_angle():
    w = _standing()
    theta = np.radians(30.0)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    img = 0.5 + 0.3 * (w[..., :2] @ rot.T) / np.array([640, 480]) * 480  # the image turned by 30°
    np.testing.assert_allclose(quality.blazepose_disagreement_deg(img, w, 640, 480), 30.0, rtol=1e-9)


def test_bones_along_the_camera_axis_are_left_out():
    w = _standing()
    w[0, [25, 26, 27, 28], 2] = -5.0  # the legs point at the camera: no image direction to compare
    w[0, [25, 26, 27, 28], :2] = w[0, [23, 24, 23, 24], :2]
    img = 0.5 + 0.3 * w[..., :2] * np.array([1.0, 640 / 480])
    img[0, 25:29] += 0.2  # whatever the image says about them is ignored
    np.testing.assert_allclose(quality.blazepose_disagreement_deg(img, w, 640, 480), 0.0, atol=1e-9)


def test_frame_flags_and_text():
    det = np.array([True, True, True, False, True])
    vis = np.array([0.9, 0.3, 0.9, np.nan, 0.9])
    res = np.array([10.0, 10.0, 500.0, np.nan, 10.0])
    dis = np.array([5.0, 5.0, 5.0, np.nan, 60.0])
    several = np.array([False, False, True, True, False])
    flags = quality.frame_flags(det, vis, res, dis, several=several)
    assert flags == [[], ["low_visibility"], ["off_ray", "several_people"], ["no_person", "several_people"],
                     ["blazepose_disagree"]]  # fmt: skip
    assert [quality.flags_text(f) for f in flags][:3] == ["ok", "low_visibility", "off_ray;several_people"]
    assert quality.parse_flags(["ok", "off_ray;several_people", float("nan")]) == [
        [],
        ["off_ray", "several_people"],
        [],
    ]
    with pytest.raises(ValueError, match="unknown quality flag 'blurry'"):
        quality.parse_flags(["blurry"])
    with pytest.raises(ValueError, match="shape"):
        quality.frame_flags(det, vis, res, dis, several=np.zeros(3, bool))


def test_masks_bands_and_summary():
    assert quality.ranges_mask(6, [(1, 2), (5, 9)]).tolist() == [False, True, True, False, False, True]
    assert quality.change_mask(8, [4], margin=1).tolist() == [False] * 3 + [True] * 3 + [False] * 2
    assert quality.bands(np.array([1, 1, 0, 1, 0, 0, 1], bool)) == [(0, 1), (3, 3), (6, 6)]
    assert quality.ranges_text([(0, 1), (3, 3)]) == "0-1, 3"
    s = quality.quality_summary([[], ["off_ray"], ["off_ray"], []])
    assert s["frames_ok"] == 2 and s["ok_rate"] == 0.5
    assert s["flags"] == {"off_ray": {"frames": 2, "ranges": [[1, 2]], "meaning": quality.FLAG_TEXT["off_ray"]}}
