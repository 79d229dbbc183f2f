"""The posture prior: what motion capture knows about how bodies are posed, as limb inclinations with confidences.

* :mod:`physiopose.engine.posture_prior.features` — input features and the network's forward pass (NumPy/numba);
* :mod:`physiopose.engine.posture_prior.model` — the ``.npz`` file: :func:`load_prior`, :class:`PosturePrior`;
* :mod:`physiopose.prior.synthesis` — training samples: virtual cameras and BlazePose's error model;
* :mod:`physiopose.prior.mocap` — motion capture readers (TotalCapture layout, TRC, C3D, NPZ, CSV);
* :mod:`physiopose.prior.training` — training with PyTorch (only there);
* :mod:`physiopose.prior.cli` — ``physiopose prior train|info``.

The cost term that uses it, ``J_P``, is in :mod:`physiopose.engine.cost`. The public names are imported on first use
(:mod:`physiopose._exports`), so that the command line's start (which registers ``physiopose prior``) loads no
numba.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from physiopose._exports import lazy_exports

if TYPE_CHECKING:
    from physiopose.engine.posture_prior.features import TAPS_S, prior_features
    from physiopose.engine.posture_prior.model import DEFAULT_PRIOR, PosturePrior, load_prior

_PUBLIC = {
    "DEFAULT_PRIOR": "physiopose.engine.posture_prior.model",
    "PosturePrior": "physiopose.engine.posture_prior.model",
    "load_prior": "physiopose.engine.posture_prior.model",
    "TAPS_S": "physiopose.engine.posture_prior.features",
    "prior_features": "physiopose.engine.posture_prior.features",
}

__getattr__, __dir__ = lazy_exports(__name__, globals(), _PUBLIC)

__all__ = ["DEFAULT_PRIOR", "TAPS_S", "PosturePrior", "load_prior", "prior_features"]
