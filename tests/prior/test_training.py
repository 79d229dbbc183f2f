"""physiopose.prior.training and ``physiopose prior train`` on a tiny synthetic mocap set (needs PyTorch: skipped
where it is not installed; the runtime never needs it)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from physiopose.engine.posture_prior.model import load_prior
from physiopose.prior.synthesis import ErrorModel

torch = pytest.importorskip("torch")


def test_trained_prior_runs_in_numpy_as_in_pytorch(tmp_path, synthetic_mocap):
    from physiopose.prior.training import TrainingOptions, train

    opts = TrainingOptions(hidden=(16, 16), rounds=1, samples_per_round=4096, epochs_per_round=1, batch=256, seed=3)
    prior = train([synthetic_mocap], [30.0], ErrorModel.none(), opts, {"licence": "test"}, log=lambda _: None)
    back = load_prior(prior.save(tmp_path / "p.npz"))
    mu, sigma = back.predict_features(back.test_x)
    np.testing.assert_allclose(mu, back.test_mu, atol=1e-5)
    np.testing.assert_allclose(sigma, back.test_sigma, rtol=1e-5, atol=1e-6)
    assert back.meta["seed"] == 3 and back.meta["hidden"] == [16, 16]


def test_dropout_is_for_training_only(synthetic_mocap):
    """With dropout the exported layers are the trained ones (no dropout layer, no rescaling) and run in NumPy as
    PyTorch's evaluation mode does."""
    from physiopose.prior.training import TrainingOptions, train

    opts = TrainingOptions(hidden=(16, 16), rounds=1, samples_per_round=4096, epochs_per_round=1, batch=256)
    opts = replace(opts, dropout=0.3)
    prior = train([synthetic_mocap], [30.0], ErrorModel.none(), opts, {"licence": "test"}, log=lambda _: None)
    assert [w.shape for w in prior.weights] == [(prior.n_features, 16), (16, 16), (16, 26)]
    mu, sigma = prior.predict_features(prior.test_x)
    np.testing.assert_allclose(mu, prior.test_mu, atol=1e-5)
    np.testing.assert_allclose(sigma, prior.test_sigma, rtol=1e-5, atol=1e-6)
    assert prior.meta["dropout"] == 0.3


def test_prior_train_command_on_a_trc_file(tmp_path, synthetic_mocap):
    from typer.testing import CliRunner

    from physiopose.cli import app
    from physiopose.io import write_trc

    names = ["LSh", "RSh", "LEl", "REl", "LWr", "RWr", "LHip", "RHip", "LKn", "RKn", "LAn", "RAn"]
    trc = tmp_path / "trial.trc"
    write_trc(trc, np.arange(len(synthetic_mocap)) / 30.0, synthetic_mocap, names, convert_axes=False)
    blaze = ["left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
             "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle"]  # fmt: skip
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps(dict(zip(blaze, names, strict=True))))
    em = tmp_path / "em.json"
    em.write_text(json.dumps(ErrorModel.none().to_dict()))
    out = tmp_path / "prior.npz"
    args = ["prior", "train", str(trc), "--mapping", str(mapping), "--error-model", str(em), "-o", str(out),
            "--hidden", "8", "--rounds", "1", "--samples-per-round", "2048"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert load_prior(out).meta["training_data"][0]["frames"] == len(synthetic_mocap)
    r = CliRunner().invoke(app, args)
    assert r.exit_code != 0 and "--overwrite" in r.output
