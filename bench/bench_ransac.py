"""Benchmark of the 9D RANSAC against Open3D's and SupeRANSAC's correspondence RANSAC.

Problems: 256 correspondences of a ~1 m object 2-3 m in front of the camera (rotation uniform on
SO(3), overall scale 0.3-3, per-axis ratios up to 1.8 in the anisotropic cases), 1 cm Gaussian noise
on the inliers, outliers uniform in the target's bounding box; outlier ratios 0.5, 0.8, 0.9;
anisotropic and isotropic; 50 seeded problems each. Every method gets the same inlier threshold
(docs/method.md step 8: ``max(0.30 r96, 0.08 m)``), confidence 0.999 and at most 300,000 iterations.

- ours: ``ransac_9d`` with MAGSAC-style scoring (``scoring="magsac"``), and with the config default
  (``"msac"``) as ``ours_msac``; no match weights (uniform sampling), since the peers get none.
- open3d (isotropic cases only; it estimates a similarity): ``registration_ransac_based_on_
  correspondence`` with ``TransformationEstimationPointToPoint(with_scaling=True)``, 3-point samples.
  It reports no iteration count.
- pysuperansac (rigid only): ``estimateRigidTransform`` on a rigid variant of each problem (the same
  rotation, translation, points and outliers with s = 1); our estimator runs on the same rigid
  problems for its ratio. Its 4x4 comes transposed.

Success: translation error < 5 cm, rotation error < 5 deg, max per-axis relative scale error < 5 %.
Run: ``.venv/bin/python bench/bench_ransac.py`` -> prints a table, writes bench/results/ransac.json.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sufleca.config import RansacConfig
from sufleca.geometry.transforms import random_rotation, rotation_angle_deg
from sufleca.robust import ransac_9d
from sufleca.robust.ransac import inlier_threshold
from sufleca.types import Transform9D

N_MATCHES = 256
N_PROBLEMS = 50
NOISE = 0.01
RATIOS = (0.5, 0.8, 0.9)
TOL = (0.05, 5.0, 0.05)
OUT = Path(__file__).resolve().parent / "results" / "ransac.json"


def make_problem(seed: int, outlier_ratio: float, anisotropic: bool, rigid: bool = False):
    """q_cam (N,3), p_cad (N,3) and the true T_cam_from_cad; ``rigid`` forces s = 1."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(0.3, 3.0)
    s = c * 1.8 ** rng.uniform(-0.5, 0.5, 3) if anisotropic else np.full(3, c)
    if rigid:
        s = np.ones(3)
    T = Transform9D(random_rotation(rng), np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5),
                                                    rng.uniform(2.0, 3.0)]), s)
    p = rng.uniform(-0.5, 0.5, (N_MATCHES, 3)) / s
    q = T.apply(p) + rng.normal(0, NOISE, (N_MATCHES, 3))
    n_out = round(outlier_ratio * N_MATCHES)
    out = rng.permutation(N_MATCHES)[:n_out]
    q[out] = rng.uniform(q.min(axis=0), q.max(axis=0), (n_out, 3))
    return q, p, T


def success(R, t, s, T: Transform9D) -> bool:
    if R is None:
        return False
    return bool(np.linalg.norm(t - T.t) < TOL[0] and rotation_angle_deg(R, T.R) < TOL[1]
                and np.max(np.abs(s / T.s - 1.0)) < TOL[2])


def split_similarity(M: np.ndarray):
    A = M[:3, :3]
    s = np.linalg.norm(A, axis=0)
    U, _, Vt = np.linalg.svd(A / s)
    return U @ Vt, M[:3, 3].copy(), s


def run_ours(q, p, cfg):
    t0 = time.perf_counter()
    res = ransac_9d(q, p, None, cfg)
    ms = (time.perf_counter() - t0) * 1e3
    if not res.ok:
        return ms, res.n_iterations, None, None, None
    return ms, res.n_iterations, res.T.R, res.T.t, res.T.s


def run_open3d(q, p, thr):
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(q))
    corr = o3d.utility.Vector2iVector(np.stack([np.arange(len(p))] * 2, axis=1).astype(np.int32))
    t0 = time.perf_counter()
    out = reg.registration_ransac_based_on_correspondence(
        src, tgt, corr, thr, reg.TransformationEstimationPointToPoint(with_scaling=True), 3, [],
        reg.RANSACConvergenceCriteria(300000, 0.999))
    ms = (time.perf_counter() - t0) * 1e3
    M = np.asarray(out.transformation)
    if (not np.all(np.isfinite(M)) or np.allclose(M, np.eye(4))
            or np.min(np.linalg.norm(M[:3, :3], axis=0)) < 1e-9):  # no model, or scale collapsed to 0
        return ms, None, None, None, None
    R, t, s = split_similarity(M)
    return ms, None, R, t, s


def run_superansac(q, p, thr):
    import pysuperansac as ps

    cfg = ps.RANSACSettings()
    cfg.inlier_threshold = thr
    cfg.confidence = 0.999
    cfg.min_iterations = 500
    cfg.max_iterations = 300000
    corr = np.ascontiguousarray(np.hstack([p, q]))
    bbox = list(np.ptp(p, axis=0)) + list(np.ptp(q, axis=0))
    t0 = time.perf_counter()
    M, inliers, _, n_it = ps.estimateRigidTransform(corr, bbox, config=cfg)
    ms = (time.perf_counter() - t0) * 1e3
    M = np.asarray(M).T  # pysuperansac returns the transpose of [R | t]
    if len(inliers) < 3 or not np.all(np.isfinite(M)):
        return ms, n_it, None, None, None
    return ms, int(n_it), M[:3, :3], M[:3, 3], np.ones(3)


def summarise(runs, truths):
    ms = [r[0] for r in runs]
    its = [r[1] for r in runs if r[1] is not None]
    ok = [success(r[2], r[3], r[4], T) for r, T in zip(runs, truths)]
    return {"median_ms": float(np.median(ms)),
            "median_iterations": float(np.median(its)) if its else None,
            "success_rate": float(np.mean(ok))}


def main() -> None:
    try:
        import open3d  # noqa: F401
        have_o3d = True
    except ImportError as exc:
        print(f"open3d unavailable ({exc}); its column stays empty")
        have_o3d = False
    try:
        import pysuperansac  # noqa: F401
        have_psa = True
    except ImportError as exc:
        print(f"pysuperansac unavailable ({exc}); its column stays empty")
        have_psa = False

    load_start = os.getloadavg()
    magsac = RansacConfig(scoring="magsac")
    msac = RansacConfig(scoring="msac")
    q0, p0, _ = make_problem(0, 0.5, True)
    ransac_9d(q0, p0, None, magsac)  # compile / load the numba kernels before timing

    cases = []
    for anisotropic in (True, False):
        for ratio in RATIOS:
            name = f"{'aniso' if anisotropic else 'iso'}_{ratio:.1f}"
            runs = {k: [] for k in ("ours", "ours_msac", "open3d", "ours_rigid", "pysuperansac")}
            truths, rigid_truths = [], []
            for k in tqdm(range(N_PROBLEMS), desc=name, leave=False):
                seed = 1000 * int(ratio * 10) + 100 * anisotropic + k
                q, p, T = make_problem(seed, ratio, anisotropic)
                truths.append(T)
                runs["ours"].append(run_ours(q, p, magsac.replace(seed=k)))
                runs["ours_msac"].append(run_ours(q, p, msac.replace(seed=k)))
                thr = inlier_threshold(q, magsac)
                if have_o3d and not anisotropic:
                    runs["open3d"].append(run_open3d(q, p, thr))
                if have_psa:
                    qr, pr, Tr = make_problem(seed, ratio, anisotropic, rigid=True)
                    rigid_truths.append(Tr)
                    runs["ours_rigid"].append(run_ours(qr, pr, magsac.replace(seed=k)))
                    runs["pysuperansac"].append(run_superansac(qr, pr, inlier_threshold(qr, magsac)))
            ours = summarise(runs["ours"], truths)
            case = {"name": name, "outlier_ratio": ratio, "anisotropic": anisotropic, "ours": ours,
                    "ours_msac": summarise(runs["ours_msac"], truths), "open3d": None, "pysuperansac": None}
            if runs["open3d"]:
                o3 = summarise(runs["open3d"], truths)
                o3["ratio_median_ms_ours_over_peer"] = ours["median_ms"] / o3["median_ms"]
                case["open3d"] = o3
            if runs["pysuperansac"]:
                ps_ = summarise(runs["pysuperansac"], rigid_truths)
                ours_rigid = summarise(runs["ours_rigid"], rigid_truths)
                ps_["ours_on_same_rigid_problems"] = ours_rigid
                ps_["ratio_median_ms_ours_over_peer"] = ours_rigid["median_ms"] / ps_["median_ms"]
                case["pysuperansac"] = ps_
            cases.append(case)

    def fmt(d, key, f):
        return "-" if d is None or d.get(key) is None else f.format(d[key])

    header = (f"{'case':<10} | {'ours ms':>8} {'its':>7} {'succ':>5} | {'msac ms':>8} {'succ':>5} | "
              f"{'o3d ms':>8} {'succ':>5} {'ratio':>6} | {'ours rig':>8} {'succ':>5} | "
              f"{'psa ms':>8} {'its':>7} {'succ':>5} {'ratio':>6}")
    print(header)
    print("-" * len(header))
    for c in cases:
        o, m, o3, ps_ = c["ours"], c["ours_msac"], c["open3d"], c["pysuperansac"]
        orig = ps_["ours_on_same_rigid_problems"] if ps_ else None
        print(f"{c['name']:<10} | {o['median_ms']:8.2f} {o['median_iterations']:7.0f} "
              f"{o['success_rate']:5.2f} | {m['median_ms']:8.2f} {m['success_rate']:5.2f} | "
              f"{fmt(o3, 'median_ms', '{:8.2f}'):>8} {fmt(o3, 'success_rate', '{:5.2f}'):>5} "
              f"{fmt(o3, 'ratio_median_ms_ours_over_peer', '{:6.2f}'):>6} | "
              f"{fmt(orig, 'median_ms', '{:8.2f}'):>8} {fmt(orig, 'success_rate', '{:5.2f}'):>5} | "
              f"{fmt(ps_, 'median_ms', '{:8.2f}'):>8} {fmt(ps_, 'median_iterations', '{:7.0f}'):>7} "
              f"{fmt(ps_, 'success_rate', '{:5.2f}'):>5} "
              f"{fmt(ps_, 'ratio_median_ms_ours_over_peer', '{:6.2f}'):>6}")
    print("ratio = median ms ours / median ms peer (ours on the same problems: the iso case for open3d, "
          "the rigid variant for pysuperansac)")

    OUT.parent.mkdir(parents=True, exist_ok=True)
    meta = {"n_matches": N_MATCHES, "n_problems": N_PROBLEMS, "noise_m": NOISE,
            "success_tolerance": {"translation_m": TOL[0], "rotation_deg": TOL[1], "scale_rel": TOL[2]},
            "ours_config": magsac.to_dict(), "machine": platform.platform(), "cpu_count": os.cpu_count(),
            "threads_note": "ours is single-threaded; Open3D and pysuperansac use their default threads",
            "load_average_start_end": [list(load_start), list(os.getloadavg())]}
    OUT.write_text(json.dumps({"meta": meta, "cases": cases}, indent=2) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
