"""physiopose.client's own methods against a real service (the uvicorn subprocess of tests/service/conftest.py)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from physiopose import io as pio
from physiopose.client import Client, InvalidInput, _encode_recording
from physiopose.engine.bones import BoneRatioState
from physiopose.synthetic import synthetic_recording


@pytest.fixture(scope="module")
def server(shared_server):
    """The module's server (tests/service/conftest.py) and tenant A's key."""
    shared_server.key = shared_server.keys["A"]
    return shared_server


@pytest.fixture(scope="module")
def rec():
    return synthetic_recording(n_frames=40, fps=30.0, seed=5)


def test_in_flight_counts_frames_sent_and_not_yet_answered(server, rec):
    with Client(server.url, server.key) as c, c.open_stream(rec.fps, rec.camera, store=False) as s:
        assert s.in_flight == 0
        seqs = [s.send(rec.normalized[i], rec.world[i], rec.visibility[i]) for i in range(3)]
        assert seqs == [0, 1, 2] and s.in_flight == 3
        first = s.recv()
        assert first.seq == 0 and s.in_flight == 2
        assert [s.recv().seq for _ in range(2)] == [1, 2] and s.in_flight == 0


def test_get_bone_ratios_returns_what_was_stored(server):
    state = BoneRatioState.initial()
    state.ratios[0] = 0.09
    state.n_updates[:] = 7
    with Client(server.url, server.key) as c:
        assert c.get_bone_ratios("nobody") is None
        c.put_participant("p-ratios", state)
        got = c.get_bone_ratios("p-ratios")
        assert isinstance(got, BoneRatioState)
        np.testing.assert_allclose(got.ratios, state.ratios, rtol=0, atol=0)
        np.testing.assert_array_equal(got.n_updates, state.n_updates)
        assert c.delete_participant("p-ratios") and c.get_bone_ratios("p-ratios") is None


def test_refine_file_equals_refine_sequence(server, rec, tmp_path):
    seq = pio.LandmarkSequence(rec.time_s, rec.normalized, rec.world, rec.visibility, fps=rec.fps)
    path = pio.write_landmarks_json(tmp_path / "rec.json", seq)
    with Client(server.url, server.key) as c:
        from_file = c.refine_file(path, fps=rec.fps, camera=rec.camera, store=False)
        from_arrays = c.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera, store=False)
        with pytest.raises(ValueError, match="not a landmark file"):
            c.refine_file(tmp_path / "rec.txt")
        with pytest.raises(InvalidInput, match="HTTP 422"):
            c.refine_file(path, fps=-1.0)
    np.testing.assert_allclose(from_file.world, from_arrays.world, rtol=0, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(from_file.ratio_history, from_arrays.ratio_history, rtol=0, atol=1e-12)
    assert from_file.camera == rec.camera and from_file.fps == rec.fps


def test_json_upload_without_pyarrow_is_the_landmark_json(rec, monkeypatch):
    """Without pyarrow the client uploads landmark JSON: the bytes io.encode_landmarks_json makes, read back as sent."""
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # `import pyarrow` raises ImportError
    name, payload, ctype = _encode_recording(rec.time_s, rec.normalized, rec.world, rec.visibility)
    assert (name, ctype) == ("recording.json", "application/json")
    seq = pio.LandmarkSequence(rec.time_s, rec.normalized, rec.world, rec.visibility)
    assert payload == pio.encode_landmarks_json(seq).encode("utf-8")
