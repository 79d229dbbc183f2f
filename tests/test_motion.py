"""Range of motion, repetitions and left/right asymmetry (physiopose.motion) against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose import motion

FPS = 30.0


@pytest.fixture()
def time_s() -> np.ndarray:
    return np.arange(300) / FPS  # 10 s


@pytest.fixture()
def squats(time_s) -> np.ndarray:
    """Knee flexion of 5 squats in 10 s: 10° standing, 100° at the bottom, a cosine cycle of 2 s."""
    return 55.0 - 45.0 * np.cos(2 * np.pi * time_s / 2.0)


def test_range_of_motion_of_known_values():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    v = np.array([20.0, np.nan, 5.0, 65.0, 30.0])
    r = motion.range_of_motion(t, v)
    assert r is not None
    assert (r.min_deg, r.max_deg, r.range_deg) == (5.0, 65.0, 60.0)
    assert (r.min_frame, r.max_frame) == (2, 3)
    assert (r.min_time_s, r.max_time_s) == (0.2, 0.3)
    assert r.mean_deg == pytest.approx(30.0) and r.frames == 4


def test_range_of_motion_first_of_equal_extremes():
    r = motion.range_of_motion(np.arange(4.0), np.array([1.0, 9.0, 1.0, 9.0]))
    assert (r.min_frame, r.max_frame) == (0, 1)


def test_range_of_motion_without_values_is_none():
    assert motion.range_of_motion(np.arange(3.0), np.full(3, np.nan)) is None


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="1-D arrays of one length"):
        motion.range_of_motion(np.arange(3.0), np.zeros(4))


def test_repetitions_of_a_cosine_cycle(time_s, squats):
    reps = motion.repetitions(time_s, squats)
    # peaks (100°) at t = 1, 3, 5, 7, 9 s: frames 30, 90, 150, 210, 270
    assert reps.count == 5
    assert reps.peak_frames == [30, 90, 150, 210, 270]
    assert reps.peak_times_s == pytest.approx([1.0, 3.0, 5.0, 7.0, 9.0])
    assert reps.mean_peak_deg == pytest.approx(100.0)
    assert reps.sd_peak_deg == pytest.approx(0.0, abs=1e-9)
    assert reps.mean_period_s == pytest.approx(2.0)
    # the last peak's right-hand trough is the recording's end, frame 299
    assert reps.prominence_deg == pytest.approx([90.0] * 4 + [100.0 - squats[-1]])
    assert reps.trough_deg == pytest.approx([10.0] * 5)
    assert reps.threshold_deg == pytest.approx(45.0)  # half the 90° range


def test_repetition_peaks_mean_and_sample_sd(time_s, squats):
    depth = np.repeat([0.0, 10.0, 20.0, 10.0, 0.0], 60)  # the 2nd and 4th squats 10° deeper, the 3rd 20°
    reps = motion.repetitions(time_s, squats + depth)
    assert reps.peak_deg == pytest.approx([100.0, 110.0, 120.0, 110.0, 100.0])
    assert reps.mean_peak_deg == pytest.approx(108.0)
    assert reps.sd_peak_deg == pytest.approx(np.std([100, 110, 120, 110, 100], ddof=1))


def test_noise_on_a_still_joint_is_no_repetition(time_s):
    still = 20.0 + np.random.default_rng(0).normal(0, 2.0, time_s.size)
    assert motion.repetitions(time_s, still).count == 0


def test_small_wobble_on_a_large_movement_is_not_counted(time_s, squats):
    wobble = 6.0 * np.sin(2 * np.pi * time_s * 7.0)  # 7 Hz, 12° peak to peak
    assert motion.repetitions(time_s, squats + wobble).count == 5


def test_no_peak_across_a_gap(time_s, squats):
    v = squats.copy()
    v[80:100] = np.nan  # the person leaves during the 2nd squat's peak (frame 90)
    reps = motion.repetitions(time_s, v)
    assert 90 not in reps.peak_frames and reps.count == 4


def test_single_peak_has_no_sd_nor_period(time_s):
    v = 10.0 + 80.0 * np.exp(-((time_s - 5.0) ** 2) / 0.5)
    reps = motion.repetitions(time_s, v)
    assert reps.count == 1 and reps.peak_frames == [150]
    assert reps.sd_peak_deg is None and reps.mean_period_s is None


def test_bad_repetition_parameters_are_refused(time_s, squats):
    with pytest.raises(ValueError, match="prominence_fraction"):
        motion.repetitions(time_s, squats, prominence_fraction=2.0)


def test_asymmetry_hand_computed():
    t = np.arange(3.0)
    left = motion.range_of_motion(t, np.array([10.0, 100.0, 10.0]))
    right = motion.range_of_motion(t, np.array([20.0, 95.0, 20.0]))
    a = motion.asymmetry(left, right)
    assert a["range_diff_deg"] == pytest.approx(90.0 - 75.0)
    assert a["max_diff_deg"] == pytest.approx(5.0)
    assert a["symmetry_index_pct"] == pytest.approx(100 * 15 / 90)


def test_asymmetry_without_a_side_is_none():
    left = motion.range_of_motion(np.arange(2.0), np.array([1.0, 2.0]))
    assert motion.asymmetry(left, None) == {"range_diff_deg": None, "max_diff_deg": None, "symmetry_index_pct": None}


def test_motion_summary_pairs_sides(time_s, squats):
    s = motion.motion_summary(time_s, {"left_knee_flexion": squats, "right_knee_flexion": squats * 0.5})
    assert set(s["asymmetry"]) == {"knee_flexion"}
    assert s["range_of_motion"]["left_knee_flexion"]["range_deg"] == pytest.approx(90.0)
    assert s["asymmetry"]["knee_flexion"]["symmetry_index_pct"] == pytest.approx(50.0)
    assert s["repetitions"]["right_knee_flexion"]["count"] == 5
