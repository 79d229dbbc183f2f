"""Fixtures of the posture prior's tests: a tiny random network in a valid file, and mocap from the synthetic
person (lab frame, +Y up)."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.prior.features import TAPS_S, n_features
from physiopose.prior.model import PosturePrior
from physiopose.skeleton import JOINTS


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
