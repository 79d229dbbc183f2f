import json

import numpy as np
import pytest

from physiopose.engine.bones import INITIAL, BoneRatioEstimator, BoneRatioState, measure_ratios
from physiopose.engine.config import DEFAULT_CONFIG
from physiopose.engine.scapulohumeral import torso_factors
from physiopose.engine.skeleton import BONE_TYPES, JOINTS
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
    r = est.ratios
    assert r[4] + 2 * (r[0] + r[1] + r[2] + r[3]) == pytest.approx(1.0)
    # one side's ulna + humerus + femur + tibia: by the normalisation pelvis + 2·(one side) = 1, so the person's
    # (1 − pelvis)/2 (its ratios are renormalised the same way by synthetic_recording)
    assert r[0] + r[1] + r[2] + r[3] == pytest.approx((1 - rec.ratios["pelvis"]) / 2, rel=2e-3)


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


def test_filter_gates_by_confidence_not_by_deviation():
    """The Kalman update takes a 20 % deviation (the ±15 % gate is measure_ratios') but not a low confidence."""
    est = BoneRatioEstimator()
    from physiopose.engine.bones import RatioMeasurement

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


def _stretched_forearms(rec, f_left: float, f_right: float, config=DEFAULT_CONFIG):
    """measure_ratios on the noiseless person with the left/right forearm (elbow → wrist) scaled by f."""
    cam = rec.true_camera[0, JOINTS].copy()
    world = rec.true_world[0, JOINTS].copy()
    for elbow, wrist, f in ((2, 4, f_left), (3, 5, f_right)):
        cam[wrist] = cam[elbow] + f * (cam[wrist] - cam[elbow])
        world[wrist] = world[elbow] + f * (world[wrist] - world[elbow])
    return measure_ratios(cam[:, :2] / cam[:, 2:3], cam[:, 2], world, np.ones(12), np.ones(4), INITIAL, config)


@pytest.mark.parametrize(
    ("f_left", "f_right", "expected"),
    [
        (1.0, 1.0, 1.0),  # the person's own ulna
        (1.10, 1.10, 1.10),  # 10 % off the initial ratio: measured
        (1.14, 1.14, 1.14),
        (1.16, 1.16, None),  # 16 % off: both sides rejected, no ulna measurement this frame
        (1.20, 1.20, None),
        (0.84, 0.84, None),  # also below: |z / initial − 1| > 15 %
        (1.20, 1.0, 1.0),  # one side rejected: the other side alone is the measurement
    ],
)
def test_ratio_gate_rejects_measurements_beyond_15_percent(f_left, f_right, expected):
    """The paper's gate: a ratio more than 15 % from its initial value is an outlier and not used."""
    rec = synthetic_recording(n_frames=1, seed=3, ratio_deviation=0.0)  # the person has the initial ratios
    ulna = BONE_TYPES.index("ulna")
    assert rec.ratios["ulna"] == pytest.approx(INITIAL[ulna], rel=1e-12)
    m = _stretched_forearms(rec, f_left, f_right)
    if expected is None:
        assert np.isnan(m.ratios[ulna]) and m.confidence[ulna] == 0.0
    else:
        assert m.ratios[ulna] == pytest.approx(expected * INITIAL[ulna], rel=1e-9)


def test_ratio_gate_is_the_configured_deviation():
    rec = synthetic_recording(n_frames=1, seed=3, ratio_deviation=0.0)
    ulna = BONE_TYPES.index("ulna")
    assert np.isnan(_stretched_forearms(rec, 1.2, 1.2).ratios[ulna])
    wide = DEFAULT_CONFIG.with_(max_ratio_deviation=0.25)
    assert _stretched_forearms(rec, 1.2, 1.2, wide).ratios[ulna] == pytest.approx(1.2 * INITIAL[ulna], rel=1e-9)
