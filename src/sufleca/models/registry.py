"""Name -> dense featuriser.

``"random"`` is the training-free ``RandomProjectionFeaturizer`` (test double and "no learning"
baseline). Anything else (``None``, ``"default"``, a variant name, a model file path) goes to
``models.feature_model.load_model``, imported only when needed.
"""

from __future__ import annotations

import torch

from ..errors import InputError
from .base import DenseFeaturizer
from .random_features import RandomProjectionFeaturizer


def resolve_device(device: str | torch.device) -> torch.device:
    """``device`` as a ``torch.device`` this torch build can use, or ``InputError`` in one line
    (an unknown name such as "banana", CUDA/MPS asked of a build or machine without it, an index
    beyond the devices present)."""
    if isinstance(device, torch.device):
        dev = device
    else:
        try:
            dev = torch.device(str(device))
        except (RuntimeError, ValueError):
            raise InputError(f"--device: {device!r} is not a torch device (cpu, cuda, cuda:1, mps, ...)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, no GPU visible"
            raise InputError(f"--device: {device!r} asked for CUDA but this torch {torch.__version__} is {build}")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise InputError(f"--device: {device!r}: only {torch.cuda.device_count()} CUDA device(s) present")
    elif dev.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise InputError(f"--device: {device!r}: MPS is not available on this machine")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise InputError(f"--device: {device!r}: only cpu, cuda and mps are supported")
    return dev


def load_featurizer(spec: str | None = None, device: str | torch.device = "cpu") -> DenseFeaturizer:
    """The featuriser named by ``spec`` (see the module docstring), on ``device`` (checked by
    ``resolve_device``)."""
    device = resolve_device(device)
    if spec == "random":
        return RandomProjectionFeaturizer(device=device)
    from .feature_model import load_model  # imported here: it pulls in the encoders (transformers)

    return load_model(spec, device)
