import math

import numpy as np
import pytest

from sufleca.data.procedural import make_object
from sufleca.errors import InputError, StaleCacheError
from sufleca.models.random_features import RandomProjectionFeaturizer
from sufleca.render.views import look_at
from sufleca.retrieval import (
    CadSource,
    IndexConfig,
    SearchConfig,
    TemplateConfig,
    build_index,
    describe_query,
    patch_similarity,
    retrieve,
    search,
)
from sufleca.retrieval.search import QueryDescriptors
from sufleca.types import Camera


def unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def test_patch_similarity_equals_the_definition():
    rng = np.random.default_rng(0)
    Q = unit(rng.normal(size=(7, 5)))
    T = [unit(rng.normal(size=(n, 5))) for n in (1, 4, 9, 3)]
    for symmetric in (False, True):
        want = []
        for P in T:
            S = Q @ P.T
            s = S.max(1).mean()
            if symmetric:
                s = (s + S.max(0).mean()) / 2
            want.append(s)
        for block in (1, 5, 10_000):  # blocks of one template, of a few, all at once
            np.testing.assert_allclose(patch_similarity(Q, T, symmetric, block), want, rtol=1e-5)
    # a template holding the query's own patches scores 1 (both directions)
    assert abs(patch_similarity(Q, [Q[::-1].astype(np.float16)])[0] - 1) < 1e-3
    with pytest.raises(InputError):
        patch_similarity(Q, [np.zeros((0, 5), np.float32)])


def test_search_reranks_by_patches_and_takes_each_cads_best_view(synthetic_index):
    idx = synthetic_index(n_cads=30, views=6, dim=16)
    # the query's patches are template 9's (cad001 view 3); its pooled vector lies between
    # templates 8 and 9 (cad001 views 2 and 3), slightly nearer 8
    pooled = unit(1.2 * idx.pooled[8] + idx.pooled[9])
    q = QueryDescriptors(patches=unit(idx.template_patches(9).astype(np.float32)), pooled=pooled)
    s, rows = idx.coarse_search(pooled, 2, exact=True)
    assert rows.tolist() == [8, 9]
    hits = search(q, idx, top=5, config=SearchConfig(coarse_k=12))
    assert hits[0].cad_id == "cad001" and hits[0].best_view == 3 and hits[0].rank == 1
    assert abs(hits[0].score - 1) < 1e-2
    assert [h.rank for h in hits] == [1, 2, 3, 4, 5]
    assert all(hits[i].score >= hits[i + 1].score for i in range(4))
    assert len({h.cad_id for h in hits}) == 5
    # coarse-only ranking: the CAD of the best pooled match first, with its coarse score
    hits = search(q, idx, top=3, config=SearchConfig(rerank=False))
    assert hits[0].cad_id == "cad001" and hits[0].best_view == 2 and hits[0].score == pytest.approx(s[0])
    # the gate: only chairs (cad000, cad003, ...), and widening finds `top` distinct CADs even
    # when the coarse k holds fewer
    hits = search(q, idx, category="chair", top=8, config=SearchConfig(coarse_k=3))
    assert len(hits) == 8 and all(h.category == "chair" for h in hits)
    hits = search(q, idx, category="chair", top=50)
    assert len(hits) == 10  # the gate holds 10 CADs
    with pytest.raises(InputError):
        search(q, idx, top=0)


@pytest.fixture(scope="module")
def library(silhouette_featurizer, renderer_for):
    """Four procedural CADs in each of three categories, indexed with the silhouette featuriser."""
    feat = silhouette_featurizer
    tcfg = TemplateConfig()
    objs = {f"{c}/{s}": make_object(c, s) for c in ("chair", "table", "cabinet") for s in range(4)}
    srcs = [CadSource(k, mesh=o.mesh, category=o.category) for k, o in objs.items()]
    idx = build_index(srcs, feat, tcfg, renderer=renderer_for(round(tcfg.render_scale * feat.input_size)),
                      progress=False)
    return objs, idx


def query_views(objs, renderer, n_per_cad=2, seed=0):
    """Textured renders of each CAD (other colours and a texture) from random new viewpoints over a
    random background colour: (cad_id, rgb, mask)."""
    cam = Camera.from_fov(50.0, renderer.width, renderer.height)
    rng = np.random.default_rng(seed)
    out = []
    for cad_id, o in objs.items():
        mesh = make_object(o.category, o.params["seed"], appearance_seed=1000 + o.params["seed"], textured=True).mesh
        rho = np.linalg.norm(mesh.extents) / 2
        for _ in range(n_per_cad):
            az, polar = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(35, 85))
            d = np.array([np.sin(polar) * np.sin(az), np.cos(polar), np.sin(polar) * np.cos(az)])
            eye = mesh.center + d * rho / math.sin(math.radians(25)) * rng.uniform(1.0, 1.6)
            r = renderer.render(cam, [(mesh, look_at(eye, mesh.center, mesh.up))], near=0.01, far=50.0,
                                background=tuple(int(c) for c in rng.integers(0, 256, 3)))
            out.append((cad_id, r.rgb, r.instance > 0))
    return out


@pytest.mark.slow
def test_textured_new_views_retrieve_their_cad(library, silhouette_featurizer, renderer_for):
    objs, idx = library
    ranks, gated_ok = [], []
    for cad_id, rgb, mask in query_views(objs, renderer_for(192)):
        hits = retrieve(rgb, mask, idx, featurizer=silhouette_featurizer, top=12)
        ids = [h.cad_id for h in hits]
        ranks.append(ids.index(cad_id) + 1 if cad_id in ids else 99)
        cat = cad_id.split("/")[0]
        gated = retrieve(rgb, mask, idx, featurizer=silhouette_featurizer, category=cat, top=3)
        gated_ok.append(all(h.category == cat for h in gated) and len(gated) == 3)
    ranks = np.array(ranks)
    assert len(ranks) == 24 and all(gated_ok)
    assert (ranks == 1).mean() >= 0.65, ranks  # 0.71-0.88 over query seeds 0-4
    assert (ranks <= 5).mean() >= 0.9, ranks


def test_ann_search_equals_brute_force_on_the_library(library, silhouette_featurizer, renderer_for):
    objs, idx = library
    # the same descriptors in HNSW partitions
    from sufleca.retrieval import RetrievalIndex

    hnsw = RetrievalIndex(meta={**idx.meta, "index_config": IndexConfig(ann="hnsw").to_dict()}, cads=idx.cads,
                          pooled=idx.pooled, template_cad=idx.template_cad, template_view=idx.template_view,
                          patch_start=idx.patch_start, patch_count=idx.patch_count, patches=idx.patches)
    assert hnsw.ann_kind("chair") == "hnsw"
    for _, rgb, mask in query_views(objs, renderer_for(192), n_per_cad=1, seed=7):
        q = describe_query(rgb, mask, idx, featurizer=silhouette_featurizer)
        a = search(q, hnsw, top=12)
        b = search(q, idx, top=12, config=SearchConfig(exact=True))
        assert [(h.cad_id, h.best_view, h.score) for h in a] == [(h.cad_id, h.best_view, h.score) for h in b]


def test_template_view_queries_itself_and_stale_featurizer_is_refused(library, silhouette_featurizer):
    objs, idx = library
    # an exact template (grey, template pose) retrieves its own CAD and view with score 1
    from sufleca.render.renderer import Renderer
    from sufleca.retrieval.templates import render_templates

    side = round(idx.template_config.render_scale * idx.input_size)
    ts = render_templates(objs["table/2"].mesh, Renderer(side, side), idx.template_config, idx.input_size)
    hits = retrieve(ts.crops[5], np.ones(ts.crops[5].shape[:2], bool) & (ts.crops[5] != 128).any(-1), idx,
                    featurizer=silhouette_featurizer, top=1)
    assert hits[0].cad_id == "table/2"
    with pytest.raises(StaleCacheError):
        retrieve(ts.crops[5], np.ones((64, 64), bool), idx, featurizer=RandomProjectionFeaturizer(input_size=64, dim=32),
                 top=1)
    with pytest.raises(InputError):
        retrieve(ts.crops[5], np.zeros((64, 64), bool), idx, featurizer=silhouette_featurizer)
