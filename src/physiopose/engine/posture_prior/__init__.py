"""The learnt posture prior as the engine evaluates it, per frame: its input/output representation
(:mod:`~physiopose.engine.posture_prior.features`) and the NumPy network
(:mod:`~physiopose.engine.posture_prior.model`).

How a prior is trained (motion capture, synthesis, PyTorch) is :mod:`physiopose.prior`'s, outside the engine.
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
