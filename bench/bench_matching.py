"""Benchmark of the correspondence engine (render selection, matching, filtering, clique).

Run: ``.venv/bin/python bench/bench_matching.py [--quick]``; writes bench/results/matching.json.

1. Per-instance time at the default sizes: render selection of 512 target descriptors against
   6 views of 512 (dim 384); mutual k-NN matching of 1024 target and 1024 source points (dim 384)
   with the FPS cap to 256; filtering (scale mode, consensus graph, clique, gate) of 256
   correspondences. Medians over repetitions.
2. Clique quality and speed against an exact peer (cliquematch, with a time limit, since exact
   solvers can take minutes on graphs with a big inlier clique) on consensus graphs (beta = 0.25)
   of 256 synthetic correspondences at 50-95% outliers. Where the peer does not finish, the
   reference is our own search run without a budget to completion (exact, and cross-checked
   against the peer wherever the peer finishes).
3. Inlier precision/recall of the gated set at outlier ratios 0.5, 0.8, 0.9, 0.95.

Synthetic correspondences: a ~1 m box-shaped object (points on its faces), a random 9D transform
(scale 0.5-2, anisotropy max/min up to 1.3), inliers with 5 mm noise; outliers pair a source point
with the target of another point of the same object (wrong matches on the object).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # torch (FPS) on a shared, busy CPU

import numpy as np
from tqdm import tqdm

from sufleca.config import FilterConfig, MatcherConfig
from sufleca.geometry.transforms import random_rotation
from sufleca.matching import consistency, filter_correspondences, match, max_clique, select_view
from sufleca.types import Correspondences

RESULTS = Path(__file__).resolve().parent / "results" / "matching.json"


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def synthetic_correspondences(rng, n=256, outlier_ratio=0.9, aniso_max=1.3, noise=0.005):
    """(Correspondences, inlier mask (n,), scales (3,)) under a random 9D transform (see module doc)."""
    extent = np.array([1.0, 0.6, 0.8])
    m = 4 * n
    face = rng.integers(0, 6, m)
    P = rng.uniform(-0.5, 0.5, (m, 3))
    P[np.arange(m), face % 3] = np.where(face < 3, -0.5, 0.5)
    P *= extent
    a = rng.uniform(1.0, aniso_max)
    s = rng.uniform(0.5, 2.0) * rng.permutation([1.0, a, rng.uniform(1.0, a)])
    R = random_rotation(rng)
    t = rng.uniform(-1, 1, 3) + np.array([0.0, 0.0, 3.0])
    Q = (P * s) @ R.T + t
    n_in = round(n * (1 - outlier_ratio))
    p, q = P[:n].copy(), Q[:n].copy()
    q[n_in:] = Q[rng.choice(np.arange(n, m), n - n_in, replace=False)]
    q += rng.normal(0.0, noise, q.shape)
    perm = rng.permutation(n)
    inlier = (np.arange(n) < n_in)[perm]
    corr = Correspondences(q[perm], p[perm], np.linspace(1, 0.5, n), np.arange(n), perm.astype(np.int64))
    return corr, inlier, s


def _times_ms(fn, reps: int) -> list[float]:
    fn()  # warm-up (numba cache load, BLAS threads)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return times


def bench_per_instance(rng, reps: int) -> dict:
    d = 384
    views = _unit(rng.standard_normal((6, 512, d)))
    target_sel = _unit(views[3, :512] + 0.05 * rng.standard_normal((512, d)))
    # matching: 60% of the targets have a noisy counterpart among the sources, the rest are random
    nt = ns = 1024
    target = _unit(rng.standard_normal((nt, d)))
    source = _unit(rng.standard_normal((ns, d)))
    shared = int(0.6 * nt)
    perm = rng.permutation(ns)[:shared]
    source[perm] = _unit(target[:shared] + 0.04 * rng.standard_normal((shared, d)))
    q_cam = rng.uniform(-0.5, 0.5, (nt, 3)) + np.array([0, 0, 3.0])
    p_cad = rng.uniform(-0.5, 0.5, (ns, 3))
    mcfg = MatcherConfig()
    n_matches = len(match(target, source, q_cam, p_cad, mcfg))
    fcfg = FilterConfig()
    filt_inputs = [synthetic_correspondences(rng, outlier_ratio=r)[0] for r in (0.5, 0.7, 0.8, 0.9, 0.95)]
    target_sel_1024 = _unit(np.concatenate([views[3], views[3]]) + 0.05 * rng.standard_normal((1024, d)))
    times = {
        "render_select": _times_ms(lambda: select_view(target_sel, views), reps),
        "render_select_1024_targets": _times_ms(lambda: select_view(target_sel_1024, views), reps),
        "match": _times_ms(lambda: match(target, source, q_cam, p_cad, mcfg), reps),
        # pooled over filter inputs at 50-95% outliers
        "filter": [t for c in filt_inputs
                   for t in _times_ms(lambda c=c: filter_correspondences(c, fcfg), max(3, reps // 5))],
    }
    out = {k: statistics.median(v) for k, v in times.items()}
    out["total"] = out["render_select"] + out["match"] + out["filter"]  # 512 selection targets
    out["n_matches"] = n_matches
    out["min"] = {k: min(v) for k, v in times.items()}
    out["min"]["total"] = out["min"]["render_select"] + out["min"]["match"] + out["min"]["filter"]
    return out


def bench_clique(rng, n_graphs: int, peer_time_limit: float) -> dict:
    import cliquematch

    ratios, ratios_all, ours_ms, peer_ms, done_ours_ms, done_peer_ms = [], [], [], [], [], []
    peer_done = ours_exact = agree = 0
    for g in tqdm(range(n_graphs), desc="clique vs cliquematch"):
        ratio = 0.5 + 0.45 * g / max(1, n_graphs - 1)
        corr, _, _ = synthetic_correspondences(rng, outlier_ratio=ratio)
        scale = consistency.scale_mode(corr.q_cam, corr.p_cad)
        adj = consistency.consensus_graph(corr.q_cam, corr.p_cad, scale, 0.25)
        t0 = time.perf_counter()
        ours = max_clique(adj, budget=20000)
        ours_ms.append(1e3 * (time.perf_counter() - t0))
        ours_exact += ours.exact
        t0 = time.perf_counter()
        graph = cliquematch.Graph.from_matrix(adj)
        peer = graph.get_max_clique(time_limit=peer_time_limit)
        peer_ms.append(1e3 * (time.perf_counter() - t0))
        if graph.search_done:
            peer_done += 1
            ratios.append(ours.size / len(peer))
            done_ours_ms.append(ours_ms[-1])
            done_peer_ms.append(peer_ms[-1])
            reference = len(peer)
        else:
            full = max_clique(adj, budget=10**9)
            assert full.exact
            reference = max(full.size, len(peer))
        agree += ours.size == reference
        ratios_all.append(ours.size / reference)
    return {
        "size_ratio_vs_exact": float(np.mean(ratios)) if ratios else None,
        "size_ratio_vs_reference_all": float(np.mean(ratios_all)),
        "median_ms": statistics.median(ours_ms),
        "max_ms": max(ours_ms),
        "exact_median_ms": statistics.median(peer_ms),
        "speedup_at_median": statistics.median(peer_ms) / statistics.median(ours_ms),
        "median_ms_where_peer_finished": statistics.median(done_ours_ms) if done_ours_ms else None,
        "exact_median_ms_where_peer_finished": statistics.median(done_peer_ms) if done_peer_ms else None,
        "exact_peer": f"cliquematch (get_max_clique, time_limit={peer_time_limit:g} s)",
        "n_graphs": n_graphs,
        "n_peer_finished": peer_done,
        "n_ours_exact_within_budget": int(ours_exact),
        "n_ours_equal_reference": int(agree),
    }


def bench_inliers(rng, n_instances: int) -> list[dict]:
    rows = []
    cfg = FilterConfig()
    for ratio in (0.5, 0.8, 0.9, 0.95):
        tp = kept = inliers = 0
        scale_err = []
        for _ in range(n_instances):
            corr, inl, s = synthetic_correspondences(rng, outlier_ratio=ratio)
            out, info = filter_correspondences(corr, cfg)
            mask = np.isin(corr.target_idx, out.target_idx)
            tp += int((mask & inl).sum())
            kept += int(mask.sum())
            inliers += int(inl.sum())
            scale_err.append(abs(info.scale / s.mean() - 1) if info.scale is not None else np.inf)
        rows.append({"outlier_ratio": ratio, "precision": tp / kept, "recall": tp / inliers,
                     "input_inlier_ratio": inliers / (n_instances * 256),
                     "mean_kept": kept / n_instances,
                     "scale_err_median": float(np.median(scale_err)),
                     "scale_within_10pct": float(np.mean(np.asarray(scale_err) < 0.10))})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and graphs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--peer-time-limit", type=float, default=2.0, help="seconds per graph for the peer")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    load_before = os.getloadavg()[0]
    per = bench_per_instance(rng, reps=10 if args.quick else 40)
    clique = bench_clique(rng, n_graphs=20 if args.quick else 100, peer_time_limit=args.peer_time_limit)
    inliers = bench_inliers(rng, n_instances=8 if args.quick else 25)
    result = {
        "per_instance_ms": per,
        "clique": clique,
        "inliers": inliers,
        "targets": {"per_instance_total_ms": 30.0, "clique_size_ratio": 0.98, "clique_speedup": 5.0,
                    "precision_at_0.9": 0.95, "recall_at_0.9": 0.8},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "load_avg_1min_start": load_before, "load_avg_1min_end": os.getloadavg()[0]},
    }
    print(f"\nper instance (median ms; load average {load_before:.1f} -> {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} CPUs)")
    print(f"  {'render_select':<16}{per['render_select']:8.2f}   (512 target points; 1024: "
          f"{per['render_select_1024_targets']:.2f})")
    print(f"  {'match':<16}{per['match']:8.2f}   ({per['n_matches']} correspondences)")
    print(f"  {'filter':<16}{per['filter']:8.2f}")
    print(f"  {'total':<16}{per['total']:8.2f}   target <= 30   (sum of the fastest runs: "
          f"{per['min']['total']:.2f})")
    print(f"\nclique on {clique['n_graphs']} consensus graphs (beta 0.25, 256 corr., 50-95% outliers)")
    r = clique["size_ratio_vs_exact"]
    print(f"  size ratio vs exact peer  {'n/a' if r is None else f'{r:.4f}'} "
          f"(on the {clique['n_peer_finished']} graphs the peer finished)   target >= 0.98")
    print(f"  size ratio vs reference   {clique['size_ratio_vs_reference_all']:.4f} (all graphs)")
    print(f"  ours exact within budget  {clique['n_ours_exact_within_budget']}/{clique['n_graphs']}")
    print(f"  median ms ours / peer     {clique['median_ms']:.3f} / {clique['exact_median_ms']:.3f}"
          f"  -> {clique['speedup_at_median']:.1f}x   target >= 5x (peer capped at its time limit)")
    if clique["median_ms_where_peer_finished"] is not None:
        a, b = clique["median_ms_where_peer_finished"], clique["exact_median_ms_where_peer_finished"]
        print(f"  same, graphs peer finished {a:.3f} / {b:.3f}  -> {b / a:.1f}x")
    print("\ngated set (pooled over instances)")
    print(f"  {'outliers':>8} {'precision':>10} {'recall':>8} {'kept':>7} {'scale<10%':>10}")
    for row in inliers:
        print(f"  {row['outlier_ratio']:>8.2f} {row['precision']:>10.3f} {row['recall']:>8.3f} "
              f"{row['mean_kept']:>7.1f} {row['scale_within_10pct']:>10.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
