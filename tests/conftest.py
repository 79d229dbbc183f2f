"""Shared fixtures: a synthetic person with known bones, and one frame's cost problem."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine import pipeline
from physiopose.engine.posture_prior.features import TAPS_S, n_features
from physiopose.engine.posture_prior.model import PosturePrior
from physiopose.engine.skeleton import JOINTS
from physiopose.synthetic import SyntheticRecording, synthetic_recording


@pytest.fixture(scope="session")
def recording() -> SyntheticRecording:
    """Ten seconds of a synthetic physio routine at 30 frames/s with BlazePose-like noise."""
    return synthetic_recording(n_frames=300, fps=30.0, seed=3)


@pytest.fixture(scope="session")
def short_recording() -> SyntheticRecording:
    return synthetic_recording(n_frames=60, fps=30.0, seed=4)


@pytest.fixture()
def frame_problem(short_recording):
    """The cost problem the pipeline builds for the 10th frame, and the previous frame's solution."""
    rec = short_recording
    refiner = pipeline.Refiner(rec.camera, rec.fps)
    for t in range(9):
        refiner.step(rec.normalized[t], rec.world[t], rec.visibility[t])
    return refiner.setup(rec.normalized[9], rec.world[9], rec.visibility[9])


# --- the posture prior's tests (tests/engine/posture_prior, tests/prior) ---------------------------------------


@pytest.fixture()
def tiny_prior() -> PosturePrior:
    """A random 2-layer network with the right input and output sizes (not trained)."""
    rng = np.random.default_rng(7)
    nf = n_features(len(TAPS_S))
    w = (rng.normal(0, 0.1, (nf, 8)).astype(np.float32), rng.normal(0, 0.1, (8, 26)).astype(np.float32))
    b = (np.zeros(8, np.float32), np.zeros(26, np.float32))
    return PosturePrior(w, b, np.zeros(nf), np.ones(nf), TAPS_S, {"licence": "test"})


@pytest.fixture(scope="session")
def synthetic_mocap(recording) -> np.ndarray:
    """The synthetic person's true joint centres (T, 12, 3) in a lab frame with +Y up (camera y down → lab −y)."""
    cam = recording.true_camera[:, JOINTS]
    return np.stack([cam[..., 0], -cam[..., 1], -cam[..., 2]], axis=-1) + np.array([0.0, 1.0, 0.0])
