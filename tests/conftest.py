"""Shared fixtures: a synthetic person with known bones, and one frame's cost problem."""

from __future__ import annotations

import pytest

from physiopose import pipeline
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
