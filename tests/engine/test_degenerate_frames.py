"""Degenerate frames (no extent, coinciding landmarks, absurd magnitudes) are rejected with a ValueError that names
the problem, by ``refine_sequence`` and ``Refiner.step`` alike, and a rejected frame leaves a stream untouched.

Before the check they reached the compiled solver and raised ZeroDivisionError (a service answered 500 / 1011).
"""

from __future__ import annotations

import numpy as np
import pytest

import physiopose as pp


def _zero_bone(n, w, v):
    n, w = n.copy(), w.copy()
    n[15], w[15] = n[13], w[13]  # left wrist on the left elbow, in the image and in the world
    return n, w, v


CASES = {
    "all zero": lambda n, w, v: (np.zeros_like(n), np.zeros_like(w), v),
    "all equal": lambda n, w, v: (np.full_like(n, 0.5), np.full_like(w, 0.1), v),
    "1e-300": lambda n, w, v: (np.full_like(n, 1e-300), np.full_like(w, 1e-300), v),
    "zero-length bone": _zero_bone,
    "world all zero": lambda n, w, v: (n, np.zeros_like(w), v),
    "1e300": lambda n, w, v: (np.full_like(n, 1e300), np.full_like(w, 1e300), v),
}
MESSAGE = {"1e300": "not BlazePose output"}


@pytest.mark.parametrize("name", CASES)
def test_refiner_step_rejects_a_degenerate_first_frame_and_goes_on(short_recording, name):
    rec = short_recording
    n, w, v = CASES[name](rec.normalized[0], rec.world[0], rec.visibility[0])
    for camera in (rec.camera, None):
        refiner = pp.Refiner(camera, rec.fps)
        with pytest.raises(ValueError, match=MESSAGE.get(name, "degenerate skeleton")):
            refiner.step(n, w, v)
        # nothing was learnt from the rejected frame: the stream goes on exactly as a fresh one
        got = refiner.step(rec.normalized[0], rec.world[0], rec.visibility[0])
        fresh = pp.Refiner(camera, rec.fps).step(rec.normalized[0], rec.world[0], rec.visibility[0])
        np.testing.assert_array_equal(got.world, fresh.world)
        assert np.isfinite(got.world).all()


@pytest.mark.parametrize("name", CASES)
@pytest.mark.parametrize("where", [0, 7])
def test_refine_sequence_rejects_a_degenerate_frame(short_recording, name, where):
    rec = short_recording
    n, w, v = rec.normalized.copy(), rec.world.copy(), rec.visibility.copy()
    n[where], w[where], v[where] = CASES[name](n[where], w[where], v[where])
    for camera in (rec.camera, None):
        with pytest.raises(ValueError, match=rf"frame\(s\) \[{where}\].*" + MESSAGE.get(name, "degenerate skeleton")):
            pp.refine_sequence(n, w, v, rec.fps, camera)


def test_a_degenerate_limb_is_named(short_recording):
    rec = short_recording
    n, w, v = _zero_bone(rec.normalized[0], rec.world[0], rec.visibility[0])
    with pytest.raises(ValueError, match="left_forearm"):
        pp.Refiner(rec.camera, rec.fps).step(n, w, v)


def test_real_recordings_are_not_rejected(short_recording):
    """The bounds are far from real data: a recording scaled to 1 cm people or moved 100 m away still refines."""
    rec = short_recording
    res = pp.refine_sequence(rec.normalized, rec.world * 0.01, rec.visibility, rec.fps, rec.camera)
    assert np.isfinite(res.world).all()
    res = pp.refine_sequence(rec.normalized, rec.world + 100.0, rec.visibility, rec.fps, rec.camera)
    assert np.isfinite(res.world).all()
