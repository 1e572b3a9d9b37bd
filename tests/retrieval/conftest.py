"""Fixtures for the retrieval tests: a shape-aware deterministic featuriser, renderers, synthetic indices.

The training-free ``RandomProjectionFeaturizer`` projects raw RGB patches, so a textured, coloured
query and a grey template of the same shape share almost nothing (it retrieves the right CAD of 12
at top-5 in about 40% of views). Retrieval quality is therefore tested with
``retrieval.silhouette.SilhouetteFeaturizer``: descriptors of the object's silhouette, which both
the grey templates and the textured queries share.
"""

from __future__ import annotations

import numpy as np
import pytest

from sufleca.retrieval import CadRecord, IndexConfig, RetrievalIndex, TemplateConfig
from sufleca.retrieval.index import index_key
from sufleca.retrieval.silhouette import SilhouetteFeaturizer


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
    meta = {"weights_hash": "aaaa", "featurizer": "FakeFeaturizer", "input_size": 64, "dim": dim,
            "key": index_key("aaaa", 64, dim, template_config=TemplateConfig(), index_config=icfg),
            "template_config": TemplateConfig().to_dict(), "index_config": icfg.to_dict(), "build_seconds": 0.0}
    return RetrievalIndex(meta=meta, cads=cads, pooled=pooled, template_cad=np.repeat(np.arange(n_cads), views),
                          template_view=np.tile(np.arange(views), n_cads), patch_start=starts, patch_count=counts,
                          patches=patches)


@pytest.fixture
def synthetic_index():
    """``make_synthetic_index``: an index of seeded random descriptors (no rendering)."""
    return make_synthetic_index
