"""The posture prior: what motion capture knows about how bodies are posed, as limb inclinations with confidences.

* :mod:`physiopose.prior.features` — input features and the network's forward pass (NumPy/numba);
* :mod:`physiopose.prior.model` — the ``.npz`` file: :func:`load_prior`, :class:`PosturePrior`;
* :mod:`physiopose.prior.synthesis` — training samples: virtual cameras and BlazePose's error model;
* :mod:`physiopose.prior.mocap` — motion capture readers (TotalCapture layout, TRC, C3D, NPZ, CSV);
* :mod:`physiopose.prior.training` — training with PyTorch (only there).

The cost term that uses it, ``J_P``, is in :mod:`physiopose.cost`.
"""

from __future__ import annotations

from .features import TAPS_S, prior_features
from .model import DEFAULT_PRIOR, PosturePrior, load_prior

__all__ = ["DEFAULT_PRIOR", "TAPS_S", "PosturePrior", "load_prior", "prior_features"]
