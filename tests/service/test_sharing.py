"""What wins when two sessions of one participant store at once: their learning adds (physiopose.service.sharing)."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine.bones import BoneRatioState
from physiopose.engine.skeleton import BONE_TYPES
from physiopose.service.sharing import merge_learnt


def kalman(state: BoneRatioState, measurements: list[tuple[str, float, float]]) -> BoneRatioState:
    """Scalar Kalman updates without process noise, of bones outside the fixed sum (so no renormalisation)."""
    out = state.copy()
    for bone, z, r in measurements:
        k = BONE_TYPES.index(bone)
        gain = out.variances[k] / (out.variances[k] + r)
        out.ratios[k] += gain * (z - out.ratios[k])
        out.variances[k] *= 1.0 - gain
        out.n_updates[k] += 1
    return out


def test_two_sessions_from_one_prior_merge_to_the_fusion_of_all_their_measurements():
    prior = BoneRatioState.initial()
    a = [("spine", 0.19, 1e-6), ("spine", 0.192, 2e-6), ("shoulder_width", 0.125, 1e-6)]
    c = [("spine", 0.185, 1e-6), ("lateral_trunk", 0.18, 3e-6)]
    row = kalman(prior, a)  # another session stored this meanwhile
    mine = kalman(prior, c)  # this session learnt this since the prior it read
    both = kalman(prior, a + c)  # one filter that saw every measurement
    merged = BoneRatioState.from_dict(merge_learnt(row.to_dict(), mine.to_dict(), prior.to_dict()))
    np.testing.assert_allclose(merged.ratios, both.ratios, rtol=1e-9)
    np.testing.assert_allclose(merged.variances, both.variances, rtol=1e-9)
    assert merged.n_updates.tolist() == both.n_updates.tolist()
    # the spine saw three measurements: more certain than either session alone
    k = BONE_TYPES.index("spine")
    assert merged.variances[k] < min(row.variances[k], mine.variances[k])
    # a bone nobody measured keeps the prior
    f = BONE_TYPES.index("femur")
    assert merged.ratios[f] == pytest.approx(prior.ratios[f], rel=1e-12)


def test_nothing_learnt_leaves_the_row_exactly_and_the_fixed_ratios_stay_normalised():
    prior = BoneRatioState.initial()
    row = kalman(prior, [("spine", 0.19, 1e-6)]).to_dict()
    assert merge_learnt(row, prior.to_dict(), prior.to_dict()) is row
    # learning on fixed bones: the result is renormalised like the engine's state (pelvis + 2 x limbs = 1)
    mine = prior.copy()
    u = BONE_TYPES.index("ulna")
    mine.ratios[u] *= 1.02
    mine.variances[u] *= 0.5
    mine.n_updates[u] += 3
    out = merge_learnt(row, mine.to_dict(), prior.to_dict())["ratios"]
    total = out["pelvis"] + 2 * (out["ulna"] + out["humerus"] + out["femur"] + out["tibia"])
    assert total == pytest.approx(1.0, abs=1e-12)
    assert out["ulna"] > row["ratios"]["ulna"]


def test_a_session_that_only_forgot_keeps_the_rows_estimate():
    prior = BoneRatioState.initial()
    row = kalman(prior, [("spine", 0.19, 1e-6)])
    forgetful = prior.copy()
    forgetful.variances = forgetful.variances * 4.0  # the random walk grew its uncertainty, nothing measured
    out = BoneRatioState.from_dict(merge_learnt(row.to_dict(), forgetful.to_dict(), prior.to_dict()))
    assert np.all(np.isfinite(out.ratios)) and np.all(out.variances > 0)
    k = BONE_TYPES.index("spine")
    assert out.ratios[k] == pytest.approx(row.ratios[k], rel=1e-9)
