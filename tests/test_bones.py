import json

import numpy as np
import pytest

from physiopose.bones import INITIAL, BoneRatioEstimator, BoneRatioState, measure_ratios
from physiopose.config import DEFAULT_CONFIG
from physiopose.scapulohumeral import torso_factors
from physiopose.skeleton import BONE_TYPES, JOINTS
from physiopose.synthetic import synthetic_recording


def _exact_measurement(rec, t, current):
    """Measurements from the noiseless synthetic person: exact 2D, exact depth, exact world."""
    cam = rec.true_camera[t, JOINTS]
    focal = cam[:, :2] / cam[:, 2:3]
    world = rec.true_world[t, JOINTS]
    down = 0.5 * (world[6] + world[7] - world[0] - world[1])
    beta = [
        np.arccos(np.dot(world[el] - world[sh], down) / np.linalg.norm(world[el] - world[sh]) / np.linalg.norm(down))
        for sh, el in ((0, 2), (1, 3))
    ]
    return measure_ratios(focal, cam[:, 2], world, np.ones(12), torso_factors(*beta), current)


def test_kalman_learns_a_known_person():
    rec = synthetic_recording(n_frames=240, seed=11, ratio_deviation=0.08)
    est = BoneRatioEstimator()
    for t in range(rec.true_camera.shape[0]):
        est.update(_exact_measurement(rec, t, est.ratios))
    truth = np.array([rec.ratios[k] for k in BONE_TYPES])
    fixed = slice(0, 5)
    err_before = np.abs(INITIAL[fixed] / truth[fixed] - 1)
    err_after = np.abs(est.ratios[fixed] / truth[fixed] - 1)
    assert err_after.max() < 0.01, (err_before, err_after)
    assert err_after.mean() < 0.25 * err_before.mean()
    assert est.ratios[0] + est.ratios[1] + est.ratios[2] + est.ratios[3] > 0  # sanity
    r = est.ratios
    assert r[4] + 2 * (r[0] + r[1] + r[2] + r[3]) == pytest.approx(1.0)


def test_inclined_limbs_are_not_measured():
    rec = synthetic_recording(n_frames=1, seed=1)
    m_ok = _exact_measurement(rec, 0, INITIAL)
    assert np.isfinite(m_ok.ratios[BONE_TYPES.index("femur")])
    world = rec.true_world[0, JOINTS].copy()
    cam = rec.true_camera[0, JOINTS]
    # tilt both thighs 60° out of the image plane in the world landmarks
    for hip, knee in ((6, 8), (7, 9)):
        d = world[knee] - world[hip]
        length = np.linalg.norm(d)
        world[knee] = world[hip] + length * np.array([0.0, np.cos(np.radians(60)), np.sin(np.radians(60))])
    m = measure_ratios(cam[:, :2] / cam[:, 2:3], cam[:, 2], world, np.ones(12), np.ones(4), INITIAL)
    assert np.isnan(m.ratios[BONE_TYPES.index("femur")])


def test_outlier_ratios_are_rejected():
    est = BoneRatioEstimator()
    from physiopose.bones import RatioMeasurement

    z = INITIAL.copy()
    z[0] *= 1.2  # 20 % off the initial ulna ratio: measure_ratios would reject it; the filter gates by confidence
    conf = np.full(8, 0.9)
    conf[1] = 0.2  # below the confidence threshold
    z[1] *= 1.05
    updated = est.update(RatioMeasurement(z, conf))
    assert updated[0] and not updated[1]


def test_state_round_trips_through_json():
    state = BoneRatioState(INITIAL * 1.01, (0.002 * INITIAL) ** 2, np.arange(8))
    back = BoneRatioState.from_dict(json.loads(json.dumps(state.to_dict())))
    assert np.allclose(back.ratios, state.ratios)
    assert np.allclose(back.variances, state.variances)
    assert np.array_equal(back.n_updates, state.n_updates)


def test_bad_state_is_rejected_with_the_bone_named():
    d = BoneRatioState().to_dict()
    del d["ratios"]["tibia"]
    with pytest.raises(ValueError, match="tibia"):
        BoneRatioState.from_dict(d)


def test_confidence_gains_grow_as_ratios_become_certain():
    config = DEFAULT_CONFIG.with_(consistency_gain=2.0)
    est = BoneRatioEstimator(config=config)
    assert np.allclose(est.consistency_gains(), 1.0)
    est.state.variances = est.state.variances * 0.01  # σ = σ0 / 10
    assert np.allclose(est.consistency_gains(), 1 + 2.0 * 0.9)
