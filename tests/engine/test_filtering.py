import numpy as np
import pytest
from scipy import signal

from physiopose.engine.filtering import StreamingLowpass, design_lowpass


@pytest.mark.parametrize("fps", [30.0, 60.0])
def test_design_matches_scipy_butterworth(fps):
    sos = design_lowpass(fps)
    assert np.allclose(sos, signal.butter(4, 10.0, fs=fps, output="sos"))
    w, h = signal.sosfreqz(sos, worN=[10.0], fs=fps)
    assert abs(h[0]) == pytest.approx(1 / np.sqrt(2), rel=1e-6)  # -3 dB at the cutoff


def test_streaming_equals_sosfilt_with_steady_state_start():
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(size=(120, 3)), axis=0) + 5.0
    f = StreamingLowpass(30.0, 3)
    y = np.array([f.step(row) for row in x])
    sos = design_lowpass(30.0)
    zi = signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    expected, _ = signal.sosfilt(sos, x, axis=0, zi=zi)
    assert np.allclose(y, expected)
    assert np.allclose(y[0], x[0])  # no transient from a zero state


def test_reset_restarts_cleanly_after_a_gap():
    f = StreamingLowpass(60.0, 1)
    for _ in range(50):
        f.step(np.array([0.0]))
    f.reset()
    assert f.step(np.array([3.0]))[0] == pytest.approx(3.0)
    assert f.step(np.array([3.0]))[0] == pytest.approx(3.0)


@pytest.mark.parametrize("fps", [20.0, 12.0, 0.0, -5.0, float("nan")])
def test_too_low_or_invalid_fps_is_rejected(fps):
    with pytest.raises(ValueError, match="fps"):
        design_lowpass(fps)
