"""Fixtures for the retrieval tests: a shape-aware deterministic featuriser and a small CAD library.

The training-free ``RandomProjectionFeaturizer`` projects raw RGB patches, so a textured, coloured
query and a grey template of the same shape share almost nothing (it retrieves the right CAD of 12
at top-5 in about 40% of views). Retrieval quality is therefore tested with
``SilhouetteFeaturizer``: descriptors of the object's silhouette (pixels that differ from the
templates' grey background), which both the grey templates and the textured queries share.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sufleca.models.base import DenseFeaturizer, images_to_tensor
from sufleca.retrieval import CadRecord, IndexConfig, RetrievalIndex, TemplateConfig


class SilhouetteFeaturizer(DenseFeaturizer):
    """Training-free, shape-aware: Gaussian-blurred silhouette at four scales and its gradients,
    averaged over ``input_size/grid`` cells, read on each cell's 3x3 neighbourhood, projected by a
    fixed seeded Gaussian matrix to ``dim`` and L2-normalised. Output (B, dim, grid, grid)."""

    def __init__(self, input_size: int = 64, dim: int = 32, grid: int = 16, background: int = 128,
                 seed: int = 0) -> None:
        self.input_size, self.dim, self.grid, self.background = input_size, dim, grid, background
        self.device = torch.device("cpu")
        gen = torch.Generator().manual_seed(seed)
        fan_in = 12 * 9
        self._proj = torch.randn(fan_in, dim, generator=gen) / fan_in ** 0.5
        self.weights_hash = hashlib.sha256(f"silhouette/{input_size}/{dim}/{grid}/{background}/{seed}"
                                           .encode()).hexdigest()[:16]

    @staticmethod
    def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
        r = int(3 * sigma)
        t = torch.arange(-r, r + 1, dtype=torch.float32)
        k = torch.exp(-t ** 2 / (2 * sigma ** 2))
        k = k / k.sum()
        x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
        return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))

    def feature_maps(self, images: np.ndarray) -> torch.Tensor:
        x = images_to_tensor(images, self.input_size)
        fg = ((x * 255 - self.background).abs().amax(1, keepdim=True) > 3).float()
        chans = []
        for s in (1.0, 2.0, 4.0, 8.0):
            b = self._blur(fg, s)
            gx = F.pad(b[..., :, 2:] - b[..., :, :-2], (1, 1, 0, 0))
            gy = F.pad(b[..., 2:, :] - b[..., :-2, :], (0, 0, 1, 1))
            chans += [b - 0.5, gx * 2 * s, gy * 2 * s]
        c = F.avg_pool2d(torch.cat(chans, 1), self.input_size // self.grid)
        cp = F.pad(c, (1, 1, 1, 1), mode="replicate")
        g = self.grid
        f = torch.cat([cp[..., i:i + g, j:j + g] for i in range(3) for j in range(3)], 1)
        return F.normalize(torch.einsum("bchw,cd->bdhw", f, self._proj), dim=1)


@pytest.fixture(scope="session")
def silhouette_featurizer() -> SilhouetteFeaturizer:
    return SilhouetteFeaturizer()


@pytest.fixture(scope="session")
def renderer_for():
    """A cached ``Renderer`` per size (one GL context per process); skips without EGL."""
    from sufleca.errors import RenderError
    from sufleca.render.renderer import Renderer

    cache: dict[int, Renderer] = {}

    def get(side: int) -> Renderer:
        if side not in cache:
            try:
                cache[side] = Renderer(side, side)
            except RenderError as exc:
                pytest.skip(f"no OpenGL renderer: {exc}")
        return cache[side]

    return get


def make_synthetic_index(n_cads=30, views=6, dim=16, categories=("chair", "table", None), ann="auto", exact_max=200_000,
                    seed=0):
    """An index of random unit descriptors: CAD c has category categories[c % len]."""
    rng = np.random.default_rng(seed)
    cads = [CadRecord(f"cad{c:03d}", f"/meshes/cad{c:03d}.ply", categories[c % len(categories)], f"h{c}", views)
            for c in range(n_cads)]
    N = n_cads * views
    pooled = rng.normal(size=(N, dim)).astype(np.float32)
    pooled /= np.linalg.norm(pooled, axis=1, keepdims=True)
    counts = rng.integers(1, 9, size=N)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    patches = rng.normal(size=(int(counts.sum()), dim))
    patches = (patches / np.linalg.norm(patches, axis=1, keepdims=True)).astype(np.float16)
    icfg = IndexConfig(ann=ann, exact_max=exact_max)
    meta = {"weights_hash": "aaaa", "featurizer": "FakeFeaturizer", "input_size": 64, "dim": dim, "key": "k",
            "template_config": TemplateConfig().to_dict(), "index_config": icfg.to_dict(), "build_seconds": 0.0}
    return RetrievalIndex(meta=meta, cads=cads, pooled=pooled, template_cad=np.repeat(np.arange(n_cads), views),
                          template_view=np.tile(np.arange(views), n_cads), patch_start=starts, patch_count=counts,
                          patches=patches)


@pytest.fixture
def synthetic_index():
    """``make_synthetic_index``: an index of seeded random descriptors (no rendering)."""
    return make_synthetic_index
