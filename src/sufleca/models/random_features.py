"""A training-free dense featuriser: fixed random projections of RGB patches.

Deterministic for a given seed, with no learnt weights: the test double for render-pool and
pipeline tests, and the documented "no learning" baseline (docs/method.md, Feature model reports raw RGB patches at
22% correct matches where a trained model reaches 85%).

For each pixel of the image resized to ``input_size`` x ``input_size``: the ``patch_size`` x
``patch_size`` RGB patch around it (replicate padding at the border), centred by subtracting 0.5,
optionally followed by the pixel's normalised position ``(x, y)`` in [-1, 1], is multiplied by a
fixed Gaussian matrix ``W`` (``dim`` x ``3 k² [+ 2]``, entries N(0, 1/fan_in), drawn from
``torch.Generator().manual_seed(seed)``) and L2-normalised. By Johnson–Lindenstrauss the cosine of
two descriptors approximates the cosine of the centred patches.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from .base import DenseFeaturizer, images_to_tensor


class RandomProjectionFeaturizer(DenseFeaturizer):
    """Random projection of k x k RGB patches to ``dim`` unit descriptors at ``input_size``².

    input_size: images are resized to this square side (per-axis scale) before featurising.
    patch_size: odd k >= 1.  dim: descriptor size.  seed: draws the projection.
    use_position: append the normalised pixel position (x, y) to each patch before projecting.
    """

    def __init__(self, input_size: int = 112, patch_size: int = 5, dim: int = 32, seed: int = 0,
                 use_position: bool = False, device: str | torch.device = "cpu") -> None:
        for name, value, low in (("input_size", input_size, 1), ("patch_size", patch_size, 1), ("dim", dim, 1)):
            if not isinstance(value, (int, np.integer)) or value < low:
                raise InputError(f"RandomProjectionFeaturizer: {name}={value!r} must be an integer >= {low}")
        if patch_size % 2 == 0:
            raise InputError(f"RandomProjectionFeaturizer: patch_size={patch_size} must be odd")
        self.input_size = int(input_size)
        self.patch_size = int(patch_size)
        self.dim = int(dim)
        self.seed = int(seed)
        self.use_position = bool(use_position)
        self.device = torch.device(device)
        gen = torch.Generator().manual_seed(self.seed)
        fan_in = 3 * self.patch_size ** 2 + (2 if self.use_position else 0)
        W = torch.randn(self.dim, fan_in, generator=gen, dtype=torch.float32) / float(np.sqrt(fan_in))
        k = self.patch_size
        # unfold orders a patch channel-major (c, dy, dx), which is conv2d's weight layout
        self._conv_weight = W[:, : 3 * k * k].reshape(self.dim, 3, k, k).contiguous().to(self.device)
        self._pos_weight = W[:, 3 * k * k:].contiguous().to(self.device)  # (dim, 2) or (dim, 0)
        params = {"kind": "random_projection", "input_size": self.input_size, "patch_size": k,
                  "dim": self.dim, "seed": self.seed, "use_position": self.use_position}
        h = hashlib.sha256(json.dumps(params, sort_keys=True).encode())
        h.update(W.numpy().tobytes())
        self.weights_hash = h.hexdigest()[:16]

    def __repr__(self) -> str:
        return (f"RandomProjectionFeaturizer(input_size={self.input_size}, patch_size={self.patch_size}, "
                f"dim={self.dim}, seed={self.seed}, use_position={self.use_position})")

    def feature_maps(self, images: np.ndarray, depths: Any = None, cameras: Any = None) -> torch.Tensor:
        """(B,H,W,3) or (H,W,3) uint8 RGB -> (B, dim, input_size, input_size) float32, unit norm over dim
        (depth is not read)."""
        x = images_to_tensor(images, self.input_size, self.device) - 0.5
        r = self.patch_size // 2
        with torch.no_grad():
            if r > 0:
                x = F.pad(x, (r, r, r, r), mode="replicate")
            out = F.conv2d(x, self._conv_weight)
            if self.use_position:
                S = self.input_size
                coords = (torch.arange(S, dtype=torch.float32, device=self.device) + 0.5) / S * 2 - 1
                gy, gx = torch.meshgrid(coords, coords, indexing="ij")
                pos = torch.stack([gx, gy])  # (2,S,S)
                out = out + torch.einsum("dc,chw->dhw", self._pos_weight, pos)[None]
            return F.normalize(out, dim=1)
