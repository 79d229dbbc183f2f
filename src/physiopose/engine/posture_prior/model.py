"""The posture prior as shipped: a small network's weights in an ``.npz`` file, loaded and run without PyTorch.

File format (``np.savez``; every array named, nothing pickled)::

    format            ()        the string "physiopose-posture-prior/1"
    meta              ()        JSON: training data and its licence, command line, seed, data hashes,
                                 validation figures, the error model (``physiopose prior info FILE`` prints it)
    taps_s            (K,)      delays of the input taps, seconds
    (:data:`physiopose.engine.posture_prior.features.TAPS_S`) mean, std         (F,)      input standardisation
    w0, b0, … w{L-1}, b{L-1}    affine layers, ``(in, out)`` float32 and ``(out,)`` float32
    test_x            (N, F)    fixed inputs …
    test_mu, test_sigma (N, 13) … and PyTorch's outputs for them at training time (the runtime is checked
                                 against these, ``tests/prior``)

:func:`load_prior` checks every array (names, shapes, dtypes, finiteness) and raises ``ValueError`` naming the
problem; :data:`DEFAULT_PRIOR` is the file shipped in ``physiopose/data/prior/``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.skeleton import N_LIMBS

from .features import mlp_forward, n_features, read_prior

FORMAT = "physiopose-posture-prior/1"
DEFAULT_PRIOR = "default"
"""Name of the shipped prior (``--prior default``)."""


@dataclass(frozen=True, eq=False)
class PosturePrior:
    """A loaded prior: weights (float32), standardisation, taps and metadata."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    mean: np.ndarray
    std: np.ndarray
    taps_s: tuple[float, ...]
    meta: dict = field(default_factory=dict)
    test_x: np.ndarray | None = None
    test_mu: np.ndarray | None = None
    test_sigma: np.ndarray | None = None
    source: str = ""

    @property
    def n_features(self) -> int:
        return int(self.mean.shape[0])

    def predict_features(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, F)`` features → (μ, σ) ``(N, 13)`` each
        (:func:`physiopose.engine.posture_prior.features.mlp_forward`)."""
        x = np.ascontiguousarray(np.asarray(features, dtype=np.float64))
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"features must be (N, {self.n_features}), got {x.shape}")
        return mlp_forward(x, self.weights, self.biases, self.mean, self.std)

    def predict(self, taps: np.ndarray, mirror: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(N, K, 12, 2)`` focal-plane joints (tap 0 current) → (μ, σ) ``(N, 13)``; with ``mirror``, the taps and
        their mirror image combined as the engine does with ``RefinementConfig.prior_mirror`` (both through
        :func:`physiopose.engine.posture_prior.features.read_prior`)."""
        taps = np.ascontiguousarray(np.asarray(taps, dtype=np.float64))
        if taps.ndim != 4 or taps.shape[1:] != (len(self.taps_s), 12, 2):
            raise ValueError(f"taps must be (N, {len(self.taps_s)}, 12, 2), got {taps.shape}")
        return read_prior(taps, self.weights, self.biases, self.mean, self.std, mirror)

    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` (module docstring); returns the path."""
        p = Path(path)
        arrays: dict[str, Any] = {
            "format": np.array(FORMAT),
            "meta": np.array(json.dumps(self.meta, sort_keys=True)),
            "taps_s": np.asarray(self.taps_s, dtype=np.float64),
            "mean": self.mean,
            "std": self.std,
        }
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        for name in ("test_x", "test_mu", "test_sigma"):
            v = getattr(self, name)
            if v is not None:
                arrays[name] = v
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("wb") as fh:
            np.savez_compressed(fh, **arrays)
        return p


def _default_path() -> Path:
    return Path(str(resources.files("physiopose") / "data" / "prior" / "default.npz"))


def load_prior(path: str | Path | None = None) -> PosturePrior:
    """Load and check a prior file (None or ``"default"``: the shipped one).

    Raises:
        ValueError: not a prior file, or an array is missing, misshapen, of the wrong type or not finite.
        FileNotFoundError: no such file.
    """
    p = _default_path() if path is None or str(path) == DEFAULT_PRIOR else Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such posture-prior file")
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError …
        raise ValueError(f"{p}: not a posture-prior file (an .npz written by `physiopose prior train`): {exc}") from exc
    where = f"{p}: "
    if "format" not in data or str(data["format"]) != FORMAT:
        raise ValueError(where + f"not a posture-prior file (its 'format' entry is not {FORMAT!r})")
    for key in ("meta", "taps_s", "mean", "std", "w0", "b0"):
        if key not in data:
            raise ValueError(where + f"the entry {key!r} is missing")
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError as exc:
        raise ValueError(where + f"its 'meta' entry is not JSON ({exc})") from exc
    taps = np.asarray(data["taps_s"], dtype=float)
    if taps.ndim != 1 or len(taps) < 1 or taps[0] != 0.0 or np.any(np.diff(taps) <= 0) or taps[-1] > 5.0:
        raise ValueError(where + "taps_s must start at 0 and increase (seconds, at most 5)")
    nf = n_features(len(taps))
    weights, biases = [], []
    i, prev = 0, nf
    while f"w{i}" in data:
        w, b = data[f"w{i}"], data.get(f"b{i}")
        if b is None:
            raise ValueError(where + f"layer {i} has weights but no biases")
        if w.dtype != np.float32 or b.dtype != np.float32:
            raise ValueError(where + f"layer {i} must be float32 (got {w.dtype}, {b.dtype})")
        if w.ndim != 2 or w.shape[0] != prev or b.shape != (w.shape[1],):
            raise ValueError(where + f"layer {i} has shape {w.shape} / {b.shape}, expected ({prev}, n) / (n,)")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise ValueError(where + f"layer {i} holds non-finite values")
        weights.append(np.ascontiguousarray(w))
        biases.append(np.ascontiguousarray(b))
        prev = w.shape[1]
        i += 1
    if prev != 2 * N_LIMBS:
        raise ValueError(where + f"the last layer gives {prev} outputs, expected {2 * N_LIMBS} (μ and log σ² per limb)")
    mean, std = np.asarray(data["mean"], dtype=np.float64), np.asarray(data["std"], dtype=np.float64)
    if mean.shape != (nf,) or std.shape != (nf,) or not np.all(std > 0) or not np.isfinite(mean).all():
        raise ValueError(where + f"mean/std must be ({nf},) finite with std > 0")
    return PosturePrior(
        tuple(weights),
        tuple(biases),
        np.ascontiguousarray(mean),
        np.ascontiguousarray(std),
        tuple(float(t) for t in taps),
        meta,
        data.get("test_x"),
        data.get("test_mu"),
        data.get("test_sigma"),
        str(p),
    )
