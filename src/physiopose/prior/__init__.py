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
from physiopose.engine import posture_prior

if TYPE_CHECKING:
    from physiopose.engine.posture_prior import DEFAULT_PRIOR, TAPS_S, PosturePrior, load_prior, prior_features

__all__ = ["DEFAULT_PRIOR", "TAPS_S", "PosturePrior", "load_prior", "prior_features"]

# the runtime's names, re-exported from where they live (physiopose.engine.posture_prior, itself lazy: no numba yet)
__getattr__, __dir__ = lazy_exports(__name__, globals(), dict.fromkeys(__all__, posture_prior.__name__))
