"""Zero-shot CAD retrieval (docs/method.md, Zero-shot retrieval).

A CAD library is rendered from 48 grey template views per CAD (``templates``), each featurised by a
``DenseFeaturizer`` into on-object patch descriptors and one generalised-mean pooled descriptor
(``pooling``), and stored in a ``RetrievalIndex`` (``index``) with per-category nearest-neighbour
partitions (``ann``). A masked image is matched coarsely against the pooled descriptors, the best
CAD-view hypotheses are reranked by patch-level similarity, and the CADs are ranked by their best
view (``search``). An optional retrieval head (``head``, trained by ``head_train``) maps the feature
model's descriptors to ones trained to tell CADs apart::

    from sufleca.retrieval import build_index, discover_cads, retrieve
    index = build_index(discover_cads(["meshes/"]), featurizer, out="library.idx")
    hits = retrieve(image, mask, index, featurizer=featurizer, category="chair", top=5)
"""

from .ann import AnnIndex, brute_force
from .build import FeaturizerSpec, build_index
from .head import HeadFeaturizer, RetrievalHead, RetrievalHeadConfig, load_head, retrieval_featurizer
from .index import (
                    CadRecord,
                    CadSource,
                    IndexConfig,
                    RetrievalIndex,
                    describe_crops,
                    discover_cads,
                    load_index,
)
from .pooling import gem_pool, masked_patch_descriptors, patch_coverage, patch_positions
from .search import (
                    QueryDescriptors,
                    RetrievalHit,
                    SearchConfig,
                    describe_query,
                    patch_similarity,
                    retrieve,
                    search,
)
from .silhouette import SilhouetteFeaturizer
from .templates import TemplateConfig, object_crop, render_templates, template_directions, template_poses

__all__ = [
    "AnnIndex", "CadRecord", "CadSource", "FeaturizerSpec", "HeadFeaturizer", "IndexConfig", "QueryDescriptors", "RetrievalHead", "RetrievalHeadConfig",
    "RetrievalHit", "RetrievalIndex",
    "SearchConfig", "SilhouetteFeaturizer", "TemplateConfig", "brute_force", "build_index", "describe_crops", "describe_query",
    "discover_cads", "gem_pool", "load_head", "load_index", "masked_patch_descriptors", "object_crop", "patch_coverage", "patch_positions", "patch_similarity",
    "render_templates", "retrieval_featurizer", "retrieve", "search", "template_directions", "template_poses",
]
