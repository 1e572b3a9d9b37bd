"""Name -> dense featuriser.

``"random"`` is the training-free ``RandomProjectionFeaturizer`` (test double and "no learning"
baseline). Anything else (``None``, ``"default"``, a variant name, a model file path) goes to
``models.feature_model.load_model``, imported only when needed.
"""

from __future__ import annotations

import torch

from .base import DenseFeaturizer
from .random_features import RandomProjectionFeaturizer


def load_featurizer(spec: str | None = None, device: str | torch.device = "cpu") -> DenseFeaturizer:
    """The featuriser named by ``spec`` (see the module docstring), on ``device``."""
    if spec == "random":
        return RandomProjectionFeaturizer(device=device)
    from .feature_model import load_model  # imported here: it pulls in the encoders (transformers)

    return load_model(spec, device)
