"""Zero-shot CAD retrieval benchmark (docs/method.md, Zero-shot retrieval): accuracy and speed on procedural furniture.

Library: every procedural CAD that appears in the query scenes plus distractors of the same split
(shape seeds of the held-out "test" range), at least ``--per-category`` per category over the nine
Scan2CAD categories. Queries: objects in synthetic test-split frames (``data.synthetic.make_scene``
+ ``render_frame`` with the "full" degradation preset: imperfect masks, eroded/dilated/occluded),
textured or coloured, anisotropically scaled, seen from ScanNet-like cameras; an object is a query
when its degraded mask keeps at least 500 pixels. Truth: the CAD with the object's shape seed.

Featuriser: the shipped model with the shipped retrieval head (``retrieval.head``; ``--head none``
for the model alone); the model without the head and the training-free random projection are
evaluated in the same run as baselines (``--peers``).

Reported: top-1/5/10 over the whole library (no gate) and with the category gate (the paper's
setup), median ms per query (featurise + search), the coarse search time through the index against
numpy brute force over the same templates (same run), index build seconds per CAD. A scale section
measures the coarse search alone on ``--scale-templates`` synthetic templates (the library's pooled
descriptors plus noise: one category partition of a 50,000-CAD x 48-view library holds about
267,000) in an HNSW partition against brute force: build time, query time, recall@100.

Run: ``.venv/bin/python bench/bench_retrieval.py`` (writes bench/results/retrieval.json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from sufleca.data.dataset import CATEGORIES
from sufleca.data.degrade import DegradeConfig
from sufleca.data.procedural import make_object
from sufleca.data.synthetic import SPLITS, SceneConfig, make_scene, render_frame
from sufleca.errors import SuflecaError
from sufleca.models.registry import load_featurizer
from sufleca.render.renderer import Renderer
from sufleca.retrieval import (
    CadSource,
    IndexConfig,
    RetrievalIndex,
    SearchConfig,
    TemplateConfig,
    build_index,
    describe_query,
    gem_pool,
    search,
)
from sufleca.retrieval.ann import AnnIndex, brute_force
from sufleca.retrieval.head import HeadFeaturizer, retrieval_featurizer
from sufleca.retrieval.silhouette import SilhouetteFeaturizer

MIN_MASK_PIXELS = 500


def pick_featurizer(spec: str, head: str = "none"):
    """(featuriser, name, note). "auto": the shipped trained model when it loads, else the
    training-free silhouette baseline; "silhouette"; anything else goes to ``load_featurizer``.
    ``head`` (``retrieval.head.retrieval_featurizer``): "auto" adds the shipped retrieval head when
    it fits the model, "none" none, or a head file."""
    if spec == "silhouette":
        feat, name, note = SilhouetteFeaturizer(), "silhouette", None
    elif spec != "auto":
        feat, name, note = load_featurizer(spec), spec, None
    else:
        try:
            feat, name, note = load_featurizer("default"), "default", None
        except (SuflecaError, FileNotFoundError) as exc:
            note = (f"trained default model unavailable ({str(exc).splitlines()[0]}); used the training-free "
                    f"silhouette baseline")
            feat, name = SilhouetteFeaturizer(), "silhouette"
    with_head = retrieval_featurizer(feat, head)
    if isinstance(with_head, HeadFeaturizer):
        return with_head, f"{name}+head", note
    return feat, name, note


def make_queries(n_scenes: int, seed: int, split: str = "test"):
    """Frames of ``split`` scenes -> list of (image, mask, category, cad_id, visible_fraction)."""
    cfg = SceneConfig(seed_range=SPLITS[split], n_views=1)
    renderer = Renderer(*cfg.image_size)
    vis = Renderer(cfg.image_size[0] // cfg.visibility_downscale, cfg.image_size[1] // cfg.visibility_downscale)
    degrade = DegradeConfig.preset("full")
    queries, shapes = [], {}
    for s in range(n_scenes):
        try:
            scene = make_scene([seed, s], cfg, scene_id=f"bench{s:04d}")
        except SuflecaError:  # no valid camera for this seed
            continue
        frame = render_frame(scene, renderer, 0, degrade=degrade, seed=[seed, s, 1], visibility_renderer=vis)
        by_id = {o.instance_id: o for o in scene.objects}
        for ann in frame.objects:
            o = by_id[ann.instance_id]
            cad_id = f"{o.category}/{int(o.params['seed'])}"
            shapes[cad_id] = (o.category, int(o.params["seed"]))
            mask = frame.masks == ann.instance_id
            if mask.sum() >= MIN_MASK_PIXELS:
                queries.append((frame.rgb, mask, o.category, cad_id, ann.visible_fraction))
    return queries, shapes


def library_sources(shapes: dict[str, tuple[str, int]], per_category: int, seed: int,
                    split: str = "test") -> list[CadSource]:
    rng = np.random.default_rng([seed, 7])
    lo, hi = SPLITS[split]
    chosen = dict(shapes)
    for cat in CATEGORIES:
        have = sum(1 for c, _ in chosen.values() if c == cat)
        while have < per_category:
            sd = int(rng.integers(lo, hi))
            key = f"{cat}/{sd}"
            if key not in chosen:
                chosen[key] = (cat, sd)
                have += 1
    return [CadSource(cad_id=k, mesh=make_object(c, sd).mesh, category=c) for k, (c, sd) in sorted(chosen.items())]


def rank_of(hits, cad_id: str) -> int:
    ids = [h.cad_id for h in hits]
    return ids.index(cad_id) + 1 if cad_id in ids else 10**6


def accuracy(ranks: list[int]) -> dict[str, float]:
    r = np.asarray(ranks)
    return {f"top{k}": round(float((r <= k).mean()), 4) for k in (1, 5, 10)}


def repooled(index: RetrievalIndex, p: float) -> RetrievalIndex:
    """The same index with every template re-pooled from its stored patches with exponent ``p``
    (an approximation: the stored patches are the FPS subset of the masked ones)."""
    pooled = np.stack([gem_pool(index.template_patches(t).astype(np.float32), p) for t in range(index.n_templates)])
    icfg = index.index_config.replace(pool_p=float(p))
    meta = {**index.meta, "index_config": icfg.to_dict()}
    return RetrievalIndex(meta=meta, cads=index.cads, pooled=pooled, template_cad=index.template_cad,
                          template_view=index.template_view, patch_start=index.patch_start,
                          patch_count=index.patch_count, patches=index.patches)


def scale_section(pooled: np.ndarray, queries: np.ndarray, n: int, icfg: IndexConfig, seed: int,
                  ef_search: int, k: int) -> dict:
    """HNSW vs brute force on ``n`` synthetic templates around the library's pooled descriptors."""
    rng = np.random.default_rng([seed, 11])
    base = pooled[rng.integers(len(pooled), size=n)]
    x = base + 0.35 * rng.normal(size=base.shape).astype(np.float32) / np.sqrt(base.shape[1])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    t0 = time.perf_counter()
    ann = AnnIndex.build(x, kind="hnsw", hnsw_m=icfg.hnsw_m, ef_construction=icfg.hnsw_ef_construction)
    build_s = time.perf_counter() - t0
    t_ann, t_bf, recall = [], [], []
    for q in queries:
        t0 = time.perf_counter()
        _, ids = ann.search(q[None], k, ef_search=ef_search)
        t_ann.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        _, ref = brute_force(x, q[None], k)
        t_bf.append(time.perf_counter() - t0)
        recall.append(len(set(ids[0].tolist()) & set(ref[0].tolist())) / k)
    return {"n_templates": n, "dim": int(x.shape[1]), "hnsw_m": icfg.hnsw_m,
            "ef_construction": icfg.hnsw_ef_construction, "ef_search": ef_search, "k": k,
            "build_s": round(build_s, 2), "hnsw_query_ms": round(1e3 * float(np.median(t_ann)), 3),
            "brute_force_query_ms": round(1e3 * float(np.median(t_bf)), 3),
            "speedup": round(float(np.median(t_bf) / np.median(t_ann)), 1),
            f"recall_at_{k}": round(float(np.mean(recall)), 4), "n_queries": len(queries)}


def build(sources, feat, tcfg: TemplateConfig, icfg: IndexConfig) -> tuple[RetrievalIndex, float]:
    """Build (through the on-disk path) and return the index held in memory, and the seconds taken."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        index = build_index(sources, feat, tcfg, index_config=icfg, out=Path(tmp) / "bench.idx")
        build_s = time.perf_counter() - t0
        index.patches = np.array(index.patches)  # into memory before the folder goes
    return index, build_s


LABELS = {"index": "all CADs (ANN)", "brute_force": "all CADs (brute)", "gated": "category gate",
          "coarse_only": "coarse only", "one_way": "rerank q->t only"}


def evaluate(feat, name: str, note: str | None, queries, sources, full: bool) -> tuple[dict, np.ndarray, RetrievalIndex]:
    """Accuracy and timings of one featuriser; ``full`` adds the brute-force baseline and ablations."""
    tcfg, icfg, scfg = TemplateConfig(), IndexConfig(), SearchConfig()
    print(f"featuriser: {name} ({type(feat).__name__}, {feat.weights_hash[:12]}, input {feat.input_size}, "
          f"dim {feat.dim})" + (f"; note: {note}" if note else ""), flush=True)
    index, build_s = build(sources, feat, tcfg, icfg)
    alt_p = 1.0 if icfg.pool_p != 1.0 else 3.0
    if full:
        index_alt, index_same = repooled(index, alt_p), repooled(index, icfg.pool_p)
    rows: dict[str, list[int]] = {k: [] for k in ("index", "gated")}
    if full:
        rows.update({k: [] for k in ("brute_force", "coarse_only", "one_way", "same_pool", "alt_pool")})
    t_query, t_coarse, t_coarse_bf, t_rerank, q_pooled = [], [], [], [], []
    bf_cfg, coarse_cfg, one_way_cfg = SearchConfig(exact=True), SearchConfig(rerank=False), SearchConfig(symmetric=False)
    agree = 0
    for img, mask, cat, cad_id, _ in queries:
        tm: dict[str, float] = {}
        t0 = time.perf_counter()
        q = describe_query(img, mask, index, featurizer=feat, config=scfg)
        hits = search(q, index, category=None, top=10, config=scfg, timings=tm)
        t_query.append(time.perf_counter() - t0)
        t_coarse.append(tm["coarse_ms"])
        t_rerank.append(tm["rerank_ms"])
        q_pooled.append(q.pooled)
        rows["index"].append(rank_of(hits, cad_id))
        rows["gated"].append(rank_of(search(q, index, category=cat, top=10, config=scfg), cad_id))
        if not full:
            continue
        tb: dict[str, float] = {}
        hits_bf = search(q, index, category=None, top=10, config=bf_cfg, timings=tb)
        t_coarse_bf.append(tb["coarse_ms"])
        agree += [h.cad_id for h in hits] == [h.cad_id for h in hits_bf]
        rows["brute_force"].append(rank_of(hits_bf, cad_id))
        rows["coarse_only"].append(rank_of(search(q, index, category=None, top=10, config=coarse_cfg), cad_id))
        rows["one_way"].append(rank_of(search(q, index, category=None, top=10, config=one_way_cfg), cad_id))
        rows["same_pool"].append(rank_of(search(q, index_same, category=None, top=10, config=scfg), cad_id))
        q_alt = describe_query(img, mask, index_alt, featurizer=feat, config=scfg)
        rows["alt_pool"].append(rank_of(search(q_alt, index_alt, category=None, top=10, config=scfg), cad_id))

    acc = {k: accuracy(v) for k, v in rows.items()}
    result = {
        **acc["index"],
        "query_ms": round(float(np.median(t_query)) * 1e3, 2),
        "build_s_per_cad": round(build_s / index.n_cads, 3),
        "n_cads": index.n_cads,
        "n_templates": index.n_templates,
        "n_queries": len(queries),
        "featurizer": name, "featurizer_class": type(feat).__name__, "weights_hash": feat.weights_hash,
        "featurizer_note": note,
        "gated": acc["gated"],
        "coarse_ms": round(float(np.median(t_coarse)), 3),
        "rerank_ms": round(float(np.median(t_rerank)), 2),
        "build_s": round(build_s, 1),
    }
    labels = dict(LABELS)
    if full:
        labels.update({"same_pool": f"GeM p={icfg.pool_p:g} (repooled)", "alt_pool": f"GeM p={alt_p:g} (repooled)"})
        result.update({
            "brute_force": acc["brute_force"], "coarse_only": acc["coarse_only"],
            "rerank_query_to_template_only": acc["one_way"],
            f"pool_p_{icfg.pool_p:g}_from_stored_patches": acc["same_pool"],
            f"pool_p_{alt_p:g}_from_stored_patches": acc["alt_pool"],
            "brute_force_same_top10": round(agree / len(queries), 4),
            "coarse_brute_force_ms": round(float(np.median(t_coarse_bf)), 3),
            "coarse_speed_ratio": round(float(np.median(t_coarse_bf) / np.median(t_coarse)), 2),
            "ann_kind": sorted({index.ann_kind(c) for c in index.categories}),
            "template_config": tcfg.to_dict(), "index_config": icfg.to_dict(), "search_config": scfg.to_dict(),
        })
    print(f"\n{name}: {'':<14}{'top1':>7}{'top5':>7}{'top10':>7}")
    for key, label in labels.items():
        if key in acc:
            a = acc[key]
            print(f"  {label:<22}{a['top1']:>7.3f}{a['top5']:>7.3f}{a['top10']:>7.3f}")
    line = f"  query {result['query_ms']:.1f} ms median (coarse {result['coarse_ms']:.2f} ms"
    if full:
        line += (f" via index vs {result['coarse_brute_force_ms']:.2f} ms brute force, "
                 f"x{result['coarse_speed_ratio']}")
    line += f"; rerank {result['rerank_ms']:.1f} ms)"
    if full:
        line += f"; same top-10 as brute force in {result['brute_force_same_top10']:.0%}"
    print(line)
    print(f"  build {result['build_s_per_cad']:.3f} s per CAD ({index.n_cads} CADs, {index.n_templates} templates)\n",
          flush=True)
    return result, np.stack(q_pooled), index


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="auto", help="featuriser: auto (the shipped model, else the silhouette "
                    "baseline), silhouette, random, default, or a model file")
    ap.add_argument("--head", default="auto", help="retrieval head on the model: auto (the shipped head when it "
                    "fits), none, or a head file")
    ap.add_argument("--peers", nargs="*", default=["nohead", "random"], help="featurisers also evaluated (accuracy, "
                    "speed); nohead = the main model without its retrieval head")
    ap.add_argument("--scenes", type=int, default=48, help="query scenes (one frame each)")
    ap.add_argument("--per-category", type=int, default=24, help="minimum CADs per category in the library")
    ap.add_argument("--scale-templates", type=int, default=240_000, help="0 skips the scale section")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", default="test", choices=["test", "val"], help="shape seeds and scenes of this "
                    "split (val: for choosing settings without looking at the test split)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "retrieval.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

    t0 = time.perf_counter()
    queries, shapes = make_queries(args.scenes, args.seed, args.split)
    t_scenes = time.perf_counter() - t0
    sources = library_sources(shapes, args.per_category, args.seed, args.split)
    print(f"{len(queries)} queries from {args.scenes} frames ({t_scenes:.0f} s); library {len(sources)} CADs")

    feat, name, note = pick_featurizer(args.model, args.head)
    result, q_pooled, index = evaluate(feat, name, note, queries, sources, full=True)
    result["split"] = args.split
    result["machine"] = f"{platform.machine()} {os.cpu_count()} cores (shared), torch {torch.__version__}"
    if args.scale_templates > 0:
        print(f"scale: HNSW over {args.scale_templates} synthetic templates ...", flush=True)
        icfg, scfg = IndexConfig(), SearchConfig()
        result["scale"] = scale_section(index.pooled, q_pooled, args.scale_templates, icfg, args.seed,
                                        scfg.ef_search, scfg.coarse_k)
        sc = result["scale"]
        recall = sc["recall_at_{}".format(sc["k"])]
        print(f"scale {sc['n_templates']} templates: HNSW {sc['hnsw_query_ms']:.2f} ms vs brute force "
              f"{sc['brute_force_query_ms']:.2f} ms (x{sc['speedup']}), recall@{sc['k']} {recall:.4f}, "
              f"build {sc['build_s']:.0f} s")
    del index
    peers = {}
    for spec in args.peers:
        if spec == "nohead":
            if not isinstance(feat, HeadFeaturizer):
                continue
            pf, pname, pnote = feat.base, name.removesuffix("+head"), note
        elif spec == name:
            continue
        else:
            pf, pname, pnote = pick_featurizer(spec)
        keep = ("top1", "top5", "top10", "gated", "query_ms", "build_s_per_cad", "weights_hash", "featurizer_class")
        peers[pname] = {k: v for k, v in evaluate(pf, pname, pnote, queries, sources, full=False)[0].items()
                        if k in keep}
    result["peers"] = peers
    print(f"\n{'featuriser':<22}{'top1':>7}{'top5':>7}{'top10':>7}{'gated5':>8}{'query ms':>10}{'x time':>8}")
    for pname, r in [(name, result), *peers.items()]:
        print(f"{pname:<22}{r['top1']:>7.3f}{r['top5']:>7.3f}{r['top10']:>7.3f}{r['gated']['top5']:>8.3f}"
              f"{r['query_ms']:>10.1f}{r['query_ms'] / result['query_ms']:>8.2f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
