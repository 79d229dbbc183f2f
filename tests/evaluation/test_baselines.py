import numpy as np
import pytest
from scipy import signal

from physiopose.engine.filtering import design_lowpass
from physiopose.engine.skeleton import L_HIP, R_HIP, bone_lengths
from physiopose.evaluation import baselines


@pytest.fixture()
def world(short_recording):
    return short_recording.world.copy()


def test_blazepose_world_is_a_copy(world):
    out = baselines.blazepose_world(world)
    assert np.array_equal(out, world)
    out[0, 0, 0] += 1
    assert not np.array_equal(out, world)


def test_butterworth_equals_scipy_sosfilt_started_at_steady_state(world):
    fps = 30.0
    out = baselines.butterworth(world, fps)
    sos = design_lowpass(fps)
    flat = world.reshape(len(world), -1)
    zi = signal.sosfilt_zi(sos)[:, :, None] * flat[0][None, None, :]
    expected, _ = signal.sosfilt(sos, flat, axis=0, zi=zi)
    assert np.allclose(out.reshape(len(world), -1), expected, atol=1e-12)


def test_butterworth_restarts_after_a_gap(world):
    w = world.copy()
    w[20] = np.nan
    out = baselines.butterworth(w, 30.0)
    assert np.isnan(out[20]).all()
    assert np.allclose(out[21], w[21])  # steady-state start: the first sample passes through
    assert np.allclose(out[:20], baselines.butterworth(world[:20], 30.0))


def _scalar_one_euro(x, fps, min_cutoff, beta, d_cutoff):
    """Straightforward scalar 1€ filter with MediaPipe's raw-value derivative, for comparison."""

    def alpha(fc):
        tau = 1.0 / (2 * np.pi * fc)
        return 1.0 / (1.0 + tau * fps)

    y_prev = x_prev = None
    edx = 0.0
    out = []
    for v in x:
        if y_prev is None:
            y = v
        else:
            dx = (v - x_prev) * fps
            edx = edx + alpha(d_cutoff) * (dx - edx)
            y = y_prev + alpha(min_cutoff + beta * abs(edx)) * (v - y_prev)
        out.append(y)
        x_prev, y_prev = v, y
    return np.array(out)


def test_one_euro_matches_a_scalar_implementation(world):
    out = baselines.one_euro(world, 30.0)
    p = baselines.MEDIAPIPE_WORLD_ONE_EURO
    for lm, c in ((15, 0), (25, 1), (0, 2)):
        ref = _scalar_one_euro(world[:, lm, c], 30.0, p["min_cutoff"], p["beta"], p["d_cutoff"])
        assert np.allclose(out[:, lm, c], ref, atol=1e-12)
    assert np.allclose(out[0], world[0])


def test_one_euro_filtered_derivative_matches_the_authors_package(world):
    OneEuroFilter = pytest.importorskip("OneEuroFilter").OneEuroFilter
    out = baselines.one_euro(world, 30.0, 1.0, 0.5, 1.0, derivative="filtered")
    f = OneEuroFilter(30.0, mincutoff=1.0, beta=0.5, dcutoff=1.0)
    ref = np.array([f(v) for v in world[:, 15, 0]])
    assert np.allclose(out[:, 15, 0], ref, atol=1e-12)


def test_one_euro_smooths_noise():
    rng = np.random.default_rng(0)
    w = np.zeros((200, 33, 3)) + rng.normal(0, 0.01, (200, 33, 3))
    out = baselines.one_euro(w, 30.0, min_cutoff=0.5, beta=0.0)  # beta = 0: a plain exponential low-pass
    assert np.std(out[50:]) < 0.3 * np.std(w[50:])
    a = 1.0 / (1.0 + 30.0 / (2 * np.pi * 0.5))
    assert np.allclose(out[1], w[0] + a * (w[1] - w[0]))
    # with MediaPipe's speed coefficient a fast step passes through quickly
    step = np.zeros((60, 33, 3))
    step[30:] = 0.3
    fast = baselines.one_euro(step, 30.0)
    assert fast[33, 0, 0] > 0.25


def test_bone_length_only_gives_constant_bones_and_keeps_directions(world):
    out = baselines.bone_length_only(world)
    lengths = bone_lengths(out)
    for name in (
        "left_ulna",
        "right_ulna",
        "left_humerus",
        "right_humerus",
        "left_femur",
        "right_femur",
        "left_tibia",
        "right_tibia",
        "pelvis",
    ):
        assert np.ptp(lengths[name]) < 1e-9, name
    # shared left/right lengths
    assert lengths["left_femur"][0] == pytest.approx(lengths["right_femur"][0])
    # same hip mid-point, same bone directions
    assert np.allclose(out[:, L_HIP] + out[:, R_HIP], world[:, L_HIP] + world[:, R_HIP])
    for a, b, _ in baselines.LIMB_CHAINS:
        d_in = world[:, b] - world[:, a]
        d_out = out[:, b] - out[:, a]
        cos = np.sum(d_in * d_out, -1) / np.linalg.norm(d_in, axis=-1) / np.linalg.norm(d_out, axis=-1)
        assert np.allclose(cos, 1.0)
    # shoulders untouched; a hand landmark keeps its offset from the wrist
    assert np.allclose(out[:, 11:13], world[:, 11:13])
    assert np.allclose(out[:, 19] - out[:, 15], world[:, 19] - world[:, 15])


def test_bone_length_only_uses_the_median_lengths(world):
    lengths = baselines.sequence_bone_lengths(world, symmetric=False)
    out = baselines.bone_length_only(world, symmetric=False)
    expected = np.median(np.linalg.norm(world[:, 27] - world[:, 25], axis=-1))
    assert lengths[(25, 27)] == pytest.approx(expected)
    assert np.linalg.norm(out[5, 27] - out[5, 25]) == pytest.approx(expected)


def test_nan_frames_stay_nan(world):
    w = world.copy()
    w[3] = np.nan
    for out in (baselines.one_euro(w, 30.0), baselines.bone_length_only(w), baselines.butterworth(w, 30.0)):
        assert np.isnan(out[3]).all()
        assert np.isfinite(out[4]).all()
