"""physiopose.engine.posture_prior.model: the shipped file, its runtime against PyTorch's outputs, round trips, bad
files."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine.posture_prior.model import FORMAT, load_prior


def test_shipped_prior_runs_as_pytorch_did_at_training_time():
    prior = load_prior("default")
    assert prior.test_x is not None and prior.test_mu is not None and prior.test_sigma is not None
    mu, sigma = prior.predict_features(prior.test_x)
    np.testing.assert_allclose(mu, prior.test_mu, atol=1e-5)
    np.testing.assert_allclose(sigma, prior.test_sigma, rtol=1e-5, atol=1e-6)


def test_shipped_prior_states_its_licence_and_data():
    meta = load_prior().meta
    assert "research use only" in meta["licence"]
    assert meta["training_data"] and all(d["sha256"] for d in meta["training_data"])
    tc = [d["name"] for d in meta["training_data"] if d["name"].startswith("TotalCapture/")]
    assert {name.split("/")[1] for name in tc} == {"S3", "S4", "S5"}  # only the training subjects, by name
    others = {d["name"].split("/")[0] for d in meta["training_data"] if not d["name"].startswith("TotalCapture/")}
    assert others == {"CMU"} and "CMU Graphics Lab" in meta["licence"]  # the arms' donors, named in the licence


def test_round_trip(tmp_path, tiny_prior):
    path = tiny_prior.save(tmp_path / "p.npz")
    back = load_prior(path)
    x = np.random.default_rng(1).normal(size=(5, tiny_prior.n_features))
    for a, b in zip(tiny_prior.predict_features(x), back.predict_features(x), strict=True):
        np.testing.assert_array_equal(a, b)
    assert back.meta == tiny_prior.meta and back.taps_s == tiny_prior.taps_s


def _write(path, **arrays):
    with path.open("wb") as fh:
        np.savez(fh, **arrays)
    return path


def _valid_arrays(prior):
    d = {"format": np.array(FORMAT), "meta": np.array("{}"), "taps_s": np.asarray(prior.taps_s),
         "mean": prior.mean, "std": prior.std}  # fmt: skip
    for i, (w, b) in enumerate(zip(prior.weights, prior.biases, strict=True)):
        d[f"w{i}"], d[f"b{i}"] = w, b
    return d


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.pop("format"), "not a posture-prior file"),
        (lambda d: d.pop("mean"), "'mean' is missing"),
        (lambda d: d.update(w0=d["w0"][:-1]), "layer 0 has shape"),
        (lambda d: d.update(w1=d["w1"].astype(np.float64)), "must be float32"),
        (lambda d: d.update(b1=np.full_like(d["b1"], np.nan)), "non-finite"),
        (lambda d: d.update(w1=d["w1"][:, :20], b1=d["b1"][:20]), "gives 20 outputs, expected 26"),
        (lambda d: d.update(std=np.zeros_like(d["std"])), "std > 0"),
        (lambda d: d.update(taps_s=np.array([0.1, 0.2])), "taps_s must start at 0"),
        (lambda d: d.update(meta=np.array("{not json")), "not JSON"),
    ],
    ids=["format", "missing", "shape", "dtype", "nan", "outputs", "std", "taps", "meta"],
)
def test_bad_prior_file_is_refused_with_its_reason(tmp_path, tiny_prior, change, message):
    d = _valid_arrays(tiny_prior)
    change(d)
    with pytest.raises(ValueError, match=message):
        load_prior(_write(tmp_path / "bad.npz", **d))


def test_a_file_that_is_not_an_npz_is_refused(tmp_path):
    p = tmp_path / "prior.npz"
    p.write_text("hello")
    with pytest.raises(ValueError, match="not a posture-prior file"):
        load_prior(p)


def test_a_missing_file_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such posture-prior file"):
        load_prior(tmp_path / "nope.npz")
