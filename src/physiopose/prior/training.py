"""Training the posture prior (PyTorch; only here: the runtime reads the exported ``.npz`` with NumPy/numba).

``pip install torch`` (the CPU build is enough) is needed for this module alone. :func:`train` draws fresh
synthetic samples (:func:`physiopose.prior.synthesis.synthesize`) for every round, fits an MLP with the Gaussian
negative log-likelihood ``½·(log σ² + (w_z − μ)²/σ²)`` per limb, and returns a
:class:`physiopose.engine.posture_prior.model.PosturePrior` whose file also stores fixed test inputs with PyTorch's
outputs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from physiopose.engine.posture_prior.features import LOGVAR_MAX, LOGVAR_MIN, TAPS_S, n_features
from physiopose.engine.posture_prior.model import PosturePrior
from physiopose.engine.skeleton import N_LIMBS

from .synthesis import ErrorModel, synthesize


@dataclass(frozen=True)
class TrainingOptions:
    hidden: tuple[int, ...] = (256, 256, 256)
    rounds: int = 10
    samples_per_round: int = 200_000
    epochs_per_round: int = 2
    batch: int = 1024
    lr: float = 1e-3
    weight_decay: float = 1e-5
    seed: int = 0
    taps_s: tuple[float, ...] = TAPS_S
    threads: int = 2
    augment: bool = False
    """Mirrored and rescaled bodies (:func:`physiopose.prior.synthesis.augment_bodies`); off for the shipped prior
    (on S1 it cost 0.15° on the tuning takes and 0.08° on the held-out ones: docs/PRIOR.md)."""
    augment_scale_std: float = 0.06
    """With ``augment``: the segments' rescaling (0: mirrored bodies with their own proportions)."""
    dropout: float = 0.0
    """Dropout after each hidden layer while training (none at inference, where the layers are used as trained)."""
    mix_arms: float = 0.0
    """Share of samples given another frame's arms (:func:`physiopose.prior.synthesis.recombine_arms`)."""
    split_arms: float = 0.0
    """Of those, the share whose right arm comes from a second frame (:func:`physiopose.prior.synthesis.synthesize`)."""
    flex_elbows: float = 0.0
    """Share of elbows bent or straightened about their hinge axis (:func:`physiopose.prior.synthesis.flex_hinges`)."""
    flex_std_deg: float = 30.0
    """With ``flex_elbows`` or ``flex_knees``: the standard deviation of the change of flexion (degrees)."""
    flex_knees: float = 0.0
    """Share of knees bent or straightened likewise."""


def _import_torch():
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError(
            "training a posture prior needs PyTorch (pip install torch; the CPU build is enough); running one does not"
        ) from exc
    return torch


def train(
    sequences: Sequence[np.ndarray],
    fps: Sequence[float],
    error_model: ErrorModel,
    options: TrainingOptions = TrainingOptions(),
    meta: dict | None = None,
    log: Callable[[str], object] = print,
    arm_donors: tuple[Sequence[np.ndarray], Sequence[float]] | None = None,
) -> PosturePrior:
    """Train a prior on motion capture ``sequences`` (each ``(T, 12, 3)`` lab-frame joint centres, +Y up, metres).

    ``arm_donors`` (sequences, frame rates): where the recombined arms (``options.mix_arms``) come from, if not from
    ``sequences`` (:func:`physiopose.prior.synthesis.synthesize`).

    Deterministic for a given seed, data and thread count (PyTorch's CPU kernels, one process).
    """
    torch = _import_torch()
    if not sequences:
        raise ValueError("no motion-capture sequence to train on")
    torch.manual_seed(options.seed)
    torch.set_num_threads(options.threads)
    rng = np.random.default_rng(options.seed)
    nf = n_features(len(options.taps_s))
    # standardisation from a first draw
    donors = None if arm_donors is None else (list(arm_donors[0]), list(arm_donors[1]))
    x0, _ = synthesize(
        rng, list(sequences), list(fps), 50_000, error_model, options.taps_s, options.augment, options.mix_arms, donors,
        options.augment_scale_std, options.split_arms, options.flex_elbows, options.flex_std_deg,
        options.flex_knees,
    )  # fmt: skip
    mean = x0.mean(axis=0)
    std = np.maximum(x0.std(axis=0), 1e-3)
    layers: list = []
    prev = nf
    for h in options.hidden:
        layers += [torch.nn.Linear(prev, h), torch.nn.ReLU()]
        if options.dropout > 0:
            layers.append(torch.nn.Dropout(options.dropout))
        prev = h
    layers.append(torch.nn.Linear(prev, 2 * N_LIMBS))
    net = torch.nn.Sequential(*layers).float()
    opt = torch.optim.AdamW(net.parameters(), lr=options.lr, weight_decay=options.weight_decay)
    total_steps = options.rounds * options.epochs_per_round * (options.samples_per_round // options.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=options.lr, total_steps=total_steps, pct_start=0.1)
    mean_t = torch.tensor(mean, dtype=torch.float64)
    std_t = torch.tensor(std, dtype=torch.float64)

    def heads(z):
        mu = torch.tanh(z[:, :N_LIMBS])
        logvar = torch.clamp(z[:, N_LIMBS:], LOGVAR_MIN, LOGVAR_MAX)
        return mu, logvar

    t_start = time.perf_counter()
    step = 0
    for r in range(options.rounds):
        x, y = synthesize(
            rng,
            list(sequences),
            list(fps),
            options.samples_per_round,
            error_model,
            options.taps_s,
            options.augment,
            options.mix_arms,
            donors,
            options.augment_scale_std,
            options.split_arms,
            options.flex_elbows,
            options.flex_std_deg,
            options.flex_knees,
        )
        xt = ((torch.tensor(x, dtype=torch.float64) - mean_t) / std_t).float()
        yt = torch.tensor(y, dtype=torch.float32)
        n = len(xt)
        losses = []
        for _ in range(options.epochs_per_round):
            perm = torch.randperm(n)
            for b in range(n // options.batch):
                if step >= total_steps:
                    break
                idx = perm[b * options.batch : (b + 1) * options.batch]
                mu, logvar = heads(net(xt[idx]))
                loss = 0.5 * (logvar + (yt[idx] - mu) ** 2 * torch.exp(-logvar)).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                step += 1
                losses.append(float(loss.detach()))
        log(f"round {r + 1}/{options.rounds}: NLL {np.mean(losses):.4f} ({time.perf_counter() - t_start:.0f} s)")
    net.eval()
    weights, biases = [], []
    for m in net:
        if isinstance(m, torch.nn.Linear):
            weights.append(np.ascontiguousarray(m.weight.detach().numpy().T.astype(np.float32)))
            biases.append(np.ascontiguousarray(m.bias.detach().numpy().astype(np.float32)))
    info = dict(meta or {})
    info.update(
        {
            "hidden": list(options.hidden),
            "rounds": options.rounds,
            "samples_per_round": options.samples_per_round,
            "epochs_per_round": options.epochs_per_round,
            "batch": options.batch,
            "lr": options.lr,
            "seed": options.seed,
            "augment_bodies": options.augment,
            "augment_scale_std": options.augment_scale_std,
            "dropout": options.dropout,
            "mix_arms": options.mix_arms,
            "split_arms": options.split_arms,
            "flex_elbows": options.flex_elbows,
            "flex_std_deg": options.flex_std_deg,
            "flex_knees": options.flex_knees,
            "taps_s": list(options.taps_s),
            "error_model": error_model.to_dict(),
            "training_seconds": round(time.perf_counter() - t_start, 1),
            "torch": str(torch.__version__),
        }
    )
    prior = PosturePrior(
        tuple(weights), tuple(biases), mean.astype(np.float64), std.astype(np.float64), tuple(options.taps_s), info
    )
    return with_test_vectors(prior, options.seed + 1)


def with_test_vectors(prior: PosturePrior, seed: int, n: int = 64) -> PosturePrior:
    """The prior with fixed test inputs and PyTorch's outputs for them (the runtime is checked against these).

    The inputs are drawn from the standardised input distribution (``mean + std·N(0, 1)``), not from the training
    data, so the file carries nothing of the motion capture but the weights learnt from it.
    """
    from dataclasses import replace

    torch = _import_torch()
    layers: list = []
    for i, (w, b) in enumerate(zip(prior.weights, prior.biases, strict=True)):
        lin = torch.nn.Linear(w.shape[0], w.shape[1])
        with torch.no_grad():
            lin.weight.copy_(torch.tensor(w.T))
            lin.bias.copy_(torch.tensor(b))
        layers.append(lin)
        if i < len(prior.weights) - 1:
            layers.append(torch.nn.ReLU())
    net = torch.nn.Sequential(*layers).float().eval()
    x = prior.mean + prior.std * np.random.default_rng(seed).normal(size=(n, prior.n_features))
    with torch.no_grad():
        z = net(((torch.tensor(x) - torch.tensor(prior.mean)) / torch.tensor(prior.std)).float())
        mu = torch.tanh(z[:, :N_LIMBS])
        sigma = torch.exp(0.5 * torch.clamp(z[:, N_LIMBS:], LOGVAR_MIN, LOGVAR_MAX))
    return replace(prior, test_x=x, test_mu=mu.numpy().astype(np.float64), test_sigma=sigma.numpy().astype(np.float64))
