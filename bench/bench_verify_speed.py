"""Speed of render-and-compare verification and of verified retrieval: the previous implementation
and the current one, interleaved in one process, with their accuracies (issue #28, items 2 and 3).

    .venv/bin/python bench/bench_verify_speed.py                     # every part, the default splits
    .venv/bin/python bench/bench_verify_speed.py --parts verify --splits val real_assets --limit 150
    .venv/bin/python bench/bench_verify_speed.py --parts retrieval --frames 100 --candidates 1,2,3

Variants (every alignment runs each of them on the same instance, one after the other, the order
alternating from one instance to the next):

- ``baseline``: verification as it was before the issue: the refinement's ICP pairs from scipy
  k-d trees and its Gauss-Newton steps from ``geometry.procrustes.gauss_newton_plane_step`` over
  (M,3,9) Jacobians (``reference_icp_round`` below, the previous ``refine.icp_round`` loop),
  ``verify.render.refine_min_gain: 0`` (every round until the score stops rising),
  ``verify.refine_candidates: 0`` (every candidate CAD verified in full), the crop and tolerance made
  again for each candidate;
- ``compiled``: the current ICP (``verification.icp``: grid nearest neighbours and the normal
  equations in one compiled call per round) with the baseline's settings: the same poses;
- ``new``: the current defaults (``refine_min_gain``, ``refine_candidates``, ``candidates_min_gain``).

Parts:

- ``verify``: each split's annotated instances aligned with their own CAD (``Aligner.align``);
  per variant the median of the ``verify`` stage and of the whole alignment (wall ms, as
  ``timings_ms`` has them), the median CPU ms of the call, and ``inst_acc`` (20 cm / 20 deg / 20 %,
  symmetry-aware, every instance with a mask counted); ratios against ``baseline``.
- ``retrieval``: verified retrieval at K = ``--k`` (default ``DEFAULT_VERIFY_TOP``) on the val
  split as ``bench/bench_retrieval_verified.py`` runs it (an index of the split's CADs, the shipped
  model and retrieval head, category given), ``baseline`` against ``compiled`` and ``new`` (or each
  ``--candidates`` value of ``refine_candidates``): top-1 (the chosen CAD is the instance's own),
  ``inst_acc`` of the chosen CAD's pose, the median ms per instance (retrieval, the shared
  observation work once, each candidate's own alignment; pools built beforehand).
- ``demo``: the demo scene's instances (``bench/bench_pipeline.py``'s), median ms per stage.

Wall times on a shared machine are noisy: compare the ratios, measured side by side. Writes
``bench/results/verify_speed.json`` (``--out``; an existing file's other parts are kept).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

import sufleca.pipeline as pipeline_module
import sufleca.verification.refine as refine_module
from sufleca.config import DEFAULT_VERIFY_TOP, AlignerConfig
from sufleca.data.dataset import FrameDataset
from sufleca.eval.errors import AccuracyConfig, pose_errors
from sufleca.geometry.procrustes import gauss_newton_plane_step
from sufleca.models.registry import load_featurizer
from sufleca.pipeline import Aligner
from sufleca.types import Observation, Transform9D
from sufleca.verification.refine import (
    MIN_PAIRS,
    POINT_REGULARISER,
    SILHOUETTE_PULL,
    ObservedPoints,
    PairSet,
    VisibleSurface,
)

ROOT = Path(__file__).resolve().parent.parent
SPLITS = {"val": "../datasets/val", "real_assets": "../datasets/real_assets", "mono": "../datasets/test"}
BASELINE_SETTINGS = {"verify": {"refine_candidates": 0, "render": {"refine_min_gain": 0.0}}}
STAGES = ("featurize", "render_select", "match", "filter", "ransac", "verify", "total")


# ---------------------------------------------------------------------------------- the baseline
def reference_pairs(surf: VisibleSurface, obs: ObservedPoints, tree_X: cKDTree, T: Transform9D, *, radius: float,
                    silhouette_weight: float) -> PairSet | None:
    """The previous ``refine.surface_pairs``: both nearest-neighbour searches by scipy k-d trees."""
    P, X = surf.P, obs.X
    X_uncovered = ~surf.covered[obs.pix[:, 1], obs.pix[:, 0]]
    Q = T.apply(P)
    N_T = surf.N @ (T.R @ surf.R_render.T).T
    d_om, j = cKDTree(Q).query(X, k=1)
    d_mo, i = tree_X.query(Q, k=1)
    use_o = (d_om <= radius) | X_uncovered
    use_m = ((d_mo <= radius) & ~surf.free) | surf.free
    sil = np.concatenate([X_uncovered[use_o], surf.free[use_m]])
    if len(sil) < MIN_PAIRS:
        return None
    p = np.concatenate([P[j[use_o]], P[use_m]])
    q_m = np.where(surf.free[:, None], surf.Q_free, X[np.minimum(i, len(X) - 1)])
    q = np.concatenate([X[use_o], q_m[use_m]])
    n = np.concatenate([N_T[j[use_o]], N_T[use_m]])
    return PairSet(p, q, n, np.where(sil, 0.0, 1.0), np.where(sil, silhouette_weight, POINT_REGULARISER))


def reference_icp_round(surf: VisibleSurface, obs: ObservedPoints, T_cam_from_cad: Transform9D, *, radius: float,
                        steps: int, silhouette_weight: float = SILHOUETTE_PULL) -> Transform9D:
    """The previous ICP of one refinement round (``refine.icp_round``'s reference)."""
    tree_X = cKDTree(obs.X)
    T = T_cam_from_cad
    for _ in range(steps):
        pairs = reference_pairs(surf, obs, tree_X, T, radius=radius, silhouette_weight=silhouette_weight)
        if pairs is None:
            break
        T = gauss_newton_plane_step(pairs.p, pairs.q, pairs.n, T, plane_weight=pairs.plane_weight,
                                    point_weight=pairs.point_weight)
    return T


@contextlib.contextmanager
def implementation(variant: str) -> Iterator[None]:
    """The previous implementation for ``baseline`` (its ICP, no render target shared by candidates)."""
    if variant != "baseline":
        yield
        return
    icp, target = refine_module.icp_round, pipeline_module.render_target
    refine_module.icp_round = reference_icp_round
    pipeline_module.render_target = lambda *a, **k: None
    try:
        yield
    finally:
        refine_module.icp_round, pipeline_module.render_target = icp, target


def aligners(model: Any, pools: Path, candidates: list[int] | None = None) -> dict[str, tuple[str, Aligner]]:
    """name -> (implementation, Aligner) of the variants (module doc)."""
    base = AlignerConfig.from_dict(BASELINE_SETTINGS)
    out = {"baseline": ("baseline", Aligner(base, model=model, pool_cache=pools)),
           "compiled": ("current", Aligner(base, model=model, pool_cache=pools)),
           "new": ("current", Aligner(AlignerConfig(), model=model, pool_cache=pools))}
    for n in candidates or []:
        out[f"new_candidates{n}"] = ("current", Aligner(AlignerConfig.from_dict({"verify": {"refine_candidates": n}}),
                                                          model=model, pool_cache=pools))
    return out


def _interleaved(names: list[str], i: int) -> list[str]:
    return names if i % 2 == 0 else names[::-1]


def _acc(poses: list, gts: list, syms: list) -> float:
    acc = AccuracyConfig()
    return round(100.0 * float(np.mean(pose_errors(poses, gts, syms, acc).correct(acc))), 2) if gts else float("nan")


def _instances(ds: FrameDataset, limit: int | None, frames: int | None = None) -> Iterator[tuple[Any, Any, np.ndarray]]:
    n = 0
    for fi in range(min(len(ds), frames or len(ds))):
        frame = ds[fi]
        for o in frame.objects:
            mask = frame.masks == o.instance_id
            if not mask.any():
                continue
            if limit is not None and n >= limit:
                return
            n += 1
            yield frame, o, mask


# ---------------------------------------------------------------------------------- the parts
def run_verify_split(name: str, root: Path, variants: dict[str, tuple[str, Aligner]], limit: int | None) -> dict:
    """The ``verify`` part on one split."""
    ds = FrameDataset(root)
    names = list(variants)
    rows: dict[str, dict[str, list]] = {v: {"ms": [], "cpu": [], "poses": []} for v in names}
    gts, syms = [], []
    for i, (frame, o, mask) in enumerate(_instances(ds, limit)):
        obs, mesh = Observation(frame.rgb, frame.depth, mask, frame.camera), ds.load_mesh(o.mesh_file)
        for v in names:
            variants[v][1].pool_for(mesh)  # pools are offline work
        for v in _interleaved(names, i):
            impl, aligner = variants[v]
            with implementation(impl):
                t = time.process_time()
                r = aligner.align(obs, mesh)
                rows[v]["cpu"].append((time.process_time() - t) * 1e3)
            rows[v]["ms"].append(r.timings_ms)
            rows[v]["poses"].append(r.T_cam_from_cad if r.ok else None)
        gts.append(o.T_cam_from_cad)
        syms.append(o.symmetry)
    out: dict[str, Any] = {"n_instances": len(gts), "data": root.name, "variants": {}}
    for v in names:
        ms = rows[v]["ms"]
        out["variants"][v] = {"median_ms": {k: round(statistics.median([m.get(k, 0.0) for m in ms]), 2) for k in STAGES},
                              "median_cpu_ms": round(statistics.median(rows[v]["cpu"]), 2),
                              "inst_acc": _acc(rows[v]["poses"], gts, syms)}
    base = rows["baseline"]["poses"]
    for v in names:
        same = [(a is None) == (b is None) and (a is None or np.allclose(a.matrix(), b.matrix(), atol=1e-6))
                for a, b in zip(base, rows[v]["poses"])]
        out["variants"][v]["same_pose_as_baseline"] = int(sum(same))
    return out


def coarse_score(result: Any, all_views: bool = False) -> float:
    """The total the coarse pass gives a candidate, read from its full verification: the best total of
    the hypotheses of its selected view (the first fitted view; ``all_views``: of every fitted view),
    before refinement; -inf without."""
    from sufleca.verification import RenderOutcome

    ver = result.verification
    if not result.ok or not isinstance(ver, RenderOutcome) or not ver.fitted:
        return -np.inf
    first = ver.fitted[0].view
    totals = [round(h.total, 6) for h in ver.hypotheses if (all_views or h.view == first) and np.isfinite(h.total)]
    return max(totals) if totals else -np.inf


def simulated_choice(full: list[float], coarse: list[float], n: int) -> int | None:
    """The candidate coarse-to-fine with ``refine_candidates`` = n chooses, from every candidate's full
    score and coarse score: the best full score among the n best by coarse score (ties: the earlier)."""
    order = sorted(range(len(full)), key=lambda i: (-coarse[i], i))[:n] if n > 0 else list(range(len(full)))
    best, key = None, -np.inf
    for i in sorted(order):
        if full[i] > key:
            best, key = i, full[i]
    return best


def run_retrieval(root: Path, variants: dict[str, tuple[str, Aligner]], *, k: int, frames: int, work: Path,
                  model: Any, simulate: list[int] | None = None, save: Any = None) -> dict:
    """The ``retrieval`` part (module doc) on one split."""
    from sufleca.retrieval import CadSource, build_index, load_index, retrieve
    from sufleca.retrieval.head import retrieval_featurizer

    ds = FrameDataset(root)
    cats: dict[str, str] = {}
    for i in range(len(ds)):
        for o in ds[i].objects:
            cats[o.mesh_file] = o.category
    feat = retrieval_featurizer(model, "auto")
    idx_path = work / f"{root.name}.idx"
    if idx_path.exists():
        index = load_index(idx_path, feat)
    else:
        sources = [CadSource(cad_id=Path(m).stem, path=str(root / m), category=c) for m, c in sorted(cats.items())]
        index = build_index(sources, feat, out=idx_path, progress=True)
    names = list(variants)
    rows: dict[str, dict[str, list]] = {v: {"ms": [], "top1": [], "poses": []} for v in names}
    sims: dict[str, dict[str, list]] = {n: {"top1": [], "poses": []} for n in simulate or []}
    gts, syms = [], []

    def summary() -> dict:
        out: dict[str, Any] = {"k": k, "n_instances": len(gts), "frames": frames, "data": root.name, "variants": {}}
        for v in names:
            out["variants"][v] = {"top1_same_category": round(float(np.mean(rows[v]["top1"])), 4),
                                  "inst_acc": _acc(rows[v]["poses"], gts, syms),
                                  "median_ms": round(statistics.median(rows[v]["ms"]), 1)}
        if sims:  # coarse-to-fine without refine_min_gain, chosen from the baseline's full verification
            out["simulated_from_baseline"] = {n: {"top1_same_category": round(float(np.mean(r["top1"])), 4),
                                                       "inst_acc": _acc(r["poses"], gts, syms)}
                                              for n, r in sims.items()}
        return out

    for i, (frame, o, mask) in enumerate(_instances(ds, None, frames)):
        obs = Observation(frame.rgb, frame.depth, mask, frame.camera)
        t = time.perf_counter()
        hits = retrieve(frame.rgb, mask, index, featurizer=feat, category=o.category, top=k)
        t_ret = (time.perf_counter() - t) * 1e3
        meshes = [ds.load_mesh(Path(h.mesh_path).relative_to(root).as_posix()) for h in hits]
        for m in meshes:
            variants[names[0]][1].pool_for(m)
        for v in _interleaved(names, i):
            impl, aligner = variants[v]
            with implementation(impl):
                results, chosen = aligner.align_candidates(obs, meshes)
            shared = results[0].timings_ms.get("featurize", 0.0)
            own = sum(max(r.timings_ms.get("total", 0.0) - shared, 0.0) for r in results)
            rows[v]["ms"].append(t_ret + shared + own)
            rows[v]["top1"].append(chosen is not None and Path(hits[chosen].mesh_path).stem == Path(o.mesh_file).stem)
            rows[v]["poses"].append(results[chosen].T_cam_from_cad if chosen is not None else None)
            if v == "baseline":
                full = [pipeline_module.candidate_score(r) for r in results]
                coarse = {a: [coarse_score(r, a) for r in results] for a in (False, True)}
                for n, r in sims.items():  # "a<n>": the coarse pass over every view's fit
                    j = simulated_choice(full, coarse[n.startswith("a")], int(n.lstrip("a")))
                    r["top1"].append(j is not None and Path(hits[j].mesh_path).stem == Path(o.mesh_file).stem)
                    r["poses"].append(results[j].T_cam_from_cad if j is not None else None)
        gts.append(o.T_cam_from_cad)
        syms.append(o.symmetry)
        print(f"\r{root.name}: {i + 1} instances", end="", file=sys.stderr, flush=True)
        if save is not None and (i + 1) % 20 == 0:
            save(summary())
    print(file=sys.stderr)
    return summary()


def run_demo(variants: dict[str, tuple[str, Aligner]], repeats: int = 3) -> dict:
    """The ``demo`` part: the demo scene's instances, ``repeats`` times, median ms per stage."""
    from sufleca.demo import DEMO_SEED, make_demo_frame

    frame, meshes = make_demo_frame(DEMO_SEED)
    objs = [o for o in frame.objects if np.any(frame.masks == o.instance_id)]
    cads = [meshes[o.instance_id] for o in objs]
    masks = [frame.masks == o.instance_id for o in objs]
    names = list(variants)
    for v in names:
        impl, aligner = variants[v]
        with implementation(impl):
            aligner.align_many(frame.rgb, frame.depth, frame.camera, masks=masks[:1], cads=cads[:1])  # warm-up
    ms: dict[str, list] = {v: [] for v in names}
    for rep in range(repeats):
        for v in _interleaved(names, rep):
            impl, aligner = variants[v]
            with implementation(impl):
                ms[v] += [r.timings_ms for r in aligner.align_many(frame.rgb, frame.depth, frame.camera, masks=masks,
                                                                     cads=cads)]
    return {"n_instances": len(objs), "repeats": repeats, "scene_seed": DEMO_SEED, "variants": {
        v: {"median_ms": {k: round(statistics.median([m.get(k, 0.0) for m in ms[v]]), 2) for k in STAGES}}
        for v in names}}


# ---------------------------------------------------------------------------------- the report
def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b else "-"


def print_verify(name: str, res: dict) -> None:
    base = res["variants"]["baseline"]
    print(f"\n{name} ({res['n_instances']} instances): median ms per instance, ratio to baseline")
    print(f"{'variant':<20}{'verify':>8}{'x':>6}{'total':>8}{'x':>6}{'cpu':>8}{'x':>6}{'inst_acc':>10}{'same pose':>11}")
    for v, r in res["variants"].items():
        mv, mt, mc = r["median_ms"]["verify"], r["median_ms"]["total"], r["median_cpu_ms"]
        print(f"{v:<20}{mv:>8.1f}{_ratio(mv, base['median_ms']['verify']):>6}{mt:>8.1f}"
              f"{_ratio(mt, base['median_ms']['total']):>6}{mc:>8.1f}{_ratio(mc, base['median_cpu_ms']):>6}"
              f"{r['inst_acc']:>10.2f}{r['same_pose_as_baseline']:>11}")


def print_retrieval(res: dict) -> None:
    base = res["variants"]["baseline"]
    print(f"\nverified retrieval K = {res['k']}, {res['data']} ({res['n_instances']} instances)")
    print(f"{'variant':<20}{'top-1':>8}{'inst_acc':>10}{'median ms':>11}{'x':>6}")
    for v, r in res["variants"].items():
        print(f"{v:<20}{r['top1_same_category']:>8.3f}{r['inst_acc']:>10.2f}{r['median_ms']:>11.0f}"
              f"{_ratio(r['median_ms'], base['median_ms']):>6}")


def print_demo(res: dict) -> None:
    names = list(res["variants"])
    base = res["variants"]["baseline"]["median_ms"]
    print(f"\ndemo scene ({res['n_instances']} instances x {res['repeats']}): median ms per stage")
    print(f"{'stage':<14}" + "".join(f"{v:>12}" for v in names) + f"{'new / base':>12}")
    for k in STAGES:
        print(f"{k:<14}" + "".join(f"{res['variants'][v]['median_ms'][k]:>12.1f}" for v in names)
              + f"{_ratio(res['variants']['new']['median_ms'][k], base[k]):>12}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="verify,retrieval,demo", help="comma-separated: verify, retrieval, demo")
    ap.add_argument("--splits", nargs="+", default=list(SPLITS), help=f"verify part: of {list(SPLITS)}")
    ap.add_argument("--limit", type=int, default=150, help="verify part: instances per split")
    ap.add_argument("--frames", type=int, default=100, help="retrieval part: frames of the val split")
    ap.add_argument("--k", type=int, default=DEFAULT_VERIFY_TOP, help="retrieval part: candidates")
    ap.add_argument("--candidates", default="", help="retrieval part: these refine_candidates values instead "
                    "of the default's")
    ap.add_argument("--simulate", default="", help="retrieval part: coarse-to-fine with these refine_candidates "
                    "values (0: all; aN: a coarse pass over every view's fit) chosen from the baseline's full "
                    "verification of every candidate")
    ap.add_argument("--work", default="bench_out/verify_speed", help="folder for the retrieval index")
    ap.add_argument("--pools", default="bench_out/verify/pools", help="render pools (bench_verify.py's by default)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "verify_speed.json"))
    args = ap.parse_args()
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    out_path = Path(args.out)
    result = json.loads(out_path.read_text()) if out_path.is_file() else {}
    model = load_featurizer(None)
    t0 = time.perf_counter()

    def write(res: dict) -> None:
        res.update({"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "cpus": os.cpu_count(),
                    "load_average": [round(x, 2) for x in os.getloadavg()], "model": model.weights_hash,
                    "seconds_last_run": round(time.perf_counter() - t0, 1),
                    "command": "python bench/bench_verify_speed.py " + " ".join(sys.argv[1:])})
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps(res, indent=1) + "\n")

    if "verify" in parts:
        variants = aligners(model, Path(args.pools))
        for name in args.splits:
            res = run_verify_split(name, (ROOT / SPLITS[name]).resolve(), variants, args.limit)
            result.setdefault("verify", {})[name] = res
            write(result)
            print_verify(name, res)
    if "retrieval" in parts:
        cands = [int(c) for c in args.candidates.split(",") if c.strip()]
        variants = aligners(model, Path(args.pools), cands)
        if cands:
            variants.pop("new")

        def save(res: dict) -> None:
            result["retrieval"] = res
            write(result)

        sims = [c.strip() for c in args.simulate.split(",") if c.strip()]
        res = run_retrieval((ROOT / SPLITS["val"]).resolve(), variants, k=args.k, frames=args.frames, work=work,
                            model=model, simulate=sims, save=save)
        save(res)
        print_retrieval(res)
    if "demo" in parts:
        res = run_demo(aligners(model, Path(args.pools)))
        result["demo"] = res
        write(result)
        print_demo(res)
    write(result)
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
