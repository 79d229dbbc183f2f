"""physiopose.engine.posture_prior.features: the input features, the training target, the causal taps."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine.posture_prior.features import (
    MIRROR_JOINTS,
    MIRROR_LIMBS,
    combine_mirrored,
    limb_inclinations,
    mirror_taps,
    n_features,
    prior_features,
    sequence_taps,
    tap_offsets,
)
from physiopose.engine.skeleton import J_L_HIP, J_R_HIP, LIMBS, N_JOINTS, points_from_joints


def _taps(rng, k=3):
    return rng.normal(0, 0.2, (1, k, N_JOINTS, 2))


def test_features_by_hand():
    """Two taps; hips at ±0.1 around (0.2, −0.1) now and around (0.3, −0.1) before; every joint of the current
    frame 0.1 from the hip mid-point (s = 0.1)."""
    taps = np.zeros((1, 2, N_JOINTS, 2))
    angles = np.linspace(0, 2 * np.pi, N_JOINTS, endpoint=False)
    ring = 0.1 * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    ring[J_L_HIP], ring[J_R_HIP] = (0.1, 0.0), (-0.1, 0.0)
    taps[0, 0] = ring + (0.2, -0.1)
    taps[0, 1] = 2 * ring + (0.3, -0.1)
    f = prior_features(taps)[0]
    assert f.shape == (n_features(2),) == (2 * 24 + 2 + 2,)
    np.testing.assert_allclose(f[:24], (ring / 0.1).ravel(), atol=1e-12)
    np.testing.assert_allclose(f[24:48], (2 * ring / 0.1).ravel(), atol=1e-12)  # scaled by the *current* size
    np.testing.assert_allclose(f[48:50], [1.0, 0.0], atol=1e-12)  # hip moved by 0.1 = one s
    np.testing.assert_allclose(f[50:], [0.2, -0.1], atol=1e-12)  # where the person is in the image


def test_features_ignore_image_scale_and_position_except_the_position_entry():
    rng = np.random.default_rng(0)
    taps = _taps(rng)
    f1 = prior_features(taps)[0]
    f2 = prior_features(3.0 * taps + 0.5)[0]
    np.testing.assert_allclose(f1[:-2], f2[:-2], atol=1e-9)
    assert not np.allclose(f1[-2:], f2[-2:])


def test_inclination_of_a_limb_along_and_across_its_line_of_sight():
    joints = np.zeros((1, N_JOINTS, 3))
    joints[0, :, 2] = 3.0  # every joint 3 m ahead on the optical axis …
    fore = [i for i, (name, _, _) in enumerate(LIMBS) if name == "left_forearm"][0]
    _, a, b = LIMBS[fore]
    joints[0, b] = joints[0, a] + (0.0, 0.0, 0.25)  # … left wrist straight behind the elbow: w_z = 1
    joints[0, :, 0] += np.arange(N_JOINTS) * 1e-3  # keep other limbs non-degenerate
    w = limb_inclinations(np.ascontiguousarray(points_from_joints(joints)))
    assert w[0, fore] == pytest.approx(1.0, abs=1e-4)
    joints[0, b] = joints[0, a] + (0.25, 0.0, 0.0)  # across the line of sight: w_z = 0
    w = limb_inclinations(np.ascontiguousarray(points_from_joints(joints)))
    assert w[0, fore] == pytest.approx(0.0, abs=1e-3)


def test_tap_offsets_are_in_frames_of_the_stream():
    assert tap_offsets((0.0, 0.1, 0.2, 0.4), 30.0).tolist() == [0, 3, 6, 12]
    assert tap_offsets((0.0, 0.1, 0.2, 0.4), 60.0).tolist() == [0, 6, 12, 24]


def test_sequence_taps_hold_the_first_frame_after_a_gap():
    t = np.arange(8, dtype=float)
    focal = np.broadcast_to(t[:, None, None], (8, N_JOINTS, 2)).copy()
    valid = np.array([True, True, True, False, True, True, True, True])
    taps = sequence_taps(focal, valid, np.array([0, 2]))
    assert taps[2, :, 0, 0].tolist() == [2.0, 0.0]
    assert np.isnan(taps[3]).all()
    assert taps[5, :, 0, 0].tolist() == [5.0, 4.0]  # frame 3 is a gap: the run starts at 4
    assert taps[7, :, 0, 0].tolist() == [7.0, 5.0]


def test_mirror_tables_exchange_left_and_right():
    from physiopose.engine.skeleton import JOINTS, LANDMARK_NAMES

    names = [LANDMARK_NAMES[j] for j in JOINTS]
    assert names[MIRROR_JOINTS[names.index("left_wrist")]] == "right_wrist"
    assert names[MIRROR_JOINTS[names.index("right_knee")]] == "left_knee"
    limb = [n for n, _, _ in LIMBS]
    assert limb[MIRROR_LIMBS[limb.index("left_forearm")]] == "right_forearm"
    assert limb[MIRROR_LIMBS[limb.index("right_lateral_trunk")]] == "left_lateral_trunk"
    assert limb[MIRROR_LIMBS[limb.index("spine")]] == "spine"
    # right → left limbs mirror to left → right, which are not limbs of LIMBS
    assert MIRROR_LIMBS[limb.index("pelvis")] == MIRROR_LIMBS[limb.index("shoulder_girdle")] == -1
    valid = MIRROR_LIMBS >= 0
    assert (MIRROR_LIMBS[MIRROR_LIMBS[valid]] == np.flatnonzero(valid)).all()


def test_mirror_taps_negate_x_and_exchange_the_sides():
    taps = np.random.default_rng(3).normal(size=(2, 3, N_JOINTS, 2))
    m = mirror_taps(taps)
    j = 4  # left wrist → the right wrist's slot
    np.testing.assert_array_equal(m[:, :, MIRROR_JOINTS[j], 0], -taps[:, :, j, 0])
    np.testing.assert_array_equal(m[:, :, MIRROR_JOINTS[j], 1], taps[:, :, j, 1])
    np.testing.assert_array_equal(mirror_taps(m), taps)


def test_a_mirrored_body_has_the_mirror_limbs_inclinations():
    """The premise of combine_mirrored: the mirror image about the optical axis of a 3D body (x → −x, sides
    exchanged) has, at limb MIRROR_LIMBS[l], limb l's inclination."""
    rng = np.random.default_rng(4)
    joints = rng.normal(0, 0.3, (5, N_JOINTS, 3)) + (0.4, -0.2, 3.5)
    mirrored = np.empty_like(joints)  # slot MIRROR_JOINTS[j] holds joint j's image
    mirrored[:, MIRROR_JOINTS] = joints * np.array([-1.0, 1.0, 1.0])
    w = limb_inclinations(np.ascontiguousarray(points_from_joints(joints)))
    wm = limb_inclinations(np.ascontiguousarray(points_from_joints(mirrored)))
    valid = MIRROR_LIMBS >= 0
    np.testing.assert_allclose(wm[:, MIRROR_LIMBS[valid]], w[:, valid], atol=1e-12)


def test_combine_mirrored_by_hand():
    """Limb 0 read as 0.2 ± 0.1 and (as its mirror image, limb 1 of the mirrored reading) 0.4 ± 0.2:
    μ̄ = (0.2·100 + 0.4·25) / 125 = 0.24, σ̄² = 2/125 + 0.1² = 0.026; the pelvis keeps the first reading."""
    mu, sigma = np.full((1, 13), 0.1), np.full((1, 13), 0.5)
    mu_m, sigma_m = np.full((1, 13), -0.3), np.full((1, 13), 0.5)
    mu[0, 0], sigma[0, 0], mu_m[0, MIRROR_LIMBS[0]], sigma_m[0, MIRROR_LIMBS[0]] = 0.2, 0.1, 0.4, 0.2
    pelvis = [n for n, _, _ in LIMBS].index("pelvis")
    out_mu, out_sigma = combine_mirrored(mu, sigma, mu_m, sigma_m)
    assert out_mu[0, 0] == pytest.approx(0.24)
    assert out_sigma[0, 0] == pytest.approx(np.sqrt(0.026))
    assert out_mu[0, pelvis] == 0.1 and out_sigma[0, pelvis] == 0.5
    assert out_mu[0, 2] == pytest.approx(-0.1) and out_sigma[0, 2] == pytest.approx(np.sqrt(0.25 + 0.04))
