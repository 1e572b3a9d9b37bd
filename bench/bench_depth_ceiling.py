"""What a degraded depth map alone costs the accuracy: the ceiling of the synthetic benchmark.

A perfect alignment to monocular-like depth (``sufleca data make --degrade mono``: a global scale
in [0.9, 1.1] and a smooth warp) places the object where the degraded depth puts it. Per annotated
instance (mask >= 500 pixels with depth), the centroid moves along its ray by
``|median(depth / depth_gt) - 1| * distance``. The fraction of instances under the translation
threshold is an upper bound of the benchmark's instance accuracy on that split, whatever the
features. The baseline is the same measure on the split's ground-truth depth (0 by construction:
it checks the reading). Prints a table, writes bench/results/depth_ceiling.json.

    .venv/bin/python bench/bench_depth_ceiling.py --data ../datasets/test_mono
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sufleca.data.dataset import FrameDataset


def shifts(ds: FrameDataset, use_gt: bool, min_pixels: int = 500) -> np.ndarray:
    out = []
    for fr in ds:
        d = np.asarray(fr.depth_gt if use_gt else fr.depth)
        g = np.asarray(fr.depth_gt)
        for o in fr.objects:
            m = (np.asarray(fr.masks) == o.instance_id) & (d > 0) & (g > 0)
            if m.sum() < min_pixels:
                continue
            out.append(abs(float(np.median(d[m] / g[m])) - 1) * float(np.linalg.norm(o.T_cam_from_cad.t)))
    return np.asarray(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a split written by `sufleca data make`")
    ap.add_argument("--threshold", type=float, default=0.20, help="translation threshold, metres")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "depth_ceiling.json"))
    args = ap.parse_args()
    ds = FrameDataset(args.data)
    t0 = time.perf_counter()
    rows = {}
    for name, use_gt in (("input depth", False), ("gt depth (baseline)", True)):
        e = shifts(ds, use_gt)
        rows[name] = {"n_instances": len(e), "median_shift_m": float(np.median(e)),
                      "frac_under_threshold": float(np.mean(e <= args.threshold)),
                      "frac_under_half_threshold": float(np.mean(e <= args.threshold / 2))}
    full, half = f"<= {args.threshold:.2f} m", f"<= {args.threshold / 2:.2f} m"
    print(f"{'depth':22} {'n':>5} {'median shift m':>15} {full:>10} {half:>10}")
    for name, r in rows.items():
        print(f"{name:22} {r['n_instances']:>5} {r['median_shift_m']:>15.3f} {r['frac_under_threshold']:>10.3f} "
              f"{r['frac_under_half_threshold']:>10.3f}")
    result = {"data": ds.make_command(), "degrade": ds.info.get("degrade"), "threshold_m": args.threshold,
              "rows": rows, "seconds": time.perf_counter() - t0}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
