"""A training-free, shape-only dense featuriser for retrieval: descriptors of the object silhouette.

Retrieval compares a masked image with grey template renders; what both share, whatever the
object's colours and textures, is the silhouette. This featuriser sees only that: the pixels that
differ from the retrieval background colour (``templates.object_crop`` paints everything outside the
mask with it). It is the classic silhouette-based view descriptor idea (light-field descriptors,
Chen et al. 2003) in dense form, and serves as the retrieval baseline that needs no learnt weights
and as a shape-aware test double (the ``RandomProjectionFeaturizer`` of raw RGB patches cannot
relate a textured photo to a grey template).

For an image resized to ``input_size``² (bilinear, antialiased): the silhouette
``f = [max_c |I_c - background_c| > tolerance]``; for each of ``scales`` (Gaussian sigmas, pixels)
the blurred silhouette ``b_s - 0.5`` and its central-difference gradients times ``2 s``; these
``3 * len(scales)`` channels averaged over ``grid`` x ``grid`` cells; each cell described by the
channels of its 3 x 3 cell neighbourhood (replicate padding), projected by a fixed Gaussian matrix
(``torch.Generator().manual_seed(seed)``) to ``dim`` and L2-normalised. Output (B, dim, grid, grid).
A pixel whose colour lies within ``tolerance`` of the background in every channel counts as
background (a hole in the silhouette).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from ..models.base import DenseFeaturizer, images_to_tensor


def _gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B,1,H,W) separable Gaussian blur, kernel radius 3 sigma, replicate padding."""
    r = max(1, int(3 * sigma))
    t = torch.arange(-r, r + 1, dtype=torch.float32, device=x.device)
    k = torch.exp(-t ** 2 / (2 * sigma ** 2))
    k = k / k.sum()
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))


class SilhouetteFeaturizer(DenseFeaturizer):
    """Dense silhouette descriptors (see the module docstring).

    input_size: square side images are resized to (a multiple of ``grid``); dim: descriptor size;
    grid: cells per side of the output map; scales: blur sigmas in pixels at ``input_size``;
    background: the retrieval background colour (``TemplateConfig.background``); tolerance: grey
    levels within which a pixel counts as background; seed: draws the projection.
    """

    def __init__(self, input_size: int = 64, dim: int = 32, grid: int = 16, *,
                 scales: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0), background: tuple[int, int, int] = (128, 128, 128),
                 tolerance: float = 3.0, seed: int = 0, device: str | torch.device = "cpu") -> None:
        for name, value in (("input_size", input_size), ("dim", dim), ("grid", grid)):
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"SilhouetteFeaturizer: {name}={value!r} must be an integer >= 1")
        if input_size % grid:
            raise InputError(f"SilhouetteFeaturizer: input_size {input_size} is not a multiple of grid {grid}")
        if not scales or any(not s > 0 for s in scales):
            raise InputError(f"SilhouetteFeaturizer: scales {scales!r} must be positive")
        bg = tuple(int(c) for c in background)
        if len(bg) != 3 or any(not 0 <= c <= 255 for c in bg):
            raise InputError(f"SilhouetteFeaturizer: background {background!r} must be (r, g, b) in 0..255")
        self.input_size, self.dim, self.grid = int(input_size), int(dim), int(grid)
        self.scales = tuple(float(s) for s in scales)
        self.background = bg
        self.tolerance = float(tolerance)
        self.seed = int(seed)
        self.device = torch.device(device)
        fan_in = 3 * len(self.scales) * 9
        gen = torch.Generator().manual_seed(self.seed)
        W = torch.randn(fan_in, self.dim, generator=gen, dtype=torch.float32) / float(np.sqrt(fan_in))
        self._proj = W.to(self.device)
        params = {"kind": "silhouette", "input_size": self.input_size, "dim": self.dim, "grid": self.grid,
                  "scales": self.scales, "background": bg, "tolerance": self.tolerance, "seed": self.seed}
        h = hashlib.sha256(json.dumps(params, sort_keys=True).encode())
        h.update(W.numpy().tobytes())
        self.weights_hash = h.hexdigest()[:16]

    def __repr__(self) -> str:
        return (f"SilhouetteFeaturizer(input_size={self.input_size}, dim={self.dim}, grid={self.grid}, "
                f"scales={self.scales}, background={self.background})")

    def silhouette(self, images: np.ndarray) -> torch.Tensor:
        """(B,H,W,3) or (H,W,3) uint8 -> (B,1,input_size,input_size) float32 in {0, 1}."""
        x = images_to_tensor(images, self.input_size, self.device) * 255.0
        bg = torch.tensor(self.background, dtype=torch.float32, device=self.device).view(1, 3, 1, 1)
        return ((x - bg).abs().amax(1, keepdim=True) > self.tolerance).float()

    def feature_maps(self, images: np.ndarray, depths: Any = None, cameras: Any = None) -> torch.Tensor:
        """(B,H,W,3) or (H,W,3) uint8 RGB -> (B, dim, grid, grid) float32, unit norm over dim
        (depth is not read)."""
        with torch.no_grad():
            fg = self.silhouette(images)
            chans = []
            for s in self.scales:
                b = _gaussian_blur(fg, s)
                gx = F.pad(b[..., :, 2:] - b[..., :, :-2], (1, 1, 0, 0))
                gy = F.pad(b[..., 2:, :] - b[..., :-2, :], (0, 0, 1, 1))
                chans += [b - 0.5, gx * 2 * s, gy * 2 * s]
            c = F.avg_pool2d(torch.cat(chans, 1), self.input_size // self.grid)
            g = self.grid
            cp = F.pad(c, (1, 1, 1, 1), mode="replicate")
            f = torch.cat([cp[..., i:i + g, j:j + g] for i in range(3) for j in range(3)], 1)
            return F.normalize(torch.einsum("bchw,cd->bdhw", f, self._proj), dim=1)
